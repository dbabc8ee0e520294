"""The evaluation's outputs: report.md from report.json's document, CSV tables, the error CDF and a top-down
trajectory plot, and summary.json's model size and cost."""
from __future__ import annotations

import csv
import json
import math
import os
from typing import Optional, Sequence

import ml_collections
import numpy as np

from flexloc_jax import config as config_lib
from flexloc_jax.eval.metrics import COVERAGE_CHI2, COVERAGE_P
from flexloc_jax.models import summary
from flexloc_jax.runtime.figures import save_figure


def variant_label(config) -> str:
  """The variant's name in reports: its conditioning, or 'late'."""
  return config_lib.variant_name(config)


def write_outputs(out_dir: str, doc: dict, run_docs: Sequence[dict], view_names: Sequence[str],
                  trajectory_view: Optional[str] = None) -> None:
  """report.json, report.md, predictions.csv, cdf.csv + cdf.png, and trajectory.png of the first run: a grid
  of every view of the split present, or its `trajectory_view` alone."""
  with open(os.path.join(out_dir, "report.json"), "w") as fh:
    json.dump(doc, fh, indent=2)
  with open(os.path.join(out_dir, "report.md"), "w") as fh:
    fh.write(markdown(doc))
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
  first = run_docs[0]
  frames0 = first["frames"]
  present = [int(v) for v in np.unique(frames0["view"])]
  ids = [view_names.index(trajectory_view)] if trajectory_view is not None else present
  config = first["run"].config
  write_trajectories(os.path.join(out_dir, "trajectory.png"), frames0, first["est"],
                     [(v, view_names[v]) for v in ids],
                     f"{variant_label(config)} ({config.size}), {first['label']} seed {first['seed']}")


def fmt(ms: dict, digits: int = 2, pct: bool = False) -> str:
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
  save_figure(fig, os.path.join(out_dir, "cdf.png"))


def write_trajectory(path: str, frames: dict, est: dict, view_id: int, view_name: str, title: str) -> None:
  """trajectory.png of one view (`write_trajectories` with one panel)."""
  write_trajectories(path, frames, est, [(view_id, view_name)], title)


def write_trajectories(path: str, frames: dict, est: dict, views: Sequence[tuple], title: str) -> None:
  """trajectory.png: `trajectory_figure` saved to `path`."""
  save_figure(trajectory_figure(frames, est, views, title), path, tight=False)


# The most uncertainty ellipses drawn per view, evenly spaced over its frames (more hide the path).
ELLIPSES_PER_VIEW = 25


def _grid_shape(n: int) -> tuple:
  """(rows, columns) of a grid of `n` panels: one row up to 3, then about square (5 -> 2 x 3, 10 -> 3 x 4)."""
  cols = n if n <= 3 else math.ceil(math.sqrt(n))
  return math.ceil(n / cols), cols


def trajectory_figure(frames: dict, est: dict, views: Sequence[tuple], title: str):
  """A grid of top-down plots, one panel per (view id, view name) of `views` in that order, on one scale: x
  right, z down the page, as bin/show_frames; the true path, the frame predictions with their
  `COVERAGE_P[1]` (2-sigma) probability ellipses (at most ELLIPSES_PER_VIEW per view, evenly spaced), the Kalman
  filter when `est` has one, and the node poses. One legend for all panels, below them, with an entry for the
  ellipses. Frames without ground truth (`target` NaN, or no `target` at all: a recording deployed without
  mocap) draw the prediction only. Returns the matplotlib figure (the caller saves and closes it)."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import patches
  from matplotlib import pyplot as plt
  from matplotlib.legend_handler import HandlerPatch
  if not views:
    raise ValueError("trajectory plot: expected at least one view, got none")
  mean, cov = est["frame"]
  panels = []
  for view_id, view_name in views:
    rows = np.nonzero(frames["view"] == view_id)[0]
    if not len(rows):
      raise ValueError(f"trajectory plot: view {view_name} (id {view_id}) has no frames")
    rows = rows[np.argsort(frames["frame"][rows], kind="stable")]
    target = frames["target"][rows] if "target" in frames else np.full((len(rows), 2), np.nan)
    has_gt = np.isfinite(target).all(axis=1)
    panels.append((view_name, rows, target[has_gt] / 100.0,
                   np.linalg.norm(mean[rows][has_gt] - target[has_gt], axis=1).mean() if has_gt.any() else None))
  # One scale for every panel (they show the same room): the union of paths, predictions and nodes.
  pts = np.concatenate([np.concatenate([g, mean[r] / 100, frames["node_pos"][r[0]][:, [0, 2]] / 100.0])
                        for _, r, g, _ in panels])
  lo, hi = pts.min(0) - 0.6, pts.max(0) + 0.6                         # room for the node labels
  n_rows, n_cols = _grid_shape(len(panels))
  side = 6.4 if len(panels) == 1 else 4.4
  fig, axes = plt.subplots(n_rows, n_cols, figsize=(side * n_cols, side * n_rows + 0.6), squeeze=False,
                           layout="constrained")
  for ax in axes.flat[len(panels):]:
    fig.delaxes(ax)                                                   # the grid's empty cells
  ellipse_label = f"{100 * COVERAGE_P[1]:.1f}% (2σ) ellipse of a prediction (at most {ELLIPSES_PER_VIEW} per view)"
  for ax, (view_name, rows, gt, err_cm) in zip(axes.flat, panels):
    if len(gt):
      ax.plot(gt[:, 0], gt[:, 1], "-", color="k", lw=1.5, label="ground truth")
    ax.plot(mean[rows, 0] / 100, mean[rows, 1] / 100, ".", color="C0", ms=3, alpha=0.6, label="prediction (frame)")
    if "kalman" in est:
      km = est["kalman"][0][rows] / 100
      ax.plot(km[:, 0], km[:, 1], "-", color="C3", lw=1.2, label="Kalman filter")
    for i, r in enumerate(rows[:: math.ceil(len(rows) / ELLIPSES_PER_VIEW)]):
      w, vec = np.linalg.eigh(cov[r])
      angle = math.degrees(math.atan2(vec[1, 0], vec[0, 0]))           # axis of the first eigenvector
      size = 2 * np.sqrt(np.maximum(w, 0) * COVERAGE_CHI2[1]) / 100
      ax.add_patch(patches.Ellipse(mean[r] / 100, size[0], size[1], angle=angle, fill=False, ec="C0", lw=0.5,
                                   alpha=0.5, label=ellipse_label if i == 0 else None))
    rot, pos = frames["node_rot"][rows[0]], frames["node_pos"][rows[0]] / 100.0
    for k in range(rot.shape[0]):
      fwd = rot[k].T @ np.array([0.0, 0.0, 1.0])                        # local +z (optical axis) in global
      ax.plot(pos[k, 0], pos[k, 2], "^", color=f"C{k + 4}", ms=9, mec="k")
      ax.arrow(pos[k, 0], pos[k, 2], 0.5 * fwd[0], 0.5 * fwd[2], width=0.03, color=f"C{k + 4}")
      ax.text(pos[k, 0] - 0.35 * fwd[0], pos[k, 2] - 0.35 * fwd[2], f"node {k + 1}\n{pos[k, 1]:.2f} m high",
              ha="center", va="center", fontsize=7, color=f"C{k + 4}")
    start = gt[0] if len(gt) else mean[rows[0]] / 100
    ax.plot(start[0], start[1], "o", color="k", ms=5, label="start")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.invert_yaxis()  # Right-handed with y up: seen from above, +z points down the page when +x points right.
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(alpha=0.3)
    err = "" if err_cm is None else f", mean error {err_cm:.1f} cm"
    ax.set_title(f"view {view_name}: {len(rows)} frames{err}", fontsize=9)
  entries = {}                                                        # label -> handle, over every panel
  for ax in axes.flat[:len(panels)]:
    for handle, label in zip(*ax.get_legend_handles_labels()):
      entries.setdefault(label, handle)
  labels, handles = list(entries), list(entries.values())
  # An ellipse's legend key is drawn as an ellipse (matplotlib's default for a patch is a rectangle).
  ellipse_key = HandlerPatch(patch_func=lambda legend, orig_handle, xdescent, ydescent, width, height, fontsize:
                             patches.Ellipse((width / 2 - xdescent, height / 2 - ydescent), width, 1.6 * height))
  fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 3 if n_cols == 1 else 5),
             fontsize=8, handler_map={patches.Ellipse: ellipse_key}, frameon=False)
  fig.suptitle(f"{title}, seen from above", fontsize=10)
  return fig


def model_summary(config) -> dict:
  """summary.json: the variant's params / MACs and its overhead against the unconditioned early-fusion model
  of the same size (the same config with model.name 'flexloc' and conditioning 'none')."""
  variant = summary.summarize(config)
  base_cfg = ml_collections.ConfigDict(config.to_dict())
  base_cfg.model.name, base_cfg.model.conditioning = "flexloc", "none"
  base = summary.summarize(base_cfg)
  pct = lambda a, b: 100.0 * (a - b) / b if b else None
  return {
      "variant": variant,
      "unconditioned": base,
      "overhead": {"extra_params": variant["params"] - base["params"],
                   "extra_params_pct": pct(variant["params"], base["params"]),
                   "extra_macs_per_sample": variant["macs_per_sample"] - base["macs_per_sample"],
                   "extra_macs_pct": pct(variant["macs_per_sample"], base["macs_per_sample"])},
      "notes": ("macs_per_sample: flexloc_jax.models.summary (XLA cost analysis of the eval forward on one sample, "
                "all nodes and modalities; FLOPs / 2). 'unconditioned' is the same config as the flexloc model "
                "with conditioning 'none' (the early-fusion baseline). A model without pose networks (late "
                "fusion) is compared with it too; its fusion (product of Gaussians / Kalman filter, a few hundred "
                "FLOPs per frame) is not counted."),
  }


# Points of 1-sigma coverage the Kalman filter may lose against the per-frame estimate before report.md
# says that it lowers coverage.
COVERAGE_DROP_NOTED = 0.05


def smoothing_note(doc: dict) -> list:
  """report.md's lines on the Kalman filter's calibration, when the report has both the per-frame estimate
  and the filter (`--smooth`, or the late-fusion baseline): the 1- and 2-sigma coverage of each over all
  frames, and what `--kf_std_acc` does to the filter's. The filter treats successive frames' errors as
  independent, while a model's errors persist from frame to frame, so its covariance shrinks faster than its
  error; its coverage is read against the per-frame one."""
  agg = doc["aggregate"]
  if "kalman" not in agg or "frame" not in agg:
    return []
  frame, kf = agg["frame"]["overall"], agg["kalman"]["overall"]
  cov = lambda s, k: fmt(s[k], 1, True)
  std_acc = doc.get("kf_std_acc_cm_s2")
  here = f", {std_acc:.0f} cm/s² here" if std_acc is not None else ""
  f1, k1 = frame["coverage_1sigma"]["mean"], kf["coverage_1sigma"]["mean"]
  lower = f1 is not None and k1 is not None and k1 < f1 - COVERAGE_DROP_NOTED
  numbers = (f"1σ coverage over all frames: {cov(frame, 'coverage_1sigma')} per frame (`frame`), "
             f"{cov(kf, 'coverage_1sigma')} with the filter (`kalman`); 2σ: {cov(frame, 'coverage_2sigma')} / "
             f"{cov(kf, 'coverage_2sigma')} (calibrated: {100 * COVERAGE_P[0]:.1f}% / {100 * COVERAGE_P[1]:.1f}%).")
  knob = (f"A larger `--kf_std_acc` (the car's acceleration std the filter assumes{here}) averages fewer frames: "
          f"wider ellipses, less lag behind the car.")
  if lower:
    return ["", f"**The Kalman filter lowers coverage.** {numbers} The filter weighs successive frames as "
            f"independent; the model's errors persist from frame to frame, so the filter's covariance comes out "
            f"too small. " + knob]
  return ["", f"**Coverage with and without the Kalman filter.** {numbers} " + knob]


def markdown(doc: dict) -> str:
  """report.md from the report.json document."""
  lines = []
  v = doc["variant"]
  n_runs = len(doc["runs"])
  runs = "1 run" if n_runs == 1 else f"{n_runs} runs"
  over_runs = "1 run (no std)" if n_runs == 1 else f"mean ± std over {n_runs} runs"  # std needs two runs
  lines.append(f"# Evaluation: {v['conditioning']} ({v['size']}), split `{doc['split']}`, {runs}")
  lines.append("")
  lines.append(f"Data: `{doc['data_root']}`. Headline estimator: **{doc['headline']}** "
               f"({doc['estimators'][doc['headline']]}).")
  lines += smoothing_note(doc)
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
    lines.append(f"Mean Euclidean error (cm) on the ground plane, {over_runs} (Table I layout).")
    lines.append("")
    const = doc.get("constant")
    lines.append("| model | " + " | ".join(views + ["average", "R² (all frames)"]) + " |")
    lines.append("|---|" + "---|" * (len(views) + 2))
    lines.append(f"| {est} | " + " | ".join([fmt(agg["views"][x]["mean_cm"]) for x in views] +
                                            [f"**{fmt(agg['view_average_cm'])}**", fmt(agg["overall"]["r2"])]) + " |")
    if const:
      lines.append("| constant | " + " | ".join([fmt(const["views"][x]["mean_cm"]) for x in views] +
                                              [fmt(const["view_average_cm"]), fmt(const["overall"]["r2"])]) + " |")
    lines.append("")
    if const:
      lines.append(f"constant: {doc['definitions']['constant']}.")
      lines.append("")
    lines.append("| view | frames | mean cm | std cm | median cm | p90 cm | R² | NLL | 1σ cov. | 2σ cov. |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for name, s in list(agg["views"].items()) + [("all frames", agg["overall"])]:
      lines.append(f"| {name} | {fmt(s['frames'], 0)} | {fmt(s['mean_cm'])} | {fmt(s['std_cm'])} | "
                   f"{fmt(s['median_cm'])} | {fmt(s['p90_cm'])} | {fmt(s['r2'])} | {fmt(s['nll'])} | "
                   f"{fmt(s['coverage_1sigma'], 1, True)} | {fmt(s['coverage_2sigma'], 1, True)} |")
    lines.append("")
  lines.append("## Modality subsets")
  lines.append("")
  lines.append(f"Inputs restricted by masking `modality_mask`; view-average mean error (cm), {over_runs}. "
               "Frames whose subset has no available input still count (the model's output without inputs).")
  lines.append("")
  ests = list(doc["aggregate"])
  lines.append("| modalities | " + " | ".join(ests) + " | frames without input |")
  lines.append("|---|" + "---|" * len(ests) + "---|")
  for name, sub in doc["modality_subsets"].items():
    lines.append(f"| {name} | " + " | ".join(fmt(sub["estimators"][e]["view_average_cm"]) for e in ests) +
                 f" | {sub['frames_without_input']} |")
  lines.append("")
  if doc.get("observers"):
    nodes = len(next(iter(doc["observers"].values()))["nodes"])
    lines.append("## Each observer alone")
    lines.append("")
    lines.append(f"Mean error (cm) of each (node, modality) observer's own estimate, over the frames where it is "
                 f"available, {over_runs}: what the fusion combines.")
    lines.append("")
    lines.append("| modality | " + " | ".join(f"node {n}" for n in range(nodes)) + " | all nodes |")
    lines.append("|---|" + "---|" * (nodes + 1))
    for m, o in doc["observers"].items():
      lines.append(f"| {m} | " + " | ".join(fmt(x) for x in o["nodes"]) + f" | {fmt(o['mean_cm'])} |")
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

