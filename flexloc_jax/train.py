"""Training: `bin/train --config=configs/NAME.py[:SIZE] --workdir=DIR` calls `train_and_evaluate(config, workdir)`.

Stages (each commented below where it happens):
  1. data: resolve `config.data.root` (simulate the default synthetic dataset when absent), open the
     cached train/val/test splits;
  2. model and optimizer: build from the config, init, optionally load ImageNet ResNet weights and the
     pretrained transformer backbones (`pretrain` stage), Adam with frozen stages masked out;
  3. resume: restore the newest checkpoint of the workdir (model, optimizer, data position) if any;
  4. loop: jitted `train_step` (modality dropout drawn inside), progress line, JSONL metrics,
     validation + checkpoints every `train.eval_every` steps, NaN/inf stop;
  5. test: evaluate the best checkpoint on the test views.

Devices (flexloc_jax/sharding.py, config.sharding): the steps are jitted once over a mesh of every device of
every process, with explicit in/out shardings: the batch split over the mesh, parameters and optimizer state
replicated (or split by the config's FSDP rules). Each process reads only its rows of each global batch. Only
process 0 writes config.json, metrics.jsonl and the progress lines; orbax writes checkpoints collectively.
With one device this is the plain single-device program.

BatchNorm, as the reference does (ARCHITECTURE_REFERENCE.md 10.6): every BatchNorm, also in the frozen
ResNet stages, runs in training mode during training (batch statistics, running statistics updated);
evaluation uses the running statistics. Frozen stages only stop their parameters from changing.

Shape letters: B batch, N nodes, M modalities.
"""
from __future__ import annotations

import collections.abc
import functools
import hashlib
import json
import math
import os
import sys
import time
from typing import Any, Callable, Optional

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct

from flexloc_jax import checkpointing, models, sharding
from flexloc_jax.nn import heads

SPLITS = ("train", "val", "test")
INPUT_KEYS = ("camera", "depth", "audio", "radar")


class TrainState(struct.PyTreeNode):
  """Everything that changes during training, as one pytree."""
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any

  def model_variables(self):
    return {"params": self.params, "batch_stats": self.batch_stats}


# ------------------------------------------------------------------------------------------ optimizer


def make_optimizer(config, params, spec: models.ModelSpec) -> optax.GradientTransformation:
  """Adam (PyTorch defaults) at `train.learning_rate`, optional global-norm clipping; frozen params masked."""
  t = config.train
  tx = optax.adam(t.learning_rate, b1=0.9, b2=0.999, eps=1e-8)
  if t.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(t.grad_clip_norm), tx)
  labels = jax.tree.map(lambda trainable: "train" if trainable else "frozen", models.frozen_mask(params, spec))
  transforms = {"train": tx, "frozen": optax.set_to_zero()}
  if not t.cln_lr_scale > 0:
    raise ValueError(f"config.train.cln_lr_scale: {t.cln_lr_scale}; expected a learning-rate multiplier > 0")
  if t.cln_lr_scale != 1.0:  # CLN's PoseExpand networks at their own learning rate.
    expand = models.pose_expand_mask(params)
    labels = jax.tree.map(lambda label, is_expand: "expand" if is_expand and label == "train" else label,
                          labels, expand)
    transforms["expand"] = optax.chain(tx, optax.scale(t.cln_lr_scale))
  return optax.multi_transform(transforms, labels)


# ------------------------------------------------------------------------------------------ steps


def draw_modality_keep(rng: jax.Array, rows: int, num_modalities: int, keep_prob: float) -> jax.Array:
  """(rows, M) bool: each modality kept with `keep_prob`, each row redrawn until it keeps at least one.

  This is the reference's rule (ARCHITECTURE_REFERENCE.md 6): with p = 0.5 it is a uniform draw over the
  2^M - 1 non-empty subsets. Rows are independent, so only empty rows are redrawn.
  """
  def draw(i):
    return jax.random.bernoulli(jax.random.fold_in(rng, i), keep_prob, (rows, num_modalities))

  def not_done(carry):
    return ~jnp.all(jnp.any(carry[1], axis=-1))

  def redraw(carry):
    i, keep = carry
    fresh = draw(i)
    return i + 1, jnp.where(jnp.any(keep, axis=-1, keepdims=True), keep, fresh)

  return jax.lax.while_loop(not_done, redraw, (jnp.int32(1), draw(0)))[1]


def make_train_step(model: models.FlexLoc, config, tx: optax.GradientTransformation) -> Callable:
  """The pure step `train_step(state, batch, rng) -> (state, metrics)`; jit it once.

  Modality dropout is drawn from `rng` (per batch, or per sample with `train.per_sample_dropout`) and
  AND-ed into the availability mask. A non-finite loss or gradient leaves the state unchanged and reports
  `finite = False`, a gradient norm above `train.max_grad_norm` likewise with `exploded = True`, so the
  caller can stop with the last good state intact.
  """
  t = config.train
  num_modalities = len(model.spec.modalities)

  def train_step(state: TrainState, batch, rng):
    trainable = models.frozen_mask(state.params, model.spec)  # static bools, from the parameter names
    keep_rng, dropout_rng = jax.random.split(rng)
    b = batch["target"].shape[0]
    keep = draw_modality_keep(keep_rng, b if t.per_sample_dropout else 1, num_modalities, t.modality_keep_prob)
    mask = batch["modality_mask"] & keep[:, None, :]                 # (B, N, M)
    # A sample whose kept modalities are all missing has no tokens: it gives no loss.
    weight = batch["valid"] & jnp.any(mask, axis=(1, 2))
    inputs = {k: batch[k] for k in model.spec.modalities}

    def loss_fn(params):
      # Frozen stages get no weight gradients: stop_gradient lets XLA drop their backward entirely (with
      # the stem and layer1..K frozen, nothing before layer K+1 needs a gradient at all).
      params = jax.tree.map(lambda p, keep: p if keep else jax.lax.stop_gradient(p), params, trainable)
      outputs, updates = model.apply(
          {"params": params, "batch_stats": state.batch_stats}, inputs, batch["pose7"], mask, train=True,
          rngs={"dropout": dropout_rng}, mutable=["batch_stats"])
      loss, terms = models.training_loss(model.spec, outputs, batch, mask, weight, t.mse_weight)
      loss = jnp.where(state.step == t.fault_nan_step, jnp.nan, loss)  # test hook for the NaN guard
      return loss, (terms, updates.get("batch_stats", state.batch_stats))

    (loss, (terms, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    # Test hook for the exploding-gradient guard: scale every gradient at step train.fault_grad_scale_step.
    grad_scale = jnp.where(state.step == t.fault_grad_scale_step, t.fault_grad_scale, 1.0)
    grads = jax.tree.map(lambda g: g * grad_scale.astype(g.dtype), grads)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    grad_norm = optax.global_norm(grads)  # Before clipping: what the explosion guard looks at.
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    exploded = (t.max_grad_norm > 0) & (grad_norm > t.max_grad_norm)
    ok = finite & ~exploded  # A bad step leaves the state unchanged; the loop then stops.
    keep_old = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
    new_state = TrainState(step=state.step + 1,
                           params=keep_old(params, state.params),
                           batch_stats=keep_old(batch_stats, state.batch_stats),
                           opt_state=keep_old(opt_state, state.opt_state))
    metrics = {"loss": loss, **terms, "grad_norm": grad_norm, "param_norm": optax.global_norm(params),
               "modalities_kept": jnp.mean(jnp.sum(keep, -1).astype(jnp.float32)), "finite": finite,
               "exploded": exploded}
    return new_state, metrics

  return train_step


def make_eval_step(model: models.FlexLoc) -> Callable:
  """`eval_step(variables, batch) -> (mean (B, 2), cov (B, 2, 2))` in global (x, z) cm, with every
  available modality."""
  def eval_step(variables, batch):
    inputs = {k: batch[k] for k in model.spec.modalities}
    outputs = model.apply(variables, inputs, batch["pose7"], batch["modality_mask"], train=False)
    return models.global_gaussian(model.spec, outputs, batch, batch["modality_mask"])
  return eval_step


STEP_KEYS = INPUT_KEYS + ("pose7", "modality_mask", "target", "valid", "node_rot", "node_pos")
META_KEYS = ("target", "view", "frame", "timestamp", "modality_mask")  # Host columns `predict` returns.


def host_inputs(batch: dict) -> dict:
  """The host arrays of a batch that the steps read."""
  return {k: v for k, v in batch.items() if k in STEP_KEYS}


def to_device(batch: dict) -> dict:
  """Host numpy batch -> device arrays (only the keys the steps read)."""
  return {k: jnp.asarray(v) for k, v in host_inputs(batch).items()}


def jit_train_step(model, config, tx, state_sharding, batch_sharding) -> Callable:
  """`make_train_step` jitted over the mesh: state in and out with `state_sharding`, batch split with
  `batch_sharding`, rng and metrics replicated; the input state is donated."""
  repl = sharding.replicated(batch_sharding.mesh)
  return jax.jit(make_train_step(model, config, tx), in_shardings=(state_sharding, batch_sharding, repl),
                 out_shardings=(state_sharding, repl), donate_argnums=0)


def jit_eval_step(model, variables_sharding, batch_sharding) -> Callable:
  """`make_eval_step` jitted over the mesh; the (mean, cov) outputs are replicated, so every process has them."""
  return jax.jit(make_eval_step(model), in_shardings=(variables_sharding, batch_sharding),
                 out_shardings=sharding.replicated(batch_sharding.mesh))


# ------------------------------------------------------------------------------------------ data


def resolve_data_root(config) -> str:
  """`config.data.root`, simulated first when absent and `data.simulate_if_missing` (the embedded default)."""
  d = config.data
  root = os.path.abspath(d.root)
  if all(os.path.isdir(os.path.join(root, s)) for s in SPLITS):
    return root
  if os.path.exists(root) and not d.simulate_if_missing:
    missing = [s for s in SPLITS if not os.path.isdir(os.path.join(root, s))]
    raise FileNotFoundError(f"config.data.root: {root} lacks split directories {missing} (expected train/ val/ test/)")
  if not d.simulate_if_missing:
    raise FileNotFoundError(f"config.data.root: {root} does not exist and data.simulate_if_missing is False")
  if os.path.exists(root):
    raise FileExistsError(f"config.data.root: {root} exists but is not a complete dataset (train/ val/ test/)")
  from flexloc_jax.data import simulate
  print(f"data: {root} is absent; simulating the synthetic '{d.sim_preset}' dataset (seed {d.sim_seed})",
        file=sys.stderr, flush=True)
  try:
    simulate.simulate_dataset(root, preset=d.sim_preset, seed=d.sim_seed, progress=True)
  except FileExistsError:
    pass  # Another process finished the same simulation first.
  return root


def open_splits(config, root: str, names=SPLITS) -> dict:
  from flexloc_jax.data import pipeline
  cache = config.data.cache_dir or None
  return {name: pipeline.open_split(os.path.join(root, name), config.data, cache) for name in names}


class SubsetSplit:
  """A view of a CachedSplit restricted to some frame indices (the pretraining stage, data.train_views).

  View ids, `view_names` and `meta` stay those of the whole split; `arrays[name]` holds the subset's rows.
  """

  def __init__(self, split, indices):
    self.split = split
    self.indices = np.asarray(indices, np.int64)
    self.cache_dir = f"{split.cache_dir}[{len(self.indices)} frames]"

  def __len__(self):
    return len(self.indices)

  def get(self, idx, keys=None):
    idx = self.indices[np.asarray(idx)]
    return self.split.get(idx) if keys is None else self.split.get(idx, keys=keys)

  @property
  def arrays(self) -> dict:
    """{name: lazily indexed rows}: `arrays[name]` reads the subset's rows of the split's array."""
    return _SubsetArrays(self.split.arrays, self.indices)

  @property
  def meta(self) -> dict:
    return self.split.meta

  @property
  def view_names(self) -> list:
    return self.split.view_names

  @property
  def num_views(self) -> int:
    return self.split.num_views

  @property
  def modalities(self) -> tuple:
    return self.split.modalities


class _SubsetArrays(collections.abc.Mapping):
  def __init__(self, arrays, indices):
    self._arrays, self._indices = arrays, indices

  def __getitem__(self, name):
    return np.asarray(self._arrays[name][self._indices])

  def __iter__(self):
    return iter(self._arrays)

  def __len__(self):
    return len(self._arrays)


def train_view_frames(config, train_split) -> tuple[np.ndarray, np.ndarray]:
  """(trained rows, held-out rows) of the train split under `data.train_views` and `data.train_fraction`.

  The trained views are `data.train_views` (indices within the split or view names; () = all). Of each,
  its frames in time order are split at `train_fraction`: the first part is trained on, the rest held out
  (bin/evaluate --split=heldout). The defaults train on every row and hold out none.
  """
  d = config.data
  names = list(train_split.view_names)
  view = np.asarray(train_split.arrays["view"][:])
  if not 0 < d.train_fraction <= 1:
    raise ValueError(f"config.data.train_fraction: expected in (0, 1], got {d.train_fraction}")
  chosen = []
  for v in (d.train_views or range(len(names))):
    if isinstance(v, str) and v in names:
      chosen.append(names.index(v))
    elif isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= v < len(names):
      chosen.append(int(v))
    else:
      raise ValueError(f"config.data.train_views: {v!r} is not a train view (indices 0..{len(names) - 1} or "
                       f"names {', '.join(names)})")
  if d.train_views and config.pretrain.enabled and config.pretrain.view not in chosen:
    raise ValueError(f"config.pretrain.view {config.pretrain.view} is not among config.data.train_views "
                     f"{tuple(d.train_views)}: pretraining would see untrained views")
  timestamp = np.asarray(train_split.arrays["timestamp"][:])
  trained, held_out = [], []
  for v in sorted(set(chosen)):
    rows = np.nonzero(view == v)[0]
    rows = rows[np.argsort(timestamp[rows], kind="stable")]
    cut = len(rows) if d.train_fraction >= 1 else int(round(d.train_fraction * len(rows)))
    trained.append(rows[:cut])
    held_out.append(rows[cut:])
  cat = lambda parts: np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
  return cat(trained), cat(held_out)


def restrict_train_split(config, train_split):
  """The train split itself by default, else the SubsetSplit of the rows `train_view_frames` trains on."""
  if not config.data.train_views and config.data.train_fraction >= 1:
    return train_split
  return SubsetSplit(train_split, train_view_frames(config, train_split)[0])


# ------------------------------------------------------------------------------------------ evaluation


def predict(eval_step, variables, split, batch_size: int, mesh=None) -> dict:
  """Runs `eval_step` over a whole split in frame order; returns host arrays for the valid rows.

  `mesh` None: host batches go to the default device (`eval_step` a plain jit). With a mesh (`eval_step`
  from `jit_eval_step`), each process reads only its rows of each batch for the model, plus the few
  metadata columns of the whole batch (every process returns the full predictions).
  """
  from flexloc_jax.data import pipeline
  out = {k: [] for k in ("mean", "cov") + META_KEYS}
  if mesh is None:
    batches = ((to_device(b), b) for b in pipeline.BatchIterator(split, batch_size, shuffle=False,
                                                                 drop_remainder=False))
  else:
    batch_sh = sharding.batch_sharding(mesh)
    index, count = sharding.process_shard(batch_sh, batch_size)
    local = pipeline.BatchIterator(split, batch_size, shuffle=False, drop_remainder=False, shard_index=index,
                                   shard_count=count)
    meta = pipeline.BatchIterator(split, batch_size, shuffle=False, drop_remainder=False,
                                  keys=META_KEYS) if count > 1 else None
    batches = ((sharding.shard_batch(host_inputs(b), batch_sh, batch_size), next(meta) if meta else b)
               for b in local)
  for device_batch, batch in batches:
    mean, cov = sharding.to_host(eval_step(variables, device_batch))
    v = batch["valid"]
    out["mean"].append(mean[v])
    out["cov"].append(cov[v])
    for k in META_KEYS:
      out[k].append(batch[k][v])
  return {k: np.concatenate(v) for k, v in out.items()}


def distance_metrics(pred: dict) -> dict:
  """Mean/median distance (cm) and the reference's median per-sample MSE (element sorted[n // 2])."""
  dist = np.linalg.norm(pred["mean"] - pred["target"], axis=-1)
  mse = np.mean((pred["mean"] - pred["target"]) ** 2, axis=-1)
  return {"mean_dist_cm": float(dist.mean()), "median_dist_cm": float(np.median(dist)),
          "median_mse": float(np.sort(mse)[len(mse) // 2]), "frames": int(len(dist))}


def per_view_distance(pred: dict, view_names) -> dict:
  dist = np.linalg.norm(pred["mean"] - pred["target"], axis=-1)
  return {view_names[v]: float(dist[pred["view"] == v].mean()) for v in np.unique(pred["view"])}


# ------------------------------------------------------------------------------------------ logging


class MetricWriter:
  """JSONL metrics in the workdir (appended across resumes), plus TensorBoard when tensorboardX exists."""

  def __init__(self, workdir: str, active: bool = True):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.active = active  # False on processes other than 0: they write nothing.
    self.tb = None
    if not active:
      return
    try:
      from tensorboardX import SummaryWriter
      self.tb = SummaryWriter(os.path.join(workdir, "tb"))
    except ImportError:
      pass

  def write(self, step: int, kind: str, metrics: dict) -> None:
    if not self.active:
      return
    row = {"step": int(step), "kind": kind, "time": time.time(),
           **{k: (float(v) if np.ndim(v) == 0 else v) for k, v in metrics.items()}}
    with open(self.path, "a") as fh:
      fh.write(json.dumps(row) + "\n")
    if self.tb is not None:
      for k, v in metrics.items():
        if np.ndim(v) == 0:
          self.tb.add_scalar(f"{kind}/{k}", float(v), step)

  def close(self) -> None:
    if self.tb is not None:
      self.tb.close()


def _fmt_eta(seconds: float) -> str:
  seconds = max(0, int(seconds))
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def log(msg: str) -> None:
  """A progress line on stderr, from process 0 only."""
  if jax.process_count() == 1 or jax.process_index() == 0:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------ pretraining


def merge_pretrained(target, pretrained, absent_ok=lambda key: False):
  """`target` (a nested dict of arrays) with every leaf that `pretrained` also has replaced by its value; a
  leaf of `pretrained` that `target` lacks, or of another shape, is an error naming its path, unless
  `absent_ok(key)` for a key the target lacks (such a subtree is dropped)."""
  out = dict(flax.core.unfreeze(target))
  for key, value in flax.core.unfreeze(pretrained).items():
    if key not in out:
      if absent_ok(key):
        continue
      raise ValueError(f"pretrained backbone: {key!r} is not in the model (has {sorted(out)})")
    if isinstance(value, dict):
      out[key] = merge_pretrained(out[key], value, absent_ok)
    else:
      if tuple(np.shape(value)) != tuple(np.shape(out[key])):
        raise ValueError(f"pretrained backbone: {key!r} has shape {np.shape(value)}, the model {np.shape(out[key])}")
      out[key] = jnp.asarray(value)
  return out


def pretrain_backbones(config, workdir: str, train_split, mesh=None) -> dict:
  """The paper's backbone pretraining: each backbone of `pretrain.modalities` (the paper: audio, radar) is
  trained alone (its modality only, no conditioning) on the first `pretrain.frames` frames of training view
  `pretrain.view`.

  The result is cached as `<cache>/<modality>-<key>.msgpack` (written atomically, by process 0), where
  `<cache>` is `pretrain.cache_dir` (default `<workdir>/pretrain`) and `<key>` a hash of everything the
  pretraining depends on (its config, seed and frames), so a resumed run does not pretrain again and runs
  that share a cache directory (bin/reproduce: every variant of one seed) pretrain each backbone once.
  `mesh`: data parallel as the main loop (default: every device). Returns {modality: backbone params}.
  """
  p = config.pretrain
  out = {}
  idx = np.nonzero(train_split.arrays["view"][:] == p.view)[0][: p.frames]
  if len(idx) < config.train.batch_size:
    raise ValueError(f"pretrain: view {p.view} of the train split has {len(idx)} frames, fewer than the batch size")
  cache = p.cache_dir or os.path.join(workdir, "pretrain")
  shared = bool(p.cache_dir) and jax.process_count() == 1
  # With a shared cache, backbones another process is pretraining come last (meanwhile this one pretrains
  # the others), so two runs starting together split the work instead of one waiting for the other.
  todo, deferred = list(p.modalities), []
  while todo or deferred:
    waiting = not todo  # only deferred ones left: wait for their holders now
    modality = todo.pop(0) if todo else deferred.pop(0)
    cfg = ml_collections.ConfigDict(config.to_dict())
    cfg.model.conditioning = "none"
    cfg.data.modalities = (modality,)
    cfg.train.learning_rate = p.learning_rate
    cfg.train.modality_keep_prob = 1.0
    m_index = list(config.data.modalities).index(modality)
    key = _pretrain_key(cfg, config.seed + 1000 + m_index, idx)
    path = os.path.join(cache, f"{modality}-{key}.msgpack")
    release = lambda: None
    if not os.path.exists(path) and shared:
      release = _claim_pretraining(path, wait=waiting)
      if release is None:
        deferred.append(modality)
        continue
    if os.path.exists(path):
      with open(path, "rb") as fh:
        out[modality] = flax.serialization.msgpack_restore(fh.read())
      log(f"pretrain: {modality} backbone from {path}")
      continue
    subset = SubsetSplit(train_split, idx)
    select = lambda b: {**b, "modality_mask": b["modality_mask"][..., [m_index]]}
    log(f"pretrain: {modality} backbone, {p.steps} steps on {len(idx)} frames of train view {p.view}")
    state, model, _ = _fit(cfg, subset, p.steps, select=select, seed=config.seed + 1000 + m_index,
                           label=f"pretrain/{modality}", mesh=mesh)
    params = sharding.to_host(state.params[f"{modality}_backbone"])
    if sharding.is_primary():
      os.makedirs(os.path.dirname(path), exist_ok=True)
      tmp = f"{path}.tmp-{os.getpid()}"
      with open(tmp, "wb") as fh:
        fh.write(flax.serialization.msgpack_serialize(params))
      os.replace(tmp, path)
    release()
    out[modality] = params
  return out


def _claim_pretraining(path: str, poll_s: float = 2.0, wait: bool = True) -> Optional[Callable[[], None]]:
  """With a shared cache, in a single-process run: when another live process is already pretraining `path`
  (its `<path>.lock` holds that pid), waits until it has written `path` or died, instead of computing the same
  backbone twice (`wait` False: returns None at once). Otherwise takes the lock. Returns the function that
  releases it (a no-op when not taken)."""
  lock = f"{path}.lock"
  os.makedirs(os.path.dirname(path), exist_ok=True)
  announced = False
  while not os.path.exists(path):
    try:
      fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
      try:
        text = open(lock).read().strip()
        age = time.time() - os.path.getmtime(lock)
      except OSError:
        continue  # released meanwhile
      alive = False
      if text.isdigit():
        try:
          os.kill(int(text), 0)
          alive = True
        except OSError:
          pass
      elif age < 30:
        alive = True  # just created, the pid not yet written
      if not alive:  # the holder died: take the lock over
        try:
          os.remove(lock)
        except OSError:
          pass
        continue
      if not wait:
        return None
      if not announced:
        log(f"pretrain: waiting for process {text}, which is pretraining {os.path.basename(path)}")
        announced = True
      time.sleep(poll_s)
      continue
    with os.fdopen(fd, "w") as fh:
      fh.write(str(os.getpid()))

    def release():
      try:
        if open(lock).read().strip() == str(os.getpid()):
          os.remove(lock)
      except OSError:
        pass
    return release
  return lambda: None


def _pretrain_key(cfg, seed: int, idx) -> str:
  """A short hash of what one backbone's pretraining depends on: the pretraining config (data, model, the
  train fields it uses, the pretrain section), the seed, the frames and the data they come from."""
  d = cfg.to_dict()
  parts = {"data": {k: v for k, v in d["data"].items() if k not in ("cache_dir", "simulate_if_missing")},
           "model": d["model"], "pretrain": {k: v for k, v in d["pretrain"].items() if k != "cache_dir"},
           "train": {k: d["train"][k] for k in ("batch_size", "learning_rate", "mse_weight", "grad_clip_norm")},
           "seed": seed, "frames": hashlib.sha256(np.asarray(idx, np.int64).tobytes()).hexdigest()}
  parts["data"]["root"] = os.path.abspath(parts["data"]["root"])
  return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _fit(cfg, split, steps: int, *, select=lambda b: b, seed: int, label: str, mesh=None):
  """A plain training loop without checkpoints (the pretraining stage), data parallel over `mesh`."""
  from flexloc_jax.data import pipeline
  mesh = sharding.make_mesh(cfg) if mesh is None else mesh
  model = models.build_model(cfg)
  variables = models.init_variables(model, jax.random.key(seed), cfg)
  tx = make_optimizer(cfg, variables["params"], model.spec)
  state = TrainState(jnp.int32(0), variables["params"], variables.get("batch_stats", {}),
                     tx.init(variables["params"]))
  state_sh = sharding.state_shardings(state, mesh, cfg)
  state = sharding.put_global(state, state_sh)
  batch_sh = sharding.batch_sharding(mesh)
  b = cfg.train.batch_size
  step_fn = jit_train_step(model, cfg, tx, state_sh, batch_sh)
  shard = sharding.process_shard(batch_sh, b)
  it = pipeline.BatchIterator(split, b, shuffle=True, seed=seed, shard_index=shard[0], shard_count=shard[1])
  base = jax.random.key(seed)
  t0 = time.time()
  metrics = {}
  for i in range(steps):
    batch = sharding.shard_batch(host_inputs(select(next(it))), batch_sh, b)
    state, metrics = step_fn(state, batch, jax.random.fold_in(base, i))
    if (i + 1) % max(1, cfg.train.log_every) == 0 or i + 1 == steps:
      m = jax.device_get(metrics)
      log(f"{label} step {i + 1}/{steps} loss {m['loss']:.3f} dist {m['dist_cm']:.1f} cm "
          f"({(i + 1) / (time.time() - t0):.1f} steps/s)")
  return state, model, metrics


# ------------------------------------------------------------------------------------------ main loop


def _check_workdir(workdir: str) -> None:
  """Fails before any compute when the workdir cannot be written (read-only, full disk)."""
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise NotADirectoryError(f"workdir {workdir}: exists and is not a directory")
  try:
    os.makedirs(workdir, exist_ok=True)
  except OSError as e:
    raise OSError(f"workdir {workdir}: cannot be created ({e.strerror or e})") from None
  probe = os.path.join(workdir, f".write-probe-{jax.process_index()}-{os.getpid()}")
  try:
    with open(probe, "wb") as fh:
      fh.write(b"\0" * (1 << 20))  # 1 MiB: a full disk fails here, not at the first checkpoint.
      fh.flush()
      os.fsync(fh.fileno())
  except OSError as e:
    raise OSError(f"workdir {workdir}: not writable ({e.strerror or e})") from None
  finally:
    try:
      os.remove(probe)
    except OSError:
      pass


def checkpoint_bytes(config) -> int:
  """Bytes of one checkpoint's arrays, uncompressed: model variables plus Adam's two moments of the params
  (shapes only: jax.eval_shape, no compile, no data)."""
  nbytes = lambda tree: int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))
  abstract = models.abstract_variables(models.build_model(config), config)
  return nbytes(abstract) + 2 * nbytes(abstract["params"])


def _check_free_space(workdir: str, config, keep: int) -> None:
  """Fails before training when the workdir's filesystem cannot hold the checkpoints this run will keep:
  `keep` latest + 1 best + 1 being written, each about `checkpoint_bytes(config)` (a full disk)."""
  one = checkpoint_bytes(config)
  need = (keep + 2) * one + (1 << 20)
  st = os.statvfs(workdir)
  free = st.f_bavail * st.f_frsize
  if free < need:
    mib = lambda n: f"{n / (1 << 20):.1f} MiB"
    raise OSError(f"workdir {workdir}: only {mib(free)} free, but checkpoints need about {mib(need)} "
                  f"({keep} latest + 1 best + 1 being written, {mib(one)} each); free space or use another --workdir")


def _require(cond: bool, key: str, expected: str, got) -> None:
  if not cond:
    raise ValueError(f"config.{key}: expected {expected}, got {got!r}")


def _positive_ints(value, n: int) -> bool:
  try:
    v = tuple(value)
  except TypeError:
    return False
  return len(v) == n and all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0 for x in v)


def validate_config(config) -> None:
  """Config faults that would only show up later: one clear line before any compute (and before the
  workdir is created)."""
  t, d, m, p = config.train, config.data, config.model, config.pretrain
  _require(t.batch_size >= 1, "train.batch_size", ">= 1", t.batch_size)
  _require(t.eval_batch_size >= 1, "train.eval_batch_size", ">= 1", t.eval_batch_size)
  _require(t.num_steps >= 0, "train.num_steps", ">= 0", t.num_steps)
  _require(0 < t.modality_keep_prob <= 1, "train.modality_keep_prob", "in (0, 1]", t.modality_keep_prob)
  _require(t.log_every >= 1, "train.log_every", ">= 1", t.log_every)
  _require(t.eval_every >= 1, "train.eval_every", ">= 1", t.eval_every)
  _require(t.keep_checkpoints >= 1, "train.keep_checkpoints", ">= 1", t.keep_checkpoints)
  _require(math.isfinite(t.learning_rate) and t.learning_rate > 0, "train.learning_rate", "a finite value > 0",
           t.learning_rate)
  _require(t.grad_clip_norm >= 0, "train.grad_clip_norm", ">= 0 (0 disables)", t.grad_clip_norm)
  _require(t.max_grad_norm >= 0, "train.max_grad_norm", ">= 0 (0 disables)", t.max_grad_norm)
  _require(t.fault_kill_in_save_phase in ("write", "manifest"), "train.fault_kill_in_save_phase",
           "'write' or 'manifest'", t.fault_kill_in_save_phase)
  _require(d.num_nodes >= 1, "data.num_nodes", ">= 1", d.num_nodes)
  for key in ("camera_hw", "depth_hw", "radar_hw"):
    _require(_positive_ints(d[key], 2), f"data.{key}", "two positive integers (H, W)", d[key])
  _require(_positive_ints(m.radar_patch, 2), "model.radar_patch", "two positive integers", m.radar_patch)
  for key in ("audio_len", "audio_channels"):
    _require(d[key] >= 1, f"data.{key}", ">= 1", d[key])
  for key in ("audio_window", "audio_hop", "audio_pos_len"):
    _require(m[key] >= 1, f"model.{key}", ">= 1", m[key])
  _require(d.radar_std > 0, "data.radar_std", "> 0", d.radar_std)
  r, dop = d.radar_hw
  p1, p2 = m.radar_patch
  if r % p1 or dop % p2:
    raise ValueError(f"config.model.radar_patch {tuple(m.radar_patch)} does not divide "
                     f"config.data.radar_hw {tuple(d.radar_hw)}")
  n_win = (d.audio_len - m.audio_window) // m.audio_hop + 1
  if m.audio_window > d.audio_len or n_win + 1 > m.audio_pos_len:
    raise ValueError(f"config.model.audio_pos_len {m.audio_pos_len} < {n_win + 1} audio tokens "
                     f"(audio_len {d.audio_len}, window {m.audio_window}, hop {m.audio_hop})")
  for name in ("camera_hw", "depth_hw"):
    h, w = d[name]
    if h < 8 or w < 8:
      raise ValueError(f"config.data.{name} {(h, w)}: ResNet-18 needs inputs of at least 8x8")
  bad = [x for x in p.modalities if x not in d.modalities] if p.enabled else []
  _require(not bad, "pretrain.modalities", f"modalities among config.data.modalities {tuple(d.modalities)}",
           tuple(p.modalities))
  _require(not (p.enabled and m.imagenet_weights and set(p.modalities) & set(models.IMAGE_MODALITIES)),
           "pretrain.modalities", "no camera/depth when model.imagenet_weights loads them", tuple(p.modalities))
  _require(p.steps >= 0, "pretrain.steps", ">= 0", p.steps)
  models.ModelSpec.from_config(config)


def _check_data_root(config) -> None:
  """A missing data root with simulation off: said before the workdir is created (resolve_data_root would
  say the same later)."""
  d = config.data
  if not d.simulate_if_missing:
    root = os.path.abspath(d.root)
    missing = [s for s in SPLITS if not os.path.isdir(os.path.join(root, s))]
    if missing:
      raise FileNotFoundError(f"config.data.root: {root} " + (
          f"lacks split directories {missing} (expected train/ val/ test/)" if os.path.isdir(root) else
          "does not exist and data.simulate_if_missing is False"))


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Trains `config` in `workdir` (resuming from its newest checkpoint) and evaluates the best checkpoint
  on the test split. Returns the final summary (also written to `<workdir>/results.json`).

  SIGTERM/SIGINT (flexloc_jax.interrupt): in the training loop the first one saves a checkpoint after the
  current step and raises `interrupt.Interrupted` (bin/train: exit 0); before the loop it raises at once
  (nothing new to save); a second signal ends the process at once.
  """
  from flexloc_jax import interrupt
  with interrupt.StopOnSignal() as stop:
    return _train_and_evaluate(config, workdir, stop)


def _train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, stop) -> dict:
  validate_config(config)
  _check_data_root(config)
  mesh = sharding.make_mesh(config)  # Unknown mesh axis, batch not divisible by the devices: fail here.
  primary = sharding.is_primary()
  workdir = os.path.abspath(workdir)
  _check_workdir(workdir)
  _check_free_space(workdir, config, config.train.keep_checkpoints)  # A full disk: before data and compute.
  if primary:
    with open(os.path.join(workdir, "config.json"), "w") as fh:
      fh.write(config.to_json(indent=2))
  t = config.train

  # 1. Data. Process 0 simulates the dataset and builds the caches first; the others then find them ready.
  if primary:
    root = resolve_data_root(config)
    splits = open_splits(config, root)
  sharding.barrier("data ready")
  if not primary:
    root = resolve_data_root(config)
    splits = open_splits(config, root)
  splits["train"] = restrict_train_split(config, splits["train"])  # data.train_views / data.train_fraction
  from flexloc_jax.data import pipeline
  if len(splits["train"]) < t.batch_size:
    raise ValueError(f"train split {root}/train: {len(splits['train'])} frames < batch size {t.batch_size}")

  # 2. Model and optimizer. The state is built on the host, identical on every process, then placed on the
  # mesh; `batch_sh` splits every batch array's rows over all devices, this process reading its `shard`.
  model = models.build_model(config)
  variables = models.init_variables(model, jax.random.key(config.seed), config)
  tx = make_optimizer(config, variables["params"], model.spec)
  ckpts = checkpointing.Checkpoints(workdir, keep=t.keep_checkpoints, fault_kill_step=t.fault_kill_in_save_step,
                                    fault_kill_phase=t.fault_kill_in_save_phase)
  state = TrainState(jnp.int32(0), variables["params"], variables.get("batch_stats", {}),
                     tx.init(variables["params"]))
  state_sh = sharding.state_shardings(state, mesh, config)
  batch_sh = sharding.batch_sharding(mesh)
  shard = sharding.process_shard(batch_sh, t.batch_size)
  train_it = pipeline.BatchIterator(splits["train"], t.batch_size, shuffle=True, seed=config.seed,
                                    shard_index=shard[0], shard_count=shard[1])
  best_dist = math.inf

  # 3. Resume, or start fresh (ImageNet weights and pretrained backbones only when fresh). Orbax restores
  # straight into this mesh's shardings, whatever device count wrote the checkpoint.
  if ckpts.latest_step() is not None:
    model_vars, opt, data_state, meta = ckpts.restore(
        sharding.abstract(state.model_variables(), state_sh.model_variables()),
        sharding.abstract({"step": state.step, "opt_state": state.opt_state},
                          {"step": state_sh.step, "opt_state": state_sh.opt_state}))
    state = TrainState(opt["step"], model_vars["params"], model_vars["batch_stats"], opt["opt_state"])
    train_it.set_state(data_state)
    best_dist = float(meta.get("best_val_dist_cm", math.inf))
    log(f"resume: {workdir} from step {int(sharding.to_host(state.step))}")
  else:
    if config.model.imagenet_weights:
      from flexloc_jax import torch_weights
      loaded = torch_weights.load_resnet18_into(state.model_variables(), config.model.imagenet_weights,
                                                ("camera_backbone", "depth_backbone"))
      state = state.replace(params=loaded["params"], batch_stats=loaded["batch_stats"],
                            opt_state=tx.init(loaded["params"]))
      log(f"init: camera/depth ResNet-18 from {config.model.imagenet_weights}")
    if config.pretrain.enabled and t.num_steps > 0:
      pre = pretrain_backbones(config, workdir, splits["train"], mesh)
      params = flax.core.unfreeze(state.params)
      for modality, backbone in pre.items():
        # Leaf by leaf: the model's backbone may hold more than the pretrained one (the cross_attention
        # variant's cond_xattn_* layers inside the encoder), which keep their initial values.
        # Under CLN the ResNet's block norms are conditional layer norms with no parameters of their own, so
        # pretrained BatchNorm affines have nowhere to go there (as ImageNet BatchNorm weights under CLN).
        # SmallCNN is pretrained with its own norm (model.cnn_norm), so all of its weights load.
        norm_ok = (lambda key: key.startswith("bn")) if model.spec.cln and modality in models.IMAGE_MODALITIES \
            else (lambda key: False)
        params[f"{modality}_backbone"] = merge_pretrained(params[f"{modality}_backbone"], backbone, norm_ok)
      state = state.replace(params=params, opt_state=tx.init(params))
    state = sharding.put_global(state, state_sh)

  train_step = jit_train_step(model, config, tx, state_sh, batch_sh)
  eval_step = jit_eval_step(model, state_sh.model_variables(), batch_sh)
  writer = MetricWriter(workdir, active=primary)
  base_rng = jax.random.key(config.seed)
  start = int(sharding.to_host(state.step))
  t0, last_t, last_step = time.time(), time.time(), start
  log(f"train: {config.model.conditioning} ({config.size}), steps {start}->{t.num_steps}, batch {t.batch_size}, "
      f"{len(splits['train'])} train frames, workdir {workdir}, mesh {dict(mesh.shape)} "
      f"({jax.process_count()} process{'es' if jax.process_count() > 1 else ''}, {config.sharding.param_rules} params)")

  def validate_and_save(step: int):
    nonlocal best_dist
    pred = predict(eval_step, state.model_variables(), splits["val"], t.eval_batch_size, mesh=mesh)
    val = distance_metrics(pred)
    is_best = val["mean_dist_cm"] < best_dist
    best_dist = min(best_dist, val["mean_dist_cm"])
    writer.write(step, "val", val)
    meta = {"step": step, "config": config.to_dict(), "val": val, "best_val_dist_cm": best_dist,
            "is_best": bool(is_best)}
    ckpts.save(step, state.model_variables(), {"step": state.step, "opt_state": state.opt_state},
               train_it.get_state(), json.loads(json.dumps(meta, default=str)), best=is_best)
    log(f"val step {step}: mean {val['mean_dist_cm']:.2f} cm, median MSE {val['median_mse']:.1f}"
        f"{' (best)' if is_best else ''}")

  def save_on_signal(step: int):
    """The checkpoint of a signalled stop: latest only, no validation (that could take minutes)."""
    if ckpts.latest_step() != step:
      meta = {"step": step, "config": config.to_dict(), "val": None, "best_val_dist_cm": best_dist,
              "is_best": False, "interrupted": stop.requested}
      ckpts.save(step, state.model_variables(), {"step": state.step, "opt_state": state.opt_state},
                 train_it.get_state(), json.loads(json.dumps(meta, default=str)))
    raise stop.interrupted(f"checkpoint saved at step {step} in {workdir}; rerun the same command to resume")

  # 4. Loop. A first SIGTERM/SIGINT only sets stop.requested: the step finishes, a checkpoint is saved.
  try:
    with stop.deferred():
      if stop.requested:
        save_on_signal(start)
      for step in range(start, t.num_steps):
        batch = sharding.shard_batch(host_inputs(next(train_it)), batch_sh, t.batch_size)
        state, metrics = train_step(state, batch, jax.random.fold_in(base_rng, step))
        metrics = sharding.to_host(metrics)
        if not metrics["finite"]:
          raise FloatingPointError(
              f"step {step}: non-finite loss ({metrics['loss']}) or gradient norm ({metrics['grad_norm']}); "
              f"stopped, the last good checkpoint (step {ckpts.latest_step()}) is kept")
        if metrics["exploded"]:
          raise FloatingPointError(
              f"step {step}: exploding gradients (global norm {metrics['grad_norm']:.3g} > config.train."
              f"max_grad_norm {t.max_grad_norm:g}); stopped, the last good checkpoint (step "
              f"{ckpts.latest_step()}) is kept (lower train.learning_rate or set train.grad_clip_norm)")
        done = step + 1
        if done % t.log_every == 0 or done == t.num_steps:
          now = time.time()
          sps = (done - last_step) * t.batch_size / max(now - last_t, 1e-9)
          eta = (t.num_steps - done) * (now - last_t) / max(done - last_step, 1)
          log(f"step {done}/{t.num_steps} loss {metrics['loss']:.3f} dist {metrics['dist_cm']:.1f} cm "
              f"|g| {metrics['grad_norm']:.2f} {sps:.1f} samples/s ETA {_fmt_eta(eta)}")
          writer.write(done, "train", {k: v for k, v in metrics.items() if k not in ("finite", "exploded")}
                       | {"samples_per_s": sps})
          last_t, last_step = now, done
        if done % t.eval_every == 0 or done == t.num_steps:
          validate_and_save(done)
          last_t = time.time()  # Keep validation and checkpoint time out of the training rate.
        if stop.requested:
          save_on_signal(done)
  finally:
    ckpts.wait()
    writer.close()
  stop.message = "during the final test; training is complete and checkpointed (rerun to redo the test)"
  train_time = time.time() - t0

  # 5. Test: the best checkpoint on the test views.
  results = {"workdir": workdir, "steps": int(state.step), "train_time_s": train_time,
             "samples_per_s": (int(state.step) - start) * t.batch_size / max(train_time, 1e-9),
             "train_step_compilations": int(train_step._cache_size())}
  if ckpts.best_step() is not None or ckpts.latest_step() is not None:
    from flexloc_jax import evaluate  # Same code as bin/evaluate (late fusion adds its Kalman number).
    results.update(evaluate.final_test(model, config, workdir, splits["test"], state.model_variables(),
                                       eval_step=eval_step, mesh=mesh))
  ckpts.close()
  if sharding.is_primary():  # one writer: several processes writing at once interleave into corrupt JSON
    tmp = os.path.join(workdir, f".results.json.tmp-{os.getpid()}")
    with open(tmp, "w") as fh:
      json.dump(results, fh, indent=2)
    os.replace(tmp, os.path.join(workdir, "results.json"))
  return results
