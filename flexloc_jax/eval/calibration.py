"""Late fusion's observers weighted by their validation error, as GDTM-tracking's Kalman filter weights its
sensors: fitted once on the val views (never the test views), stored in `<workdir>/calibration.json`, and applied
by every prediction of the workdir (bin/evaluate, bin/predict, bin/export, the Localizer, bin/train's test).

Each (node, modality) observer predicts its own Gaussian, and the late-fusion baseline multiplies them. Trained
one observer at a time, their covariances are neither comparable across modalities nor independent (the
observers of one frame see the same scene, so their product is far too sure). Three fits, in order, all on the
val predictions of the best checkpoint, all modalities present:

  1. relative weights   a factor w_m on the covariances of modality m (the first modality's is 1), chosen on a
                        log2 grid by coordinate descent to minimise the mean error of the per-frame product;
  2. frame scale        a common factor c on all of them: the maximum-likelihood scale of the product's 2-D
                        Gaussian, c = mean(Mahalanobis^2) / 2, so the per-frame product is calibrated;
  3. filter scale       a factor g on the observations the Kalman filter takes, chosen on a log grid to minimise
                        the filter's val NLL (g trades the observations against the motion model, so it sets both
                        the filter's mean and its covariance; it is fitted for the filter's std_acc).

The per-frame estimate is then the product of N(mu_k, c w_m S_k), and the filter takes N(mu_k, g c w_m S_k).
`apply` does this on the outputs of the eval step (eval/predict.py `make_eval_step(model, calibration)`).
Models that fuse inside the network (flexloc.FlexLoc) have one observer per frame and are not calibrated.

Shape letters: F frames, K = N * M observers per frame (node-major), M modalities.
"""
from __future__ import annotations

import json
import math
import os
from typing import Optional, Sequence

import jax.numpy as jnp
import numpy as np

from flexloc_jax.eval import kalman, metrics
from flexloc_jax.models.late import fuse_static
from flexloc_jax.runtime.fileio import write_text_atomic

FILENAME = "calibration.json"
FORMAT = "flexloc-jax observer calibration 1"
WEIGHT_GRID = tuple(2.0 ** k for k in range(-6, 7))          # relative covariance factors w_m
FILTER_GRID = tuple(2.0 ** (k / 2) for k in range(-4, 17))   # Kalman observation factors g: 0.25 .. 256
MAX_PASSES = 5                                                # coordinate-descent passes over the modalities


def needs_calibration(model) -> bool:
  """Whether the model's per-frame estimate is a product of several observers that the evaluation fuses."""
  return bool(getattr(model, "CALIBRATED_OBSERVERS", False))


def observer_factors(cal: dict, num_nodes: int) -> np.ndarray:
  """(K,) the per-frame covariance factor c * w_m of each observer, node-major."""
  return np.tile(np.asarray(cal["observer_cov_scale"], np.float32), num_nodes)


def apply(out: dict, cal: dict, num_nodes: int) -> dict:
  """The eval step's outputs (`mean`, `cov`, `obs_mean`, `obs_cov`, `obs_mask`; jnp or numpy) with `cal` applied:
  the per-frame Gaussian re-fused from the scaled observers, and the filter's observations scaled by g."""
  scale = jnp.asarray(observer_factors(cal, num_nodes))[None, :, None, None]
  obs_cov = out["obs_cov"] * scale
  mean, cov = fuse_static(out["obs_mean"], obs_cov, out["obs_mask"])
  return {**out, "mean": mean, "cov": cov, "obs_cov": obs_cov * jnp.float32(cal["kalman_obs_cov_scale"])}


# ------------------------------------------------------------------------------------------ fitting (numpy)


def _fuse(mean, cov, avail, factors):
  """The per-frame product (late.fuse_static) with per-observer covariance factors (K,) -> (F, 2), (F, 2, 2)."""
  fused, fused_cov = fuse_static(jnp.asarray(mean, jnp.float32),
                                 jnp.asarray(cov * factors[None, :, None, None], jnp.float32), jnp.asarray(avail))
  return np.asarray(fused, np.float64), np.asarray(fused_cov, np.float64)


def _summary(mean, cov, target) -> dict:
  """Mean error (cm), 1-/2-sigma coverage and NLL of Gaussians against the truth (metrics.frame_metrics)."""
  m = metrics.frame_metrics(mean, cov, target)
  s = metrics.error_stats(m)
  return {k: s[k] for k in ("mean_cm", "coverage_1sigma", "coverage_2sigma", "nll")}


def fit(frames: dict, out: dict, modalities: Sequence[str], std_acc: float = kalman.DEFAULT_STD_ACC_CM_S2) -> dict:
  """The calibration of one run from its uncalibrated val predictions: `frames` (target, view, frame, timestamp)
  and the eval step's outputs `out` (obs_mean (F, K, 2), obs_cov (F, K, 2, 2), obs_mask (F, K)). Frames
  without any observer carry no information and are left out. Returns calibration.json's fields (no step)."""
  m_count = len(modalities)
  mean = np.asarray(out["obs_mean"], np.float64)
  cov = np.asarray(out["obs_cov"], np.float64)
  avail = np.asarray(out["obs_mask"], bool)
  if mean.shape[1] % m_count:
    raise ValueError(f"{mean.shape[1]} observers per frame is not a multiple of the {m_count} modalities")
  num_nodes = mean.shape[1] // m_count
  rows = np.any(avail, 1)
  if not rows.any():
    raise ValueError("calibration: no val frame has an available observer")
  target = np.asarray(frames["target"], np.float64)
  mean, cov, avail, target = mean[rows], cov[rows], avail[rows], target[rows]
  sub = {k: np.asarray(frames[k])[rows] for k in ("view", "frame", "timestamp")}

  def error(w):
    fused, _ = _fuse(mean, cov, avail, np.tile(w, num_nodes))
    return float(np.mean(np.linalg.norm(fused - target, axis=-1)))

  # 1. Relative weights, by coordinate descent over the modalities after the first.
  w = np.ones(m_count)
  best = error(w)
  for _ in range(MAX_PASSES):
    changed = False
    for j in range(1, m_count):
      for value in WEIGHT_GRID:
        trial = w.copy()
        trial[j] = value
        e = error(trial)
        if e < best - 1e-9:
          best, w, changed = e, trial, True
    if not changed:
      break
  # 2. The common scale of the per-frame product.
  fused, fused_cov = _fuse(mean, cov, avail, np.tile(w, num_nodes))
  c = float(np.mean(metrics.frame_metrics(fused, fused_cov, target)["maha2"]) / 2.0)
  factors = np.tile(c * w, num_nodes)                                 # (K,) the per-frame factors c * w_m

  # 3. The filter's observation factor, by the filter's val NLL.
  def filtered(obs_factors):
    fm, fc = kalman.filter_by_view(mean, cov * obs_factors[None, :, None, None], avail, sub["view"], sub["frame"],
                                   sub["timestamp"], std_acc)
    return fm.astype(np.float64), fc.astype(np.float64)

  nlls = [float(np.mean(metrics.frame_metrics(*filtered(g * factors), target)["nll"])) for g in FILTER_GRID]
  g = FILTER_GRID[int(np.argmin(nlls))]
  unweighted = np.ones(mean.shape[1])
  return {
      "observer_cov_scale": {mod: float(x) for mod, x in zip(modalities, c * w)},
      "kalman_obs_cov_scale": float(g),
      "std_acc_cm_s2": float(std_acc),
      "val_frames": int(rows.sum()),
      "val": {"before": {"frame": _summary(*_fuse(mean, cov, avail, unweighted), target),
                         "kalman": _summary(*filtered(unweighted), target)},
              "after": {"frame": _summary(*_fuse(mean, cov, avail, factors), target),
                        "kalman": _summary(*filtered(g * factors), target)}},
  }


# ------------------------------------------------------------------------------------------ the workdir's file


def write(workdir: str, doc: dict, step: int) -> str:
  """Writes `doc` (fit's fields) for checkpoint `step` to `<workdir>/calibration.json`, whole or not at all."""
  path = os.path.join(workdir, FILENAME)
  write_text_atomic(path, json.dumps({"format": FORMAT, "step": int(step), "fitted_on": "val", **doc}, indent=2))
  return path


def read(workdir: str, step: int, modalities: Sequence[str]) -> Optional[dict]:
  """The workdir's calibration for checkpoint `step`, {'observer_cov_scale': (M,) in `modalities` order,
  'kalman_obs_cov_scale', 'std_acc_cm_s2', 'step'}; None when there is none for that step (the observers are
  then fused unweighted). A file that is not a calibration of these modalities is a ValueError naming it."""
  path = os.path.join(workdir, FILENAME)
  if not os.path.exists(path):
    return None
  try:
    with open(path) as fh:
      doc = json.load(fh)
    if doc.get("format") != FORMAT:
      raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT!r}")
    if sorted(doc["observer_cov_scale"]) != sorted(modalities):
      raise ValueError(f"modalities {sorted(doc['observer_cov_scale'])}, expected {sorted(modalities)}")
    cal = loaded(doc, modalities, int(doc["step"]))
    if not all(math.isfinite(v) and v > 0 for v in cal["observer_cov_scale"] + (cal["kalman_obs_cov_scale"],)):
      raise ValueError("scales must be finite and positive")
  except (ValueError, KeyError, TypeError) as e:
    raise ValueError(f"{path}: not a calibration file ({e}); delete it, or refit with bin/evaluate --calibrate") from None
  return cal if cal["step"] == int(step) else None


def loaded(doc: dict, modalities: Sequence[str], step: int) -> dict:
  """fit's fields in the form `read` returns (what `apply` takes)."""
  return {"observer_cov_scale": tuple(float(doc["observer_cov_scale"][m]) for m in modalities),
          "kalman_obs_cov_scale": float(doc["kalman_obs_cov_scale"]), "std_acc_cm_s2": float(doc["std_acc_cm_s2"]),
          "step": int(step)}
