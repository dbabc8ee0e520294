"""The paper's experiments on the synthetic benchmark, and REPORT.md: `bin/reproduce --size=cpu --seeds=3 --out=results/`.

Stages:
  1. plan (plan.py): `PLAN` lists every run: variant config, config overrides, which study it belongs to, seeds,
     the splits it is evaluated on; `STEPS` the training / pretraining steps per size and mode. `--quick`
     is 1 seed and the `quick` steps; `--steps` / `--pretrain_steps` override the table. `--studies` adds
     the beyond-the-paper studies (`STUDIES`): the placements rows (`STUDY_ROWS`) and, per main-row run of
     seed 0, further bin/evaluate passes with pose noise or a node dropped (`study_evals`);
  2. data: the size's default synthetic dataset is simulated and cached once, before any run;
  3. runs (runner.py): each run (variant, seed) lives in `OUT/runs/<name>-seed<k>/` and is two child processes,
     `bin/train` (its results.json) and `bin/evaluate` per split (`eval-<split>/report.json`, predictions.csv,
     summary.json), with logs in the workdir. A run whose results.json is complete (a test result, at least
     the planned steps) is not trained again; an interrupted one is resumed by bin/train from its newest
     checkpoint; an evaluation is redone only when older than results.json. A failing child marks that run
     failed (its last error line is reported) and the others go on. `--jobs=N` runs N at once, each child
     then single-threaded in XLA. All children share a persistent XLA compilation cache
     (`JAX_COMPILATION_CACHE_DIR`, default `OUT/.xla-cache`), so seeds of one variant reuse compiled programs;
  4. report (report.py; the --studies sections and figures in studies.py): `OUT/REPORT.md`, `OUT/report.json`,
     `OUT/cdf.png`, `OUT/table1.png`, computed only
     from the run outputs (`--report_only` regenerates them without training) and the paper's numbers in
     `report.PAPER`.

Definitions used in the report: a run's error is its headline estimator's mean Euclidean ground-plane error
(bin/evaluate: per-frame Gaussian, Kalman filter for late fusion); the view average is the mean of the per-view
means; seeds combine as mean and sample std (ddof 1). "A beats B by more than the seed spread" means
mean_B - mean_A > std_A + std_B (their mean +- std intervals do not overlap); with one seed this cannot be told.
"""
from __future__ import annotations

import datetime
import json
import os
import time
from typing import Optional, Sequence

from flexloc_jax.lab.reproduce.plan import (DEFAULT_PLACEMENT, FULL_SEEDS, PLAN, ROOT, SIZES,
                                            SAME_VIEW_BLOCK_S, SLOW_STEPS_SCALE, STEPS, PlanRow, Run, dataset_root,
                                            make_plan)
from flexloc_jax.lab.reproduce.report import (LABELS, PAPER, PAPER_SOURCE, _paper_pct, _verdict, collect, compare,
                                              mean_std, write_report)
from flexloc_jax.lab.reproduce.runner import (LOG_NAME, SERIAL_XLA_FLAGS, STOP, _child, _fmt_s, child_env, execute,
                                              git_commit, log, run_all, run_finished)

__all__ = ["DEFAULT_PLACEMENT", "dataset_root", "FULL_SEEDS", "PLAN", "ROOT", "SAME_VIEW_BLOCK_S", "SIZES", "SLOW_STEPS_SCALE", "STEPS", "PlanRow", "Run", "make_plan",
           "LABELS", "PAPER", "PAPER_SOURCE", "_paper_pct", "_verdict", "collect", "compare", "mean_std",
           "write_report", "LOG_NAME", "SERIAL_XLA_FLAGS", "STOP", "_child", "child_env", "execute", "git_commit",
           "run_all", "run_finished", "reproduce"]


def reproduce(out: str, size: str = "cpu", seeds: Optional[int] = None, quick: bool = False,
              steps: Optional[int] = None, pretrain_steps: Optional[int] = None, variants: Sequence[str] = (),
              jobs: int = 1, report_only: bool = False, data_root: Optional[str] = None,
              command: Optional[str] = None, steps_study: bool = False, studies: bool = False,
              placement: str = DEFAULT_PLACEMENT) -> dict:
  """Runs what is missing of the plan (unless `report_only`) and writes the report; returns its summary.
  `studies`: also the beyond-the-paper studies (plan.STUDIES: their rows and the main rows' study evaluations).
  `placement`: the simulated benchmark's node placement; another than the default gets its own dataset root
  (data/synthetic-<size>-<placement> unless `data_root`), since a root holds one placement."""
  t0 = time.time()
  out = os.path.abspath(out)
  seeds = (1 if quick else FULL_SEEDS) if seeds is None else seeds
  if jobs < 1:
    raise ValueError(f"--jobs={jobs}: expected >= 1")
  data_root = dataset_root(size, placement, data_root)
  plan_args = dict(variants=variants, data_root=data_root, placement=placement)
  runs = make_plan(out, size, seeds, quick, steps, pretrain_steps, steps_study=steps_study, studies=studies,
                   **plan_args)
  # The report also covers the opt-in rows that an earlier --steps_study or --studies invocation finished.
  planned = {r.name for r in runs}
  report_runs = runs + [r for r in make_plan(out, size, seeds, quick, steps, pretrain_steps, steps_study=True,
                                             studies=True, **plan_args)
                        if r.row.opt_in and r.name not in planned and run_finished(r)]
  os.makedirs(out, exist_ok=True)
  outcome = {"runs": {}, "data_wall_s": 0.0}
  if not report_only:
    outcome = run_all(runs, out, jobs, size, data_root, placement)
  failed = sorted(n for n, r in outcome["runs"].items() if r.get("status") not in ("done", "interrupted", "not run"))
  interrupted = outcome.get("interrupted")
  executed = sorted(n for n, r in outcome["runs"].items() if not r.get("skipped"))
  entry = {"command": command or "bin/reproduce", "started": datetime.datetime.fromtimestamp(t0).isoformat(timespec="seconds"),
           "wall_s": time.time() - t0, "data_wall_s": outcome["data_wall_s"], "report_only": report_only,
           "executed": executed, "failed": failed, "interrupted": interrupted, "commit": git_commit()["commit"]}
  if not report_only:
    with open(os.path.join(out, LOG_NAME), "a") as fh:
      fh.write(json.dumps(entry) + "\n")
  doc = write_report(out, report_runs, size, outcome["runs"], studies)
  log(f"reproduce: report {os.path.join(out, 'REPORT.md')} ({len(doc['runs'])} of {len(report_runs)} runs finished"
      f"{', failed: ' + ', '.join(failed) if failed else ''}); wall {_fmt_s(time.time() - t0)}")
  if interrupted:
    log(f"interrupted: {interrupted} received: the running runs saved their checkpoints; rerun the same command to "
        f"resume")
  return {"executed": executed, "failed": failed, "interrupted": interrupted,
          "report": os.path.join(out, "REPORT.md"), "doc": doc}
