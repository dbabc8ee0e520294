"""The report: each run's numbers from its outputs (`collect`), mean +- std over seeds (`_agg`), comparisons
against the seed spread (`compare`), and OUT/REPORT.md, report.json, cdf.png, table1.png (`write_report`, one
function per section)."""
from __future__ import annotations

import csv
import json
import os
from typing import Optional, Sequence

import numpy as np

from flexloc_jax import data as data_lib
from flexloc_jax.lab.reproduce.studies import studies as study_report
from flexloc_jax.lab.reproduce.plan import DEFAULT_PLACEMENT, LABELS, PLAN, ROOT, Run
from flexloc_jax.lab.reproduce.runner import LOG_NAME, _fmt_s, _read_json, _write_json, git_commit
from flexloc_jax.lab.reproduce.spread import compare
from flexloc_jax.runtime.figures import save_figure

# ------------------------------------------------------------------------------------------ paper numbers

# From the FlexLoc paper (IROS 2024): Table I, its overhead table and its text. cm, mean Euclidean
# ground-plane error on the 5 unseen test viewpoints, mean (std) over 3 seeds.
PAPER_SOURCE = "FlexLoc (IROS 2024), Table I, its overhead table and its text"
PAPER = {
    "table1": {  # Table I: (per-view means, per-view stds, average mean, average std)
        "condconv": ([17.10, 14.45, 13.30, 11.89, 14.67], [0.96, 0.68, 1.06, 1.07, 2.03], 14.28, 1.16),
        "cln": ([20.50, 24.88, 21.98, 24.38, 18.45], [0.55, 2.78, 4.04, 11.90, 2.33], 22.04, 4.32),
        "early": ([32.61, 24.66, 26.52, 24.25, 26.29], [3.57, 3.27, 3.40, 7.38, 5.78], 26.86, 4.68),
        "late": ([33.69, 25.36, 20.93, 32.97, 24.71], [4.97, 1.16, 0.05, 1.23, 1.94], 27.53, 1.87),
    },
    "claims_pct": {("condconv", "early"): 46.8, ("cln", "early"): 17.9, ("condconv", "late"): 48.0},
    "averages": {"both": 16.11, "cross_attention": 56.0},  # table "params"; cross-attention figure (cm)
    "p90_cm": {"condconv": 25.0},  # "20 cm below the next best method"
    "pretraining": {"condconv": (14.28, 14.92), "cln": (22.04, 29.14)},  # (pretrained, from scratch)
    "overhead": {  # (extra params, extra params %, extra MACs, extra MACs %) against early fusion
        "condconv": ("+53,904", "+0.19%", "+95.46 M", "+0.57%"),
        "cln": ("-11,788", "-0.04%", "-54.04 M", "-0.32%"),
        "both": ("+42,116", "+0.15%", "+41.28 M", "+0.24%"),
    },
    "dropout": "without modality dropout the model over-relies on the camera: depth-only 150 cm, mmWave-only 60 cm; "
               "with it, accuracy holds without the camera",
    "motivation": "early and late fusion trained on one viewpoint exceed 1 m of error on a new sensor placement; "
                  "same-viewpoint early fusion 12.91 cm, late fusion 20.98 cm",
    "cond_compare": "CondConv and CLN about 20% better than a pose token; cross-attention inside the backbones 56 cm",
}



# ------------------------------------------------------------------------------------------ numbers of the runs


def mean_std(values) -> dict:
  v = np.asarray([x for x in values if x is not None], np.float64)
  if len(v) == 0:
    return {"mean": None, "std": None, "runs": 0}
  return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None, "runs": int(len(v))}


def _fmt(ms: Optional[dict], digits: int = 2) -> str:
  if not ms or ms.get("mean") is None:
    return "n/a"
  text = f"{ms['mean']:.{digits}f}"
  return text + (f" ± {ms['std']:.{digits}f}" if ms.get("std") is not None else "")


def _pct(x: Optional[float], digits: int = 1) -> str:
  return "n/a" if x is None else f"{x:+.{digits}f}%"


def _share(x: Optional[float]) -> str:
  """A fraction as a percentage: 0.683 -> '68%'."""
  return "n/a" if x is None else f"{100 * x:.0f}%"


def collect(runs: Sequence[Run], outcomes: Optional[dict] = None) -> dict:
  """Per plan row: the finished runs' numbers from their results.json and eval-<split>/report.json.
  `outcomes`: this invocation's records by run name (they know failures no workdir records)."""
  rows = {}
  for run in runs:
    entry = rows.setdefault(run.row.name, {"row": run.row, "runs": [], "missing": []})
    rec = (outcomes or {}).get(run.name) or _read_json(os.path.join(run.workdir, "reproduce.json")) or {}
    results = _read_json(os.path.join(run.workdir, "results.json"))
    evals = {s: _read_json(os.path.join(run.eval_dir(s), "report.json")) for s in run.row.splits}
    if not (results and "test" in results and all(evals.values())):
      entry["missing"].append({"name": run.name, "status": rec.get("status", "not run"), "error": rec.get("error")})
      continue
    r = {"name": run.name, "seed": run.seed, "workdir": run.workdir, "steps": int(results["steps"]),
         "best_step": results.get("best_step"), "train_wall_s": rec.get("train_wall_s"),
         "eval_wall_s": rec.get("eval_wall_s"), "commit": (rec.get("commit") or {}).get("commit"),
         "config": _read_json(os.path.join(run.workdir, "config.json")) or {}, "splits": {}}
    for split, doc in evals.items():
      headline = doc["headline"]
      stats = doc["runs"][0]["estimators"][headline]
      r["splits"][split] = {
          "headline": headline,
          "views": {v: s["mean_cm"] for v, s in stats["views"].items()},
          "average": stats["view_average_cm"],
          "p90": stats["overall"]["p90_cm"],
          "subsets": {name: sub["estimators"][headline]["view_average_cm"]["mean"]
                      for name, sub in doc["modality_subsets"].items()},
          "frames": stats["overall"]["frames"],
          "r2": stats["overall"].get("r2"),
          "coverage_1sigma": stats["overall"]["coverage_1sigma"],
          "coverage_2sigma": stats["overall"]["coverage_2sigma"],
          "constant": _constant_of(doc),
      }
      if split == "test":
        r["summary"] = _read_json(os.path.join(run.eval_dir(split), "summary.json"))
        r["errors"] = _read_errors(os.path.join(run.eval_dir(split), "predictions.csv"), headline)
    r["train_dist_end"] = _train_dist_end(os.path.join(run.workdir, "metrics.jsonl"))
    r["val_curve"] = _val_curve(os.path.join(run.workdir, "metrics.jsonl"))
    entry["runs"].append(r)
  return rows


def _constant_of(doc: dict) -> Optional[dict]:
  """The constant baseline's view average and R^2 in an eval report.json (None in reports from before it)."""
  c = doc.get("constant")
  if not c:
    return None
  return {"average": c["view_average_cm"]["mean"], "r2": c["overall"]["r2"]["mean"]}


def _val_curve(path: str) -> list:
  """[(step, val mean distance cm, val R^2 or None)] of a run's validations, in step order."""
  try:
    with open(path) as fh:
      rows = [json.loads(line) for line in fh if line.strip()]
  except (OSError, ValueError):
    return []
  out = {int(r["step"]): (int(r["step"]), float(r["mean_dist_cm"]), r.get("r2"))
         for r in rows if r.get("kind") == "val" and "mean_dist_cm" in r}
  return [out[k] for k in sorted(out)]


def val_plateau(curve: Sequence, tail: float = 0.3) -> Optional[dict]:
  """Has validation flattened? The best val error up to the step at (1 - tail) of the run against the best
  over the whole run: `improvement_pct` is how much the last `tail` of the steps still improved it."""
  if len(curve) < 2:
    return None
  last = curve[-1][0]
  before = [d for step, d, _ in curve if step <= (1 - tail) * last]
  if not before:
    return None
  best_before, best = min(before), min(d for _, d, _ in curve)
  return {"validations": len(curve), "best_before_cm": best_before, "best_cm": best,
          "improvement_pct": 100.0 * (best_before - best) / best_before}


def _train_dist_end(path: str) -> Optional[float]:
  """Mean training distance (cm, under modality dropout) of the last 5 logged training steps, or None."""
  try:
    with open(path) as fh:
      rows = [json.loads(line) for line in fh if line.strip()]
  except (OSError, ValueError):
    return None
  dist = [r["dist_cm"] for r in rows if r.get("kind") == "train" and "dist_cm" in r]
  return float(np.mean(dist[-5:])) if dist else None


def _read_errors(path: str, estimator: str) -> np.ndarray:
  with open(path, newline="") as fh:
    return np.asarray([float(row["error_cm"]) for row in csv.DictReader(fh) if row["estimator"] == estimator])


def _agg(entry: dict, split: str = "test") -> dict:
  """Mean +- std over the seeds of a plan row: per view, average, p90, modality subsets."""
  rs = [r["splits"][split] for r in entry["runs"] if split in r["splits"]]
  if not rs:
    return {}
  views = list(rs[0]["views"])
  const = [r.get("constant") for r in rs if r.get("constant")]
  return {"views": {v: mean_std([r["views"].get(v) for r in rs]) for v in views},
          "average": mean_std([r["average"] for r in rs]), "p90": mean_std([r["p90"] for r in rs]),
          "r2": mean_std([r.get("r2") for r in rs]),
          "coverage_1sigma": mean_std([r.get("coverage_1sigma") for r in rs]),
          "coverage_2sigma": mean_std([r.get("coverage_2sigma") for r in rs]),
          "constant": {"average": mean_std([c["average"] for c in const]), "r2": mean_std([c["r2"] for c in const])}
          if const else None,
          "subsets": {s: mean_std([r["subsets"].get(s) for r in rs]) for s in rs[0]["subsets"]},
          "headline": rs[0]["headline"], "seeds": len(rs)}


# The training-length rows (study "steps", opt-in): (the main row, its longer row).
LONG_ROWS = (("early", "early-3x"), ("cln", "cln-3x"))


def _training_length(rows: dict) -> dict:
  """Each main row of LONG_ROWS against its longer row, over the seeds both finished: {rows: {name: long row,
  seeds, steps, long steps, and of each the test view average, R^2, 1-/2-sigma coverage and best validation error
  (mean +- std; keys with a `long_` prefix for the longer row) and the selected steps}}. {} when none has both.
  The best validation error is what a choice between the two lengths may be made on; the test figures are not."""
  def figures(runs: list, prefix: str) -> dict:
    test = lambda key: mean_std([r["splits"]["test"].get(key) for r in runs])
    best_val = [min(d for _, d, _ in r["val_curve"]) if r.get("val_curve") else None for r in runs]
    return {prefix + "cm": test("average"), prefix + "r2": test("r2"),
            prefix + "coverage_1sigma": test("coverage_1sigma"), prefix + "coverage_2sigma": test("coverage_2sigma"),
            prefix + "val_best_cm": mean_std(best_val), prefix + "best_steps": [r["best_step"] for r in runs]}

  out = {}
  for name, long_name in LONG_ROWS:
    short = {r["seed"]: r for r in (rows.get(name) or {}).get("runs", [])}
    long = {r["seed"]: r for r in (rows.get(long_name) or {}).get("runs", [])}
    seeds = sorted(set(short) & set(long))
    if not seeds:
      continue
    a, b = [short[k] for k in seeds], [long[k] for k in seeds]
    out[name] = {"long_row": long_name, "seeds": seeds, "steps": a[0]["steps"], "long_steps": b[0]["steps"],
                 **figures(a, ""), **figures(b, "long_")}
  if not out:
    return {}
  doc = {"rows": out}
  if "early" in out and "cln" in out:
    e, c = out["early"]["long_cm"]["mean"], out["cln"]["long_cm"]["mean"]
    doc["cln_vs_early_pct"] = 100.0 * (e - c) / e
  return doc


def _paper_pct(a: str, b: str) -> Optional[float]:
  t = PAPER["table1"]
  if a in t and b in t:
    return 100.0 * (t[b][2] - t[a][2]) / t[b][2]
  return None


def _verdict(c: dict, a: str, b: str) -> str:
  if not c.get("available"):
    return f"{LABELS[a]} vs {LABELS[b]}: not available (runs missing)."
  if c["beyond_spread"] is None:
    verdict = "cannot be told against the seed spread (one seed)"
  elif c["beyond_spread"]:
    verdict = (f"{'better' if c['gap_cm'] > 0 else 'worse'} by more than the seed spread "
               f"({abs(c['gap_cm']):.2f} cm gap > {c['spread_cm']:.2f} cm)")
  else:
    verdict = f"not separated from it by more than the seed spread ({c['gap_cm']:+.2f} cm gap <= {c['spread_cm']:.2f} cm)"
  claimed = PAPER["claims_pct"].get((a, b))
  paper = _paper_pct(a, b)
  paper_text = (f"paper: {claimed:.1f}% better" if claimed is not None else
                f"paper: {paper:+.1f}% from Table I" if paper is not None else "paper: no number")
  return (f"**{LABELS[a]} vs {LABELS[b]}** on the unseen test views: {c['a_cm']:.2f} vs {c['b_cm']:.2f} cm, "
          f"{c['improvement_pct']:+.1f}% ({paper_text}); {verdict}.")


def write_cdf(path: str, rows: dict, names: Sequence[str]) -> dict:
  """All methods' frame-error CDFs (seeds pooled) on one plot; {name: pooled p90}."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt
  fig, ax = plt.subplots(figsize=(7.0, 4.6))
  pooled = {}
  for i, name in enumerate(names):
    errs = [r["errors"] for r in rows[name]["runs"] if r.get("errors") is not None and len(r["errors"])]
    if not errs:
      continue
    e = np.sort(np.concatenate(errs))
    pooled[name] = float(np.percentile(e, 90))
    ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", color=f"C{i % 10}",
            label=f"{LABELS.get(name, name)} (p90 {pooled[name]:.1f} cm)")
  ax.axhline(0.9, color="0.6", lw=0.8, ls=":")
  ax.set_xlabel("error on the ground plane (cm)")
  ax.set_ylabel("fraction of frames (unseen test views, seeds pooled)")
  ax.set_xlim(left=0)
  ax.set_ylim(0, 1.01)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7, loc="lower right")
  ax.set_title("CDF of localization error, all methods")
  save_figure(fig, path)
  return pooled


def write_table1_plot(path: str, aggs: dict, names: Sequence[str], views: Sequence[str]) -> None:
  """Per-view mean error bars (+- std over seeds) of every method."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt
  cols = list(views) + ["average"]
  fig, ax = plt.subplots(figsize=(max(6.4, 1.2 * len(cols) + 2), 4.2))
  width = 0.8 / max(1, len(names))
  for i, name in enumerate(names):
    a = aggs[name]
    cells = [a["views"].get(v, {}) for v in views] + [a["average"]]
    means = [c.get("mean") if c.get("mean") is not None else np.nan for c in cells]
    stds = [c.get("std") or 0.0 for c in cells]
    ax.bar(np.arange(len(cols)) + (i - (len(names) - 1) / 2) * width, means, width, yerr=stds, capsize=2,
           color=f"C{i % 10}", label=LABELS.get(name, name))
  ax.set_xticks(np.arange(len(cols)), cols)
  ax.set_ylabel("mean error (cm), mean ± std over seeds")
  ax.grid(alpha=0.3, axis="y")
  ax.legend(fontsize=7)
  ax.set_title("Zero-shot error on the unseen test views (Table I analogue)")
  save_figure(fig, path)


def _invocations(out: str) -> list:
  try:
    with open(os.path.join(out, LOG_NAME)) as fh:
      return [json.loads(line) for line in fh if line.strip()]
  except (OSError, ValueError):
    return []



# ------------------------------------------------------------------------------------------ REPORT.md

HEADLINE_PAIRS = (("condconv", "early"), ("condconv", "late"), ("cln", "early"), ("cln", "late"))


def write_report(out: str, runs: Sequence[Run], size: str, outcomes: Optional[dict] = None,
                 studies: bool = False) -> dict:
  """OUT/REPORT.md, report.json, cdf.png, table1.png (and the studies' figures, studies.py) from the finished
  runs; returns report.json's dict. `studies`: --studies was asked for (the interpolation study, which needs
  no run of its own, is then reported too)."""
  rows = collect(runs, outcomes)
  aggs = {name: _agg(e) for name, e in rows.items()}
  main = [r.name for r in PLAN if r.study == "main" and r.name in rows and aggs[r.name]]
  views = []
  for name in main:
    views += [v for v in aggs[name]["views"] if v not in views]
  invocations = [i for i in _invocations(out) if not i.get("report_only")]
  last = invocations[-1] if invocations else None
  commit = git_commit()
  # The report's own outputs (this directory) being rewritten is not a change to the code that made them.
  inside = os.path.relpath(out, ROOT) + "/"
  commit["dirty"] = [d for d in commit["dirty"] if not d.startswith(inside)]
  done_runs = [r for e in rows.values() for r in e["runs"]]
  missing = [m for e in rows.values() for m in e["missing"]]
  motivation = _motivation(rows, aggs)
  comparisons = {f"{a}_vs_{b}": compare(aggs.get(a), aggs.get(b)) for a, b in HEADLINE_PAIRS}
  pooled = write_cdf(os.path.join(out, "cdf.png"), rows, main) if main else {}
  if main:
    write_table1_plot(os.path.join(out, "table1.png"), aggs, main, views)
  claim_rows = claims(rows, aggs, comparisons, motivation)
  overhead = _overhead(rows, main)
  pretraining = _pretraining(aggs)
  training_length = _training_length(rows)
  study_doc, study_lines = study_report(
      out, rows, lambda entry, seeds: _agg({"runs": [r for r in entry["runs"] if seeds is None or r["seed"] in seeds]}),
      studies)
  sections = (
      _header_section(size, len(runs), commit, invocations, done_runs, missing),
      _headline_section(comparisons, motivation),
      _claims_section(claim_rows),
      _table1_section(aggs, main, views),
      _cdf_section(aggs, main, pooled),
      _overhead_section(rows, main, overhead),
      _dropout_section(aggs),
      _pretraining_section(aggs, done_runs, pretraining),
      _training_length_section(training_length),
      study_lines,
      _learning_section(rows),
      _findings_section(),
      _motivation_section(motivation),
      _runs_section(rows, out),
  )
  with open(os.path.join(out, "REPORT.md"), "w") as fh:
    fh.write("\n".join(line for section in sections for line in section))
  doc = {"size": size, "commit": commit, "invocation": last, "views": views,
         "aggregates": {k: {kk: vv for kk, vv in v.items()} for k, v in aggs.items() if v},
         "comparisons": comparisons, "claims": claim_rows, "pooled_p90_cm": pooled, "overhead": overhead, "pretraining": pretraining,
         "training_length": training_length, "studies": study_doc,
         "motivation": {k: v for k, v in (motivation or {}).items() if k not in ("text", "table")},
         "runs": [{k: v for k, v in r.items() if k not in ("errors", "config", "summary")} for r in done_runs],
         "missing": missing, "paper": {k: (v if k != "claims_pct" else {f"{a}_vs_{b}": x for (a, b), x in v.items()})
                                       for k, v in PAPER.items()}}
  _write_json(os.path.join(out, "report.json"), doc)
  return doc


def _header_section(size: str, planned: int, commit: dict, invocations: list, done_runs: list,
                    missing: list) -> list:
  """Title, provenance (commits, commands, wall times) and what ran."""
  lines = []
  add = lines.append
  last = invocations[-1] if invocations else None
  add(f"# FlexLoc reproduction on the synthetic `{size}` benchmark")
  add("")
  add("Generated by `bin/reproduce` (flexloc_jax/lab/reproduce/) from the run outputs in `runs/` beside this file "
      "(bin/train's results.json, bin/evaluate's report.json / predictions.csv / summary.json); every number and "
      "figure below is computed by that code. Paper numbers: " + PAPER_SOURCE + ".")
  add("")
  add(f"- Report written from commit `{commit['commit']}`" +
      (f" (uncommitted changes in {', '.join(commit['dirty'])})" if commit["dirty"] else "") + ".")
  run_commits = sorted({r["commit"] for r in done_runs if r.get("commit")})
  if run_commits:
    add(f"- Runs trained at commit(s): {', '.join(f'`{c}`' for c in run_commits)}.")
  if last:
    add(f"- Command: `{last['command']}`")
    add(f"- Wall time of that invocation: {_fmt_s(last['wall_s'])} (data preparation {_fmt_s(last.get('data_wall_s', 0))}); "
        f"{len(invocations)} invocation(s) in all, {_fmt_s(sum(i['wall_s'] for i in invocations))} together.")
  if len(invocations) > 1:
    add(f"- The invocations (`{LOG_NAME}`), each with the runs it trained:")
    for i in invocations:
      add(f"  - {i.get('started', '?')}: `{i['command']}` at `{str(i.get('commit', 'unknown'))[:7]}`, "
          f"{_fmt_s(i['wall_s'])} (data preparation {_fmt_s(i.get('data_wall_s', 0))}), "
          f"{len(i.get('executed') or [])} run(s) trained"
          + (f", {len(i['failed'])} failed" if i.get("failed") else "")
          + (", interrupted" if i.get("interrupted") else "") + ".")
  total_train = sum((r.get("train_wall_s") or 0) + (r.get("eval_wall_s") or 0) for r in done_runs)
  add(f"- Runs finished: {len(done_runs)} of {planned}; their training + evaluation wall time summed: "
      f"{_fmt_s(total_train)}.")
  if missing:
    add(f"- **Missing or failed runs ({len(missing)}):** " + "; ".join(
        f"`{m['name']}` {m['status']}" + (f" ({m['error']})" if m.get("error") else "") for m in missing))
  steps = sorted({r["steps"] for r in done_runs})
  if done_runs:
    cfg = done_runs[0]["config"]
    add(f"- Training steps per run: {', '.join(map(str, steps))}; batch {cfg.get('train', {}).get('batch_size')}; "
        f"pretraining steps per backbone: {', '.join(sorted({str(r['config'].get('pretrain', {}).get('steps')) for r in done_runs}))}; "
        f"data `{cfg.get('data', {}).get('root')}` (node placement "
        f"`{cfg.get('data', {}).get('sim_placement', DEFAULT_PLACEMENT)}`).")
  add("")
  return lines


SAME_VIEW_RATIO_TARGET = 2.08   # GDTM: early fusion's unseen-view error over its same-view error (paper)
ONE_VIEW_MIN_RATIO = 3.0         # the one-view model must degrade at least this much on new views
EARLY_MIN_R2 = 0.5               # early fusion's unseen-view R^2: the benchmark is not at chance
CONDCONV_MAX_OVER_SAME_VIEW = 1.3  # CondConv unseen / early same-view (the paper: 1.11)
COVERAGE_1SIGMA = (0.55, 0.80)    # a main model's 1-sigma coverage on the unseen views: a learned uncertainty
COVERAGE_2SIGMA = (0.85, 0.99)    # ... and its 2-sigma coverage (the 68.3% / 95.4% probability ellipses of
                                  # eval/metrics.py: a calibrated model covers 68% / 95%)
FLAT_MAX_PCT = 3.0                # converged: the last 30% of the steps improved the best val error by less


def claims(rows: dict, aggs: dict, comparisons: dict, motivation: Optional[dict]) -> list:
  """The paper's claims and the benchmark's calibration checks on this benchmark: [{claim, value, holds}]
  (holds None when a run it needs is missing). Computed from the runs; nothing here is tuned on test views."""
  out = []

  def add(claim, value, holds):
    out.append({"claim": claim, "value": value, "holds": holds})

  for (a, b), pct in PAPER["claims_pct"].items():
    c = comparisons.get(f"{a}_vs_{b}") or {}
    if c.get("available"):
      add(f"{a} at least {pct}% better than {b}, beyond the seed spread", f"{c['improvement_pct']:+.1f}%",
          bool(c["improvement_pct"] >= pct and c["beyond_spread"]))
    else:
      add(f"{a} at least {pct}% better than {b}, beyond the seed spread", "missing", None)
  c = comparisons.get("cln_vs_late") or {}
  add("cln better than late fusion, beyond the seed spread",
      f"{c['improvement_pct']:+.1f}%" if c.get("available") else "missing",
      bool(c["gap_cm"] > 0 and c["beyond_spread"]) if c.get("available") else None)
  early = aggs.get("early") or {}
  r2 = (early.get("r2") or {}).get("mean")
  add(f"early fusion's unseen-view R² at least {EARLY_MIN_R2}", "missing" if r2 is None else f"{r2:.2f}",
      None if r2 is None else bool(r2 >= EARLY_MIN_R2))
  same = rows.get("early-sameview")
  same_cm = _agg(same, "heldout")["average"]["mean"] if same and same["runs"] else None
  new_cm = _agg(same, "test")["average"]["mean"] if same and same["runs"] else None
  ratio = new_cm / same_cm if same_cm else None
  add(f"early fusion unseen / same-view error about {SAME_VIEW_RATIO_TARGET} (the calibration; 1.5-2.7 accepted)",
      "missing" if ratio is None else f"{ratio:.2f} ({new_cm:.1f} / {same_cm:.1f} cm)",
      None if ratio is None else bool(1.5 <= ratio <= 2.7))
  one = (motivation or {}).get("ratio")
  add(f"the one-view early-fusion model degrades at least {ONE_VIEW_MIN_RATIO}x on new views",
      "missing" if one is None else f"{one:.2f}x", None if one is None else bool(one >= ONE_VIEW_MIN_RATIO))
  cc = (aggs.get("condconv") or {}).get("average", {}).get("mean")
  over = cc / same_cm if cc is not None and same_cm else None
  add(f"condconv's unseen-view error within {CONDCONV_MAX_OVER_SAME_VIEW}x early fusion's same-view error",
      "missing" if over is None else f"{over:.2f}x", None if over is None else bool(over <= CONDCONV_MAX_OVER_SAME_VIEW))
  for name in MAIN_CLAIM_MODELS:
    a = aggs.get(name) or {}
    c1, c2 = ((a.get(k) or {}).get("mean") for k in ("coverage_1sigma", "coverage_2sigma"))
    lo1, hi1 = COVERAGE_1SIGMA
    lo2, hi2 = COVERAGE_2SIGMA
    add(f"{name}: unseen-view 1σ coverage in {lo1:.0%}-{hi1:.0%} and 2σ in {lo2:.0%}-{hi2:.0%}",
        "missing" if c1 is None or c2 is None else f"{c1:.0%} / {c2:.0%}",
        None if c1 is None or c2 is None else bool(lo1 <= c1 <= hi1 and lo2 <= c2 <= hi2))
  plateaus = [(r["name"], val_plateau(r.get("val_curve") or [])) for e in rows.values() for r in e["runs"]]
  plateaus = [(n, p) for n, p in plateaus if p is not None]
  worst = max(plateaus, key=lambda np_: np_[1]["improvement_pct"]) if plateaus else None
  add(f"every run converged: its last 30% of steps improved val by less than {FLAT_MAX_PCT:g}%",
      "missing" if worst is None else f"worst {worst[0]}: {worst[1]['improvement_pct']:.1f}% "
      f"({sum(p['improvement_pct'] < FLAT_MAX_PCT for _, p in plateaus)}/{len(plateaus)} runs flat)",
      None if worst is None else bool(worst[1]["improvement_pct"] < FLAT_MAX_PCT))
  return out


MAIN_CLAIM_MODELS = ("early", "condconv", "cln", "late", "both")  # the models whose uncertainty the claims check


def _claims_section(claim_rows: list) -> list:
  lines = ["## The paper's claims on this benchmark", "",
           "| claim | this benchmark | holds |", "|---|---|---|"]
  for c in claim_rows:
    lines.append(f"| {c['claim']} | {c['value']} | {'n/a' if c['holds'] is None else 'yes' if c['holds'] else '**no**'} |")
  return lines + [""]


def _headline_section(comparisons: dict, motivation: Optional[dict]) -> list:
  """The paper's claims, each against the seed spread."""
  lines = ["## Headline", ""]
  for a, b in HEADLINE_PAIRS:
    lines.append(f"- {_verdict(comparisons[f'{a}_vs_{b}'], a, b)}")
  if motivation:
    lines.append(f"- {motivation['text']}")
  lines += ["", "\"By more than the seed spread\": the gap between the two view averages exceeds the sum of their seed "
            "standard deviations. Percentages are (error_B - error_A) / error_B.", ""]
  return lines


def _table1_section(aggs: dict, main: Sequence[str], views: Sequence[str]) -> list:
  """Per-view errors of the main rows, and the paper's Table I."""
  lines = []
  add = lines.append
  add("## Table I analogue: zero-shot error on the unseen test views")
  add("")
  add("Mean localization error (cm) per test view, mean ± std over seeds; average = mean of the per-view means. "
      "Late fusion is its Kalman-filtered estimate, its observers weighted by their val error (calibration.json), "
      "the others the per-frame estimate. Our test views are "
      "synthetic and not the paper's views, so only the averages compare across the two tables.")
  add("")
  add("| model | seeds | " + " | ".join(views) + " | average | R² | 1σ / 2σ coverage | paper average |")
  add("|---|---|" + "---|" * (len(views) + 4))
  for name in main:
    a = aggs[name]
    paper = PAPER["table1"].get(name)
    paper_avg = (f"{paper[2]:.2f} ± {paper[3]:.2f}" if paper else
                 f"{PAPER['averages'][name]:.2f}" if name in PAPER["averages"] else "—")
    add(f"| {LABELS.get(name, name)} | {a['seeds']} | " + " | ".join(_fmt(a["views"].get(v)) for v in views) +
        f" | **{_fmt(a['average'])}** | {_fmt(a['r2'])} | {_share(a['coverage_1sigma']['mean'])} / "
        f"{_share(a['coverage_2sigma']['mean'])} | {paper_avg} |")
  const = next((aggs[n]["constant"] for n in main if aggs[n].get("constant")), None)
  if const:
    add(f"| Constant (train mean) | | " + " | ".join("" for _ in views) +
        f" | **{_fmt(const['average'])}** | {_fmt(const['r2'])} | | |")
  add("")
  add("R²: 1 - sum |truth - prediction|² / sum |truth - mean truth|² over all test frames (0: no better than "
      "their mean position). Coverage: the fraction of test frames whose truth lies in the predicted 1σ / 2σ "
      "ellipse (calibrated: 68% / 95%). Constant: every frame predicted at the mean position of the training "
      "frames, the least-squares best constant fitted on train.")
  add("")
  add("The paper's Table I (its 5 real test viewpoints):")
  add("")
  add("| model | view 1 | view 2 | view 3 | view 4 | view 5 | average |")
  add("|---|---|---|---|---|---|---|")
  for name, (m, s, am, asd) in PAPER["table1"].items():
    add(f"| {LABELS[name]} | " + " | ".join(f"{x:.2f} ± {y:.2f}" for x, y in zip(m, s)) + f" | **{am:.2f} ± {asd:.2f}** |")
  add("")
  add(f"Paper, conditioning methods: {PAPER['cond_compare']}.")
  add("")
  if main:
    add("![Table I analogue](table1.png)")
    add("")
  return lines


def _cdf_section(aggs: dict, main: Sequence[str], pooled: dict) -> list:
  """The CDF figure and each main row's p90."""
  lines = ["## CDF of all methods", ""]
  if main:
    lines += ["![CDF](cdf.png)", ""]
  lines += ["| model | p90 (cm), mean ± std over seeds | p90 (cm), seeds pooled | paper p90 |", "|---|---|---|---|"]
  for name in main:
    paper = PAPER["p90_cm"].get(name)
    lines.append(f"| {LABELS.get(name, name)} | {_fmt(aggs[name]['p90'])} | "
                 f"{'n/a' if name not in pooled else f'{pooled[name]:.2f}'} | "
                 f"{'—' if paper is None else f'{paper:.0f}'} |")
  lines.append("")
  return lines


def _overhead(rows: dict, main: Sequence[str]) -> dict:
  """{name: params, MACs and their overhead against early fusion} from the first summary.json of each row."""
  overhead = {}
  for name in main:
    s = next((r.get("summary") for r in rows[name]["runs"] if r.get("summary")), None)
    if s:
      overhead[name] = {"params": s["variant"]["params"], "macs": s["variant"]["macs_per_sample"], **s["overhead"]}
  return overhead


def _overhead_section(rows: dict, main: Sequence[str], overhead: dict) -> list:
  """Parameters and MACs against early fusion, ours and the paper's."""
  lines = []
  add = lines.append
  add("## Overhead against early fusion")
  add("")
  add("Parameters and MACs per sample (3 nodes, 4 modalities) from bin/evaluate's summary.json "
      "(flexloc_jax.models.summary: XLA cost analysis); the reference model is each variant's config with "
      "conditioning 'none' (early fusion).")
  add("")
  add("| model | params | extra params | MACs per sample | extra MACs | paper extra params | paper extra MACs |")
  add("|---|---|---|---|---|---|---|")
  for name in main:
    if name not in overhead:
      continue
    o, p = overhead[name], PAPER["overhead"].get(name)
    add(f"| {LABELS.get(name, name)} | {o['params']:,} | {o['extra_params']:+,} ({o['extra_params_pct']:+.2f}%) | "
        f"{o['macs'] / 1e6:,.2f} M | {o['extra_macs_per_sample'] / 1e6:+,.2f} M ({o['extra_macs_pct']:+.2f}%) | "
        f"{f'{p[0]} ({p[1]})' if p else '—'} | {f'{p[2]} ({p[3]})' if p else '—'} |")
  add("")
  return lines


def _dropout_section(aggs: dict) -> list:
  """CondConv with and without modality dropout, on each modality subset."""
  lines = []
  add = lines.append
  add("## Modality-dropout ablation")
  add("")
  add("CondConv trained with modality dropout (each modality kept with probability 0.5 per batch) and without "
      "(keep probability 1.0), each evaluated with the inputs restricted to a modality subset (bin/evaluate "
      "masks the others). View-average error (cm) on the unseen test views, mean ± std over seeds.")
  add("")
  subsets = []
  for name in ("condconv", "condconv-nodropout"):
    if aggs.get(name):
      subsets += [s for s in aggs[name]["subsets"] if s not in subsets]
  add("| training | seeds | " + " | ".join(subsets) + " |")
  add("|---|---|" + "---|" * len(subsets))
  for name, label in (("condconv", "with modality dropout"), ("condconv-nodropout", "without modality dropout")):
    if aggs.get(name):
      add(f"| {label} | {aggs[name]['seeds']} | " + " | ".join(_fmt(aggs[name]["subsets"].get(s)) for s in subsets) + " |")
  add("")
  verdict = _dropout_verdict(aggs)
  if verdict:
    add(verdict)
    add("")
  add(f"Paper: {PAPER['dropout']}.")
  add("")
  return lines


def _dropout_verdict(aggs: dict) -> Optional[str]:
  """The ablation in words: on the subsets without the camera (where the paper says dropout matters), is
  training with modality dropout better, and on how many of them?"""
  a, b = aggs.get("condconv"), aggs.get("condconv-nodropout")
  if not a or not b:
    return None
  pairs = [(s, a["subsets"][s]["mean"], b["subsets"][s]["mean"]) for s in a["subsets"]
           if s in b["subsets"] and "camera" not in s and a["subsets"][s]["mean"] is not None
           and b["subsets"][s]["mean"] is not None]
  if not pairs:
    return None
  better = [s for s, x, y in pairs if x < y]
  mean_with, mean_without = float(np.mean([x for _, x, _ in pairs])), float(np.mean([y for _, _, y in pairs]))
  return (f"Verdict: without the camera, modality dropout is better on {len(better)} of {len(pairs)} subsets "
          f"(mean {mean_with:.1f} cm with it, {mean_without:.1f} cm without: "
          f"{100.0 * (mean_without - mean_with) / mean_without:+.1f}%); "
          f"{'it helps' if mean_with < mean_without else 'it does not help'} where the camera is missing "
          "(the no-dropout row has one seed, so this is not tested against the seed spread).")


PRETRAINING_PAIRS = (("condconv", "condconv-nopretrain"), ("cln", "cln-nopretrain"))


def _pretraining(aggs: dict) -> dict:
  """{name: pretrained against from scratch (`compare`)} for the rows that have either."""
  return {name: compare(aggs.get(name), aggs.get(scratch)) for name, scratch in PRETRAINING_PAIRS
          if aggs.get(name) or aggs.get(scratch)}


def _pretraining_section(aggs: dict, done_runs: list, pretraining: dict) -> list:
  """Pretrained against from scratch, ours and the paper's."""
  lines = []
  add = lines.append
  add("## Pretraining ablation")
  add("")
  pretrained = {m for r in done_runs if (r["config"].get("pretrain") or {}).get("enabled")
                for m in r["config"]["pretrain"].get("modalities") or ()}
  add(f"The {', '.join(data_lib.MODALITY_LABELS[m] for m in data_lib.MODALITIES if m in pretrained) or 'configured'} backbones (config.pretrain.modalities of "
      "the pretrained runs) each pretrained alone on one training view before the main training "
      "(config.pretrain.enabled), against training from scratch. View-average error (cm), unseen test views. "
      "The paper pretrains only the audio and mmWave backbones (its camera and depth ResNets start from ImageNet).")
  add("")
  add("| model | pretrained | from scratch | change from pretraining | paper pretrained | paper from scratch |")
  add("|---|---|---|---|---|---|")
  for name, scratch in PRETRAINING_PAIRS:
    if name not in pretraining:
      continue
    c, p = pretraining[name], PAPER["pretraining"][name]
    add(f"| {LABELS[name]} | {_fmt((aggs.get(name) or {}).get('average'))} | {_fmt((aggs.get(scratch) or {}).get('average'))} | "
        f"{_pct(c.get('improvement_pct')) + ' better' if c.get('available') else 'n/a'} | {p[0]:.2f} | {p[1]:.2f} |")
  add("")
  for name, _ in PRETRAINING_PAIRS:
    c = pretraining.get(name) or {}
    if c.get("available"):
      paper = PAPER["pretraining"][name]
      add(f"- Verdict, {LABELS[name]}: pretraining {'helps' if c['gap_cm'] > 0 else 'does not help'} "
          f"({c['a_cm']:.2f} cm pretrained, {c['b_cm']:.2f} cm from scratch; the paper: "
          f"{paper[0]:.2f} / {paper[1]:.2f} cm); the from-scratch row has one seed, so the gap is "
          + ("beyond" if c.get("beyond_spread") else "within" if c.get("beyond_spread") is False else "not tested against")
          + " the seed spread.")
  add("")
  return lines


def _training_length_section(training_length: dict) -> list:
  """The main rows against their longer rows (nothing when those runs are absent)."""
  if not training_length:
    return []
  lines = []
  add = lines.append
  add("## Training length")
  add("")
  add("Main rows at the plan's steps against the same model trained longer (pretraining unchanged), over the seeds "
      "both finished. View-average error (cm) on the unseen test views of the checkpoint selected on the "
      "validation views, mean ± std over those seeds; the selected steps in brackets. A model whose selected step "
      "stays early has stopped transferring to new placements. Best val: the lowest validation error of each run "
      "(the 4 val views), the figure on which a choice between the two lengths may be made.")
  add("")
  add("| model | seeds | plan's steps | longer | longer is better by | best val (cm): plan's / longer | "
      "R²: plan's / longer | 1σ / 2σ coverage: plan's; longer |")
  add("|---|---|---|---|---|---|---|---|")
  for name, t in training_length["rows"].items():
    steps = lambda xs: ", ".join(str(x) for x in xs)
    cov = lambda p: f"{_share(t[p + 'coverage_1sigma']['mean'])} / {_share(t[p + 'coverage_2sigma']['mean'])}"
    add(f"| {LABELS[name]} | {len(t['seeds'])} | {_fmt(t['cm'])} (steps {steps(t['best_steps'])} of {t['steps']}) | "
        f"{_fmt(t['long_cm'])} (steps {steps(t['long_best_steps'])} of {t['long_steps']}) | "
        f"{_pct(100.0 * (t['cm']['mean'] - t['long_cm']['mean']) / t['cm']['mean'])} | "
        f"{_fmt(t['val_best_cm'])} / {_fmt(t['long_val_best_cm'])} | {_fmt(t['r2'])} / {_fmt(t['long_r2'])} | "
        f"{cov('')}; {cov('long_')} |")
  if "cln_vs_early_pct" in training_length:
    add("")
    add(f"At 3x the steps CLN is {_pct(training_length['cln_vs_early_pct'])} better than early fusion "
        f"(paper {_pct(_paper_pct('cln', 'early'))}).")
  add("")
  return lines


LEARNED_MIN_VAL_R2 = 0.3  # "Did every model learn": the best checkpoint's validation R^2 must exceed this.


def _learning_section(rows: dict) -> list:
  """Every run's validation R^2 (did it learn to localize, not just to predict a plausible constant?) and its
  validation curve (had it flattened?)."""
  lines = []
  add = lines.append
  add("## Did every model learn?")
  add("")
  add(f"A run has learned when its selected checkpoint's R² on the validation views exceeds {LEARNED_MIN_VAL_R2}: "
      "its predictions then follow the truth, which a model that predicts about the same point everywhere "
      "cannot do, however small its error. The validation curve has flattened when the last 30% of the steps "
      "improved the best validation error by less than 3%. A run marked † selected its checkpoint on frames "
      "of its own trained views (data.select_fraction), not on the validation views; its val R² is theirs.")
  add("")
  add("| run | validations | val R² (selected) | learned | last 30% improved val by | test R² | test view average (cm) |")
  add("|---|---|---|---|---|---|---|")
  for name, e in rows.items():
    for r in e["runs"]:
      curve = r.get("val_curve") or []
      best = min(curve, key=lambda c: c[1]) if curve else None
      r2 = best[2] if best else None
      learned = "n/a" if r2 is None else ("yes" if r2 > LEARNED_MIN_VAL_R2 else "**no**")
      plateau = val_plateau(curve)
      test_r2 = r["splits"]["test"].get("r2")
      improved = "" if plateau is None else f"{plateau['improvement_pct']:.1f}%"
      own = " †" if (r.get("config", {}).get("data") or {}).get("select_fraction") else ""
      add(f"| {r['name']}{own} | {len(curve)} | {'' if r2 is None else f'{r2:.2f}'} | {learned} | {improved} | "
          f"{'' if test_r2 is None else f'{test_r2:.2f}'} | {r['splits']['test']['average']:.2f} |")
  add("")
  return lines


def _findings_section() -> list:
  """Where the findings are: they are prose, kept with the project's documentation, not generated here."""
  return ["## Findings", "",
          "What the reproduction found and what was changed because of it (the image backbones that first learned "
          "nothing, CLN's norm and its slow pose pathway, the speed fixes, what was tried and not adopted), with "
          "the command behind each, is in the repository's `docs/FINDINGS.md`.", ""]


def _motivation_section(motivation: Optional[dict]) -> list:
  """The one-view early- and late-fusion models on their own view and on the unseen ones."""
  return ["## Motivation study: fusion trained on one view", "",
          motivation["table"] if motivation else "Not run.", "",
          f"Paper: {PAPER['motivation']}.", ""]


def _runs_section(rows: dict, out: str) -> list:
  """Every planned run: finished (steps, checkpoint, wall times, workdir) or missing (why)."""
  lines = []
  add = lines.append
  add("## Runs")
  add("")
  add("| run | study | steps | checkpoint step | test view average (cm) | train wall | eval wall | workdir |")
  add("|---|---|---|---|---|---|---|---|")
  for name, e in rows.items():
    for r in e["runs"]:
      add(f"| {r['name']} | {e['row'].study} | {r['steps']} | {r['best_step']} | {r['splits']['test']['average']:.2f} | "
          f"{_fmt_s(r['train_wall_s'] or 0)} | {_fmt_s(r['eval_wall_s'] or 0)} | `{os.path.relpath(r['workdir'], out)}` |")
    for m in e["missing"]:
      add(f"| {m['name']} | {e['row'].study} | {m['status']} | | | | | {m.get('error') or ''} |")
  add("")
  add("Runs resume and skip: rerunning the command trains only what is missing. `bin/reproduce --report_only` "
      "rewrites this file from the finished runs.")
  add("")
  return lines


def _one_view(rows: dict, aggs: dict, name: str) -> Optional[dict]:
  """A motivation row's run on held-out frames of its view and on the unseen test views; None if not run."""
  e = rows.get(name)
  if not e or not e["runs"]:
    return None
  same, new = _agg(e, "heldout"), aggs[name]
  ratio = new["average"]["mean"] / same["average"]["mean"] if same["average"]["mean"] else None
  return {"row": e, "same": same, "new": new, "ratio": ratio, "comparison": compare(same, new)}


def _degrade_verdict(c: dict) -> str:
  if c["beyond_spread"] is None:
    return ("degrades on the new views" if c["gap_cm"] > 0 else "does not degrade") + \
        " (one seed: the seed spread is unknown)"
  if c["beyond_spread"] and c["gap_cm"] > 0:
    return "degrades on the new views by more than the seed spread"
  return "does not degrade on the new views by more than the seed spread"


def _motivation(rows: dict, aggs: dict) -> Optional[dict]:
  """The one-view early- and late-fusion models on held-out frames of their view and on the unseen test views,
  beside the same models trained on every train view; None when neither row has a run. The top-level figures
  (same_view, new_views, ratio, comparison: the claim's) are early fusion's; late fusion's are under "late"."""
  found = {name: _one_view(rows, aggs, f"{name}-1view") for name in ("early", "late")}
  found = {name: v for name, v in found.items() if v is not None}
  if not found:
    return None
  base = next(iter(found.values()))
  cfg = base["row"]["runs"][0]["config"].get("data", {})
  one = ("; every train recording at its placement, data.sim_one_train_placement"  # simulate.sample_views
         if cfg.get("sim_one_train_placement") else "")
  trained = ", ".join(base["same"]["views"]) + f" (data.train_views={tuple(cfg.get('train_views') or ())}{one})"
  sentences = []
  for name, v in found.items():
    steps = sorted({r["steps"] for r in v["row"]["runs"] if r.get("steps")})
    label = LABELS.get(name, name) + (f", {'/'.join(map(str, steps))} steps" if steps else "")
    all_views = aggs.get(name)
    sentences.append(
        f"{label}, trained on train view(s) {trained} only: {v['same']['average']['mean']:.2f} cm on held-out "
        f"frames of that view, {v['new']['average']['mean']:.2f} cm on the unseen test views ({v['ratio']:.1f}x); "
        f"it {_degrade_verdict(v['comparison'])}" +
        (f"; trained on all train views: {all_views['average']['mean']:.2f} cm on the unseen views"
         if all_views else ""))
  text = ("**Motivation study:** " + ". ".join(sentences) + ". Paper: > 100 cm on a new placement for early and "
          "late fusion, against 12.91 cm (early) and 20.98 cm (late) same-view.")
  tviews = list(base["new"]["views"])
  train_pct, select_pct = (100 * float(cfg.get(k, d)) for k, d in (("train_fraction", 1), ("select_fraction", 0)))
  block_s = float(cfg.get("holdout_block_s", 0))
  held_pct = 100 - train_pct - select_pct
  if block_s:  # subsets.train_view_parts: the cuts apply to the view's blocks in a random order
    parts = (f"{train_pct:.0f}% of its {block_s:g} s blocks, drawn at random (pretraining too); ",
             f"its checkpoint selected on {select_pct:.0f}% of them", f"the other {held_pct:.0f}%")
  else:
    parts = (f"the first {train_pct:.0f}% of its frames (pretraining too); ",
             f"its checkpoint selected on the next {select_pct:.0f}%", f"the last {held_pct:.0f}%")
  late = found.get("late")
  headline = late["new"].get("headline") if late else None
  table = [f"Trained on train view(s) {trained}: {parts[0]}"
           + (f"{parts[1]} (never on the unseen validation views"
              + ("; late fusion's observers are weighted on the same frames" if late else "")
              + f"); held out: {parts[2]}. " if select_pct else "its checkpoint selected on the validation views. ")
           + f"Mean error (cm), mean ± std over {base['new']['seeds']} seed(s)"
           + (f"; late fusion by its {headline} estimate." if headline else "."),
           "", "| model | held-out frames of the trained view | " + " | ".join(tviews) + " | unseen test views average |",
           "|---|---|" + "---|" * (len(tviews) + 1)]
  for name, v in found.items():
    table.append(f"| {name} fusion, one view | {_fmt(v['same']['average'])} | " +
                 " | ".join(_fmt(v["new"]["views"].get(t)) for t in tviews) + f" | **{_fmt(v['new']['average'])}** |")
    all_views = aggs.get(name)
    if all_views:
      table.append(f"| {name} fusion, all train views | — | " +
                   " | ".join(_fmt(all_views["views"].get(t)) for t in tviews) + f" | **{_fmt(all_views['average'])}** |")
  out = {"text": text, "table": "\n".join(table)}
  for name, v in found.items():
    figures = {"same_view": v["same"]["average"], "new_views": v["new"]["average"], "ratio": v["ratio"],
               "comparison": v["comparison"]}
    if name == "early":
      out.update(figures)
    else:
      out[name] = figures
  return out
