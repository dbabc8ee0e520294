"""Executing the runs: each run is a bin/train child and a bin/evaluate child per split, skipped when finished,
resumed when interrupted; a signal to bin/reproduce is forwarded to the running children."""
from __future__ import annotations

import concurrent.futures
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

from flexloc_jax.lab.reproduce.plan import DEFAULT_PLACEMENT, ROOT, Run

# Only `--` flags: XLA stops reading XLA_FLAGS at a bare token (`intra_op_parallelism_threads=1`, a TensorFlow
# option that used to stand here, silently dropped the device-count flag after it).
SERIAL_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false"
LOG_NAME = "reproduce-log.jsonl"  # one JSON line per invocation, in OUT


def log(msg: str) -> None:
  print(msg, file=sys.stderr, flush=True)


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
    if run.row.config == "late" and not evaluated.get("calibration"):
      return False  # late fusion evaluated before its observers were weighted on val
    if evaluated.get("checkpoint") == "best" and res.get("best_step") is not None:
      return int(evaluated["step"]) == int(res["best_step"])
  except (KeyError, IndexError, TypeError, ValueError):
    pass
  return os.path.getmtime(report) >= os.path.getmtime(results)


def calibration_missing(run: Run) -> bool:
  """A late-fusion workdir without a calibration.json (eval/calibration.py) for its final best checkpoint: trained
  before bin/train weighted late fusion's observers on val, so its evaluation fits them first (--calibrate)."""
  if run.row.config != "late":
    return False
  cal, res = (_read_json(os.path.join(run.workdir, n)) for n in ("calibration.json", "results.json"))
  return not (cal and res and cal.get("step") is not None and cal.get("step") == res.get("best_step"))


def run_finished(run: Run) -> bool:
  """Trained, and every evaluation (its row's splits and its study evaluations) made from the final checkpoint."""
  return train_finished(run) and all(eval_finished(run, s) for s in run.eval_names())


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
  for split in run.eval_names():
    if eval_finished(run, split):
      continue
    ran = True
    cmd = run.eval_command(split) + (["--calibrate"] if calibration_missing(run) else [])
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


def prepare_data(size: str, data_root: Optional[str], env: dict, placement: str = DEFAULT_PLACEMENT,
                 one_train_placement: bool = False) -> None:
  """Simulates (if absent) and caches the size's default dataset (or its one-train-placement variant) in a
  child process (`run_all` times the preparation of all of them together)."""
  code = ("import sys; from flexloc_jax import config; from flexloc_jax.train import trainer; "
          "c = config.get_config('none', sys.argv[1]); c.data.root = sys.argv[2] or c.data.root; "
          "c.data.sim_placement = sys.argv[3]; c.data.sim_one_train_placement = sys.argv[4] == '1'; "
          "trainer.open_splits(c, trainer.resolve_data_root(c))")
  proc = subprocess.run([sys.executable, "-c", code, size, data_root or "", placement,
                         "1" if one_train_placement else "0"], cwd=ROOT, env=env,
                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  if proc.returncode != 0:
    tail = [line for line in proc.stdout.splitlines() if line.strip()][-1:] or ["no output"]
    what = (data_root or f"the {size} default") + (" (one train placement)" if one_train_placement else "")
    raise RuntimeError(f"data preparation of {what} failed: {tail[0]}")


def _fmt_s(seconds: float) -> str:
  seconds = max(0, int(round(seconds)))
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def run_all(runs: Sequence[Run], out: str, jobs: int = 1, size: str = "cpu", data_root: Optional[str] = None,
            placement: str = DEFAULT_PLACEMENT) -> dict:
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
  t_data = time.time()
  datasets = [(data_root, False)] + [(root, True) for root in
                                     sorted({r.overrides()["data.root"] for r in todo if r.row.one_placement})]
  # Each dataset is prepared by its own child (the simulator's worker pool, then the caches), up to `jobs` of
  # them at a time: one child's serial parts (view sampling, cache building) overlap the other's simulation.
  with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(jobs, len(datasets)))) as pool:
    futures = [pool.submit(prepare_data, size, root, env, placement, one) for root, one in datasets]
    errors = [str(e) for e in (f.exception() for f in futures) if e is not None]
  if errors:
    raise RuntimeError("; ".join(errors))
  data_wall = time.time() - t_data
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

