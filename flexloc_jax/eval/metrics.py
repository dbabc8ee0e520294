"""Localization metrics on the ground plane (x, z), cm, in float64 numpy.

Per frame: Euclidean error, 2-D Gaussian NLL (with log 2 pi), squared Mahalanobis distance. Per view and over
all frames: mean, std (over frames), median and 90th percentile of the error, mean NLL, and the 1-sigma /
2-sigma coverage = fraction of frames whose ground truth lies in the predicted Gaussian's 68.27% / 95.45%
probability ellipse (Mahalanobis^2 <= chi^2_2 quantile -2 ln(1 - p) = 2.2957 / 6.1801). The view average is the
mean of the per-view mean errors (the paper's "average" column). R^2 = 1 - sum |truth - prediction|^2 /
sum |truth - mean truth|^2 over the frames in question (1: perfect, 0: no better than predicting their own
mean position, below 0: worse); it tells a model that localizes from one that predicts a plausible constant,
which the error alone does not. Seeds are combined as the mean and the sample standard deviation (ddof 1) of
each run's value; with one run the std is null.

The baseline every table is read against is `constant_prediction`: the mean and covariance of the frames a
run trained on, predicted for every frame.

Shape letters: F frames, N nodes, M modalities.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

COVERAGE_P = (math.erf(1 / math.sqrt(2)), math.erf(2 / math.sqrt(2)))    # 0.682689, 0.954500
COVERAGE_CHI2 = tuple(-2.0 * math.log(1.0 - p) for p in COVERAGE_P)       # chi^2_2 quantiles 2.2957, 6.1801
COVERAGE_DEFINITION = (
    "k-sigma coverage = fraction of frames whose ground truth (x, z) lies inside the predicted 2-D Gaussian's "
    f"{100 * COVERAGE_P[0]:.2f}% / {100 * COVERAGE_P[1]:.2f}% probability ellipse (the mass of +-1 / +-2 sigma "
    f"of a 1-D normal), i.e. Mahalanobis^2 <= chi^2_2 quantile -2 ln(1 - p) = {COVERAGE_CHI2[0]:.4f} / "
    f"{COVERAGE_CHI2[1]:.4f}; a calibrated model gives {100 * COVERAGE_P[0]:.2f}% / {100 * COVERAGE_P[1]:.2f}%")
STATS = ("mean_cm", "std_cm", "median_cm", "p90_cm", "r2", "nll", "coverage_1sigma", "coverage_2sigma")
R2_DEFINITION = ("R^2 = 1 - sum |truth - prediction|^2 / sum |truth - mean truth|^2 over the frames of the row "
                 "(1 perfect; 0 no better than the frames' own mean position; below 0 worse)")


def distance_metrics(mean, target) -> dict:
  """Mean/median distance (cm), the reference's median per-sample MSE (element sorted[n // 2]) and R^2."""
  mean, target = np.asarray(mean, np.float64), np.asarray(target, np.float64)
  dist = np.linalg.norm(mean - target, axis=-1)
  mse = np.mean((mean - target) ** 2, axis=-1)
  return {"mean_dist_cm": float(dist.mean()), "median_dist_cm": float(np.median(dist)),
          "median_mse": float(np.sort(mse)[len(mse) // 2]), "r2": r_squared(dist, target),
          "frames": int(len(dist))}


def per_view_distance(mean, target, view, view_names) -> dict:
  """{view name: mean distance (cm)} over the views present."""
  dist = np.linalg.norm(mean - target, axis=-1)
  return {view_names[v]: float(dist[view == v].mean()) for v in np.unique(view)}


def frame_metrics(mean, cov, target) -> dict:
  """Per frame (numpy, float64): Euclidean error (cm), 2-D Gaussian NLL, squared Mahalanobis distance, and
  the truth itself (for R^2)."""
  mean, cov, target = (np.asarray(a, np.float64) for a in (mean, cov, target))
  diff = target - mean
  det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
  maha2 = np.einsum("fi,fij,fj->f", diff, np.linalg.inv(cov), diff)
  return {"error": np.linalg.norm(diff, axis=-1), "nll": 0.5 * (maha2 + np.log(det)) + math.log(2 * math.pi),
          "maha2": maha2, "target": target}


def r_squared(error: np.ndarray, target: np.ndarray) -> float | None:
  """R^2 of predictions whose Euclidean errors are `error` (F,) against the truth `target` (F, 2) (module
  docstring); None for fewer than 2 frames or truth without spread."""
  if len(error) < 2:
    return None
  total = float(np.sum(np.square(target - target.mean(axis=0))))
  return 1.0 - float(np.sum(np.square(error))) / total if total > 0 else None


def constant_prediction(train_target: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
  """The constant baseline for `frames` frames: mean (frames, 2) = the mean of `train_target` (the (x, z) of
  the frames trained on; NaN rows ignored), the least-squares best constant, and cov (frames, 2, 2) their
  covariance, so that its NLL and coverage are those of a calibrated constant."""
  t = np.asarray(train_target, np.float64)
  t = t[np.all(np.isfinite(t), axis=-1)]
  if len(t) < 2:
    raise ValueError(f"constant baseline: {len(t)} finite train targets; expected at least 2")
  mean, cov = t.mean(axis=0), np.cov(t, rowvar=False) + np.eye(2)
  return np.broadcast_to(mean, (frames, 2)).copy(), np.broadcast_to(cov, (frames, 2, 2)).copy()


def error_stats(m: dict, rows=None) -> dict:
  """Summary statistics of `frame_metrics` output (restricted to `rows`, a bool mask, when given)."""
  err, nll, maha2, target = (m[k] if rows is None else m[k][rows] for k in ("error", "nll", "maha2", "target"))
  if len(err) == 0:
    return {"frames": 0, **{k: None for k in STATS}}
  return {"frames": int(len(err)), "mean_cm": float(err.mean()), "std_cm": float(err.std()),
          "median_cm": float(np.median(err)), "p90_cm": float(np.percentile(err, 90)),
          "r2": r_squared(err, target), "nll": float(nll.mean()),
          "coverage_1sigma": float(np.mean(maha2 <= COVERAGE_CHI2[0])),
          "coverage_2sigma": float(np.mean(maha2 <= COVERAGE_CHI2[1]))}


def per_view_stats(m: dict, view: np.ndarray, view_names: Sequence[str]) -> dict:
  """{'views': {name: stats}, 'overall': stats over all frames, 'view_average_cm': mean of view means}."""
  views = {view_names[v]: error_stats(m, view == v) for v in np.unique(view)}
  return {"views": views, "overall": error_stats(m),
          "view_average_cm": float(np.mean([s["mean_cm"] for s in views.values()]))}


def mean_std(values) -> dict:
  """Mean and sample std (ddof 1; None with one value) over runs."""
  v = np.asarray([x for x in values if x is not None], np.float64)
  if len(v) == 0:
    return {"mean": None, "std": None, "runs": 0}
  return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None, "runs": int(len(v))}


def observer_errors(obs_mean, obs_mask, target, modalities: Sequence[str]) -> Optional[dict]:
  """Each observer alone, for a model with several (late fusion's (node, modality) heads, K node-major):
  {modality: {"nodes": [mean error (cm) of node n's head over the frames it is available, or None], "frames":
  [those frame counts], "mean_cm": over every available (frame, node) of the modality}}; None for a model
  with one observer (its per-frame Gaussian is the whole prediction). obs_mean (F, K, 2), obs_mask (F, K),
  target (F, 2); the error is the Euclidean (x, z) distance of the observer's global mean."""
  obs_mean, obs_mask = np.asarray(obs_mean, np.float64), np.asarray(obs_mask, bool)
  f, k = obs_mask.shape
  m = len(modalities)
  if k <= 1:
    return None
  if k % m:
    raise ValueError(f"observers: {k} observers is not nodes x {m} modalities")
  err = np.linalg.norm(obs_mean - np.asarray(target, np.float64)[:, None, :], axis=-1).reshape(f, k // m, m)
  avail = obs_mask.reshape(f, k // m, m)
  out = {}
  for j, modality in enumerate(modalities):
    e, a = err[:, :, j], avail[:, :, j]
    counts = a.sum(axis=0)
    out[modality] = {"nodes": [float(e[a[:, n], n].mean()) if counts[n] else None for n in range(k // m)],
                     "frames": [int(c) for c in counts],
                     "mean_cm": float(e[a].mean()) if a.any() else None}
  return out


def aggregate(per_run: Sequence[dict]) -> dict:
  """per_view_stats of several runs -> the same structure with {mean, std} over runs for every number."""
  views = list(per_run[0]["views"])
  return {
      "views": {v: {k: mean_std([r["views"][v][k] for r in per_run]) for k in ("frames",) + STATS} for v in views},
      "overall": {k: mean_std([r["overall"][k] for r in per_run]) for k in ("frames",) + STATS},
      "view_average_cm": mean_std([r["view_average_cm"] for r in per_run]),
  }


def availability(frames: dict, modalities: Sequence[str], view_names: Sequence[str]) -> dict:
  """Per view: frames, and frames with each modality on at least one node / on each node."""
  mask = frames["modality_mask"]                                       # (F, N, M)
  out = {}
  for v in np.unique(frames["view"]):
    rows = mask[frames["view"] == v]
    out[view_names[v]] = {
        "frames": int(len(rows)),
        "frames_with_modality": {m: int(np.any(rows[:, :, i], axis=1).sum()) for i, m in enumerate(modalities)},
        "frames_with_modality_per_node": {m: [int(c) for c in rows[:, :, i].sum(0)] for i, m in enumerate(modalities)},
        "frames_without_any_input": int((~np.any(rows, axis=(1, 2))).sum()),
    }
  return out

