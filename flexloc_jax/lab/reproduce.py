"""The paper's experiments on the synthetic benchmark, and REPORT.md: `bin/reproduce --size=cpu --seeds=3 --out=results/`.

Stages:
  1. plan: `PLAN` (below) lists every run: variant config, config overrides, which study it belongs to, seeds,
     the splits it is evaluated on; `STEPS` the training / pretraining steps per size and mode. `--quick`
     is 1 seed and the `quick` steps; `--steps` / `--pretrain_steps` override the table;
  2. data: the size's default synthetic dataset is simulated and cached once, before any run;
  3. runs: each run (variant, seed) lives in `OUT/runs/<name>-seed<k>/` and is two child processes,
     `bin/train` (its results.json) and `bin/evaluate` per split (`eval-<split>/report.json`, predictions.csv,
     summary.json), with logs in the workdir. A run whose results.json is complete (a test result, at least
     the planned steps) is not trained again; an interrupted one is resumed by bin/train from its newest
     checkpoint; an evaluation is redone only when older than results.json. A failing child marks that run
     failed (its last error line is reported) and the others go on. `--jobs=N` runs N at once, each child
     then single-threaded in XLA. All children share a persistent XLA compilation cache
     (`JAX_COMPILATION_CACHE_DIR`, default `OUT/.xla-cache`), so seeds of one variant reuse compiled programs;
  4. report: `OUT/REPORT.md`, `OUT/report.json`, `OUT/cdf.png`, `OUT/table1.png`, computed only from the run
     outputs (`--report_only` regenerates them without training) and the paper's numbers in `PAPER` below.

Definitions used in the report: a run's error is its headline estimator's mean Euclidean ground-plane error
(bin/evaluate: per-frame Gaussian, Kalman filter for late fusion); the view average is the mean of the per-view
means; seeds combine as mean and sample std (ddof 1). "A beats B by more than the seed spread" means
mean_B - mean_A > std_A + std_B (their mean +- std intervals do not overlap); with one seed this cannot be told.
"""
from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import datetime
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from typing import Optional, Sequence

import numpy as np

from flexloc_jax import data as data_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZES = ("tiny", "cpu", "paper")
SERIAL_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def log(msg: str) -> None:
  print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------ paper numbers

# From ../shared/PAPER_RESULTS.md (the FlexLoc paper, IROS 2024; text in ../shared/paper/flexloc.tex): cm,
# mean Euclidean ground-plane error on the 5 unseen test viewpoints, mean (std) over 3 seeds.
PAPER_SOURCE = "FlexLoc (IROS 2024), as transcribed in shared/PAPER_RESULTS.md"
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

LABELS = {
    "condconv": "FlexLoc (CondConv)", "cln": "FlexLoc-light (CLN)", "both": "CondConv + CLN",
    "early": "Early fusion (no pose)", "late": "Late fusion (pose transform + Kalman)",
    "pose_token": "Pose token", "cross_attention": "Cross-attention pose fusion",
}


# ------------------------------------------------------------------------------------------ 1. plan


@dataclasses.dataclass(frozen=True)
class PlanRow:
  """One experiment: run `name` for each of its seeds."""
  name: str                      # run name: workdirs OUT/runs/<name>-seed<k>
  config: str                    # config file under configs/
  study: str                     # main (Table I, CDF, overhead) | dropout | pretrain | motivation | steps
  overrides: tuple = ()          # ((config key, value), ...) beyond the size's defaults
  seeds: str = "all"             # "all": the --seeds seeds; "one": seed 0 only
  splits: tuple = ("test",)      # bin/evaluate splits ("heldout": the train frames the run held out)
  subsets: bool = False          # bin/evaluate also evaluates each modality subset (the dropout ablation's rows)
  select_last: bool = False      # validate only at the last step: the final checkpoint, no model selection
  steps_factor: int = 1          # train this many times the plan's steps (pretraining unchanged); --quick
                                 # leaves such rows out (at the quick steps they would repeat another row)
  opt_in: bool = False           # run only with --steps_study (or when named in --variants); the report
                                 # still includes its finished runs


PLAN = (
    # Table I, the CDF and the overhead table: every variant with the paper's training recipe.
    PlanRow("early", "early", "main"),
    PlanRow("condconv", "condconv", "main", subsets=True),
    PlanRow("cln", "cln", "main"),
    PlanRow("late", "late", "main"),
    PlanRow("both", "both", "main"),
    PlanRow("pose_token", "pose_token", "main"),
    PlanRow("cross_attention", "cross_attention", "main"),
    # Modality dropout: condconv (keep prob 0.5 in "condconv") against keep prob 1.0 (no dropout).
    PlanRow("condconv-nodropout", "condconv", "dropout", (("train.modality_keep_prob", 1.0),), seeds="one",
            subsets=True),
    # Backbone pretraining: condconv and cln (pretrained in "condconv", "cln") from scratch.
    PlanRow("condconv-nopretrain", "condconv", "pretrain", (("pretrain.enabled", False),), seeds="one"),
    PlanRow("cln-nopretrain", "cln", "pretrain", (("pretrain.enabled", False),), seeds="one"),
    # Motivation: early fusion on the first 80% of train view 0's frames (pretraining too), tested on the held-out
    # 20% of that view and on the unseen test views; no model selection on the (unseen) validation views.
    PlanRow("early-1view", "early", "motivation", (("data.train_views", (0,)), ("data.train_fraction", 0.8)),
            seeds="one", splits=("test", "heldout"), select_last=True),
    # Training length: early fusion and CLN at 3x the steps. At the plan's steps CLN had not separated from
    # early fusion; is it undertrained (CLN's pose pathway, two scalars per norm, learns slowly)?
    # Opt-in (--steps_study): ~9 min a run on 2 cores (the two together 9m40s at --jobs=2, 2026-12-17).
    PlanRow("early-3x", "early", "steps", seeds="one", steps_factor=3, opt_in=True),
    PlanRow("cln-3x", "cln", "steps", seeds="one", steps_factor=3, opt_in=True),
)
MOTIVATION_TRAIN_FRACTION = 0.8

# (train.num_steps, pretrain.steps per backbone) per size and mode. cpu full: the 25 runs within 90 minutes on
# 2 cores (--jobs=2, ~7 minutes a run); every model has left the initial plateau by ~350 steps. quick: a smoke
# run of the whole plan within 15 minutes (too short for the models to learn).
STEPS = {
    "tiny": {"full": (20, 4), "quick": (4, 2)},
    "cpu": {"full": (500, 200), "quick": (60, 20)},
    "paper": {"full": (100_000, 3000), "quick": (2000, 100)},
}
FULL_SEEDS = 3


@dataclasses.dataclass
class Run:
  row: PlanRow
  seed: int
  workdir: str
  size: str
  steps: int
  pretrain_steps: int
  data_root: Optional[str] = None

  @property
  def name(self) -> str:
    return f"{self.row.name}-seed{self.seed}"

  def overrides(self) -> dict:
    """Config overrides (key -> value) of this run, train.num_steps included."""
    out = {"seed": self.seed, "train.num_steps": self.steps, "pretrain.steps": self.pretrain_steps}
    if self.data_root:
      out["data.root"] = self.data_root
    # Every run of the reproduction shares one pretraining cache (files keyed by what they depend on, so the
    # variants of one seed pretrain each backbone once; train.pretrain_backbones).
    out["pretrain.cache_dir"] = os.path.join(os.path.dirname(os.path.dirname(self.workdir)), "pretrain-cache")
    out.update(dict(self.row.overrides))
    if self.row.select_last:
      out["train.eval_every"] = self.steps
    return out

  def train_command(self) -> list:
    args = [sys.executable, os.path.join(ROOT, "bin", "train"),
            f"--config={os.path.join(ROOT, 'configs', self.row.config + '.py')}:{self.size}",
            f"--workdir={self.workdir}"]
    return args + [f"--config.{k}={_flag_value(v)}" for k, v in self.overrides().items()]

  def eval_dir(self, split: str) -> str:
    return os.path.join(self.workdir, f"eval-{split}")

  def eval_command(self, split: str) -> list:
    return ([sys.executable, os.path.join(ROOT, "bin", "evaluate"), f"--workdir={self.workdir}",
             f"--out={self.eval_dir(split)}", f"--split={split}"]
            + ([] if self.row.subsets else ["--nosubsets"]) + ([] if self.has_summary(split) else ["--nosummary"]))

  def has_summary(self, split: str) -> bool:
    """Params and MACs depend on the variant's config alone: the overhead table needs them once per main row,
    from its first seed's test evaluation (two compilations, ~10 s a run on one core, saved elsewhere)."""
    return split == "test" and self.row.study == "main" and self.seed == 0


def _flag_value(v) -> str:
  return v if isinstance(v, str) else repr(v)


def make_plan(out: str, size: str, seeds: int, quick: bool, steps: Optional[int] = None,
              pretrain_steps: Optional[int] = None, variants: Sequence[str] = (),
              data_root: Optional[str] = None, steps_study: bool = False) -> list:
  """The runs of `PLAN` (restricted to the row names in `variants`, when given) for `seeds` seeds. Opt-in
  rows are included with `steps_study` or when `variants` names them."""
  if size not in SIZES:
    raise ValueError(f"--size={size}: expected one of {', '.join(SIZES)}")
  if seeds < 1:
    raise ValueError(f"--seeds={seeds}: expected >= 1")
  names = [r.name for r in PLAN]
  unknown = [v for v in variants if v not in names]
  if unknown:
    raise ValueError(f"--variants: unknown {', '.join(unknown)}; the plan has {', '.join(names)}")
  default_steps, default_pre = STEPS[size]["quick" if quick else "full"]
  steps = default_steps if steps is None else steps
  pretrain_steps = default_pre if pretrain_steps is None else pretrain_steps
  if steps < 1 or pretrain_steps < 1:
    raise ValueError(f"--steps={steps} / --pretrain_steps={pretrain_steps}: expected >= 1")
  runs = []
  for row in PLAN:
    if (variants and row.name not in variants) or (quick and row.steps_factor != 1):
      continue
    if row.opt_in and not steps_study and row.name not in variants:
      continue
    for seed in (range(seeds) if row.seeds == "all" else (0,)):
      runs.append(Run(row, seed, os.path.join(out, "runs", f"{row.name}-seed{seed}"), size, steps * row.steps_factor,
                      pretrain_steps, data_root))
  # Seed-major: every experiment's first seed runs before any second seed, so an interrupted reproduction
  # already has one seed of everything (its report says which runs are missing).
  return sorted(runs, key=lambda r: r.seed)


# ------------------------------------------------------------------------------------------ 2-3. runs


def child_env(out: str, jobs: int) -> dict:
  """Environment of the child processes: shared compilation cache; single-threaded XLA when jobs > 1."""
  env = dict(os.environ)
  env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(out, ".xla-cache"))  # the test suite sets its own
  env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
  env.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
  if jobs > 1:  # one core per child: serial XLA and one host device (bin/train would otherwise take one per core)
    env["XLA_FLAGS"] = " ".join(x for x in (env.get("XLA_FLAGS", ""), SERIAL_XLA_FLAGS,
                                            "--xla_force_host_platform_device_count=1") if x)
  env["PYTHONPATH"] = os.pathsep.join(x for x in (ROOT, env.get("PYTHONPATH", "")) if x)
  return env


def _read_json(path: str):
  try:
    with open(path) as fh:
      return json.load(fh)
  except (OSError, ValueError):
    return None


def _write_json(path: str, obj) -> None:
  tmp = f"{path}.tmp-{os.getpid()}-{threading.get_ident()}"
  with open(tmp, "w") as fh:
    json.dump(obj, fh, indent=2, default=str)
  os.replace(tmp, path)


def train_finished(run: Run) -> bool:
  """results.json present, with a test result, after at least the planned steps."""
  r = _read_json(os.path.join(run.workdir, "results.json"))
  return bool(r) and "test" in r and int(r.get("steps", -1)) >= run.steps


def eval_finished(run: Run, split: str) -> bool:
  """eval-<split>/report.json present and made from the run's final best checkpoint: its evaluated step is
  results.json's best_step (file times decide only for records without those fields; a git checkout does not
  keep file times, and results/runs' small outputs are committed)."""
  report = os.path.join(run.eval_dir(split), "report.json")
  results = os.path.join(run.workdir, "results.json")
  doc, res = _read_json(report), _read_json(results)
  if not (doc and res):
    return False
  try:
    evaluated = doc["runs"][0]
    if evaluated.get("checkpoint") == "best" and res.get("best_step") is not None:
      return int(evaluated["step"]) == int(res["best_step"])
  except (KeyError, IndexError, TypeError, ValueError):
    pass
  return os.path.getmtime(report) >= os.path.getmtime(results)


def run_finished(run: Run) -> bool:
  return train_finished(run) and all(eval_finished(run, s) for s in run.row.splits)


def _identity(run: Run) -> dict:
  """What a workdir must have been started with to be resumed (steps may grow)."""
  o = {k: v for k, v in run.overrides().items() if k not in ("train.num_steps", "train.eval_every", "data.root",
                                                                    "pretrain.cache_dir")}
  return {"config": f"configs/{run.row.config}.py:{run.size}", "overrides": json.loads(json.dumps(o))}


def git_commit() -> dict:
  """{'commit': HEAD, 'dirty': tracked files with uncommitted changes} of the repository (or unknown)."""
  try:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split("\n")
    return {"commit": head, "dirty": sorted(line[3:] for line in dirty if line.strip())}
  except (OSError, subprocess.CalledProcessError):
    return {"commit": "unknown", "dirty": []}


def _last_error(log_path: str) -> str:
  """The child's `error: ...` line, else its last non-empty line."""
  try:
    with open(log_path, errors="replace") as fh:
      lines = [line.strip() for line in fh if line.strip()]
  except OSError:
    return "no log"
  errors = [line for line in lines if line.startswith("error:")]
  return (errors or lines or ["no output"])[-1][:300]


class _Stop:
  """A SIGTERM/SIGINT to bin/reproduce: it is forwarded to the running children (bin/train saves a checkpoint
  and exits 0, bin/evaluate stops), no new run starts, and the invocation is still logged and reported."""

  def __init__(self):
    self.signal = None  # name of the signal received, or None
    self.children = set()
    self.lock = threading.Lock()

  def handle(self, signum, frame) -> None:
    name = signal.Signals(signum).name
    with self.lock:
      first = self.signal is None
      self.signal = self.signal or name
      children = list(self.children)
    if first:
      log(f"reproduce: {name} received; stopping the {len(children)} running child(ren) (they save a checkpoint), "
          f"starting no new run; a second signal stops them at once")
    for proc in children:
      try:
        proc.send_signal(signum)
      except OSError:
        pass


STOP = _Stop()


def _child(cmd: list, log_path: str, env: dict) -> tuple[int, float]:
  """Runs `cmd` with stdout+stderr appended to `log_path`; (exit status, wall seconds). A child started after
  a stop request is not started (exit status None)."""
  t0 = time.time()
  with open(log_path, "a") as fh:
    with STOP.lock:
      if STOP.signal:
        return None, 0.0
      fh.write(f"\n$ {shlex.join(cmd)}  # {datetime.datetime.now().isoformat(timespec='seconds')}\n")
      fh.flush()
      proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
      STOP.children.add(proc)
    try:
      rc = proc.wait()
    finally:
      with STOP.lock:
        STOP.children.discard(proc)
  return rc, time.time() - t0


def _interrupted(rec: dict, path: str, what: str) -> dict:
  rec.update(status="interrupted", error=f"{what} stopped by {STOP.signal}; rerun the same command to resume")
  _write_json(path, rec)
  return rec | {"skipped": False}


def execute(run: Run, env: dict) -> dict:
  """Trains (or resumes) and evaluates one run; returns and stores its record (OUT/runs/<name>/reproduce.json)."""
  os.makedirs(run.workdir, exist_ok=True)
  path = os.path.join(run.workdir, "reproduce.json")
  rec = _read_json(path) or {}
  ident = _identity(run)
  if rec.get("identity") not in (None, ident):
    return {"status": "failed", "error": f"{run.workdir} holds a different run ({rec['identity']}); delete it or "
                                         f"use another --out", "skipped": False}
  rec.update(identity=ident, name=run.name, variant=run.row.name, seed=run.seed, study=run.row.study)
  rec.setdefault("train_wall_s", 0.0)
  rec.setdefault("eval_wall_s", 0.0)
  ran = False
  if not train_finished(run):
    ran = True
    cmd = run.train_command()
    rec.update(train_command=shlex.join(cmd), commit=git_commit())
    _write_json(path, rec | {"status": "training"})
    rc, wall = _child(cmd, os.path.join(run.workdir, "train.log"), env)
    rec["train_wall_s"] += wall
    if STOP.signal and not train_finished(run):
      return _interrupted(rec, path, "bin/train")
    if rc != 0 or not train_finished(run):
      rec.update(status="failed", error=f"bin/train exit {rc}: {_last_error(os.path.join(run.workdir, 'train.log'))}")
      _write_json(path, rec)
      return rec | {"skipped": False}
  for split in run.row.splits:
    if eval_finished(run, split):
      continue
    ran = True
    cmd = run.eval_command(split)
    rec.setdefault("eval_commands", {})[split] = shlex.join(cmd)
    rc, wall = _child(cmd, os.path.join(run.workdir, f"evaluate-{split}.log"), env)
    rec["eval_wall_s"] += wall
    if STOP.signal and not eval_finished(run, split):
      return _interrupted(rec, path, f"bin/evaluate --split={split}")
    if rc != 0 or not eval_finished(run, split):
      rec.update(status="failed", error=f"bin/evaluate --split={split} exit {rc}: "
                                        f"{_last_error(os.path.join(run.workdir, f'evaluate-{split}.log'))}")
      _write_json(path, rec)
      return rec | {"skipped": False}
  rec.update(status="done", error=None)
  rec.setdefault("finished_at", time.time())
  if ran:
    rec["finished_at"] = time.time()
  _write_json(path, rec)
  return rec | {"skipped": not ran}


def prepare_data(size: str, data_root: Optional[str], env: dict) -> float:
  """Simulates (if absent) and caches the size's default dataset in a child process; its wall seconds."""
  code = ("import sys; from flexloc_jax import config, train; c = config.get_config('none', sys.argv[1]); "
          "c.data.root = sys.argv[2] or c.data.root; train.open_splits(c, train.resolve_data_root(c))")
  t0 = time.time()
  proc = subprocess.run([sys.executable, "-c", code, size, data_root or ""], cwd=ROOT, env=env,
                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  if proc.returncode != 0:
    tail = [line for line in proc.stdout.splitlines() if line.strip()][-1:] or ["no output"]
    raise RuntimeError(f"data preparation failed: {tail[0]}")
  return time.time() - t0


def _fmt_s(seconds: float) -> str:
  seconds = max(0, int(round(seconds)))
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def run_all(runs: Sequence[Run], out: str, jobs: int = 1, size: str = "cpu", data_root: Optional[str] = None) -> dict:
  """Executes the runs not yet finished, `jobs` at a time, printing progress; {run name: record}."""
  env = child_env(out, jobs)
  STOP.signal = None
  todo = [r for r in runs if not run_finished(r)]
  results = {r.name: (_read_json(os.path.join(r.workdir, "reproduce.json")) or {}) | {"skipped": True}
             for r in runs if r not in todo}
  for name in results:
    log(f"reproduce: {name}: finished earlier, skipped")
  if not todo:
    return {"runs": results, "data_wall_s": 0.0}
  log(f"reproduce: {len(todo)} of {len(runs)} runs to do, {jobs} at a time; data first")
  data_wall = prepare_data(size, data_root, env)
  log(f"reproduce: data ready ({_fmt_s(data_wall)})")
  t0 = time.time()
  lock = threading.Lock()
  done = [0]

  def one(i_run):
    i, run = i_run
    if STOP.signal:
      return run.name, {"status": "not run", "skipped": True}
    with lock:
      log(f"reproduce: [{i + 1}/{len(todo)}] {run.name}: start ({shlex.join(run.train_command()[2:])}), "
          f"elapsed {_fmt_s(time.time() - t0)}")
    try:
      rec = execute(run, env)
    except Exception as e:  # a bug here must not stop the other runs
      rec = {"status": "failed", "error": f"{type(e).__name__}: {e}", "skipped": False}
    with lock:
      done[0] += 1
      elapsed = time.time() - t0
      eta = elapsed / done[0] * (len(todo) - done[0])
      what = {"done": "done", "interrupted": f"interrupted: {rec.get('error')}"}.get(rec["status"],
                                                                                    f"FAILED: {rec.get('error')}")
      log(f"reproduce: [{done[0]}/{len(todo)} finished] {run.name}: {what} (train {_fmt_s(rec.get('train_wall_s', 0))}, "
          f"eval {_fmt_s(rec.get('eval_wall_s', 0))}); elapsed {_fmt_s(elapsed)}, ETA {_fmt_s(eta)}")
    return run.name, rec

  main_thread = threading.current_thread() is threading.main_thread()
  previous = {sig: signal.signal(sig, STOP.handle) for sig in (signal.SIGTERM, signal.SIGINT)} if main_thread else {}
  try:
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
      for name, rec in pool.map(one, enumerate(todo)):
        results[name] = rec
  finally:
    for sig, handler in previous.items():
      signal.signal(sig, handler)
  return {"runs": results, "data_wall_s": data_wall, "interrupted": STOP.signal}


# ------------------------------------------------------------------------------------------ 4. report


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
      }
      if split == "test":
        r["summary"] = _read_json(os.path.join(run.eval_dir(split), "summary.json"))
        r["errors"] = _read_errors(os.path.join(run.eval_dir(split), "predictions.csv"), headline)
        r["spread"] = _read_spread(os.path.join(run.eval_dir(split), "predictions.csv"), headline)
    r["train_dist_end"] = _train_dist_end(os.path.join(run.workdir, "metrics.jsonl"))
    entry["runs"].append(r)
  return rows


def _read_spread(path: str, estimator: str) -> dict:
  """RMS distance of the predictions (and of the ground truth) from their own mean over the test frames, cm:
  a model that ignores its inputs predicts nearly the same point everywhere (spread ~0)."""
  with open(path, newline="") as fh:
    rows = [r for r in csv.DictReader(fh) if r["estimator"] == estimator]
  pred = np.asarray([[float(r["pred_x_cm"]), float(r["pred_z_cm"])] for r in rows])
  gt = np.asarray([[float(r["gt_x_cm"]), float(r["gt_z_cm"])] for r in rows])
  rms = lambda a: float(np.sqrt(np.mean(np.sum((a - a.mean(0)) ** 2, -1)))) if len(a) else float("nan")
  return {"pred_cm": rms(pred), "gt_cm": rms(gt)}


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
  return {"views": {v: mean_std([r["views"].get(v) for r in rs]) for v in views},
          "average": mean_std([r["average"] for r in rs]), "p90": mean_std([r["p90"] for r in rs]),
          "subsets": {s: mean_std([r["subsets"].get(s) for r in rs]) for s in rs[0]["subsets"]},
          "headline": rs[0]["headline"], "seeds": len(rs)}


def _training_length(rows: dict) -> dict:
  """Seed 0 of `early`/`cln` against their 3x-steps rows: {rows: {name: test cm, steps, best steps}} ({} when
  none has both)."""
  out = {}
  for name in ("early", "cln"):
    short = [r for r in (rows.get(name) or {}).get("runs", []) if r["seed"] == 0]
    long = (rows.get(f"{name}-3x") or {}).get("runs", [])
    if short and long:
      a, b = short[0], long[0]
      out[name] = {"cm": a["splits"]["test"]["average"], "steps": a["steps"], "best_step": a["best_step"],
                   "long_cm": b["splits"]["test"]["average"], "long_steps": b["steps"],
                   "long_best_step": b["best_step"]}
  if not out:
    return {}
  doc = {"rows": out}
  if len(out) == 2:
    doc["cln_vs_early_pct"] = 100.0 * (out["early"]["long_cm"] - out["cln"]["long_cm"]) / out["early"]["long_cm"]
  return doc


def compare(a: dict, b: dict) -> dict:
  """A against B (view averages, mean +- std over seeds): improvement in % of B; is the gap, better or worse,
  beyond the seed spread?"""
  if not a or not b or a["average"]["mean"] is None or b["average"]["mean"] is None:
    return {"available": False}
  ma, mb = a["average"]["mean"], b["average"]["mean"]
  sa, sb = a["average"]["std"], b["average"]["std"]
  spread = None if sa is None or sb is None else sa + sb
  return {"available": True, "a_cm": ma, "b_cm": mb, "improvement_pct": 100.0 * (mb - ma) / mb,
          "gap_cm": mb - ma, "spread_cm": spread,
          "beyond_spread": None if spread is None else bool(abs(mb - ma) > spread)}  # either direction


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
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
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
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


LOG_NAME = "reproduce-log.jsonl"  # one JSON line per invocation, in OUT


def _invocations(out: str) -> list:
  try:
    with open(os.path.join(out, LOG_NAME)) as fh:
      return [json.loads(line) for line in fh if line.strip()]
  except (OSError, ValueError):
    return []


# What the reproduction found and what was changed because of it (issue 6). No numbers here: those above are
# computed from the runs; the measurements behind each change are named where they can be rerun.
FINDINGS = """## What we found and changed

- **First attempt (cpu ViT image backbones, committed REPORT.md at 84ffe5a):** early fusion, CLN and the pose
  token never left the initial plateau, and CondConv's camera-only and depth-only errors equalled a constant
  prediction: the image backbones had learned nothing, so CondConv won only through the pretrained radar
  backbone plus the pose. That compared undertrained baselines, not conditioning.
- **Cause: the cpu-size image backbone, not the simulator.** The camera frames do locate the car: on one train
  view, a quadratic fit of the red pixels' centroid gives the car's position to a few cm. But the 16x16-patch
  ViT (cls token) and a plain MLP on the pixels stayed at the constant prediction for 300 steps even on that one
  view, while a small strided CNN whose final map is flattened (so it keeps where the car is in the image)
  fitted it within 200 steps. The cpu size now uses that CNN (`model.image_backbone=cnn`, `SmallCNN`).
- **Image backbones are pretrained at cpu size.** The paper starts its camera/depth ResNets from ImageNet
  weights, which this offline project cannot download; at cpu size the camera and depth backbones are instead
  pretrained alone on one training view, exactly as the radar and audio backbones are (`pretrain.modalities`),
  the same for every variant. The pretraining ablation removes all four.
- **Speed fix that made the budget possible:** XLA's CPU backend runs its own convolution's backward inside
  `lax.cond` 15-20x slower than outside it, so dropped modalities' encoders are skipped only where that does not
  apply (`model.skip_dropped_convs`, README Performance): at cpu size the SmallCNN's convolutions are matmuls
  (`model.cnn_conv=patches`) and its dropped camera and depth encoders are skipped (the paper-size ResNets are
  skipped too since their default convolutions became Winograd + matmuls, `model.resnet_conv=winograd`).
- **Evaluation bug found by the second attempt:** a cpu CLN model has no BatchNorm anywhere (its SmallCNN norms
  are conditional, the ViTs use LayerNorm); its checkpoints held an empty `batch_stats` that bin/evaluate's
  restore template lacked, so every CLN run failed to evaluate. Fixed in `models.init_variables` (test in
  tests/test_evaluate.py); the affected runs were re-evaluated, not retrained.
- **CLN's slow learning (second attempt, REPORT.md at 42a3308), cause found and fixed:** the cpu SmallCNN
  under CLN had every BatchNorm replaced by the reference's parameterless ConditionalLN((1,1,1)) (a per-sample
  layer norm over H, W, C scaled and shifted by the pose's scalar pair), and its BatchNorm-pretrained convs were
  loaded with their affines dropped; one of its two seeds never left the plateau. That layer norm is the
  problem by itself: pretrained alone on one view, the camera SmallCNN with it is still at or near the
  constant prediction after 200 steps, where with BatchNorm it has fitted the view (compare the
  `pretrain/camera step 200/200` line of `bin/train --config=configs/cln.py:cpu --config.model.cnn_norm=layer`
  with that of any run here). Now the pose's pair modulates the SmallCNN's BatchNorm (a conditional
  BatchNorm, `model.cnn_norm=batch`): at the (0, 0) pair it is exactly early fusion's backbone with the same
  pretrained weights, so CLN against early measures the conditioning alone. The reference's form stays
  available (`model.cnn_norm=layer`) and is what the ResNet's block norms do at paper size. The CLN and
  CondConv+CLN runs were retrained with the fix.
- **CLN's pose pathway learns slowly (third attempt, REPORT.md at 100d185):** after the fix CLN trained like
  early fusion, step for step on the same dropout draws, and was not separated from it at the plan's steps.
  It did use the pose in two of its three seeds (`bin/evaluate --pose=rolled`, which gives every node the next
  node's pose, made them worse on the unseen views; early fusion's predictions do not change at all). Trained
  3x longer, CLN kept improving on the validation and test views, while early fusion's best validation
  checkpoint stayed at the plan's step count: it fits the training placements and transfers no further.
  CLN's pose pathway is two scalars per norm layer (4-5 layers per backbone at cpu size, 13-16 in the paper's
  model), fed by a small MLP (PoseExpand) whose weights move at most about the learning rate per Adam step.
  **Changed:** at cpu size the PoseExpand networks train at 10x the common learning rate
  (`train.cln_lr_scale`; 1 at paper size, where the reference's long schedule applies). The check behind it,
  one seed each: `bin/train --config=configs/cln.py:cpu --config.seed=0 --config.train.num_steps=500
  --config.pretrain.steps=200 --config.train.cln_lr_scale=S` for S = 1, 10, 30 (its final `test` line). Every
  CLN and CondConv+CLN run here was trained with it; the Headline and the Training length section give the
  effect. Every row at 3x the steps does not fit this machine's time budget.
- **Tried for CLN and not adopted:** PoseExpand's output layer initialised at zero, so that every conditional
  norm starts as the plain one (`model.pose_expand_zero_init=True`, off by default). Seeds 1 and 2 at the plan's
  steps gave 137.8 and 117.9 cm on the test views, against 113.7 and 127.1 without it in the previous
  reproduction: no better on average, and no smaller spread. Command: `bin/train --config=configs/cln.py:cpu
  --config.seed=K --config.train.num_steps=500 --config.pretrain.steps=200
  --config.model.pose_expand_zero_init=True` (its final `test` line), with bin/reproduce's child environment
  (single-threaded XLA, one host device).
- **Left alone, the same for every variant:** the depth backbone's pretraining does not leave the constant
  prediction in its 200 steps (each run's `pretrain/depth step 200/200` line in its train.log, where the camera's
  is ~10 cm): at 48x64 the car is a few pixels of small depth contrast. The depth SmallCNN learns only in the
  main training, and the radar and audio backbones reach 30-60 and 110-125 cm in pretraining.
- **Speed (issue 9), all runs retrained:** the SmallCNN's convolutions run as shifted views plus one matmul
  (`model.cnn_conv=patches`, the same weights as XLA's convolution; `bin/bench` reports `conv_impl`), which
  made the training steps faster; the runs without the dropout table skip bin/evaluate's modality-subset
  passes (`--nosubsets`), and every process keeps XLA's per-step scratch memory mapped between steps
  (`flexloc_jax/malloc.py`, a glibc malloc setting: the same losses bit for bit, ~1.6x the single-threaded
  step rate, README Performance). Every run of the plan was trained in one invocation at one commit (the
  header says which); the two training-length rows are opt-in (`--steps-study`) and, when present, come from
  a second invocation.
- Baselines were never weakened: every variant shares the backbones, pretraining, steps and head start; the
  late-fusion local mean range was widened earlier so that it can reach the car from every node."""


def write_report(out: str, runs: Sequence[Run], size: str, outcomes: Optional[dict] = None) -> dict:
  """OUT/REPORT.md, report.json, cdf.png, table1.png from the finished runs; returns report.json's dict."""
  rows = collect(runs, outcomes)
  aggs = {name: _agg(e) for name, e in rows.items()}
  main = [r.name for r in PLAN if r.study == "main" and r.name in rows and aggs[r.name]]
  views = []
  for name in main:
    views += [v for v in aggs[name]["views"] if v not in views]
  lines = []
  add = lines.append
  invocations = [i for i in _invocations(out) if not i.get("report_only")]
  last = invocations[-1] if invocations else None
  commit = git_commit()
  # The report's own outputs (this directory) being rewritten is not a change to the code that made them.
  inside = os.path.relpath(out, ROOT) + "/"
  commit["dirty"] = [d for d in commit["dirty"] if not d.startswith(inside)]
  done_runs = [r for e in rows.values() for r in e["runs"]]
  missing = [m for e in rows.values() for m in e["missing"]]

  add(f"# FlexLoc reproduction on the synthetic `{size}` benchmark")
  add("")
  add("Generated by `bin/reproduce` (flexloc_jax/reproduce.py) from the run outputs in `runs/` beside this file "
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
  add(f"- Runs finished: {len(done_runs)} of {len(runs)}; their training + evaluation wall time summed: "
      f"{_fmt_s(total_train)}.")
  if missing:
    add(f"- **Missing or failed runs ({len(missing)}):** " + "; ".join(
        f"`{m['name']}` {m['status']}" + (f" ({m['error']})" if m.get("error") else "") for m in missing))
  steps = sorted({r["steps"] for r in done_runs})
  if done_runs:
    cfg = done_runs[0]["config"]
    add(f"- Training steps per run: {', '.join(map(str, steps))}; batch {cfg.get('train', {}).get('batch_size')}; "
        f"pretraining steps per backbone: {', '.join(sorted({str(r['config'].get('pretrain', {}).get('steps')) for r in done_runs}))}; "
        f"data `{cfg.get('data', {}).get('root')}`.")
  add("")

  # Headline.
  add("## Headline")
  add("")
  comparisons = {}
  for a, b in (("condconv", "early"), ("condconv", "late"), ("cln", "early"), ("cln", "late")):
    comparisons[f"{a}_vs_{b}"] = c = compare(aggs.get(a), aggs.get(b))
    add(f"- {_verdict(c, a, b)}")
  motivation = _motivation(rows, aggs)
  if motivation:
    add(f"- {motivation['text']}")
  add("")
  add("\"By more than the seed spread\": the gap between the two view averages exceeds the sum of their seed "
      "standard deviations. Percentages are (error_B - error_A) / error_B.")
  add("")

  # Table I.
  add("## Table I analogue: zero-shot error on the unseen test views")
  add("")
  add("Mean localization error (cm) per test view, mean ± std over seeds; average = mean of the per-view means. "
      "Late fusion is its Kalman-filtered estimate, the others the per-frame estimate. Our test views are "
      "synthetic and not the paper's views, so only the averages compare across the two tables.")
  add("")
  add("| model | seeds | " + " | ".join(views) + " | average | paper average |")
  add("|---|---|" + "---|" * (len(views) + 2))
  for name in main:
    a = aggs[name]
    paper = PAPER["table1"].get(name)
    paper_avg = (f"{paper[2]:.2f} ± {paper[3]:.2f}" if paper else
                 f"{PAPER['averages'][name]:.2f}" if name in PAPER["averages"] else "—")
    add(f"| {LABELS.get(name, name)} | {a['seeds']} | " + " | ".join(_fmt(a["views"].get(v)) for v in views) +
        f" | **{_fmt(a['average'])}** | {paper_avg} |")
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
    write_table1_plot(os.path.join(out, "table1.png"), aggs, main, views)
    add("![Table I analogue](table1.png)")
    add("")

  # CDF.
  add("## CDF of all methods")
  add("")
  pooled = write_cdf(os.path.join(out, "cdf.png"), rows, main) if main else {}
  if main:
    add("![CDF](cdf.png)")
    add("")
  add("| model | p90 (cm), mean ± std over seeds | p90 (cm), seeds pooled | paper p90 |")
  add("|---|---|---|---|")
  for name in main:
    paper = PAPER["p90_cm"].get(name)
    add(f"| {LABELS.get(name, name)} | {_fmt(aggs[name]['p90'])} | "
        f"{'n/a' if name not in pooled else f'{pooled[name]:.2f}'} | {'—' if paper is None else f'{paper:.0f}'} |")
  add("")

  # Overhead.
  add("## Overhead against early fusion")
  add("")
  add("Parameters and MACs per sample (3 nodes, 4 modalities) from bin/evaluate's summary.json "
      "(flexloc_jax.summary: XLA cost analysis); the reference model is each variant's config with "
      "conditioning 'none' (early fusion).")
  add("")
  add("| model | params | extra params | MACs per sample | extra MACs | paper extra params | paper extra MACs |")
  add("|---|---|---|---|---|---|---|")
  overhead = {}
  for name in main:
    s = next((r.get("summary") for r in rows[name]["runs"] if r.get("summary")), None)
    if not s:
      continue
    v, o = s["variant"], s["overhead"]
    overhead[name] = {"params": v["params"], "macs": v["macs_per_sample"], **o}
    p = PAPER["overhead"].get(name)
    add(f"| {LABELS.get(name, name)} | {v['params']:,} | {o['extra_params']:+,} ({o['extra_params_pct']:+.2f}%) | "
        f"{v['macs_per_sample'] / 1e6:,.2f} M | {o['extra_macs_per_sample'] / 1e6:+,.2f} M ({o['extra_macs_pct']:+.2f}%) | "
        f"{f'{p[0]} ({p[1]})' if p else '—'} | {f'{p[2]} ({p[3]})' if p else '—'} |")
  add("")

  # Modality dropout.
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
  add(f"Paper: {PAPER['dropout']}.")
  add("")

  # Pretraining.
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
  pretraining = {}
  for name, scratch in (("condconv", "condconv-nopretrain"), ("cln", "cln-nopretrain")):
    if not (aggs.get(name) or aggs.get(scratch)):
      continue
    c = compare(aggs.get(name), aggs.get(scratch))
    pretraining[name] = c
    p = PAPER["pretraining"][name]
    add(f"| {LABELS[name]} | {_fmt((aggs.get(name) or {}).get('average'))} | {_fmt((aggs.get(scratch) or {}).get('average'))} | "
        f"{_pct(c.get('improvement_pct')) + ' better' if c.get('available') else 'n/a'} | {p[0]:.2f} | {p[1]:.2f} |")
  add("")

  # Training length.
  training_length = _training_length(rows)
  if training_length:
    add("## Training length")
    add("")
    add("Seed 0 of early fusion and CLN at the plan's steps and at 3x the steps (pretraining unchanged). View-average "
        "error (cm) on the unseen test views of the checkpoint selected on the validation views; its step in "
        "brackets. A model whose selected step stays early has stopped transferring to new placements.")
    add("")
    add("| model | plan's steps | 3x steps | change |")
    add("|---|---|---|---|")
    for name, t in training_length["rows"].items():
      add(f"| {LABELS[name]} | {t['cm']:.2f} (step {t['best_step']} of {t['steps']}) | "
          f"{t['long_cm']:.2f} (step {t['long_best_step']} of {t['long_steps']}) | "
          f"{_pct(100.0 * (t['cm'] - t['long_cm']) / t['cm'])} better |")
    if "cln_vs_early_pct" in training_length:
      add("")
      add(f"At 3x the steps CLN is {_pct(training_length['cln_vs_early_pct'])} better than early fusion (one seed; "
          f"paper {_pct(_paper_pct('cln', 'early'))}).")
    add("")

  # Learning check.
  add("## Did every model learn?")
  add("")
  add("A model that has not left the initial plateau predicts about the same point for every frame: its "
      "prediction spread on the test frames (RMS distance of its predictions from their mean) is far below the "
      "ground truth's. Training distance: the last 5 logged training steps, under modality dropout.")
  add("")
  add("| run | training distance (cm) | test prediction spread (cm) | ground-truth spread (cm) | test view average (cm) |")
  add("|---|---|---|---|---|")
  for name, e in rows.items():
    for r in e["runs"]:
      sp = r.get("spread") or {}
      td = r.get("train_dist_end")
      add(f"| {r['name']} | {'' if td is None else f'{td:.1f}'} | {sp.get('pred_cm', float('nan')):.1f} | "
          f"{sp.get('gt_cm', float('nan')):.1f} | {r['splits']['test']['average']:.2f} |")
  add("")
  add(FINDINGS)
  add("")

  # Motivation.
  add("## Motivation study: early fusion trained on one view")
  add("")
  if motivation:
    add(motivation["table"])
  else:
    add("Not run.")
  add("")
  add(f"Paper: {PAPER['motivation']}.")
  add("")

  # Runs.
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
  text = "\n".join(lines)
  with open(os.path.join(out, "REPORT.md"), "w") as fh:
    fh.write(text)
  doc = {"size": size, "commit": commit, "invocation": last, "views": views,
         "aggregates": {k: {kk: vv for kk, vv in v.items()} for k, v in aggs.items() if v},
         "comparisons": comparisons, "pooled_p90_cm": pooled, "overhead": overhead, "pretraining": pretraining,
         "training_length": training_length,
         "motivation": {k: v for k, v in (motivation or {}).items() if k not in ("text", "table")},
         "runs": [{k: v for k, v in r.items() if k not in ("errors", "config", "summary")} for r in done_runs],
         "missing": missing, "paper": {k: (v if k != "claims_pct" else {f"{a}_vs_{b}": x for (a, b), x in v.items()})
                                       for k, v in PAPER.items()}}
  _write_json(os.path.join(out, "report.json"), doc)
  return doc


def _motivation(rows: dict, aggs: dict) -> Optional[dict]:
  """The one-view early-fusion model on held-out frames of its view and on the unseen test views."""
  e = rows.get("early-1view")
  if not e or not e["runs"]:
    return None
  same = _agg(e, "heldout")
  new = aggs["early-1view"]
  all_views = aggs.get("early")
  cfg = e["runs"][0]["config"].get("data", {})
  trained = ", ".join(same["views"]) + f" (data.train_views={tuple(cfg.get('train_views') or ())})"
  c = compare(same, new)  # "same" better than "new" by c's improvement
  ratio = new["average"]["mean"] / same["average"]["mean"] if same["average"]["mean"] else None
  if c["beyond_spread"] is None:
    verdict = "degrades on the new views" if c["gap_cm"] > 0 else "does not degrade"
    verdict += " (one seed: the seed spread is unknown)"
  elif c["beyond_spread"] and c["gap_cm"] > 0:
    verdict = "degrades on the new views by more than the seed spread"
  else:
    verdict = "does not degrade on the new views by more than the seed spread"
  text = (f"**Motivation study:** early fusion trained on train view(s) {trained} only: {same['average']['mean']:.2f} cm on "
          f"held-out frames of that view, {new['average']['mean']:.2f} cm on the unseen test views "
          f"({ratio:.1f}x); it {verdict}" +
          (f"; early fusion trained on all train views: {all_views['average']['mean']:.2f} cm on the unseen views"
           if all_views else "") + ". Paper: > 100 cm on a new placement vs 12.91 cm same-view.")
  tviews = list(new["views"])
  table = [f"Trained on train view(s) {trained}: the first {100 * float(cfg.get('train_fraction', 1)):.0f}% of its frames "
           f"(pretraining too); validated only at the last step (no model selection on the unseen validation views). "
           f"Mean error (cm), mean ± std over {new['seeds']} seed(s).", "",
           "| model | held-out frames of the trained view | " + " | ".join(tviews) + " | unseen test views average |",
           "|---|---|" + "---|" * (len(tviews) + 1),
           f"| early fusion, one view | {_fmt(same['average'])} | " + " | ".join(_fmt(new["views"][v]) for v in tviews) +
           f" | **{_fmt(new['average'])}** |"]
  if all_views:
    table.append("| early fusion, all train views | — | " + " | ".join(_fmt(all_views["views"].get(v)) for v in tviews) +
                 f" | **{_fmt(all_views['average'])}** |")
  return {"text": text, "table": "\n".join(table), "same_view": same["average"], "new_views": new["average"],
          "ratio": ratio, "comparison": c}


# ------------------------------------------------------------------------------------------ entry


def reproduce(out: str, size: str = "cpu", seeds: Optional[int] = None, quick: bool = False,
              steps: Optional[int] = None, pretrain_steps: Optional[int] = None, variants: Sequence[str] = (),
              jobs: int = 1, report_only: bool = False, data_root: Optional[str] = None,
              command: Optional[str] = None, steps_study: bool = False) -> dict:
  """Runs what is missing of the plan (unless `report_only`) and writes the report; returns its summary."""
  t0 = time.time()
  out = os.path.abspath(out)
  seeds = (1 if quick else FULL_SEEDS) if seeds is None else seeds
  if jobs < 1:
    raise ValueError(f"--jobs={jobs}: expected >= 1")
  data_root = os.path.abspath(data_root) if data_root else None
  runs = make_plan(out, size, seeds, quick, steps, pretrain_steps, variants, data_root, steps_study)
  # The report also covers the opt-in rows that an earlier --steps_study invocation finished.
  planned = {r.name for r in runs}
  report_runs = runs + [r for r in make_plan(out, size, seeds, quick, steps, pretrain_steps, variants, data_root, True)
                        if r.row.opt_in and r.name not in planned and run_finished(r)]
  os.makedirs(out, exist_ok=True)
  outcome = {"runs": {}, "data_wall_s": 0.0}
  if not report_only:
    outcome = run_all(runs, out, jobs, size, data_root)
  failed = sorted(n for n, r in outcome["runs"].items() if r.get("status") not in ("done", "interrupted", "not run"))
  interrupted = outcome.get("interrupted")
  executed = sorted(n for n, r in outcome["runs"].items() if not r.get("skipped"))
  entry = {"command": command or "bin/reproduce", "started": datetime.datetime.fromtimestamp(t0).isoformat(timespec="seconds"),
           "wall_s": time.time() - t0, "data_wall_s": outcome["data_wall_s"], "report_only": report_only,
           "executed": executed, "failed": failed, "interrupted": interrupted, "commit": git_commit()["commit"]}
  if not report_only:
    with open(os.path.join(out, LOG_NAME), "a") as fh:
      fh.write(json.dumps(entry) + "\n")
  doc = write_report(out, report_runs, size, outcome["runs"])
  log(f"reproduce: report {os.path.join(out, 'REPORT.md')} ({len(doc['runs'])} of {len(report_runs)} runs finished"
      f"{', failed: ' + ', '.join(failed) if failed else ''}); wall {_fmt_s(time.time() - t0)}")
  if interrupted:
    log(f"interrupted: {interrupted} received: the running runs saved their checkpoints; rerun the same command to "
        f"resume")
  return {"executed": executed, "failed": failed, "interrupted": interrupted,
          "report": os.path.join(out, "REPORT.md"), "doc": doc}
