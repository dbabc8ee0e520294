"""Streaming localization: the model and the online Kalman filter, one frame at a time, as sensors deliver.

  loc = Localizer.from_workdir("runs/condconv")          # or Localizer.from_export("model.jaxexport")
  loc.set_poses("poses.json")                            # or [(R or quaternion, position_m), ...] per node
  mean, cov = loc.update({"camera": {1: rgb, 3: rgb}, "radar": [rd1, None, rd3]}, timestamp_ms=t)

A frame is a dict of whichever modalities arrived, each either {node number: array} or a sequence with one
entry per node (None where that node sent nothing). Arrays are what the GDTM reader decodes
(flexloc_jax/data/gdtm.py `Frame.sensors`):
  camera  uint8 (H, W, 3) RGB, any size      depth  uint8 (H, W), the grey of the colour-mapped depth image
  audio   float (4, n <= audio_len), the raw microphones (ReSpeaker columns 1..4)
  radar   float (range, Doppler) = data.radar_hw, the raw range-Doppler heatmap
They are preprocessed as the training cache preprocesses them (`pipeline.preprocess_sensor`), and, as the
cache's forward fill does, a stream's latest sample is held until a newer one arrives, for at most
`data.max_fill_ms` (a 4 Hz radar serves the 15 Hz frames between its samples; a stream that stops is masked).
A radar or audio sample holding NaN or inf is a dropout: that stream is masked until its next sample.

Each `update` runs one compiled program: the eval forward at batch 1 (eval/predict.py's step, or the
exported artifact's) and one step of the online Kalman filter (eval/kalman.py `step`); it is compiled once, when
the Localizer is made, and a frame with another set of sensors only changes the modality mask. `set_poses`
restarts the filter and drops the held samples (the nodes moved). `update` returns the filtered (mean (2,),
cov (2, 2)) in cm and cm^2, or the model's per-frame Gaussian with `smooth=False`; `last` holds both.
"""
from __future__ import annotations

import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from flexloc_jax.data import MODALITIES, pipeline
from flexloc_jax.deploy.export import input_specs, load_export
from flexloc_jax.deploy.poses import NodePoses, as_poses
from flexloc_jax.eval import kalman


def _validate(modality: str, x, pre: dict, where: str) -> np.ndarray:
  """A raw sample as the reader decodes it, checked (one-line ValueError) and padded (short audio)."""
  a = np.asarray(x)
  if modality == "camera":
    ok = a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and min(a.shape[:2]) > 0
    expected = "uint8 (H, W, 3) RGB"
  elif modality == "depth":
    ok = a.dtype == np.uint8 and a.ndim == 2 and min(a.shape) > 0
    expected = "uint8 (H, W) grey of the colour-mapped depth image"
  elif modality == "audio":
    ok = (a.dtype.kind == "f" and a.ndim == 2 and a.shape[0] == pre["audio_channels"]
          and 1 <= a.shape[1] <= pre["audio_len"])
    expected = f"float ({pre['audio_channels']}, n <= {pre['audio_len']}) raw microphone samples"
    if ok and a.shape[1] < pre["audio_len"]:
      a = np.pad(a, ((0, 0), (0, pre["audio_len"] - a.shape[1])))  # the reader's right zero-padding
  else:
    ok = a.dtype.kind == "f" and a.shape == tuple(pre["radar_hw"])
    expected = f"float {tuple(pre['radar_hw'])} range-Doppler heatmap"
  if not ok:
    raise ValueError(f"{where}: expected {expected}, got {a.dtype} {a.shape}")
  return a.astype(np.float32, copy=False) if modality in ("audio", "radar") else a


class Localizer:
  """See the module docstring. Build it with `from_workdir`, `from_export` or `from_model`."""

  def __init__(self, forward: Callable, variables, pre: dict, *, smooth: bool = True,
               std_acc: float = kalman.DEFAULT_STD_ACC_CM_S2, source: str = ""):
    """`forward(variables, inputs) -> outputs`: the eval step's outputs (export.OUTPUT_CONTENT) of a batch dict
    with the keys of `export.input_names`; `pre`: pipeline.preprocess_config of the model's data config."""
    self.pre = pipeline.preprocess_config(pre)
    self.modalities = tuple(self.pre["modalities"])
    self.num_nodes = int(self.pre["num_nodes"])
    self.smooth, self.std_acc, self.source = bool(smooth), float(std_acc), source
    self.max_fill_ms = float(self.pre["max_fill_ms"])
    self._variables = variables
    specs = input_specs(self.pre, 1)
    self._inputs = {name: np.zeros(shape, dtype) for name, shape, dtype in specs}   # (1, N, ...) buffers
    self._held = {}     # (modality index, node index) -> timestamp of the sample in the buffers
    self._poses = None
    self._reset = True
    self._last_ms = None
    self._kstate = kalman.initial_state()

    def frame_step(variables, kstate, inputs, dt, reset):
      out = forward(variables, inputs)
      mean, cov, has_input = out["mean"][0], out["cov"][0], out["has_input"][0]
      if not self.smooth:
        return kstate, mean, cov, mean, cov, has_input
      x0, p0 = kalman.initial_state()
      state = (jnp.where(reset, x0, kstate[0]), jnp.where(reset, p0, kstate[1]))
      obs_mask = out["obs_mask"][0] & has_input  # no input at all: predict only
      state, (km, kc) = kalman.step(state, out["obs_mean"][0], out["obs_cov"][0], obs_mask,
                                    jnp.where(reset, 0.0, dt), self.std_acc)
      return state, mean, cov, km, kc, has_input

    self._compiled = jax.jit(frame_step).lower(variables, self._kstate, self._inputs, np.float32(0),
                                               np.bool_(True)).compile()
    self.last: Optional[dict] = None

  # ---------------------------------------------------------------------------------------------- building

  @classmethod
  def from_model(cls, model, variables, data_config, calibration: Optional[dict] = None, **kw) -> "Localizer":
    """A model object and its variables (models.build_model / init_variables or a restored run), and a late-fusion
    run's observer weights (`Run.calibration`, eval/calibration.py)."""
    from flexloc_jax.eval.predict import make_eval_step
    step = make_eval_step(model, calibration)
    keep = np.ones(len(model.spec.modalities), bool)
    return cls(lambda v, inputs: step(v, inputs, keep), variables, pipeline.preprocess_config(data_config), **kw)

  @classmethod
  def from_workdir(cls, workdir: str, **kw) -> "Localizer":
    """The best (else latest) checkpoint of a bin/train workdir (eval/runs.py `load_run`)."""
    from flexloc_jax.eval import runs
    run = runs.load_run(workdir)
    return cls.from_model(run.model, run.variables, run.config.data, run.calibration, source=run.workdir, **kw)

  @classmethod
  def from_export(cls, path: str, **kw) -> "Localizer":
    """A bin/export artifact and its sidecar (deploy/export.py); this package only preprocesses and filters."""
    exported, side = load_export(path)
    names = [i["name"] for i in side["inputs"]]
    return cls(lambda _, inputs: exported.call(*[inputs[n] for n in names]), (), side["preprocessing"],
               source=path, **kw)

  # ---------------------------------------------------------------------------------------------- use

  def set_poses(self, poses) -> None:
    """The node poses (a poses file, a poses dict or (rotation or quaternion, position m) pairs: deploy/poses.py).
    Restarts the filter and forgets held samples: the nodes are somewhere else now."""
    p = as_poses(poses, self.num_nodes)
    for name, value in p.arrays().items():
      self._inputs[name][0] = value
    self._poses = p
    self.reset()

  def reset(self) -> None:
    """Forgets the held samples and restarts the filter (the next frame starts a new track)."""
    self._held.clear()
    self._inputs["modality_mask"][:] = False
    self._reset, self._last_ms = True, None

  def _take(self, frame: dict, now: int) -> None:
    """Preprocesses the arrived samples of `frame` into the input buffers."""
    if not isinstance(frame, dict):
      raise ValueError(f"frame: expected a dict {{modality: per-node samples}}, got {type(frame).__name__}")
    for modality, per_node in frame.items():
      if modality not in MODALITIES:
        raise ValueError(f"frame[{modality!r}]: unknown modality; expected names from {MODALITIES}")
      if modality not in self.modalities or per_node is None:
        continue  # a sensor this model does not take
      if isinstance(per_node, dict):
        items = per_node.items()
      else:
        if len(per_node) != self.num_nodes:
          raise ValueError(f"frame[{modality!r}]: {len(per_node)} entries; expected one per node "
                           f"({self.num_nodes}, None where absent) or a dict {{node: sample}}")
        items = zip(range(1, self.num_nodes + 1), per_node)
      k = self.modalities.index(modality)
      for node, x in items:
        if isinstance(node, bool) or not isinstance(node, (int, np.integer)) or not 1 <= node <= self.num_nodes:
          raise ValueError(f"frame[{modality!r}]: node {node!r}; expected 1..{self.num_nodes}")
        if x is None:
          continue
        a = _validate(modality, x, self.pre, f"frame[{modality!r}][node {node}]")
        if modality in ("audio", "radar") and not np.isfinite(a).all():
          self._held.pop((k, node - 1), None)  # a dropout, as the reader treats one
          continue
        self._inputs[modality][0, node - 1] = pipeline.preprocess_sensor(modality, a, self.pre)
        self._held[(k, node - 1)] = now

  def update(self, frame: dict, timestamp_ms: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
    """One frame (module docstring) at `timestamp_ms` (default: now, from the monotonic clock) -> the
    estimate (mean (2,) cm, cov (2, 2) cm^2)."""
    if self._poses is None:
      raise ValueError("Localizer.update: no node poses yet; call set_poses(...) first")
    t0 = time.perf_counter()
    now = int(round(time.monotonic() * 1000)) if timestamp_ms is None else int(timestamp_ms)
    if self._last_ms is not None and now < self._last_ms:
      raise ValueError(f"timestamp {now} ms is before the previous frame's {self._last_ms} ms; frames must come "
                       "in time order (reset() starts a new track)")
    self._take(frame, now)
    mask = self._inputs["modality_mask"]
    mask[:] = False
    for (k, j), ts in self._held.items():
      mask[0, j, k] = now - ts <= self.max_fill_ms  # the cache's fill limit (inf: hold without limit)
    dt = 0.0 if self._last_ms is None else (now - self._last_ms) / 1000.0
    t1 = time.perf_counter()
    self._kstate, *est = self._compiled(self._variables, self._kstate, self._inputs, np.float32(dt),
                                        np.bool_(self._reset))
    mean, cov, km, kc, has_input = jax.device_get(est)
    self._reset, self._last_ms = False, now
    present = {m: [j + 1 for j in range(self.num_nodes) if mask[0, j, k]] for k, m in enumerate(self.modalities)}
    t2 = time.perf_counter()
    self.last = {"timestamp_ms": now, "mean": mean, "cov": cov, "kalman_mean": km if self.smooth else None,
                 "kalman_cov": kc if self.smooth else None, "has_input": bool(has_input),
                 "modalities": {m: n for m, n in present.items() if n},
                 "preprocess_ms": 1000 * (t1 - t0), "step_ms": 1000 * (t2 - t1)}
    return (km, kc) if self.smooth else (mean, cov)

  @property
  def poses(self) -> Optional[NodePoses]:
    return self._poses

  def __repr__(self) -> str:
    return (f"Localizer({self.source or 'model'}: {', '.join(self.modalities)}, {self.num_nodes} nodes, "
            f"{'online Kalman' if self.smooth else 'per frame'})")
