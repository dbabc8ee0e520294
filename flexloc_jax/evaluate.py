"""Evaluation of trained workdirs on held-out views: `bin/evaluate --workdir=DIR [--workdir=DIR2 ...]`.

  >>> evaluate.evaluate(["runs/condconv-s0", "runs/condconv-s1"], out_dir="runs/eval-condconv", smooth=True)

Stages:
  1. runs: each workdir's `config.json` (overlaid on the current defaults of its variant and size, so lists
     become tuples again and keys added since keep their defaults) and its model variables only (best
     checkpoint, else the latest; never the optimizer). All runs must be the same variant (seeds may differ);
  2. predictions: every frame of every view of the split, all modalities present (the data's availability
     mask only), and again for each modality subset (masking `modality_mask`);
  3. estimators per run: `frame` (the model's per-frame global Gaussian; for late fusion the static
     product of its observers) and `kalman` (flexloc_jax.kalman, per view: the late-fusion baseline's own
     number, always computed for 'late'; with `smooth` also for the other models, over their per-frame
     Gaussians). The headline estimator is `kalman` for late fusion, else `frame`;
  4. metrics per view and overall, aggregated as mean +- std over runs (seeds), like the paper's Table I;
  5. outputs in `out_dir` (default `<first workdir>/eval`): report.md, report.json, cdf.png, cdf.csv,
     predictions.csv, summary.json, trajectory.png.

Metrics (errors on the ground plane (x, z), cm): mean, std (over frames), median and 90th percentile of the
Euclidean error, NLL = mean -log N(gt; mean, cov) (2-D, with log 2 pi), the 1-sigma / 2-sigma coverage =
fraction of frames whose ground truth lies in the predicted Gaussian's 68.27% / 95.45% probability ellipse
(Mahalanobis^2 <= chi^2_2 quantile -2 ln(1 - p) = 2.2957 / 6.1801), and frame counts. The view average is
the mean of the per-view mean errors (the paper's "average" column). Seeds are combined as the mean and
the sample standard deviation (ddof 1) of each run's value; with one run the std is null.

Unlike the reference's scripts (GDTM_FORMAT.md section 6) every frame counts (no skipped batch of one),
there is no frame offset between prediction and truth, the distance is Euclidean (not sqrt(MSE)), outputs
are overwritten (not appended), and the Kalman filter restarts per view.

Shape letters: F frames of the split, N nodes, M modalities, K observers per frame.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import sys
from typing import Optional, Sequence

import jax
import ml_collections
import numpy as np

from flexloc_jax import checkpointing, kalman, models
from flexloc_jax import config as config_lib
from flexloc_jax import data as data_lib

SPLITS = ("train", "val", "test")
# Also evaluable: "heldout", the train-split frames a run held out (config.data.train_views / train_fraction).
EVAL_SPLITS = SPLITS + ("heldout",)
COVERAGE_P = (math.erf(1 / math.sqrt(2)), math.erf(2 / math.sqrt(2)))    # 0.682689, 0.954500
COVERAGE_CHI2 = tuple(-2.0 * math.log(1.0 - p) for p in COVERAGE_P)       # chi^2_2 quantiles 2.2957, 6.1801
COVERAGE_DEFINITION = (
    "k-sigma coverage = fraction of frames whose ground truth (x, z) lies inside the predicted 2-D Gaussian's "
    f"{100 * COVERAGE_P[0]:.2f}% / {100 * COVERAGE_P[1]:.2f}% probability ellipse (the mass of +-1 / +-2 sigma "
    f"of a 1-D normal), i.e. Mahalanobis^2 <= chi^2_2 quantile -2 ln(1 - p) = {COVERAGE_CHI2[0]:.4f} / "
    f"{COVERAGE_CHI2[1]:.4f}; a calibrated model gives {100 * COVERAGE_P[0]:.2f}% / {100 * COVERAGE_P[1]:.2f}%")
STATS = ("mean_cm", "std_cm", "median_cm", "p90_cm", "nll", "coverage_1sigma", "coverage_2sigma")
MODALITY_LABELS = data_lib.MODALITY_LABELS


def log(msg: str) -> None:
  print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------ 1. runs


def _overlay(base: ml_collections.ConfigDict, saved: dict, where: str, path: str) -> None:
  """Writes `saved` values into `base` in place; tuples stay tuples, unknown saved keys are ignored."""
  for key, value in saved.items():
    if key not in base:
      continue  # A field removed since the run: it cannot matter to the current code.
    name = f"{where}.{key}"
    current = base[key]
    try:
      if isinstance(current, ml_collections.ConfigDict):
        if not isinstance(value, dict):
          raise TypeError(f"expected a dict, got {type(value).__name__}")
        _overlay(current, value, name, path)
      elif isinstance(current, tuple):
        base[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
      else:
        base[key] = value
    except (TypeError, ValueError) as e:
      raise ValueError(f"{path}: {name}: {e}") from None


def load_config(workdir: str) -> ml_collections.ConfigDict:
  """The run's config: `<workdir>/config.json` over the defaults of its conditioning and size."""
  path = os.path.join(workdir, "config.json")
  if not os.path.isdir(workdir):
    raise FileNotFoundError(f"--workdir={workdir}: no such directory")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: missing (a bin/train workdir holds config.json)")
  try:
    with open(path) as fh:
      saved = json.load(fh)
    conditioning, size = saved["model"]["conditioning"], saved["size"]
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise ValueError(f"{path}: not a config written by bin/train ({type(e).__name__}: {e})") from None
  try:
    config = config_lib.get_config(conditioning, size)
  except ValueError as e:
    raise ValueError(f"{path}: {e}") from None
  _overlay(config, saved, "config", path)
  return config


@dataclasses.dataclass(eq=False)  # identity comparison: fields hold arrays
class Run:
  """One restored workdir."""
  workdir: str
  config: ml_collections.ConfigDict
  model: object
  variables: dict
  step: int
  meta: dict

  @property
  def seed(self) -> int:
    return int(self.config.seed)

  @property
  def late(self) -> bool:
    return self.config.model.conditioning == "late"


def _check_no_extra_leaves(workdir: str, abstract) -> None:
  """checkpointing.check_shapes finds leaves the checkpoint lacks; this finds leaves the config lacks."""
  import orbax.checkpoint as ocp
  for kind in ("best", "checkpoints"):
    directory = os.path.join(workdir, kind)
    steps = [int(d) for d in os.listdir(directory) if d.isdigit()] if os.path.isdir(directory) else []
    if not steps:
      continue
    item = os.path.join(directory, str(max(steps)), "model")
    saved = ocp.StandardCheckpointer().metadata(item)
    saved = getattr(saved, "item_metadata", saved)
    saved = getattr(saved, "tree", saved)
    want = {jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    for key_path, _ in jax.tree_util.tree_flatten_with_path(saved)[0]:
      name = jax.tree_util.keystr(key_path)
      if name not in want:
        raise ValueError(f"{item}: the checkpoint has {name}, which the config's model lacks; "
                         f"it does not match {workdir}/config.json")
    return


def load_run(workdir: str) -> Run:
  """Config, model and restored model variables (best checkpoint, else latest) of one workdir."""
  from flexloc_jax import train
  workdir = os.path.abspath(workdir)
  config = load_config(workdir)
  try:
    train.validate_config(config)
  except ValueError as e:
    raise ValueError(f"{workdir}/config.json: {e}") from None
  model = models.build_model(config)
  abstract = models.abstract_variables(model, config)
  if not any(os.path.isdir(os.path.join(workdir, d)) and any(s.isdigit() for s in os.listdir(os.path.join(workdir, d)))
             for d in ("best", "checkpoints")):
    raise FileNotFoundError(f"{workdir}: no checkpoint (expected {workdir}/best/<step> or "
                            f"{workdir}/checkpoints/<step>; has bin/train run a validation yet?)")
  _check_no_extra_leaves(workdir, abstract)
  variables, meta, step = checkpointing.restore_model(workdir, abstract)
  return Run(workdir, config, model, variables, int(step), dict(meta or {}))


_SAME_VARIANT_IGNORED = ("seed", "data.root", "data.cache_dir", "data.simulate_if_missing", "data.sim_seed",
                         "data.sim_preset", "model.imagenet_weights")


def _flat(d: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def check_same_variant(runs: Sequence[Run]) -> None:
  """All runs share the model, data and size config (seeds and data locations may differ)."""
  first = _flat(runs[0].config.to_dict())
  for run in runs[1:]:
    other = _flat(run.config.to_dict())
    for key in sorted(set(first) | set(other)):
      if key in _SAME_VARIANT_IGNORED or not (key.startswith(("model.", "data.")) or key == "size"):
        continue
      if first.get(key) != other.get(key):
        raise ValueError(f"--workdir={run.workdir}: config.{key} = {other.get(key)!r} differs from "
                         f"{first.get(key)!r} in {runs[0].workdir}; aggregate only seeds of one variant")


# ------------------------------------------------------------------------------------------ 2. predictions


def modality_subsets(modalities: Sequence[str]) -> list:
  """[(name, keep (M,) bool)]: all modalities first, then each alone, then all without the camera."""
  m = tuple(modalities)
  out = [("all", np.ones(len(m), bool))]
  if len(m) > 1:
    out += [(f"{MODALITY_LABELS.get(x, x)} only", np.array([y == x for y in m])) for x in m]
    if "camera" in m:
      out.append(("all but camera", np.array([y != "camera" for y in m])))
  return out


def make_eval_fn(model):
  """Jitted `eval_fn(variables, batch, keep (M,)) -> dict` of the per-frame global Gaussian (mean (B, 2),
  cov (B, 2, 2)) with the modalities of `keep` and, for late fusion, every observer's global Gaussian."""
  spec = model.spec

  def eval_fn(variables, batch, keep):
    mask = batch["modality_mask"] & keep[None, None, :]               # (B, N, M)
    inputs = {k: batch[k] for k in spec.modalities}
    outputs = model.apply(variables, inputs, batch["pose7"], mask, train=False)
    mean, cov = models.global_gaussian(spec, outputs, batch, mask)
    out = {"mean": mean, "cov": cov, "has_input": jax.numpy.any(mask, axis=(1, 2))}
    if spec.conditioning == "late":
      from flexloc_jax import late
      out["obs_mean"], out["obs_cov"], out["obs_mask"] = late.observations(outputs, batch, mask)
    return out

  return jax.jit(eval_fn)


POSES = ("true", "rolled")
POSE_KEYS = ("pose7", "node_rot", "node_pos")  # (B, N, ...): every pose the model and its fusion are given


def roll_poses(batch: dict) -> dict:
  """The batch with every node given the next node's pose (node i <- node (i + 1) mod N): wrong poses of
  the same scene, to measure how much a model relies on the pose (`--pose=rolled`). The sensor data, the
  targets and the recorded poses of the outputs stay true."""
  n = batch["pose7"].shape[1]
  if n < 2:
    raise ValueError(f"--pose=rolled: the split has {n} node per frame; rolling the poses needs at least 2")
  return {**batch, **{k: np.roll(batch[k], -1, axis=1) for k in POSE_KEYS}}


def predict(run: Run, split, subsets, batch_size: int, pose: str = "true") -> tuple[dict, dict]:
  """One pass over `split` in frame order -> (frames: host arrays of the split's rows, {subset: outputs}).
  `pose`: "true", or "rolled" (`roll_poses`) for the model's inputs (`evaluate` checks it)."""
  from flexloc_jax import train
  from flexloc_jax.data import pipeline
  eval_fn = make_eval_fn(run.model)
  frames = {k: [] for k in ("target", "view", "frame", "timestamp", "modality_mask", "node_rot", "node_pos")}
  outs = {name: {} for name, _ in subsets}
  keeps = [(name, jax.numpy.asarray(keep)) for name, keep in subsets]
  for batch in pipeline.BatchIterator(split, batch_size, shuffle=False, drop_remainder=False):
    valid = batch["valid"]
    device_batch = train.to_device(roll_poses(batch) if pose == "rolled" else batch)
    for name, keep in keeps:
      for k, v in jax.device_get(eval_fn(run.variables, device_batch, keep)).items():
        outs[name].setdefault(k, []).append(np.asarray(v)[valid])
    for k in frames:
      frames[k].append(batch[k][valid])
  frames = {k: np.concatenate(v) for k, v in frames.items()}
  outs = {name: {k: np.concatenate(v) for k, v in o.items()} for name, o in outs.items()}
  return frames, outs


def estimates(run: Run, frames: dict, out: dict, smooth: bool, std_acc: float) -> dict:
  """{estimator: (mean (F, 2), cov (F, 2, 2))} of one run and one modality subset."""
  est = {"frame": (out["mean"].astype(np.float64), out["cov"].astype(np.float64))}
  if run.late:
    m, c = kalman.filter_by_view(out["obs_mean"], out["obs_cov"], out["obs_mask"], frames["view"],
                                 frames["frame"], frames["timestamp"], std_acc)
    est["kalman"] = (m.astype(np.float64), c.astype(np.float64))
  elif smooth:
    m, c = kalman.filter_by_view(out["mean"][:, None], out["cov"][:, None], np.ones((len(out["mean"]), 1), bool),
                                 frames["view"], frames["frame"], frames["timestamp"], std_acc)
    est["kalman"] = (m.astype(np.float64), c.astype(np.float64))
  return est


# ------------------------------------------------------------------------------------------ 3. metrics


def frame_metrics(mean, cov, target) -> dict:
  """Per frame (numpy, float64): Euclidean error (cm), 2-D Gaussian NLL, squared Mahalanobis distance."""
  mean, cov, target = (np.asarray(a, np.float64) for a in (mean, cov, target))
  diff = target - mean
  det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
  maha2 = np.einsum("fi,fij,fj->f", diff, np.linalg.inv(cov), diff)
  return {"error": np.linalg.norm(diff, axis=-1), "nll": 0.5 * (maha2 + np.log(det)) + math.log(2 * math.pi),
          "maha2": maha2}


def error_stats(m: dict, rows=None) -> dict:
  """Summary statistics of `frame_metrics` output (restricted to `rows`, a bool mask, when given)."""
  err, nll, maha2 = (m[k] if rows is None else m[k][rows] for k in ("error", "nll", "maha2"))
  if len(err) == 0:
    return {"frames": 0, **{k: None for k in STATS}}
  return {"frames": int(len(err)), "mean_cm": float(err.mean()), "std_cm": float(err.std()),
          "median_cm": float(np.median(err)), "p90_cm": float(np.percentile(err, 90)), "nll": float(nll.mean()),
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


# ------------------------------------------------------------------------------------------ 4. outputs


def _fmt(ms: dict, digits: int = 2, pct: bool = False) -> str:
  if ms["mean"] is None:
    return "n/a"
  scale = 100.0 if pct else 1.0
  text = f"{ms['mean'] * scale:.{digits}f}"
  if ms["std"] is not None:
    text += f" ± {ms['std'] * scale:.{digits}f}"
  return text + ("%" if pct else "")


def _write_csv(path: str, header: Sequence[str], rows) -> None:
  with open(path, "w", newline="") as fh:
    w = csv.writer(fh)
    w.writerow(header)
    w.writerows(rows)


def _run_label(run: Run, runs: Sequence[Run]) -> str:
  names = [os.path.basename(r.workdir.rstrip("/")) for r in runs]
  name = os.path.basename(run.workdir.rstrip("/"))
  return name if names.count(name) == 1 else f"{name}#{[r is run for r in runs].index(True)}"


def write_cdf(out_dir: str, labelled_errors: Sequence[tuple]) -> None:
  """cdf.csv (run, seed, estimator, error_cm, cdf) and cdf.png, all runs and estimators on one plot."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt
  rows = []
  fig, ax = plt.subplots(figsize=(6.4, 4.4))
  labels = list(dict.fromkeys(label for label, *_ in labelled_errors))
  for label, seed, estimator, err in labelled_errors:
    e = np.sort(err)
    cdf = np.arange(1, len(e) + 1) / len(e)
    rows += [(label, seed, estimator, f"{x:.4f}", f"{c:.6f}") for x, c in zip(e, cdf)]
    # One colour per run, one line style per estimator.
    ax.step(e, cdf, where="post", color=f"C{labels.index(label) % 10}", ls="-" if estimator == "frame" else "--",
            label=f"{label} (seed {seed}) {estimator}")
  _write_csv(os.path.join(out_dir, "cdf.csv"), ("run", "seed", "estimator", "error_cm", "cdf"), rows)
  ax.set_xlabel("error on the ground plane (cm)")
  ax.set_ylabel("fraction of frames")
  ax.set_ylim(0, 1.01)
  ax.set_xlim(left=0)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7, loc="lower right")
  ax.set_title("CDF of frame errors")
  fig.tight_layout()
  fig.savefig(os.path.join(out_dir, "cdf.png"), dpi=110)
  plt.close(fig)


def write_trajectory(path: str, frames: dict, est: dict, view_id: int, view_name: str, title: str) -> None:
  """Top-down (x right, z down the page, as bin/show_frames) true and predicted paths, node poses."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import patches
  from matplotlib import pyplot as plt
  rows = np.nonzero(frames["view"] == view_id)[0]
  rows = rows[np.argsort(frames["frame"][rows], kind="stable")]
  fig, ax = plt.subplots(figsize=(6.4, 6.4))
  gt = frames["target"][rows] / 100.0
  ax.plot(gt[:, 0], gt[:, 1], "-", color="k", lw=1.5, label="ground truth")
  mean, cov = est["frame"]
  ax.plot(mean[rows, 0] / 100, mean[rows, 1] / 100, ".", color="C0", ms=3, alpha=0.6, label="prediction (frame)")
  if "kalman" in est:
    km = est["kalman"][0][rows] / 100
    ax.plot(km[:, 0], km[:, 1], "-", color="C3", lw=1.2, label="Kalman filter")
  # 2-sigma ellipses of every ~25th frame prediction.
  for r in rows[:: max(1, len(rows) // 25)]:
    w, vec = np.linalg.eigh(cov[r])
    angle = math.degrees(math.atan2(vec[1, 0], vec[0, 0]))             # axis of the first eigenvector
    size = 2 * np.sqrt(np.maximum(w, 0) * COVERAGE_CHI2[1]) / 100
    ax.add_patch(patches.Ellipse(mean[r] / 100, size[0], size[1], angle=angle, fill=False, ec="C0",
                                 lw=0.5, alpha=0.5))
  rot, pos = frames["node_rot"][rows[0]], frames["node_pos"][rows[0]] / 100.0
  for k in range(rot.shape[0]):
    fwd = rot[k].T @ np.array([0.0, 0.0, 1.0])                          # local +z (optical axis) in global
    ax.plot(pos[k, 0], pos[k, 2], "^", color=f"C{k + 4}", ms=9, mec="k")
    ax.arrow(pos[k, 0], pos[k, 2], 0.5 * fwd[0], 0.5 * fwd[2], width=0.03, color=f"C{k + 4}")
    ax.text(pos[k, 0] - 0.35 * fwd[0], pos[k, 2] - 0.35 * fwd[2], f"node {k + 1}\n{pos[k, 1]:.2f} m high",
            ha="center", va="center", fontsize=7, color=f"C{k + 4}")
  ax.plot(gt[0, 0], gt[0, 1], "o", color="k", ms=5, label="start")
  pts = np.concatenate([gt, mean[rows] / 100, pos[:, [0, 2]]])
  lo, hi = pts.min(0) - 0.6, pts.max(0) + 0.6                         # room for the node labels
  ax.set_xlim(lo[0], hi[0])
  ax.set_ylim(lo[1], hi[1])
  ax.set_aspect("equal")
  ax.invert_yaxis()  # Right-handed with y up: seen from above, +z points down the page when +x points right.
  ax.set_xlabel("x (m)")
  ax.set_ylabel("z (m)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7, loc="best")
  ax.set_title(f"{title}\nview {view_name}, {len(rows)} frames, seen from above", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def model_summary(config) -> dict:
  """summary.json: the variant's params / MACs and its overhead against the unconditioned model of the same size."""
  from flexloc_jax import summary
  variant = summary.summarize(config)
  base_cfg = ml_collections.ConfigDict(config.to_dict())
  base_cfg.model.conditioning = "none"
  base = summary.summarize(base_cfg)
  pct = lambda a, b: 100.0 * (a - b) / b if b else None
  return {
      "variant": variant,
      "unconditioned": base,
      "overhead": {"extra_params": variant["params"] - base["params"],
                   "extra_params_pct": pct(variant["params"], base["params"]),
                   "extra_macs_per_sample": variant["macs_per_sample"] - base["macs_per_sample"],
                   "extra_macs_pct": pct(variant["macs_per_sample"], base["macs_per_sample"])},
      "notes": ("macs_per_sample: flexloc_jax.summary (XLA cost analysis of the eval forward on one sample, all "
                "nodes and modalities; FLOPs / 2). 'unconditioned' is the same config with model.conditioning="
                "'none' (the early-fusion baseline)." +
                (" For 'late' the variant has no pose networks; the 'overhead' compares it with early fusion, "
                 "and excludes the fusion itself (product of Gaussians / Kalman filter, a few hundred FLOPs per "
                 "frame)." if config.model.conditioning == "late" else "")),
  }


def _markdown(doc: dict) -> str:
  """report.md from the report.json document."""
  lines = []
  v = doc["variant"]
  lines.append(f"# Evaluation: {v['conditioning']} ({v['size']}), split `{doc['split']}`, {len(doc['runs'])} run(s)")
  lines.append("")
  lines.append(f"Data: `{doc['data_root']}`. Headline estimator: **{doc['headline']}** "
               f"({doc['estimators'][doc['headline']]}).")
  if doc.get("pose") == "rolled":
    lines.append("")
    lines.append("**Poses rolled** (`--pose=rolled`): every node was given the next node's pose, so these errors "
                 "measure how much the model relies on the pose, not how well it localizes.")
  lines.append("")
  lines.append("| run | seed | checkpoint | step | val mean (cm) |")
  lines.append("|---|---|---|---|---|")
  for r in doc["runs"]:
    val = r.get("val_mean_dist_cm")
    lines.append(f"| {r['label']} | {r['seed']} | {r['checkpoint']} | {r['step']} | "
                 f"{'n/a' if val is None else f'{val:.2f}'} |")
  lines.append("")
  views = list(doc["availability"])
  for est, agg in doc["aggregate"].items():
    lines.append(f"## Error per view: {est} ({doc['estimators'][est]})")
    lines.append("")
    lines.append("Mean Euclidean error (cm) on the ground plane, mean ± std over runs (Table I layout).")
    lines.append("")
    lines.append("| " + " | ".join(views + ["average"]) + " |")
    lines.append("|" + "---|" * (len(views) + 1))
    lines.append("| " + " | ".join([_fmt(agg["views"][x]["mean_cm"]) for x in views] +
                                   [f"**{_fmt(agg['view_average_cm'])}**"]) + " |")
    lines.append("")
    lines.append("| view | frames | mean cm | std cm | median cm | p90 cm | NLL | 1σ cov. | 2σ cov. |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for name, s in list(agg["views"].items()) + [("all frames", agg["overall"])]:
      lines.append(f"| {name} | {_fmt(s['frames'], 0)} | {_fmt(s['mean_cm'])} | {_fmt(s['std_cm'])} | "
                   f"{_fmt(s['median_cm'])} | {_fmt(s['p90_cm'])} | {_fmt(s['nll'])} | "
                   f"{_fmt(s['coverage_1sigma'], 1, True)} | {_fmt(s['coverage_2sigma'], 1, True)} |")
    lines.append("")
  lines.append("## Modality subsets")
  lines.append("")
  lines.append("Inputs restricted by masking `modality_mask`; view-average mean error (cm), mean ± std over runs. "
               "Frames whose subset has no available input still count (the model's output without inputs).")
  lines.append("")
  ests = list(doc["aggregate"])
  lines.append("| modalities | " + " | ".join(ests) + " | frames without input |")
  lines.append("|---|" + "---|" * len(ests) + "---|")
  for name, sub in doc["modality_subsets"].items():
    lines.append(f"| {name} | " + " | ".join(_fmt(sub["estimators"][e]["view_average_cm"]) for e in ests) +
                 f" | {sub['frames_without_input']} |")
  lines.append("")
  lines.append("## Frames and available modalities per view")
  lines.append("")
  mods = doc["modalities"]
  lines.append("| view | frames | " + " | ".join(f"with {m}" for m in mods) + " | without any input |")
  lines.append("|---|---|" + "---|" * len(mods) + "---|")
  for name, a in doc["availability"].items():
    lines.append(f"| {name} | {a['frames']} | " + " | ".join(str(a["frames_with_modality"][m]) for m in mods) +
                 f" | {a['frames_without_any_input']} |")
  lines.append("")
  lines.append("(with m: frames in which at least one node has modality m.)")
  lines.append("")
  s = doc.get("summary")
  if s:
    lines.append("## Model size and cost (summary.json)")
    lines.append("")
    lines.append("| model | params | conditioning params | MACs per sample |")
    lines.append("|---|---|---|---|")
    for key in ("variant", "unconditioned"):
      x = s[key]
      lines.append(f"| {x['conditioning']} | {x['params']:,} | {x['conditioning_params']:,} | {x['macs_per_sample']:,} |")
    o = s["overhead"]
    lines.append(f"| overhead | {o['extra_params']:+,} ({o['extra_params_pct']:+.2f}%) | | "
                 f"{o['extra_macs_per_sample']:+,} ({o['extra_macs_pct']:+.2f}%) |")
    lines.append("")
  lines.append("## Definitions")
  lines.append("")
  lines.append(f"- Coverage: {doc['definitions']['coverage']}.")
  for k, text in doc["definitions"].items():
    if k != "coverage":
      lines.append(f"- {k}: {text}")
  lines.append("")
  return "\n".join(lines)


# ------------------------------------------------------------------------------------------ main entry


def open_eval_split(config, split: str, data_root: Optional[str] = None):
  """The cached split `split` of the run's dataset (never simulated here)."""
  from flexloc_jax.data import pipeline
  if split not in EVAL_SPLITS:
    raise ValueError(f"--split={split}: unknown split; expected one of {', '.join(EVAL_SPLITS)}")
  root = os.path.abspath(data_root or config.data.root)
  if split == "heldout":  # The frames of the trained views after config.data.train_fraction (never trained on).
    from flexloc_jax import train
    full = open_eval_split(config, "train", data_root)
    rows = train.train_view_frames(config, full)[1]
    if not len(rows):
      raise ValueError("--split=heldout: the run holds out no frames (config.data.train_fraction is 1)")
    return train.SubsetSplit(full, rows)
  split_dir = os.path.join(root, split)
  if not os.path.isdir(split_dir):
    raise FileNotFoundError(f"{split_dir}: split directory missing (data root from "
                            f"{'--data_root' if data_root else 'config.data.root'})")
  return pipeline.open_split(split_dir, config.data, config.data.cache_dir or None)


def evaluate(workdirs: Sequence[str], out_dir: Optional[str] = None, split: str = "test", smooth: bool = False,
             data_root: Optional[str] = None, std_acc: float = kalman.DEFAULT_STD_ACC_CM_S2,
             trajectory_view: Optional[str] = None, batch_size: Optional[int] = None,
             with_summary: bool = True, pose: str = "true", subsets: bool = True) -> dict:
  """Evaluates the workdirs (seeds of one variant) on `split`; writes the outputs; returns report.json's dict.
  `pose="rolled"` gives each node the next node's pose (`roll_poses`): how much the model relies on it.
  `subsets=False` evaluates all modalities only, not also each modality subset (`modality_subsets`)."""
  if not workdirs:
    raise ValueError("--workdir: give at least one workdir")
  if pose not in POSES:
    raise ValueError(f"--pose={pose}: expected one of {', '.join(POSES)}")
  if split not in EVAL_SPLITS:
    raise ValueError(f"--split={split}: unknown split; expected one of {', '.join(EVAL_SPLITS)}")
  # 1. Runs.
  runs = [load_run(w) for w in workdirs]
  check_same_variant(runs)
  config = runs[0].config
  out_dir = os.path.abspath(out_dir or os.path.join(runs[0].workdir, "eval"))
  split_data = open_eval_split(config, split, data_root)
  view_names = split_data.view_names
  view_id = None
  if trajectory_view is not None:
    if trajectory_view not in view_names:
      raise ValueError(f"--trajectory_view={trajectory_view}: not a view of {split} ({', '.join(view_names)})")
    view_id = view_names.index(trajectory_view)
  modalities = tuple(config.data.modalities)
  subsets = modality_subsets(modalities) if subsets else modality_subsets(modalities)[:1]
  bs = int(batch_size or config.train.eval_batch_size)

  # 2-4. Predictions, estimators, metrics.
  run_docs, per_run_stats, subset_stats = [], [], {name: [] for name, _ in subsets}
  first = None
  subset_no_input = {}
  for run in runs:
    log(f"evaluate: {run.workdir} (step {run.step}) on {split}: {len(split_data)} frames, "
        f"{len(subsets)} modality subsets" + (", poses rolled" if pose == "rolled" else ""))
    frames, outs = predict(run, split_data, subsets, bs, pose)
    stats = {}
    for name, _ in subsets:
      est = estimates(run, frames, outs[name], smooth, std_acc)
      est_stats = {e: per_view_stats(frame_metrics(m, c, frames["target"]), frames["view"], view_names)
                   for e, (m, c) in est.items()}
      subset_stats[name].append(est_stats)
      subset_no_input[name] = int((~outs[name]["has_input"]).sum())
      if name == "all":
        stats = est_stats
        if first is None:
          first = (run, frames, est)
        run_docs.append({"run": run, "frames": frames, "est": est})
    per_run_stats.append(stats)
    val = (run.meta.get("val") or {}).get("mean_dist_cm")
    checkpoint = "best" if os.path.isdir(os.path.join(run.workdir, "best", str(run.step))) else "latest"
    run_docs[-1].update(label=_run_label(run, runs), seed=run.seed, step=run.step, checkpoint=checkpoint,
                        val=val, stats=stats)
    log(f"evaluate: {run_docs[-1]['label']}: " + ", ".join(
        f"{e} {s['view_average_cm']:.2f} cm" for e, s in stats.items()))

  estimator_names = list(per_run_stats[0])
  estimators_doc = {"frame": ("static product-of-Gaussians fusion of the (node, modality) observers, per frame"
                              if runs[0].late else "the model's per-frame Gaussian")}
  if "kalman" in estimator_names:
    estimators_doc["kalman"] = (
        ("multi-observation constant-velocity Kalman filter over all available (node, modality) observers, "
         if runs[0].late else "constant-velocity Kalman filter over the per-frame Gaussians (--smooth), ") +
        f"per view, causal, std_acc {std_acc:.1f} cm/s^2")
  headline = "kalman" if runs[0].late else "frame"
  doc = {
      "split": split,
      "pose": pose,
      "data_root": os.path.dirname(split_data.meta["split_dir"]),
      "variant": {"conditioning": config.model.conditioning, "size": config.size},
      "modalities": list(modalities),
      "headline": headline,
      "estimators": estimators_doc,
      "runs": [{"label": r["label"], "workdir": r["run"].workdir, "seed": r["seed"], "step": r["step"],
                "checkpoint": r["checkpoint"], "val_mean_dist_cm": r["val"], "estimators": r["stats"]}
               for r in run_docs],
      "aggregate": {e: aggregate([s[e] for s in per_run_stats]) for e in estimator_names},
      "modality_subsets": {
          name: {"modalities": [m for m, k in zip(modalities, keep) if k],
                 "frames_without_input": subset_no_input[name],
                 "estimators": {e: {"view_average_cm": mean_std([s[e]["view_average_cm"] for s in subset_stats[name]]),
                                    "views": {v: mean_std([s[e]["views"][v]["mean_cm"] for s in subset_stats[name]])
                                              for v in subset_stats[name][0][e]["views"]}}
                                for e in estimator_names}}
          for name, keep in subsets},
      "availability": availability(first[1], modalities, view_names),
      "definitions": {
          "coverage": COVERAGE_DEFINITION,
          "error": "Euclidean distance between predicted and true (x, z), cm; std_cm is the std over frames",
          "view_average_cm": "mean of the per-view mean errors (the paper's average column)",
          "seeds": "mean and sample std (ddof 1) over runs; std null with one run",
          "nll": "mean over frames of -log N(gt; mean, cov), 2-D, including log(2 pi); cm units",
      },
  }

  # 5. Outputs.
  os.makedirs(out_dir, exist_ok=True)
  if with_summary:
    log("evaluate: model summary (params, MACs) of the variant and of the unconditioned model")
    doc["summary"] = model_summary(config)
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
      json.dump(doc["summary"], fh, indent=2)
  with open(os.path.join(out_dir, "report.json"), "w") as fh:
    json.dump(doc, fh, indent=2)
  with open(os.path.join(out_dir, "report.md"), "w") as fh:
    fh.write(_markdown(doc))
  pred_rows, cdf_input = [], []
  for r in run_docs:
    fr = r["frames"]
    for e, (m, c) in r["est"].items():
      err = np.linalg.norm(m - fr["target"], axis=-1)
      cdf_input.append((r["label"], r["seed"], e, err))
      for i in np.argsort(fr["frame"], kind="stable"):
        pred_rows.append((r["label"], r["seed"], e, view_names[fr["view"][i]], int(fr["frame"][i]),
                          int(fr["timestamp"][i]), f"{m[i, 0]:.3f}", f"{m[i, 1]:.3f}", f"{c[i, 0, 0]:.3f}",
                          f"{c[i, 0, 1]:.3f}", f"{c[i, 1, 1]:.3f}", f"{fr['target'][i, 0]:.3f}",
                          f"{fr['target'][i, 1]:.3f}", f"{err[i]:.3f}"))
  _write_csv(os.path.join(out_dir, "predictions.csv"),
             ("run", "seed", "estimator", "view", "frame", "timestamp", "pred_x_cm", "pred_z_cm", "cov_xx",
              "cov_xz", "cov_zz", "gt_x_cm", "gt_z_cm", "error_cm"), pred_rows)
  write_cdf(out_dir, cdf_input)
  run0, frames0, est0 = first
  if view_id is None:
    view_id = int(np.unique(frames0["view"])[0])
  write_trajectory(os.path.join(out_dir, "trajectory.png"), frames0, est0, view_id, view_names[view_id],
                   f"{config.model.conditioning} ({config.size}), {_run_label(run0, runs)} seed {run0.seed}")
  agg = doc["aggregate"][headline]
  log(f"evaluate: {headline}: view average {_fmt(agg['view_average_cm'])} cm; per view " +
      ", ".join(f"{v} {_fmt(s['mean_cm'])}" for v, s in agg["views"].items()) + f"; outputs in {out_dir}")
  return doc


def final_test(model, config, workdir: str, split, template_variables, *, eval_step=None, mesh=None) -> dict:
  """bin/train's final stage: the best (else latest) checkpoint on the test split -> results.json entries.

  Keys `best_step`, `test` (mean_dist_cm, median_dist_cm, median_mse, frames), `test_per_view` (mean
  error per view, cm) of the per-frame estimate, `test_availability` (per view: frames, and frames with each
  modality on any node / per node, as bin/evaluate's report); for late fusion also `test_kalman` and
  `test_kalman_per_view`, the baseline's Kalman-filtered number. Empty when there is no checkpoint.
  `template_variables` fixes the structure and the shardings to restore into. With the trainer's
  `eval_step` and `mesh` the per-frame predictions are computed over the mesh (train.predict, every process
  gets them all); late fusion, whose filter needs every observer's Gaussian, runs here on this process's
  default device from a host copy of the variables.
  """
  from flexloc_jax import sharding, train
  try:
    variables, meta, step = checkpointing.restore_model(workdir, template_variables)
  except FileNotFoundError:
    return {}
  bs = int(config.train.eval_batch_size)
  if eval_step is not None and config.model.conditioning != "late":
    pred = train.predict(eval_step, variables, split, bs, mesh=mesh)
    frames = {k: pred[k] for k in train.META_KEYS}
    est = {"frame": (pred["mean"].astype(np.float64), pred["cov"].astype(np.float64))}
  else:
    run = Run(os.path.abspath(workdir), config, model, sharding.to_host(variables), int(step), dict(meta or {}))
    frames, outs = predict(run, split, [("all", np.ones(len(config.data.modalities), bool))], bs)
    est = estimates(run, frames, outs["all"], False, kalman.DEFAULT_STD_ACC_CM_S2)
  results = {"best_step": int(step)}
  for name, (mean, cov) in est.items():
    dist = np.linalg.norm(mean - frames["target"], axis=-1)
    mse = np.mean((mean - frames["target"]) ** 2, axis=-1)
    key = "test" if name == "frame" else f"test_{name}"
    results[key] = {"mean_dist_cm": float(dist.mean()), "median_dist_cm": float(np.median(dist)),
                    "median_mse": float(np.sort(mse)[len(mse) // 2]), "frames": int(len(dist))}
    results[f"{key}_per_view"] = {split.view_names[v]: float(dist[frames["view"] == v].mean())
                                  for v in np.unique(frames["view"])}
  # Missing sensors are masked, not zero-filled data: say how many frames each view had per modality.
  results["test_availability"] = availability(frames, tuple(config.data.modalities), split.view_names)
  log(f"test (checkpoint step {step}): mean {results['test']['mean_dist_cm']:.2f} cm over "
      f"{results['test']['frames']} frames; per view " +
      ", ".join(f"{k} {v:.1f}" for k, v in results["test_per_view"].items()) +
      (f"; Kalman {results['test_kalman']['mean_dist_cm']:.2f} cm" if "test_kalman" in results else ""))
  return results
