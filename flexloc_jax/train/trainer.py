"""Training: `bin/train --config=configs/NAME.py[:SIZE] --workdir=DIR` calls `train_and_evaluate(config, workdir)`.

Stages, each a function below:
  0. preflight: the config, the mesh, the workdir (locked: one trainer at a time), a resumed run's config
     against the stored one (only RESUME_SAFE_KEYS may change: train/preflight.py) and the free space, checked
     before any compute;
  1. data: resolve `config.data.root` (simulate the default synthetic dataset when absent), open the cached
     train/val/test splits;
  2. model: the one setup chain (train/setup.py); when the workdir has no checkpoint, ImageNet ResNet weights
     and the pretrained backbones (train/pretrain.py) are loaded into it;
  3. resume: restore the newest checkpoint of the workdir (model, optimizer, data position) if any;
  4. loop: the jitted train step (modality dropout drawn inside), progress line, JSONL metrics, validation +
     checkpoints every `train.eval_every` steps, NaN/inf stop;
  5. test: the best checkpoint on the test views (eval/evaluate.py, the same code as bin/evaluate);
  6. report (bin/train, unless --noevaluate; `closing_report`): bin/evaluate's full report of the best
     checkpoint on the test views into `<workdir>/eval`, so that the quick start ends with report.md and plots.

Devices (flexloc_jax/runtime/sharding.py, config.sharding): the steps are jitted once over a mesh of every
device of every process, with explicit in/out shardings: the batch split over the mesh, parameters and
optimizer state replicated (or split by the config's FSDP rules). Each process reads only its rows of each
global batch. Only process 0 writes config.json, metrics.jsonl and the progress lines; orbax writes
checkpoints collectively. With one device this is the plain single-device program.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time

import flax
import jax
import ml_collections

from flexloc_jax import config as config_lib
from flexloc_jax import models
from flexloc_jax.data import SPLITS, pipeline
from flexloc_jax.data.batch import host_inputs
from flexloc_jax.data.subsets import restrict_train_split, selection_split
from flexloc_jax.eval import evaluate, metrics
from flexloc_jax.eval.predict import jit_eval_step, predict
from flexloc_jax.models import weights
from flexloc_jax.runtime import checkpointing, interrupt, sharding
from flexloc_jax.runtime.fileio import write_text_atomic
from flexloc_jax.runtime.log import Eta, MetricWriter, log
from flexloc_jax.sim import simulate
from flexloc_jax.train import preflight, setup
from flexloc_jax.train.pretrain import merge_pretrained, pretrain_backbones
from flexloc_jax.validation import validate_config



def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Trains `config` in `workdir` (resuming from its newest checkpoint) and evaluates the best checkpoint
  on the test split. Returns the final summary (also written to `<workdir>/results.json`).

  SIGTERM/SIGINT (runtime/interrupt.py): in the training loop the first one saves a checkpoint after the
  current step and raises `interrupt.Interrupted` (bin/train: exit 0); before the loop it raises at once
  (nothing new to save); a second signal ends the process at once.
  """
  with interrupt.StopOnSignal() as stop, contextlib.ExitStack() as held:
    workdir, mesh = _preflight(config, workdir, held)
    splits = _open_data(config)
    ckpts = checkpointing.Checkpoints(workdir, keep=config.train.keep_checkpoints)
    run = _model(config, workdir, splits["train"], mesh, fresh=ckpts.latest_step() is None)
    loop = _Loop(config, workdir, run, splits, ckpts, stop)
    loop.resume()
    train_time = loop.train()
    stop.message = "during the final test; training is complete and checkpointed (rerun to redo the test)"
    return _test(config, workdir, run, loop, splits, ckpts, train_time)


# ------------------------------------------------------------------------------------------ 0. preflight


def _preflight(config, workdir: str, held: contextlib.ExitStack):
  """Config, mesh, workdir, lock, resume config and free space, in that order, before anything is written
  but the workdir itself; process 0 takes the workdir's lock (released by `held`, or when the process dies)
  and writes config.json last."""
  validate_config(config)
  preflight.check_data_root(config)
  mesh = sharding.make_mesh(config)  # Unknown mesh axis, batch not divisible by the devices: fail here.
  workdir = os.path.abspath(workdir)
  preflight.check_workdir(workdir)
  if sharding.is_primary():  # A second trainer on this workdir: refused here, naming the holder.
    held.callback(checkpointing.lock_workdir(workdir).release)
  changes = preflight.check_resume_config(config, workdir)  # A changed model/data/seed: refused, nothing written.
  if changes:
    log("resume: config changed since the run's config.json (allowed on resume): " +
        ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changes))
  preflight.check_free_space(workdir, config, config.train.keep_checkpoints)  # A full disk: before data/compute.
  if sharding.is_primary():
    write_text_atomic(os.path.join(workdir, "config.json"), config.to_json(indent=2))
  return workdir, mesh


# ------------------------------------------------------------------------------------------ 1. data


def resolve_data_root(config) -> str:
  """`config.data.root`, simulated first when absent and `data.simulate_if_missing` (the embedded default)."""
  d = config.data
  root = os.path.abspath(d.root)
  if all(os.path.isdir(os.path.join(root, s)) for s in SPLITS):
    if d.simulate_if_missing:
      simulate.check_placement(root, d.sim_placement, d.get("sim_one_train_placement", False))
    return root
  if os.path.exists(root) and not d.simulate_if_missing:
    missing = [s for s in SPLITS if not os.path.isdir(os.path.join(root, s))]
    raise FileNotFoundError(f"config.data.root: {root} lacks split directories {missing} (expected train/ val/ test/)")
  if not d.simulate_if_missing:
    raise FileNotFoundError(f"config.data.root: {root} does not exist and data.simulate_if_missing is False")
  if os.path.exists(root):
    raise FileExistsError(f"config.data.root: {root} exists but is not a complete dataset (train/ val/ test/)")
  log(f"data: {root} is absent; simulating the synthetic '{d.sim_preset}' dataset (seed {d.sim_seed})")
  try:
    simulate.simulate_dataset(root, preset=d.sim_preset, seed=d.sim_seed, progress=True, placement=d.sim_placement,
                              one_train_placement=d.get("sim_one_train_placement", False))
  except FileExistsError:
    pass  # Another process finished the same simulation first.
  return root


def open_splits(config, root: str, names=SPLITS) -> dict:
  """{split name: cached split} of the dataset at `root` (caches built on first use; a cache that cannot be
  built where it belongs is one line saying to set data.cache_dir)."""
  cache = config.data.cache_dir or None
  hint = "data.cache_dir (--config.data.cache_dir=DIR)"
  return {name: preflight.open_split(os.path.join(root, name), config.data, hint, cache) for name in names}


def _open_data(config) -> dict:
  """Process 0 simulates the dataset and builds the caches first; the others then find them ready."""
  if sharding.is_primary():
    splits = open_splits(config, resolve_data_root(config))
  sharding.barrier("data ready")
  if not sharding.is_primary():
    splits = open_splits(config, resolve_data_root(config))
  full = splits["train"]
  splits["train"] = restrict_train_split(config, full)  # data.train_views / data.train_fraction
  selection = selection_split(config, full)  # data.select_fraction: select on the trained views' next frames
  if selection is not None:
    splits["val"] = selection
    log(f"validation: {len(selection)} frames of the trained views (data.select_fraction="
        f"{config.data.select_fraction:g}), in place of the val views")
  if len(splits["train"]) < config.train.batch_size:
    raise ValueError(f"train split {full.meta['split_dir']}: {len(splits['train'])} frames < batch size "
                     f"{config.train.batch_size}")
  return splits


# ------------------------------------------------------------------------------------------ 2. model


def _model(config, workdir: str, train_split, mesh, fresh: bool) -> setup.Setup:
  """The setup chain; a fresh run (no checkpoint yet) also loads ImageNet weights and pretrained backbones."""
  if not fresh:
    return setup.create(config, mesh, config.seed)

  def prepare(state, tx):
    if config.model.imagenet_weights:
      loaded = weights.load_resnet18_into(state.model_variables(), config.model.imagenet_weights,
                                          ("camera_backbone", "depth_backbone"))
      state = state.replace(params=loaded["params"], batch_stats=loaded["batch_stats"],
                            opt_state=tx.init(loaded["params"]))
      log(f"init: camera/depth ResNet-18 from {config.model.imagenet_weights}")
    if config.pretrain.enabled and config.train.num_steps > 0:
      state = _load_pretrained(config, state, tx, pretrain_backbones(config, workdir, train_split, mesh))
    return state

  return setup.create(config, mesh, config.seed, prepare)


def _load_pretrained(config, state, tx, pretrained: dict):
  """Leaf by leaf: the model's backbone may hold more than the pretrained one (the cross_attention variant's
  cond_xattn_* layers inside the encoder), which keep their initial values. Under CLN the ResNet's block norms
  are conditional layer norms with no parameters of their own, so pretrained BatchNorm affines have nowhere to
  go there (as ImageNet BatchNorm weights under CLN). SmallCNN is pretrained with its own norm
  (model.cnn_norm), so all of its weights load."""
  spec = models.ModelSpec.from_config(config)
  params = flax.core.unfreeze(state.params)
  for modality, backbone in pretrained.items():
    resnet_cln = spec.cln and modality in models.IMAGE_MODALITIES
    norm_ok = (lambda key: key.startswith("bn")) if resnet_cln else (lambda key: False)
    params[f"{modality}_backbone"] = merge_pretrained(params[f"{modality}_backbone"], backbone, norm_ok)
  return state.replace(params=params, opt_state=tx.init(params))


# ------------------------------------------------------------------------------------------ 3-4. resume, loop


@dataclasses.dataclass
class _Loop:
  """The training loop's state: the train state, the data position and the best validation error so far."""
  config: ml_collections.ConfigDict
  workdir: str
  run: setup.Setup
  splits: dict
  ckpts: checkpointing.Checkpoints
  stop: interrupt.StopOnSignal

  def __post_init__(self):
    t = self.config.train
    self.state = self.run.state
    shard = sharding.process_shard(self.run.batch_sharding, t.batch_size)
    self.train_it = pipeline.BatchIterator(self.splits["train"], t.batch_size, shuffle=True, seed=self.config.seed,
                                           shard_index=shard[0], shard_count=shard[1])
    self.best_dist = math.inf
    self.start = 0
    self.writer = MetricWriter(self.workdir, active=sharding.is_primary())

  def resume(self) -> None:
    """3. The newest intact checkpoint, if any. Orbax restores straight into this mesh's shardings, whatever
    device count wrote the checkpoint."""
    if self.ckpts.latest_step() is not None:
      st, sh = self.state, self.run.state_sharding
      model_vars, opt, data_state, meta = self.ckpts.restore(
          sharding.abstract(st.model_variables(), sh.model_variables()),
          sharding.abstract({"step": st.step, "opt_state": st.opt_state}, {"step": sh.step, "opt_state": sh.opt_state}))
      self.state = st.replace(step=opt["step"], params=model_vars["params"], batch_stats=model_vars["batch_stats"],
                              opt_state=opt["opt_state"])
      self.train_it.set_state(data_state)
      self.best_dist = float(meta.get("best_val_dist_cm", math.inf))
      log(f"resume: {self.workdir} from step {int(sharding.to_host(self.state.step))}")
    self.start = int(sharding.to_host(self.state.step))

  def _meta(self, step: int, **extra) -> dict:
    meta = {"step": step, "config": self.config.to_dict(), "best_val_dist_cm": self.best_dist, **extra}
    return json.loads(json.dumps(meta, default=str))

  def _save(self, step: int, meta: dict, best: bool = False) -> None:
    self.ckpts.save(step, self.state.model_variables(), {"step": self.state.step, "opt_state": self.state.opt_state},
                    self.train_it.get_state(), meta, best=best)

  def validate_and_save(self, step: int) -> None:
    t = self.config.train
    frames, outs = predict(self.run.eval_step, self.state.model_variables(), self.splits["val"], t.eval_batch_size,
                           mesh=self.run.mesh)
    val = metrics.distance_metrics(outs["all"]["mean"], frames["target"])
    is_best = val["mean_dist_cm"] < self.best_dist
    self.best_dist = min(self.best_dist, val["mean_dist_cm"])
    self.writer.write(step, "val", val)
    self._save(step, self._meta(step, val=val, is_best=bool(is_best)), best=is_best)
    log(f"val step {step}: mean {val['mean_dist_cm']:.2f} cm, median MSE {val['median_mse']:.1f}"
        f"{' (best)' if is_best else ''}")

  def save_on_signal(self, step: int) -> None:
    """The checkpoint of a signalled stop: latest only, no validation (that could take minutes)."""
    if self.ckpts.latest_step() != step:
      self._save(step, self._meta(step, val=None, is_best=False, interrupted=self.stop.requested))
    raise self.stop.interrupted(f"checkpoint saved at step {step} in {self.workdir}; rerun the same command to resume")

  def _check(self, step: int, m: dict) -> None:
    latest = self.ckpts.latest_step()
    kept = ("no checkpoint was written yet" if latest is None else
            f"the last good checkpoint (step {latest}) is kept")
    if not m["finite"]:
      raise FloatingPointError(
          f"step {step}: non-finite loss ({m['loss']}) or gradient norm ({m['grad_norm']}); "
          f"stopped, {kept}")
    if m["exploded"]:
      raise FloatingPointError(
          f"step {step}: exploding gradients (global norm {m['grad_norm']:.3g} > config.train."
          f"max_grad_norm {self.config.train.max_grad_norm:g}); stopped, {kept} (lower train.learning_rate or "
          f"set train.grad_clip_norm)")

  def train(self) -> float:
    """4. Steps `start`..`num_steps`; returns the training time. A first SIGTERM/SIGINT only sets
    stop.requested: the step finishes, a checkpoint is saved."""
    config, t, run = self.config, self.config.train, self.run
    base_rng = jax.random.key(config.seed)
    t0 = last_t = time.time()
    last_step = self.start
    eta = Eta(t.num_steps)
    validated = False  # a validation has run in this process (its eval step compiled)
    log(f"train: {config_lib.variant_name(config)} ({config.size}), steps {self.start}->"
        f"{t.num_steps}, batch {t.batch_size}, {len(self.splits['train'])} train frames, workdir {self.workdir}, "
        f"mesh {dict(run.mesh.shape)} ({jax.process_count()} process{'es' if jax.process_count() > 1 else ''}, "
        f"{config.sharding.param_rules} params)")
    try:
      with self.stop.deferred():
        if self.stop.requested:
          self.save_on_signal(self.start)
        for step in range(self.start, t.num_steps):
          if step == self.start:  # the first call compiles (minutes at cpu size; a persistent-cache hit: seconds)
            log("compiling the train step ...")
          batch = sharding.shard_batch(host_inputs(next(self.train_it)), run.batch_sharding, t.batch_size)
          self.state, m = run.train_step(self.state, batch, jax.random.fold_in(base_rng, step))
          m = sharding.to_host(m)
          self._check(step, m)
          done = step + 1
          if step == self.start:
            log(f"compiled the train step and ran step {done} in {time.time() - t0:.1f} s")
            eta.first_step_done(done)
          if done % t.log_every == 0 or done == t.num_steps:
            now = time.time()
            sps = (done - last_step) * t.batch_size / max(now - last_t, 1e-9)
            # validations still to come, this step's included (it follows this line)
            vals_left = t.num_steps // t.eval_every - (done - 1) // t.eval_every + (t.num_steps % t.eval_every > 0)
            log(f"step {done}/{t.num_steps} loss {m['loss']:.3f} dist {m['dist_cm']:.1f} cm "
                f"|g| {m['grad_norm']:.2f} {sps:.1f} samples/s {eta.text(done, vals_left)}")
            self.writer.write(done, "train", {k: v for k, v in m.items() if k not in ("finite", "exploded")}
                              | {"samples_per_s": sps})
            last_t, last_step = now, done
          if done % t.eval_every == 0 or done == t.num_steps:
            before = time.time()
            self.validate_and_save(done)
            last_t = time.time()  # Keep validation and checkpoint time out of the training rate.
            if done == eta.step0:  # right after the first step: restart the step clock after it
              eta.first_step_done(done)
            else:  # the first validation compiles the eval step: not a sample of a validation's time
              eta.pause(last_t - before, sample=validated)
            validated = True
          if self.stop.requested:
            self.save_on_signal(done)
    finally:
      self.ckpts.wait()
      self.writer.close()
    return time.time() - t0


# ------------------------------------------------------------------------------------------ 5. test


def _test(config, workdir: str, run: setup.Setup, loop: _Loop, splits: dict, ckpts, train_time: float) -> dict:
  """The best checkpoint on the test views -> results.json (written by process 0); a late-fusion model's observer
  weights are fitted on the val views first (calibration.json)."""
  t = config.train
  steps = int(sharding.to_host(loop.state.step))
  results = {"workdir": workdir, "steps": steps, "train_time_s": train_time,
             "samples_per_s": (steps - loop.start) * t.batch_size / max(train_time, 1e-9),
             "train_step_compilations": int(run.train_step._cache_size())}
  if ckpts.best_step() is not None or ckpts.latest_step() is not None:
    def step_for(cal):  # the trainer's eval step, over the same shardings, with late fusion's observer weights
      return jit_eval_step(run.model, run.state_sharding.model_variables(), run.batch_sharding, cal)

    results.update(evaluate.test_checkpoint(run.model, config, workdir, splits["test"],
                                            loop.state.model_variables(), run.eval_step, run.mesh,
                                            val_split=splits["val"], step_for=step_for))
  ckpts.close()
  if sharding.is_primary():  # one writer: several processes writing at once interleave into corrupt JSON
    write_text_atomic(os.path.join(workdir, "results.json"), json.dumps(results, indent=2))
  return results


# ------------------------------------------------------------------------------------------ 6. report


def closing_report(workdir: str, stated_cm: float | None = None) -> dict | None:
  """bin/train's last stage: `evaluate.evaluate` of the workdir's best checkpoint on the test views, with
  bin/evaluate's defaults, into `<workdir>/eval` (what `bin/evaluate --workdir=WORKDIR` writes), then the paths
  of report.md and the plots and one result line: the headline estimator's view-average error, its R² and the
  constant baseline's error (the number the error is read against), and `stated_cm`, the error the README
  states for this command, where given. Returns report.json's dict.

  bin/evaluate is a single-process program: in a job of several processes nothing is evaluated (None) and
  the command to run afterwards is printed instead."""
  if jax.process_count() > 1:
    log(f"evaluate: skipped in a multi-process job; run bin/evaluate --workdir={workdir} on one host")
    return None
  out_dir = os.path.join(workdir, "eval")
  doc = evaluate.evaluate([workdir], out_dir=out_dir, split="test")
  from flexloc_jax.eval.report import fmt  # matplotlib and the report's helpers: only once there is a report
  paths = [os.path.join(out_dir, n) for n in ("report.md", "cdf.png", "trajectory.png")]
  log("report: " + ", ".join(p for p in paths if os.path.exists(p)))
  agg = doc["aggregate"][doc["headline"]]
  line = (f"result: {doc['variant']['conditioning']} ({doc['variant']['size']}), {doc['headline']} estimate, "
          f"test view average {fmt(agg['view_average_cm'])} cm")
  r2 = agg.get("overall", {}).get("r2")
  if r2 is not None and r2.get("mean") is not None:
    line += f", R² {fmt(r2, 3)}"
  const = doc.get("constant")
  if const:
    line += f"; constant baseline {fmt(const['view_average_cm'])} cm"
  if stated_cm is not None:
    line += f"; the README states {stated_cm:g} cm for this command"
  log(line)
  return doc
