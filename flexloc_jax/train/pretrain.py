"""The paper's backbone pretraining stage: each backbone of `pretrain.modalities` trained alone on one training
view before the main training, cached by a hash of what it depends on, with a lock so that runs sharing the cache
pretrain each backbone once."""
from __future__ import annotations

import hashlib
import json
import os
import time
from typing import Callable, Optional

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from flexloc_jax.data import pipeline
from flexloc_jax.data.batch import host_inputs
from flexloc_jax.data.subsets import SubsetSplit
from flexloc_jax.runtime import sharding
from flexloc_jax.runtime.log import Eta, log
from flexloc_jax.train import setup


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


def pretrain_backbones(config, workdir: str, train_split, mesh) -> dict:
  """The paper's backbone pretraining: each backbone of `pretrain.modalities` (the paper: audio, radar) is
  trained alone (its modality only, no conditioning) on the first `pretrain.frames` frames of training view
  `pretrain.view`.

  The result is cached as `<cache>/<modality>-<key>.msgpack` (written atomically, by process 0), where
  `<cache>` is `pretrain.cache_dir` (default `<workdir>/pretrain`) and `<key>` a hash of everything the
  pretraining depends on (its config, seed and frames), so a resumed run does not pretrain again and runs
  that share a cache directory (bin/reproduce: every variant of one seed) pretrain each backbone once.
  `mesh`: data parallel as the main loop. Returns {modality: backbone params}.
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
    cfg = backbone_config(config, modality)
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
    state = _fit(cfg, subset, p.steps, select=select, seed=config.seed + 1000 + m_index,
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


def backbone_config(config, modality: str):
  """The config of one backbone's pretraining: the early-fusion model of `modality` alone, with no conditioning
  (as every model has the backbone), at the pretraining's own constant learning rate, nothing dropped."""
  cfg = ml_collections.ConfigDict(config.to_dict())
  cfg.model.name, cfg.model.conditioning = "flexloc", "none"
  cfg.model.pose_input = "pose"  # no network is given the pose (or a node index) here
  cfg.data.modalities = (modality,)
  cfg.train.learning_rate = config.pretrain.learning_rate
  cfg.train.lr_schedule = "constant"  # the stage's own rate, not the main run's schedule
  cfg.train.modality_keep_prob = 1.0
  return cfg


def _pretrain_key(cfg, seed: int, idx) -> str:
  """A short hash of what one backbone's pretraining depends on: the pretraining config (data, model, the
  train fields it uses, the pretrain section), the seed, the frames and the data they come from."""
  d = cfg.to_dict()
  parts = {"data": {k: v for k, v in d["data"].items() if k not in ("cache_dir", "simulate_if_missing")},
           "model": d["model"], "pretrain": {k: v for k, v in d["pretrain"].items() if k != "cache_dir"},
           "train": {k: d["train"][k] for k in ("batch_size", "learning_rate", "mse_weight", "grad_clip_norm",
                                                 "compute_dtype")},
           "seed": seed, "frames": hashlib.sha256(np.asarray(idx, np.int64).tobytes()).hexdigest()}
  parts["data"]["root"] = os.path.abspath(parts["data"]["root"])
  return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _fit(cfg, split, steps: int, *, select=lambda b: b, seed: int, label: str, mesh):
  """A plain training loop without checkpoints (the pretraining stage), data parallel over `mesh`."""
  run = setup.create(cfg, mesh, seed)
  b = cfg.train.batch_size
  shard = sharding.process_shard(run.batch_sharding, b)
  it = pipeline.BatchIterator(split, b, shuffle=True, seed=seed, shard_index=shard[0], shard_count=shard[1])
  base = jax.random.key(seed)
  t0 = time.time()
  eta = Eta(steps)  # this backbone's steps left, at the mean step time after the compile
  state, metrics = run.state, {}
  for i in range(steps):
    if i == 0:
      log(f"{label}: compiling the train step ...")
    batch = sharding.shard_batch(host_inputs(select(next(it))), run.batch_sharding, b)
    state, metrics = run.train_step(state, batch, jax.random.fold_in(base, i))
    if i == 0:
      jax.block_until_ready(metrics)
      log(f"{label}: compiled the train step and ran step 1 in {time.time() - t0:.1f} s")
      eta.first_step_done(1)
    if (i + 1) % max(1, cfg.train.log_every) == 0 or i + 1 == steps:
      m = jax.device_get(metrics)
      log(f"{label} step {i + 1}/{steps} loss {m['loss']:.3f} dist {m['dist_cm']:.1f} cm "
          f"({(i + 1) / (time.time() - t0):.1f} steps/s, {eta.text(i + 1)})")
  return state
