"""The one evaluation step and the one prediction pass, used by bin/evaluate and by the trainer's validation
and final test alike.

  eval_step = jit_eval_step(model)                                   # or over a mesh, with shardings
  frames, outs = predict(eval_step, variables, split, batch_size, subsets=modality_subsets(modalities))
  outs["all"]["mean"]                                                # (F, 2) cm, frame order

`eval_step(variables, batch, keep)` gives the model's per-frame global Gaussian with the modalities of `keep`
(M,) and the Gaussians a Kalman filter over time takes (`obs_*`): every model answers the same questions
(models/__init__.py), so nothing here asks which model it is.

Shape letters: B batch, F frames of the split, N nodes, M modalities, K observers per frame.
"""
from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from flexloc_jax import models, pose_noise
from flexloc_jax.data import MODALITY_LABELS, pipeline
from flexloc_jax.data.batch import FRAME_KEYS, POSE_KEYS, host_inputs
from flexloc_jax.eval.calibration import apply as calibrated
from flexloc_jax.runtime import sharding

POSES = ("true", "rolled")


def modality_subsets(modalities: Sequence[str]) -> list:
  """[(name, keep (M,) bool)]: all modalities first, then each alone, then all without the camera."""
  m = tuple(modalities)
  out = [("all", np.ones(len(m), bool))]
  if len(m) > 1:
    out += [(f"{MODALITY_LABELS.get(x, x)} only", np.array([y == x for y in m])) for x in m]
    if "camera" in m:
      out.append(("all but camera", np.array([y != "camera" for y in m])))
  return out


def make_eval_step(model, calibration: Optional[dict] = None):
  """`eval_step(variables, batch, keep (M,) bool) -> dict`: 'mean' (B, 2), 'cov' (B, 2, 2) of the per-frame
  global Gaussian in cm, 'has_input' (B,), and the filter's observations 'obs_mean' (B, K, 2), 'obs_cov'
  (B, K, 2, 2), 'obs_mask' (B, K). The model runs in its spec's compute dtype (`models.compute_variables`
  casts the params); the outputs are float32. `calibration`: a late-fusion run's observer weights
  (eval/calibration.py; `Run.calibration`), applied to the outputs."""
  spec = model.spec

  def eval_step(variables, batch, keep):
    mask = batch["modality_mask"] & keep[None, None, :]               # (B, N, M)
    inputs = {k: batch[k] for k in spec.modalities}
    outputs = model.apply(models.compute_variables(variables, spec), inputs, batch["pose7"], mask, train=False)
    mean, cov = model.global_gaussian(outputs, batch, mask)
    obs_mean, obs_cov, obs_mask = model.observations(outputs, batch, mask)
    out = {"mean": mean, "cov": cov, "has_input": jnp.any(mask, axis=(1, 2)), "obs_mean": obs_mean,
           "obs_cov": obs_cov, "obs_mask": obs_mask}
    return out if calibration is None else calibrated(out, calibration, mask.shape[1])

  return eval_step


def jit_eval_step(model, variables_sharding=None, batch_sharding=None, calibration: Optional[dict] = None):
  """`make_eval_step` jitted: plainly (host batches to the default device), or over `batch_sharding`'s mesh
  with the outputs replicated, so every process has them all."""
  step = make_eval_step(model, calibration)
  if batch_sharding is None:
    return jax.jit(step)
  repl = sharding.replicated(batch_sharding.mesh)
  return jax.jit(step, in_shardings=(variables_sharding, batch_sharding, repl), out_shardings=repl)


def roll_poses(batch: dict) -> dict:
  """The batch with every node given the next node's pose (node i <- node (i + 1) mod N): wrong poses of
  the same scene, to measure how much a model relies on the pose (`--pose=rolled`). The sensor data, the
  targets and the recorded poses of the outputs stay true."""
  n = batch["pose7"].shape[1]
  if n < 2:
    raise ValueError(f"--pose=rolled: the split has {n} node per frame; rolling the poses needs at least 2")
  return {**batch, **{k: np.roll(batch[k], -1, axis=1) for k in POSE_KEYS}}


def drop_node(batch: dict, node: int) -> dict:
  """The batch with node `node`'s sensors removed: its modality_mask row all False (a copy; the batch's own
  mask, which the prediction pass records as the frames' availability, is untouched). The node's pose stays:
  the study is a node that stopped sending data (`--drop_node`)."""
  mask = np.asarray(batch["modality_mask"])
  n = mask.shape[1]
  if not 0 <= int(node) < n:
    raise ValueError(f"--drop_node={node}: out of range; expected a node index 0..{n - 1}")
  mask = mask.copy()
  mask[:, int(node), :] = False
  return {**batch, "modality_mask": mask}


def _batches(split, batch_size: int, mesh):
  """(batch sharding or None, this process's host batch, the whole batch's FRAME_KEYS columns) over `split` in
  frame order. With a mesh each process reads only its rows of each batch for the model, plus the few frame
  columns of the whole batch."""
  if mesh is None:
    for b in pipeline.BatchIterator(split, batch_size, shuffle=False, drop_remainder=False):
      yield None, b, b
    return
  batch_sh = sharding.batch_sharding(mesh)
  index, count = sharding.process_shard(batch_sh, batch_size)
  local = pipeline.BatchIterator(split, batch_size, shuffle=False, drop_remainder=False, shard_index=index,
                                 shard_count=count)
  meta = pipeline.BatchIterator(split, batch_size, shuffle=False, drop_remainder=False,
                                keys=FRAME_KEYS) if count > 1 else None
  for b in local:
    yield batch_sh, b, (next(meta) if meta else b)


def predict(eval_step, variables, split, batch_size: int, *, subsets: Optional[Sequence] = None, mesh=None,
            pose: str = "true", pose_error: Optional[tuple] = None,
            dropped_node: Optional[int] = None) -> tuple[dict, dict]:
  """One pass over `split` in frame order -> (frames: the FRAME_KEYS columns of its rows, {subset name:
  eval_step outputs}), host arrays of the valid rows. `subsets`: [(name, keep (M,))], default all modalities.
  `mesh`: None for a plain `jit_eval_step`, else the mesh of a sharded one. `pose`: "true", or "rolled"
  (`roll_poses`) for the model's inputs. `pose_error`: (offset_cm (V, N, 3), rotvec (V, N, 3)) per view of the
  split (pose_noise.draw_view_noise), added to the poses the model is given after any rolling.
  `dropped_node`: that node's sensors masked (`drop_node`). The frames keep the true poses and availability."""
  if pose not in POSES:
    raise ValueError(f"pose={pose!r}: expected one of {POSES}")
  if subsets is None:
    subsets = [("all", np.ones(len(split.modalities), bool))]
  keeps = [(name, jnp.asarray(keep)) for name, keep in subsets]
  frames = {k: [] for k in FRAME_KEYS}
  outs = {name: {} for name, _ in subsets}
  for batch_sh, local, batch in _batches(split, batch_size, mesh):
    if pose == "rolled":
      local = roll_poses(local)
    if pose_error is not None:
      local = pose_noise.perturb_by_view(local, *pose_error)
    if dropped_node is not None:
      local = drop_node(local, dropped_node)
    if batch_sh is None:
      device_batch = {k: jnp.asarray(v) for k, v in host_inputs(local).items()}
    else:
      device_batch = sharding.shard_batch(host_inputs(local), batch_sh, batch_size)
    valid = batch["valid"]
    for name, keep in keeps:
      for k, v in sharding.to_host(eval_step(variables, device_batch, keep)).items():
        outs[name].setdefault(k, []).append(np.asarray(v)[valid])
    for k in frames:
      frames[k].append(batch[k][valid])
  frames = {k: np.concatenate(v) for k, v in frames.items()}
  outs = {name: {k: np.concatenate(v) for k, v in o.items()} for name, o in outs.items()}
  return frames, outs
