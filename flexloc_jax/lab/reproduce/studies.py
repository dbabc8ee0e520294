"""The beyond-the-paper studies (`bin/reproduce --studies`): their numbers, computed from the run outputs, and
their REPORT.md sections and figures.

  pose error      the main rows' study evaluations eval-test-posenoise<g>cm / -deg (bin/evaluate
                  --pose_noise_cm / --pose_noise_deg) against the same runs' eval-test
  node drop       eval-test-dropnode<k> (bin/evaluate --drop_node=K) against eval-test
  placements      the placements rows (early / condconv on the first k train views) and the main rows' seeds as
                  the all-views case
  identity        the condconv-nodeid row (CondConv given one-hot node indices in place of the poses) against
                  the condconv and early rows over the same seeds
  interpolation   each test view's pose distance to the nearest train view (views.json, the simulator's
                  pose_distance) against each main row's error on it (its eval-test/predictions.csv)

A study evaluation counts only when it was made from the run's selected checkpoint (its step is results.json's
best_step), as the runner's own check. Every error table has the constant predictor's row and R².
"""
from __future__ import annotations

import csv
import glob
import json
import os
import types
from typing import Optional, Sequence

import numpy as np

from flexloc_jax.eval import metrics
from flexloc_jax.lab.reproduce.plan import (LABELS, NODE_DROP_MODELS, PLACEMENT_VIEWS, PLAN, POSE_NOISE_MODELS, ROOT,
                                            STUDY_ROWS)
from flexloc_jax.lab.reproduce.runner import _read_json
from flexloc_jax.lab.reproduce.spread import compare
from flexloc_jax.runtime.fileio import write_text_atomic
from flexloc_jax.runtime.figures import save_figure

FIGURES = {"pose_noise": "study_pose_noise.png", "node_drop": "study_node_drop.png",
           "placements": "study_placements.png", "identity": "study_identity.png",
           "interpolation": "study_interpolation.png"}
KINDS = {"position": ("cm", "position noise, std per axis (cm)"),
         "rotation": ("deg", "rotation noise, std per axis (degrees)")}


def _ms(values) -> dict:
  return metrics.mean_std(values)


def _fmt(ms: Optional[dict], digits: int = 1) -> str:
  if not ms or ms.get("mean") is None:
    return "n/a"
  return f"{ms['mean']:.{digits}f}" + (f" ± {ms['std']:.{digits}f}" if ms.get("std") is not None else "")


def _cell(err: Optional[dict], r2: Optional[dict]) -> str:
  """'error (R² r)' of a table cell."""
  if not err or err.get("mean") is None:
    return "n/a"
  return f"{_fmt(err)} (R² {_fmt(r2, 2)})"


def _pct(ms: Optional[dict]) -> str:
  return "n/a" if not ms or ms.get("mean") is None else f"{ms['mean']:+.1f}%"


def _label(name: str) -> str:
  return LABELS.get(name, name)


# ------------------------------------------------------------------------------------------ study evaluations


def _headline_numbers(doc: dict) -> dict:
  """{'cm': view average, 'r2': overall R², 'constant_cm', 'constant_r2'} of an eval report.json."""
  stats = doc["runs"][0]["estimators"][doc["headline"]]
  c = doc.get("constant") or {}
  return {"cm": stats["view_average_cm"], "r2": stats["overall"].get("r2"),
          "constant_cm": (c.get("view_average_cm") or {}).get("mean"),
          "constant_r2": ((c.get("overall") or {}).get("r2") or {}).get("mean")}


def study_evaluations(run: dict) -> list:
  """The study evaluations of one collected run (report.collect's entry): [{kind, level, cm, r2, ...}] from
  its eval-test-* folders made from its selected checkpoint."""
  out = []
  for path in sorted(glob.glob(os.path.join(run["workdir"], "eval-test-*", "report.json"))):
    doc = _read_json(path)
    if not doc or not doc.get("runs"):
      continue
    if run.get("best_step") is not None and int(doc["runs"][0].get("step", -1)) != int(run["best_step"]):
      continue  # made from another checkpoint than the run's final selection: stale
    noise, node = doc.get("pose_noise") or {}, doc.get("drop_node")
    cm, deg = float(noise.get("cm") or 0.0), float(noise.get("deg") or 0.0)
    if node is not None and not (cm or deg):
      kind, level = "node", int(node)
    elif cm and not deg and node is None:
      kind, level = "position", cm
    elif deg and not cm and node is None:
      kind, level = "rotation", deg
    else:
      continue  # a combination no study asks for
    drawn = list((noise.get("drawn") or {}).values())
    out.append({"kind": kind, "level": level, "folder": os.path.basename(os.path.dirname(path)),
                "drawn_cm": float(np.mean([d["offset_cm"] for d in drawn])) if drawn else None,
                "drawn_deg": float(np.mean([d["angle_deg"] for d in drawn])) if drawn else None,
                **_headline_numbers(doc)})
  return out


def _per_model(rows: dict, models: Sequence[str], kind: str) -> dict:
  """{model: {'levels': {level: {cm, r2 mean±std over runs}}, 'base': the same runs' unperturbed test,
  'constant', 'runs'}} for the study evaluations of `kind`."""
  out = {}
  for name in models:
    entry = rows.get(name)
    if not entry:
      continue
    per_level, base, const, used = {}, [], [], []
    for r in entry["runs"]:
      evs = [e for e in study_evaluations(r) if e["kind"] == kind]
      if not evs:
        continue
      used.append(r["name"])
      test = r["splits"]["test"]
      base.append((test["average"], test.get("r2")))
      if test.get("constant"):
        const.append((test["constant"]["average"], test["constant"]["r2"]))
      for e in evs:
        per_level.setdefault(e["level"], []).append({**e, "base_cm": test["average"]})
    if not per_level:
      continue
    out[name] = {
        "runs": used,
        "base": {"cm": _ms([b[0] for b in base]), "r2": _ms([b[1] for b in base])},
        "constant": {"cm": _ms([c[0] for c in const]), "r2": _ms([c[1] for c in const])} if const else None,
        "levels": {lv: {"cm": _ms([e["cm"] for e in es]), "r2": _ms([e["r2"] for e in es]),
                        "drawn_cm": _ms([e["drawn_cm"] for e in es]), "drawn_deg": _ms([e["drawn_deg"] for e in es]),
                        "change_pct": _ms([100.0 * (e["cm"] - e["base_cm"]) / e["base_cm"] for e in es
                                           if e["base_cm"]])}
                   for lv, es in sorted(per_level.items())},
    }
  return out


def _constant_row(per_model: dict) -> Optional[dict]:
  return next((m["constant"] for m in per_model.values() if m.get("constant")), None)


# ------------------------------------------------------------------------------------------ pose error


def pose_noise_study(rows: dict) -> dict:
  """Pose error: {'position': _per_model, 'rotation': _per_model} of POSE_NOISE_MODELS ({} when none ran)."""
  doc = {kind: _per_model(rows, POSE_NOISE_MODELS, kind) for kind in KINDS}
  return doc if any(doc.values()) else {}


def _pose_noise_section(study: dict) -> list:
  lines = ["## Beyond the paper: pose error", ""]
  if not study:
    return []
  lines += ["The poses the models are given at test time are off by Gaussian noise (bin/evaluate --pose_noise_cm / "
            "--pose_noise_deg, flexloc_jax/pose_noise.py): node position + N(0, σ²) per axis, or rotation "
            "exp([w]×) R with w ~ N(0, σ²) per axis; one draw per (test view, node), the same draws for every "
            "model. The sensor data stay true: the pose is what is wrong. Late fusion's known transform gets the "
            "wrong pose too. View-average error (cm) on the unseen test views (R² over all test frames), mean ± "
            "std over the runs evaluated (seed 0 unless more had the evaluations).", "",
            f"![pose error]({FIGURES['pose_noise']})", ""]
  for kind, (unit, title) in KINDS.items():
    per = study.get(kind) or {}
    if not per:
      continue
    levels = sorted({lv for m in per.values() for lv in m["levels"]})
    lines += [f"**{title[0].upper() + title[1:]}**", "",
              "| model | runs | true pose | " + " | ".join(f"σ = {lv:g} {unit}" for lv in levels) + " |",
              "|---|---|---|" + "---|" * len(levels)]
    for name, m in per.items():
      lines.append(f"| {_label(name)} | {len(m['runs'])} | {_cell(m['base']['cm'], m['base']['r2'])} | " +
                   " | ".join(_cell((m["levels"].get(lv) or {}).get("cm"), (m["levels"].get(lv) or {}).get("r2"))
                              for lv in levels) + " |")
    const = _constant_row(per)
    if const:
      lines.append(f"| Constant (train mean; no pose) | | {_cell(const['cm'], const['r2'])} | " +
                   " | ".join(_cell(const["cm"], const["r2"]) for _ in levels) + " |")
    key = "drawn_cm" if kind == "position" else "drawn_deg"
    first = next(iter(per.values()))
    drawn = [(first["levels"].get(lv) or {}).get(key) or {} for lv in levels]
    lines.append(f"| mean {'offset length (cm)' if kind == 'position' else 'error angle (deg)'} drawn | | 0 | " +
                 " | ".join(_fmt(d, 2 if kind == "rotation" else 1) for d in drawn) + " |")
    lines.append("")
    worst = max(levels)
    verdicts = []
    for name, m in per.items():
      ch = (m["levels"].get(worst) or {}).get("change_pct") or {}
      if ch.get("mean") is not None:
        verdicts.append(f"{_label(name)} {ch['mean']:+.1f}%")
    if verdicts:
      lines += [f"At σ = {worst:g} {unit} the error changes by: " + ", ".join(verdicts) +
                " (against the same runs with the true pose).", ""]
  return lines


def _pose_noise_figure(path: str, study: dict) -> None:
  from matplotlib import pyplot as plt
  fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0))
  for ax, (kind, (unit, title)) in zip(axes, KINDS.items()):
    per = study.get(kind) or {}
    for i, (name, m) in enumerate(per.items()):
      lv = [0.0] + sorted(m["levels"])
      ys = [m["base"]["cm"]["mean"]] + [m["levels"][x]["cm"]["mean"] for x in sorted(m["levels"])]
      ax.plot(lv, ys, "o-", color=f"C{i}", label=_label(name))
    const = _constant_row(per)
    if const and const["cm"]["mean"] is not None:
      ax.axhline(const["cm"]["mean"], color="0.4", ls="--", lw=1, label="constant (train mean)")
    ax.set_xlabel(title)
    ax.set_ylabel("view-average error (cm), unseen test views")
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
  fig.suptitle("Pose error at test time")
  save_figure(fig, path)


# ------------------------------------------------------------------------------------------ node drop


def node_drop_study(rows: dict) -> dict:
  """A node missing: _per_model of NODE_DROP_MODELS, levels = the dropped node ({} when none ran)."""
  per = _per_model(rows, NODE_DROP_MODELS, "node")
  for m in per.values():  # the mean over the nodes dropped: what losing "a" node costs
    m["any_node"] = {"cm": _ms([v["cm"]["mean"] for v in m["levels"].values()]),
                     "change_pct": _ms([v["change_pct"]["mean"] for v in m["levels"].values()])}
  return per


def _node_drop_section(study: dict) -> list:
  if not study:
    return []
  nodes = sorted({k for m in study.values() for k in m["levels"]})
  lines = ["## Beyond the paper: a node missing", "",
           "Each node in turn removed at test time: all its sensors masked in every frame (bin/evaluate "
           "--drop_node=K; the model is the one trained with all nodes, whose modality dropout never removed a "
           "whole node). View-average error (cm) on the unseen test views (R² over all test frames).", "",
           f"![node missing]({FIGURES['node_drop']})", "",
           "| model | runs | all nodes | " + " | ".join(f"node {k} missing" for k in nodes) +
           " | mean over the nodes | change |", "|---|---|---|" + "---|" * (len(nodes) + 2)]
  for name, m in study.items():
    lines.append(f"| {_label(name)} | {len(m['runs'])} | {_cell(m['base']['cm'], m['base']['r2'])} | " +
                 " | ".join(_cell((m["levels"].get(k) or {}).get("cm"), (m["levels"].get(k) or {}).get("r2"))
                            for k in nodes) +
                 f" | {_fmt(m['any_node']['cm'])} | {_pct(m['any_node']['change_pct'])} |")
  const = _constant_row(study)
  if const:
    lines.append(f"| Constant (train mean) | | {_cell(const['cm'], const['r2'])} | " +
                 " | ".join(_cell(const["cm"], const["r2"]) for _ in nodes) + f" | {_fmt(const['cm'])} | |")
  lines.append("")
  ranked = sorted(((m["any_node"]["change_pct"]["mean"], n) for n, m in study.items()
                   if m["any_node"]["change_pct"]["mean"] is not None))
  if len(ranked) > 1:
    lines += [f"Least hurt by a missing node: {_label(ranked[0][1])} ({ranked[0][0]:+.0f}%); most: "
              f"{_label(ranked[-1][1])} ({ranked[-1][0]:+.0f}%).", ""]
  return lines


def _node_drop_figure(path: str, study: dict) -> None:
  from matplotlib import pyplot as plt
  nodes = sorted({k for m in study.values() for k in m["levels"]})
  cols = ["all nodes"] + [f"node {k} missing" for k in nodes]
  fig, ax = plt.subplots(figsize=(max(6.4, 1.4 * len(cols) + 2), 4.0))
  width = 0.8 / max(1, len(study))
  for i, (name, m) in enumerate(study.items()):
    cells = [m["base"]["cm"]] + [(m["levels"].get(k) or {}).get("cm") or {} for k in nodes]
    ys = [c.get("mean") if c.get("mean") is not None else np.nan for c in cells]
    ax.bar(np.arange(len(cols)) + (i - (len(study) - 1) / 2) * width, ys, width, color=f"C{i}", label=_label(name))
  const = _constant_row(study)
  if const and const["cm"]["mean"] is not None:
    ax.axhline(const["cm"]["mean"], color="0.4", ls="--", lw=1, label="constant (train mean)")
  ax.set_xticks(np.arange(len(cols)), cols)
  ax.set_ylabel("view-average error (cm), unseen test views")
  ax.grid(alpha=0.3, axis="y")
  ax.legend(fontsize=7)
  ax.set_title("A node missing at test time")
  save_figure(fig, path)


# ------------------------------------------------------------------------------------------ placements


PLACEMENT_MODELS = ("early", "condconv")


def placements_study(rows: dict, aggs_of) -> dict:
  """Placements needed: {model: {k: {cm, r2, constant, seeds}}} for k train views (PLACEMENT_VIEWS rows, and
  'all': the main row's first as many seeds as the placement rows have); `aggs_of(entry, seeds)` aggregates a
  plan row's runs of those seeds. {} when no placements row finished."""
  rows_by = {r.name: r for r in STUDY_ROWS}
  out = {}
  for model in PLACEMENT_MODELS:
    per, seeds = {}, set()
    for k in PLACEMENT_VIEWS:
      entry = rows.get(f"{model}-views{k}")
      if entry and entry["runs"] and f"{model}-views{k}" in rows_by:
        a = aggs_of(entry, None)
        per[str(k)] = a
        seeds |= {r["seed"] for r in entry["runs"]}
    if not per:
      continue
    main = rows.get(model)
    if main and main["runs"]:
      a = aggs_of(main, seeds)
      if a:
        per["all"] = a
    out[model] = per
  return out


def _placements_section(study: dict, train_views: Optional[int]) -> list:
  if not study:
    return []
  cols = [str(k) for k in PLACEMENT_VIEWS if any(str(k) in m for m in study.values())]
  if any("all" in m for m in study.values()):
    cols.append("all")
  head = [f"{c} train view{'s' if c != '1' else ''}" if c != "all" else
          f"all {train_views or ''} train views (main row)".replace("  ", " ") for c in cols]
  lines = ["## Beyond the paper: placements needed", "",
           "Early fusion and CondConv trained on the first k train views (data.train_views; pretraining on view 0 "
           "as in every run), model selection on the val views as in the main rows; the all-views column is the "
           "main rows' runs of the same seeds. View-average error (cm) on the unseen test views, mean ± std over "
           "seeds (R² over all test frames). The constant is fitted on the frames of the same k views.", "",
           f"![placements needed]({FIGURES['placements']})", "",
           "| model | " + " | ".join(head) + " |", "|---|" + "---|" * len(cols)]
  for name, per in study.items():
    lines.append(f"| {_label(name)} | " + " | ".join(
        f"{_cell(per[c]['average'], per[c]['r2'])} [{per[c]['seeds']} seed{'s' if per[c]['seeds'] != 1 else ''}]"
        if c in per else "n/a" for c in cols) + " |")
  const = {c: next((per[c]["constant"] for per in study.values() if c in per and per[c].get("constant")), None)
           for c in cols}
  lines.append("| Constant (train mean of those views) | " + " | ".join(
      _cell(const[c]["average"], const[c]["r2"]) if const[c] else "n/a" for c in cols) + " |")
  lines.append("")
  for name, per in study.items():
    if "1" in per and "all" in per and per["1"]["average"]["mean"] and per["all"]["average"]["mean"]:
      lines.append(f"- {_label(name)}: one view {per['1']['average']['mean']:.1f} cm, all views "
                   f"{per['all']['average']['mean']:.1f} cm ({per['1']['average']['mean'] / per['all']['average']['mean']:.2f}x).")
  lines.append("")
  return lines


def _placements_figure(path: str, study: dict, train_views: Optional[int]) -> None:
  from matplotlib import pyplot as plt
  fig, ax = plt.subplots(figsize=(6.4, 4.2))
  for i, (name, per) in enumerate(study.items()):
    ks = [(int(c) if c != "all" else (train_views or max(PLACEMENT_VIEWS) * 2), per[c]) for c in per]
    ks.sort(key=lambda x: x[0])
    ax.errorbar([k for k, _ in ks], [a["average"]["mean"] for _, a in ks],
                yerr=[a["average"]["std"] or 0.0 for _, a in ks], fmt="o-", capsize=3, color=f"C{i}",
                label=_label(name))
    const = [(k, a["constant"]["average"]["mean"]) for k, a in ks if a.get("constant")]
    if const:
      ax.plot([k for k, _ in const], [c for _, c in const], ":", color=f"C{i}", lw=1,
              label=f"constant of those views ({name})")
  ax.set_xscale("log")
  ticks = sorted({int(c) if c != "all" else (train_views or max(PLACEMENT_VIEWS) * 2)
                  for per in study.values() for c in per})
  ax.set_xticks(ticks, [str(t) for t in ticks])
  ax.xaxis.set_minor_locator(plt.NullLocator())
  ax.set_xlabel("train views (placements) trained on")
  ax.set_ylabel("view-average error (cm), unseen test views")
  _finish(fig, ax, "Placements needed", path)


# ------------------------------------------------------------------------------------------ interpolation


# ------------------------------------------------------------------------------------------ node identity

# The identity study's rows: (plan row, what its conditioning is given).
IDENTITY_ROWS = (("early", "nothing (no pose)"), ("condconv-nodeid", "the node's one-hot index"),
                 ("condconv", "the node's pose"))
IDENTITY_LABELS = {"condconv-nodeid": "CondConv, node identity"}


def identity_study(rows: dict, aggs_of) -> dict:
  """Pose as geometry or as node identity: {seeds, placement, models: {row: aggregate over those seeds},
  constant, identity_share_pct, pose_vs_identity} from the condconv-nodeid row and the condconv and early rows,
  over the seeds that every row finished. `identity_share_pct`: the share of CondConv's gain over early fusion
  that node identity alone recovers, (early - node id) / (early - condconv); `pose_vs_identity`: CondConv
  against the node-id row (spread.compare: its `gap_cm` is the poses' gain). {} without condconv-nodeid runs."""
  entry = rows.get("condconv-nodeid")
  if not entry or not entry["runs"]:
    return {}
  seeds = {r["seed"] for r in entry["runs"]}
  for name, _ in IDENTITY_ROWS:  # the seeds every row finished, so that the rows are paired
    finished = {r["seed"] for r in (rows.get(name) or {}).get("runs", [])}
    seeds = seeds & finished if finished else seeds
  placement = ((entry["runs"][0].get("config") or {}).get("data") or {}).get("sim_placement")
  models = {}
  for name, _ in IDENTITY_ROWS:
    e = rows.get(name)
    a = aggs_of(e, seeds) if e and e["runs"] else None
    if a:
      models[name] = a
  pose_vs_identity = compare(models.get("condconv"), models.get("condconv-nodeid"))
  out = {"seeds": sorted(seeds), "placement": placement, "models": models,
         "constant": next((m["constant"] for m in models.values() if m.get("constant")), None),
         "identity_share_pct": None, "pose_vs_identity": pose_vs_identity if pose_vs_identity["available"] else None}
  if all(k in models for k in ("early", "condconv", "condconv-nodeid")):
    e, c, i = (models[k]["average"]["mean"] for k in ("early", "condconv", "condconv-nodeid"))
    out["identity_share_pct"] = 100.0 * (e - i) / (e - c) if e > c else None  # only of a gain
  return out


def _identity_section(study: dict) -> list:
  if not study:
    return []
  placement = study.get("placement")
  if placement == "sectors":
    placement_text = ("The node placement is `sectors`: each node keeps a home sector of the room, so its index "
                      "also tells roughly where it stands (its sector), and the poses add where in the sector and "
                      "how it looks. ")
  else:
    placement_text = f"The node placement is `{placement}`. " if placement else ""
  lines = ["## Beyond the paper: the pose as geometry or as node identity", "",
           "CondConv given, in place of each node's pose, the node's one-hot index (model.pose_input='node_id': "
           "the same network, whose conditioning then knows which node a sensor belongs to and not its pose), "
           "against CondConv given the poses and early fusion, which pools the tokens of all nodes alike. "
           + placement_text + "View-average error (cm) on the unseen test views, mean ± std over the "
           f"{len(study['seeds'])} seed(s) that every row finished (R² over all test frames).", "",
           f"![node identity]({FIGURES['identity']})", "",
           "| model | its conditioning is given | seeds | view average (cm) | R² | 1σ / 2σ coverage |",
           "|---|---|---|---|---|---|"]
  for name, given in IDENTITY_ROWS:
    a = study["models"].get(name)
    if not a:
      continue
    cov = "n/a" if a["coverage_1sigma"]["mean"] is None else (
        f"{100 * a['coverage_1sigma']['mean']:.0f}% / {100 * a['coverage_2sigma']['mean']:.0f}%")
    lines.append(f"| {IDENTITY_LABELS.get(name, _label(name))} | {given} | {a['seeds']} | {_fmt(a['average'], 2)} | "
                 f"{_fmt(a['r2'], 2)} | {cov} |")
  const = study["constant"]
  if const:
    lines.append(f"| Constant (train mean) | | | {_fmt(const['average'], 2)} | {_fmt(const['r2'], 2)} | |")
  lines.append("")
  share, pv = study["identity_share_pct"], study["pose_vs_identity"]
  if share is not None:
    lines.append(f"- Node identity alone recovers {share:.0f}% of CondConv's gain over early fusion "
                 "((early - node identity) / (early - CondConv)).")
  if pv:
    if pv["beyond_spread"] is None:
      told = "one seed: not tested against the seed spread"
    else:
      told = (f"{'beyond' if pv['beyond_spread'] else 'inside'} the seed spread "
              f"({abs(pv['gap_cm']):.2f} cm against {pv['spread_cm']:.2f} cm)")
    lines.append(f"- The poses against node identity: {pv['gap_cm']:+.2f} cm of error in the poses' favour, {told}.")
  lines.append("")
  return lines


def _identity_figure(path: str, study: dict) -> None:
  from matplotlib import pyplot as plt
  fig, ax = plt.subplots(figsize=(6.4, 4.2))
  names = [n for n, _ in IDENTITY_ROWS if n in study["models"]]
  means = [study["models"][n]["average"]["mean"] for n in names]
  stds = [study["models"][n]["average"]["std"] or 0.0 for n in names]
  ax.bar(range(len(names)), means, yerr=stds, capsize=4, color="tab:blue", label="unseen test views")
  if study["constant"]:
    ax.axhline(study["constant"]["average"]["mean"], color="gray", linestyle="--", label="constant (train mean)")
  ax.set_xticks(range(len(names)), [IDENTITY_LABELS.get(n, _label(n)) for n in names], fontsize=8)
  ax.set_ylabel("view-average error (cm)")
  _finish(fig, ax, "The pose as geometry or as node identity", path)


VIEWS_COPY = "views.json"  # OUT's copy of the runs' dataset views.json (keep_views)


def _dataset_views_path(config: dict) -> Optional[str]:
  root = (config.get("data") or {}).get("root")
  if not root:
    return None
  root = root if os.path.isabs(root) else os.path.join(ROOT, root)
  return os.path.join(root, "views.json")


def _views_json(config: dict, out: Optional[str] = None) -> Optional[dict]:
  """The views.json of a run's dataset (its data.root), else OUT's copy of that dataset's (`keep_views`)."""
  path = _dataset_views_path(config)
  doc = _read_json(path) if path else None
  if doc is None and out and path:
    kept = _read_json(os.path.join(out, VIEWS_COPY)) or {}
    doc = (kept.get("datasets") or {}).get((config.get("data") or {}).get("root"))
  return doc


def keep_views(out: str, rows: dict) -> None:
  """Keeps in OUT/views.json a copy of each of the runs' datasets' views.json (the views' poses and splits),
  keyed by the runs' data.root, so that a report rewritten where the datasets are absent (a clean checkout of
  committed results) still has them. A dataset not here, or whose views.json does not parse, keeps its copy."""
  target = os.path.join(out, VIEWS_COPY)
  kept = _read_json(target) or {}
  datasets = dict(kept.get("datasets") or {})
  configs = {(r["config"].get("data") or {}).get("root"): r["config"] for e in rows.values() for r in e["runs"]}
  for root, config in configs.items():  # each dataset read once, however many runs share it
    path = _dataset_views_path(config)
    doc = _read_json(path) if path else None
    if doc is not None:
      datasets[root] = doc
  if datasets != (kept.get("datasets") or {}):
    write_text_atomic(target, json.dumps({"format": "flexloc-jax reproduce views 1", "datasets": datasets},
                                         indent=1, sort_keys=True))


def view_distances(views_doc: dict, train_views: Sequence = ()) -> dict:
  """{test view name: (distance (m) to the nearest train view, its name)} by the simulator's pose_distance
  (mean node-position distance under the best node matching); `train_views`: data.train_views (indices or
  names within the train split; () all)."""
  from flexloc_jax.sim.simulate import pose_distance

  def spec(v):
    nodes = sorted(v["nodes"], key=lambda n: int(n["id"]))
    return types.SimpleNamespace(nodes=[types.SimpleNamespace(position=np.asarray(n["position"], np.float64))
                                        for n in nodes])

  train = [v for v in views_doc["views"] if v.get("split") == "train"]
  if train_views:
    train = [v for i, v in enumerate(train) if i in train_views or v["name"] in train_views]
  out = {}
  for v in views_doc["views"]:
    if v.get("split") == "test" and train:
      d = [(pose_distance(spec(v), spec(t)), t["name"]) for t in train]
      out[v["name"]] = min(d)
  return out


def _per_view_errors(path: str, estimator: str) -> dict:
  """{view: (mean error cm, R² within the view)} of a predictions.csv's `estimator` rows."""
  per = {}
  try:
    with open(path, newline="") as fh:
      for row in csv.DictReader(fh):
        if row["estimator"] == estimator:
          per.setdefault(row["view"], []).append((float(row["error_cm"]), float(row["gt_x_cm"]), float(row["gt_z_cm"])))
  except OSError:
    return {}
  out = {}
  for v, rs in per.items():
    a = np.asarray(rs)
    out[v] = (float(a[:, 0].mean()), metrics.r_squared(a[:, 0], a[:, 1:]))
  return out


def interpolation_study(rows: dict, out: Optional[str] = None) -> dict:
  """Interpolation against extrapolation: per test view its distance to the nearest train view and each main
  row's per-view error (seeds averaged), the constant's, and per model the Pearson correlation and the
  least-squares slope of error on distance. {} without views.json or test predictions."""
  main = [r.name for r in PLAN if r.study == "main" and rows.get(r.name) and rows[r.name]["runs"]]
  if not main:
    return {}
  first = rows[main[0]]["runs"][0]
  views_doc = _views_json(first["config"], out)
  if not views_doc:
    return {}
  dist = view_distances(views_doc, tuple((first["config"].get("data") or {}).get("train_views") or ()))
  models, const = {}, None
  for name in main:
    per_seed = []
    for r in rows[name]["runs"]:
      test = r["splits"]["test"]
      per_seed.append(_per_view_errors(os.path.join(r["workdir"], "eval-test", "predictions.csv"), test["headline"]))
      if const is None and test.get("constant"):
        doc = _read_json(os.path.join(r["workdir"], "eval-test", "report.json")) or {}
        c = doc.get("constant") or {}
        const = {v: {"cm": s["mean_cm"]["mean"], "r2": (s.get("r2") or {}).get("mean")}
                 for v, s in (c.get("views") or {}).items()}
    views = [v for v in dist if all(v in p for p in per_seed)]
    if not views:
      continue
    per_view = {v: {"cm": _ms([p[v][0] for p in per_seed]), "r2": _ms([p[v][1] for p in per_seed])} for v in views}
    d = np.array([dist[v][0] for v in views])
    e = np.array([per_view[v]["cm"]["mean"] for v in views])
    corr = float(np.corrcoef(d, e)[0, 1]) if len(views) > 2 and d.std() > 0 and e.std() > 0 else None
    slope = float(np.polyfit(d, e, 1)[0]) if len(views) > 2 and d.std() > 0 else None
    models[name] = {"views": per_view, "seeds": len(per_seed), "pearson_r": corr, "slope_cm_per_m": slope}
  if not models:
    return {}
  return {"distance_m": {v: d for v, (d, _) in dist.items()}, "nearest": {v: n for v, (_, n) in dist.items()},
          "models": models, "constant": const}


def _interpolation_section(study: dict) -> list:
  if not study:
    return []
  views = sorted(study["distance_m"], key=lambda v: study["distance_m"][v])
  models = study["models"]
  lines = ["## Beyond the paper: interpolation against extrapolation", "",
           "Each test view's pose distance to the nearest view the models trained on (the simulator's "
           "pose_distance: mean node-position distance under the best node matching, from views.json), against "
           "each main model's mean error on that view (its test evaluation's predictions.csv, mean ± std over "
           "seeds; R² within the view). Near views are interpolation, far ones extrapolation.", "",
           f"![interpolation]({FIGURES['interpolation']})", "",
           "| test view | nearest train view | distance (m) | " + " | ".join(_label(n) for n in models) +
           " | Constant (train mean) |", "|---|---|---|" + "---|" * (len(models) + 1)]
  const = study.get("constant") or {}
  for v in views:
    c = const.get(v)
    lines.append(f"| {v} | {study['nearest'][v]} | {study['distance_m'][v]:.2f} | " + " | ".join(
        _cell((m["views"].get(v) or {}).get("cm"), (m["views"].get(v) or {}).get("r2")) for m in models.values()) +
        f" | {'n/a' if not c else _cell({'mean': c['cm']}, {'mean': c['r2']})} |")
  lines.append("| Pearson r (error, distance) | | | " + " | ".join(
      "n/a" if m["pearson_r"] is None else f"{m['pearson_r']:+.2f}" for m in models.values()) + " | |")
  lines.append("| slope (cm per m of distance) | | | " + " | ".join(
      "n/a" if m["slope_cm_per_m"] is None else f"{m['slope_cm_per_m']:+.1f}" for m in models.values()) + " | |")
  lines.append("")
  return lines


def _interpolation_figure(path: str, study: dict) -> None:
  from matplotlib import pyplot as plt
  fig, ax = plt.subplots(figsize=(7.0, 4.4))
  views = sorted(study["distance_m"], key=lambda v: study["distance_m"][v])
  for i, (name, m) in enumerate(study["models"].items()):
    vs = [v for v in views if v in m["views"]]
    d = np.array([study["distance_m"][v] for v in vs])
    e = np.array([m["views"][v]["cm"]["mean"] for v in vs])
    ax.plot(d, e, "o", color=f"C{i % 10}",
            label=_label(name) + ("" if m["pearson_r"] is None else f" (r {m['pearson_r']:+.2f})"))
    if m["slope_cm_per_m"] is not None:  # its least-squares line
      fit = np.polyfit(d, e, 1)
      ax.plot(d[[0, -1]], np.polyval(fit, d[[0, -1]]), "-", color=f"C{i % 10}", lw=1, alpha=0.7)
  const = study.get("constant") or {}
  if const:
    vs = [v for v in views if v in const]
    ax.plot([study["distance_m"][v] for v in vs], [const[v]["cm"] for v in vs], "kx", label="constant (train mean)")
  ax.set_xlabel("pose distance of the test view to the nearest train view (m)")
  ax.set_ylabel("mean error on the view (cm)")
  _finish(fig, ax, "Interpolation against extrapolation", path)


# ------------------------------------------------------------------------------------------ all of them


def _train_view_count(rows: dict, out: Optional[str] = None) -> Optional[int]:
  for e in rows.values():
    for r in e["runs"]:
      doc = _views_json(r["config"], out)
      if doc:
        return sum(v.get("split") == "train" for v in doc["views"])
  return None


def studies(out: str, rows: dict, aggs_of, requested: bool = False) -> tuple[dict, list]:
  """(report.json's 'studies', REPORT.md's lines) of every study with finished outputs; writes their
  figures into `out`. `aggs_of(entry, seeds)`: the report's aggregation of a plan row's runs (seeds None: all).
  The interpolation study needs no run of its own: it is reported with `requested` (--studies) or beside
  another study's outputs."""
  import matplotlib
  matplotlib.use("Agg")
  keep_views(out, rows)
  doc = {"pose_noise": pose_noise_study(rows), "node_drop": node_drop_study(rows),
         "placements": placements_study(rows, aggs_of), "identity": identity_study(rows, aggs_of),
         "interpolation": interpolation_study(rows, out)}
  train_views = _train_view_count(rows, out)
  lines = []
  if doc["pose_noise"]:
    _pose_noise_figure(os.path.join(out, FIGURES["pose_noise"]), doc["pose_noise"])
    lines += _pose_noise_section(doc["pose_noise"])
  if doc["placements"]:
    _placements_figure(os.path.join(out, FIGURES["placements"]), doc["placements"], train_views)
    lines += _placements_section(doc["placements"], train_views)
  if doc["identity"]:
    _identity_figure(os.path.join(out, FIGURES["identity"]), doc["identity"])
    lines += _identity_section(doc["identity"])
  if doc["node_drop"]:
    _node_drop_figure(os.path.join(out, FIGURES["node_drop"]), doc["node_drop"])
    lines += _node_drop_section(doc["node_drop"])
  if not (requested or lines):
    doc["interpolation"] = {}
  if doc["interpolation"]:
    _interpolation_figure(os.path.join(out, FIGURES["interpolation"]), doc["interpolation"])
    lines += _interpolation_section(doc["interpolation"])
  # JSON keys are strings: levels as their printed value.
  for key in ("pose_noise",):
    for kind in list(doc[key]):
      for m in doc[key][kind].values():
        m["levels"] = {f"{lv:g}": v for lv, v in m["levels"].items()}
  for m in doc["node_drop"].values():
    m["levels"] = {str(k): v for k, v in m["levels"].items()}
  return doc, lines


def _finish(fig, ax, title: str, path: str) -> None:
  """The studies' figures alike: errors from 0, a light grid, the legend, the title; written and closed."""
  ax.set_ylim(bottom=0)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  ax.set_title(title)
  save_figure(fig, path)
