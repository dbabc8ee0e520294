"""Orbax checkpoints for training runs: the latest few, plus the best by validation distance.

Layout of a workdir:
  checkpoints/<step>/{model,opt,data,meta}   latest `keep` checkpoints (resume from the newest)
  best/<step>/{model,opt,data,meta}        the single best checkpoint by validation mean distance
Items are separate, so evaluation restores the model alone, never the optimizer:
  model  {'params', 'batch_stats'}
  opt    {'step', 'opt_state'}
  data   JSON: the training iterator's position (flexloc_jax.data.pipeline.BatchIterator.get_state)
  meta   JSON: step, config (as a dict), validation metrics

Orbax writes each checkpoint into a temporary directory and renames it when complete, so a checkpoint
that was being written when the process died is never listed as the latest or the best.

Devices: arrays are saved as global arrays, whatever mesh or process count holds them (with several
processes every process calls `save`, orbax writes each shard once and the JSON items from process 0), and
are restored straight into the shardings of the restore targets: a leaf of a target that is a jax.Array or
a ShapeDtypeStruct with `.sharding` is read into that sharding; any other leaf (eval_shape output, numpy)
onto this process's first device. So a run trained on 4 devices can be evaluated on 1 and resumed on 2.
"""
from __future__ import annotations

import os
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

ITEMS = ("model", "opt", "data", "meta")


def restore_targets(tree: Any) -> Any:
  """ShapeDtypeStructs with the shardings to restore `tree`'s leaves into (see the module docstring)."""
  default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

  def target(x):
    s = getattr(x, "sharding", None)
    if not isinstance(s, jax.sharding.Sharding):
      s = default
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype, sharding=s)

  return jax.tree.map(target, tree)


def _manager(directory: str, keep: int, create: bool = True) -> ocp.CheckpointManager:
  return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=create),
                               item_names=ITEMS)


class Checkpoints:
  """The latest-k and best-1 checkpoint managers of one workdir."""

  def __init__(self, workdir: str, keep: int = 2):
    self.workdir = os.path.abspath(workdir)
    self.latest = _manager(os.path.join(self.workdir, "checkpoints"), keep)
    self.best = _manager(os.path.join(self.workdir, "best"), 1)

  @staticmethod
  def _args(model, opt, data, meta):
    return ocp.args.Composite(model=ocp.args.StandardSave(model), opt=ocp.args.StandardSave(opt),
                              data=ocp.args.JsonSave(data), meta=ocp.args.JsonSave(meta))

  def save(self, step: int, model, opt, data: dict, meta: dict, *, best: bool = False) -> None:
    """Saves the latest checkpoint at `step` (and the best one when `best`); blocks until written."""
    self.latest.save(step, args=self._args(model, opt, data, meta), force=True)
    if best:
      self.best.save(step, args=self._args(model, opt, data, meta), force=True)
    self.wait()

  def wait(self) -> None:
    self.latest.wait_until_finished()
    self.best.wait_until_finished()

  def latest_step(self) -> Optional[int]:
    return self.latest.latest_step()

  def best_step(self) -> Optional[int]:
    return self.best.latest_step()

  def restore(self, abstract_model, abstract_opt, *, which: str = "latest", step: Optional[int] = None):
    """Restores (model, opt, data, meta) of `which` ('latest' or 'best') at `step` (default: newest), the
    arrays into the shardings of the targets (restore_targets)."""
    mngr = self.latest if which == "latest" else self.best
    step = mngr.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"{mngr.directory}: no checkpoint")
    check_shapes(os.path.join(str(mngr.directory), str(step), "model"), abstract_model)
    out = mngr.restore(step, args=ocp.args.Composite(
        model=ocp.args.StandardRestore(restore_targets(abstract_model)),
        opt=ocp.args.StandardRestore(restore_targets(abstract_opt)),
        data=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()))
    return out["model"], out["opt"], out["data"], out["meta"]

  def close(self) -> None:
    self.latest.close()
    self.best.close()


def check_shapes(item_dir: str, abstract) -> None:
  """Raises ValueError naming the first leaf whose saved shape (or presence) differs from `abstract`."""
  saved = ocp.StandardCheckpointer().metadata(item_dir)
  saved = getattr(saved, "item_metadata", saved)
  saved = getattr(saved, "tree", saved)
  have = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(saved)[0]}
  for key_path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]:
    name = jax.tree_util.keystr(key_path)
    got = have.get(name)
    if got is None:
      raise ValueError(f"{item_dir}: checkpoint lacks {name}; it does not match the config")
    if tuple(got.shape) != tuple(leaf.shape):
      raise ValueError(f"{item_dir}: {name} has shape {tuple(got.shape)} in the checkpoint but "
                       f"{tuple(leaf.shape)} in the config")


def restore_model(workdir: str, abstract_model: Any, *, which: str = "best") -> tuple[Any, dict, int]:
  """Restores only the model variables ({'params', 'batch_stats'}) and the metadata of a workdir.

  Never reads the optimizer state. `abstract_model` (e.g. `jax.eval_shape` of the init) fixes the
  structure (and, where its leaves carry one, the sharding to restore into: restore_targets); a checkpoint
  that does not match the config raises ValueError naming the leaf. `which='best'`
  falls back to the latest checkpoint when no best one exists. Returns (variables, meta, step).
  """
  root = os.path.abspath(workdir)
  kinds = ("best", "latest") if which == "best" else (which,)
  for kind in kinds:
    directory = os.path.join(root, "checkpoints" if kind == "latest" else "best")
    if not os.path.isdir(directory):
      continue
    mngr = _manager(directory, 1, create=False)
    try:
      step = mngr.latest_step()
      if step is None:
        continue
      check_shapes(os.path.join(directory, str(step), "model"), abstract_model)
      out = mngr.restore(step, args=ocp.args.Composite(model=ocp.args.StandardRestore(restore_targets(abstract_model)),
                                                       meta=ocp.args.JsonRestore()))
      return out["model"], out["meta"], step
    finally:
      mngr.close()
  raise FileNotFoundError(f"{root}: no checkpoint (expected {root}/best/<step> or {root}/checkpoints/<step>)")
