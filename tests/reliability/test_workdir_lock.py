"""Concurrent use of one workdir: a second trainer is refused with one line naming the holder's pid (a flock the
kernel drops when the holder dies); readers (bin/evaluate during training) read a sealed step consistently, never
see it vanish under them, and retry when one vanishes anyway; the trainer never deletes a step a reader holds."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from relhelp import ROOT, Train, env, make_config, train_cmd
from flexloc_jax import models
from flexloc_jax.runtime import checkpointing
from flexloc_jax.runtime.fileio import FileLock

# Another process holding the workdir's lock as lock_workdir does (plain flock: it starts in milliseconds).
_HOLD = ("import fcntl, os, sys, time\n"
         "fd = os.open(os.path.join(sys.argv[1], '.lock'), os.O_RDWR | os.O_CREAT)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\n"
         "os.write(fd, b'pid %d on elsewhere\\n' % os.getpid())\n"
         "print('locked', flush=True)\n"
         "time.sleep(600)\n")


def _one_line(stderr: str) -> str:
  lines = stderr.strip().splitlines()
  assert len(lines) == 1, lines
  return lines[0]


def test_second_trainer_is_refused_naming_the_holder_and_a_dead_holder_frees_the_workdir(tiny_root, tmp_path):
  workdir = str(tmp_path / "run")
  os.makedirs(workdir)
  holder = subprocess.Popen([sys.executable, "-c", _HOLD, workdir], stdout=subprocess.PIPE, text=True, env=env())
  try:
    assert holder.stdout.readline().strip() == "locked"
    out = subprocess.run(train_cmd(workdir, tiny_root), capture_output=True, text=True, env=env(), timeout=120)
    line = _one_line(out.stderr)
    assert out.returncode == 1 and line.startswith(f"error: workdir {workdir}: in use by another training process "
                                                   f"(pid {holder.pid} on elsewhere, lock "), line
    assert sorted(os.listdir(workdir)) == [".lock"]  # nothing written: no config.json, no checkpoint
    with pytest.raises(checkpointing.WorkdirBusy, match=f"pid {holder.pid} "):
      checkpointing.lock_workdir(workdir)  # a second lock of this process conflicts too
  finally:
    holder.kill()
    holder.wait()
  lock = checkpointing.lock_workdir(workdir)  # kill -9 of the holder released its lock
  try:
    assert open(os.path.join(workdir, checkpointing.LOCK)).read().startswith(f"pid {os.getpid()} on ")
  finally:
    lock.release()


def _state(value: float):
  return {"params": {"w": np.full(3, value, np.float32)}, "batch_stats": {}}


def _save(ckpts, step: int, best: bool = False) -> None:
  ckpts.save(step, _state(step), {"step": np.int32(step)}, {"position": step}, {"step": step}, best=best)


def test_reader_retries_a_step_that_vanishes_and_never_blames_the_config(tmp_path, monkeypatch, capfd):
  """A step deleted mid-read by a process that ignores the read lock: the reader reads the then newest step."""
  workdir = str(tmp_path / "run")
  ckpts = checkpointing.Checkpoints(workdir, keep=2)
  for step in (1, 2):
    _save(ckpts, step)
  ckpts.close()
  latest = os.path.join(workdir, "checkpoints")
  real = checkpointing._restore_step
  calls = []

  def restore_step(mngr, step_dir, step, *args, **kwargs):
    calls.append(step)
    if step == 2:  # vanishes between the listing and the restore (as orbax's own deletion did)
      os.rename(step_dir, os.path.join(tmp_path, "elsewhere"))
    return real(mngr, step_dir, step, *args, **kwargs)

  monkeypatch.setattr(checkpointing, "_restore_step", restore_step)
  variables, meta, step, kind = checkpointing.read_model(workdir, _state(0.0), which="latest")
  assert (step, kind, calls) == (1, "latest", [2, 1]) and meta["step"] == 1
  np.testing.assert_array_equal(variables["params"]["w"], np.full(3, 1.0))
  assert checkpointing.intact_steps(latest) == [1]
  err = capfd.readouterr().err
  assert "config" not in err and "corrupt" not in err


def test_trainer_deletes_no_step_while_a_reader_holds_the_read_lock(tmp_path):
  workdir = str(tmp_path / "run")
  ckpts = checkpointing.Checkpoints(workdir, keep=1)
  latest = os.path.join(workdir, "checkpoints")
  try:
    _save(ckpts, 1, best=True)
    reader = FileLock(os.path.join(workdir, checkpointing.READ_LOCK), shared=True)
    with reader:
      _save(ckpts, 2, best=True)  # keep=1, but a reader holds the lock: step 1 stays (deleted after a later save)
      assert checkpointing.intact_steps(latest) == [2, 1]
      assert checkpointing.intact_steps(os.path.join(workdir, "best")) == [2, 1]
    _save(ckpts, 3)
    assert sorted(os.listdir(latest)) == ["3"]
    assert sorted(os.listdir(os.path.join(workdir, "best"))) == ["2"]  # collected after a latest-only save
  finally:
    ckpts.close()


def _bin(name: str, *args, timeout: float = 300):
  return subprocess.run([sys.executable, os.path.join(ROOT, "bin", name), *args], capture_output=True, text=True,
                        env=env(), timeout=timeout)


# slow: a long bin/train and ten bin/evaluate runs while it trains (about 3 minutes on 2 cores). By default the
# tests above check the refusal, the retry and that no step is deleted under a reader.
@pytest.mark.slow
def test_evaluate_during_training_succeeds_ten_times_out_of_ten(tiny_root, tmp_path):
  """bin/train checkpoints every step keeping one (each save deletes the previous step); meanwhile bin/evaluate
  runs ten times on its latest checkpoint and an in-process reader reads it in a loop: every read succeeds, on a
  sealed step, and a second bin/train on the workdir is refused naming the first one's pid."""
  workdir = str(tmp_path / "run")
  run = Train(train_cmd(workdir, tiny_root, num_steps=100_000, eval_every=1, keep_checkpoints=1, log_every=50))
  try:
    run.wait_for(lambda line: line.startswith("val step 1:"))
    second = subprocess.run(train_cmd(workdir, tiny_root), capture_output=True, text=True, env=env(), timeout=120)
    assert second.returncode == 1 and f"in use by another training process (pid {run.proc.pid} " in second.stderr
    steps = []
    for i in range(10):
      out = str(tmp_path / f"eval{i}")
      proc = _bin("evaluate", f"--workdir={workdir}", "--checkpoint=latest", "--nosubsets", "--nosummary",
                  f"--out={out}")
      assert proc.returncode == 0, (i, proc.stderr[-2000:])
      doc = json.load(open(os.path.join(out, "report.json")))
      steps.append(doc["runs"][0]["step"])
      assert doc["runs"][0]["checkpoint"] == "latest"
    assert steps == sorted(steps) and steps[-1] > steps[0], steps  # the trainer went on meanwhile
    cfg = make_config(tiny_root)
    abstract = models.abstract_variables(models.build_model(cfg), cfg)
    reads, end = [], time.monotonic() + 20
    while time.monotonic() < end:
      reads.append(checkpointing.read_model(workdir, abstract, which="latest").step)
    assert len(reads) > 10 and reads == sorted(reads) and reads[-1] > reads[0], reads
    print(f"\nevaluate during training: {len(steps)}/10 bin/evaluate runs succeeded (steps {steps}); "
          f"{len(reads)} in-process reads, steps {reads[0]}..{reads[-1]}")
  finally:
    if run.proc.poll() is None:
      run.signal(signal.SIGTERM)
    rc = run.finish(timeout=120)
  assert rc == 0, run.text()[-2000:]
  assert len(os.listdir(os.path.join(workdir, "checkpoints"))) == 1  # keep_checkpoints=1 once sealed
  assert len(os.listdir(os.path.join(workdir, "best"))) == 1
