"""Helpers of the fault-injection suite: the uninterrupted reference run (the session's `tiny_run`), and
bin/train as a subprocess whose stderr lines are timestamped (to signal it at a given moment)."""
from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexloc_jax import models
from flexloc_jax.runtime import checkpointing
from flexloc_jax.train.state import make_optimizer
from tiny import EVAL_EVERY, STEPS, make_config, overrides  # noqa: F401  (re-exported for the tests here)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# bin/train with a SIGKILL inside one checkpoint save (train_kill_in_save.py; the library has no such hook).
KILL_IN_SAVE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train_kill_in_save.py")
KILL_IN_SAVE_ENV = "FLEXLOC_TEST_KILL_IN_SAVE"


def train_cmd(workdir: str, root: str, *, kill_in_save: Optional[str] = None, **train_overrides) -> list:
  """bin/train's command line; with `kill_in_save` ("STEP:PHASE") the wrapper that runs bin/train and SIGKILLs
  it inside that checkpoint save (give the process `env(kill_in_save)` too)."""
  program = KILL_IN_SAVE if kill_in_save else os.path.join(ROOT, "bin", "train")
  return ([sys.executable, program, f"--config={ROOT}/configs/condconv.py:tiny", "--noevaluate",
           f"--workdir={workdir}"] + [f"--config.{k}={v}" for k, v in overrides(root, **train_overrides).items()])


def env(kill_in_save: Optional[str] = None, devices: int = 1) -> dict:
  """The subprocesses' environment: the session's XLA flags and `devices` XLA host devices (1: as in this, the
  reference's, process, so that bin/train and in-process runs execute the same program; bin/train would
  otherwise use one per core). `kill_in_save`: "STEP:PHASE" for train_kill_in_save.py."""
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
  out = dict(os.environ, PYTHONPATH=ROOT,
             XLA_FLAGS=" ".join(flags + [f"--xla_force_host_platform_device_count={devices}"]))
  out.pop(KILL_IN_SAVE_ENV, None)
  if kill_in_save:
    out[KILL_IN_SAVE_ENV] = kill_in_save
  return out


class Train:
  """bin/train in a subprocess; `lines` collects (time, stderr line) as they arrive."""

  def __init__(self, cmd):
    self.proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env(),
                                 start_new_session=True)
    self.lines = []
    self._q = queue.Queue()
    self._reader = threading.Thread(target=self._read, daemon=True)
    self._reader.start()

  def _read(self):
    for line in self.proc.stderr:
      self._q.put((time.monotonic(), line.rstrip("\n")))
    self._q.put(None)

  def wait_for(self, predicate, timeout: float = 240.0) -> str:
    """Blocks until a stderr line satisfies `predicate`; returns it (fails on exit or timeout)."""
    end = time.monotonic() + timeout
    while True:
      try:
        item = self._q.get(timeout=max(0.01, end - time.monotonic()))
      except queue.Empty:
        self.kill()
        pytest.fail(f"no matching line within {timeout} s; got {self.text()[-2000:]}")
      if item is None:
        pytest.fail(f"bin/train exited ({self.proc.wait()}) before the expected line: {self.text()[-2000:]}")
      self.lines.append(item)
      if predicate(item[1]):
        return item[1]

  def finish(self, timeout: float = 240.0) -> int:
    rc = self.proc.wait(timeout=timeout)
    self._reader.join(timeout=10)
    while True:
      try:
        item = self._q.get_nowait()
      except queue.Empty:
        break
      if item is not None:
        self.lines.append(item)
    return rc

  def signal(self, sig) -> float:
    self.proc.send_signal(sig)
    return time.monotonic()

  def kill(self) -> None:
    if self.proc.poll() is None:
      self.proc.kill()

  def text(self) -> str:
    return "\n".join(line for _, line in self.lines)


def run_train(workdir: str, root: str, timeout: float = 300.0, *, kill_in_save: Optional[str] = None,
              **train_overrides) -> subprocess.CompletedProcess:
  """bin/train to the end; with `kill_in_save` ("STEP:PHASE") SIGKILLed once per workdir inside that save
  (train_kill_in_save.py; the same command again then resumes)."""
  return subprocess.run(train_cmd(workdir, root, kill_in_save=kill_in_save, **train_overrides), capture_output=True,
                        text=True, env=env(kill_in_save), timeout=timeout)


def abstract_targets(cfg):
  model = models.build_model(cfg)
  init = models.init_variables(model, jax.random.key(cfg.seed), cfg)
  tx = make_optimizer(cfg, init["params"], model.spec)
  return init, {"step": jnp.int32(0), "opt_state": tx.init(init["params"])}


def latest_state(workdir: str, cfg):
  """(model variables, opt, data position, meta) of the workdir's latest checkpoint, read-only."""
  init, opt = abstract_targets(cfg)
  mngr = checkpointing._manager(os.path.join(workdir, "checkpoints"), create=False)
  try:
    step = checkpointing.intact_steps(os.path.join(workdir, "checkpoints"))[0]
    assert checkpointing.verify(os.path.join(workdir, "checkpoints", str(step))) is None
    model, o, data, meta = checkpointing._restore_step(mngr, os.path.join(workdir, "checkpoints", str(step)), step,
                                                       init, opt)
  finally:
    mngr.close()
  return model, o, data, meta


def assert_same_state(a_workdir: str, b_workdir: str, cfg) -> None:
  """The latest checkpoints of two workdirs hold the same step, data position and (to float tolerance)
  parameters, batch statistics and optimizer state."""
  ma, oa, da, _ = latest_state(a_workdir, cfg)
  mb, ob, db, _ = latest_state(b_workdir, cfg)
  assert int(oa["step"]) == int(ob["step"]) and da == db
  for x, y in zip(jax.tree.leaves((ma, oa)), jax.tree.leaves((mb, ob))):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


@pytest.fixture(scope="session")
def reference(tiny_run):
  """The session's uninterrupted run of the suite config (tests/conftest.py `tiny_run`); read-only here."""
  return tiny_run


@pytest.fixture
def copy_of(tmp_path):
  def copy(workdir: str, name: str = "copy") -> str:
    dst = str(tmp_path / name)
    shutil.copytree(workdir, dst)
    return dst
  return copy


def _unshare_ok() -> bool:
  """Can this process make a user + mount namespace (for read-only bind mounts and small tmpfs disks)?"""
  if not shutil.which("unshare"):
    return False
  probe = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
                          "d=$(mktemp -d) && mount -t tmpfs -o size=1m none $d && umount $d && rmdir $d"],
                         capture_output=True)
  return probe.returncode == 0


UNSHARE = _unshare_ok()
