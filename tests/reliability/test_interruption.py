"""Interruption: kill -9 of bin/train (also while a checkpoint is being written), SIGTERM/SIGINT, a second
signal. After each, the same command again resumes, and the final state equals an uninterrupted run's."""
from __future__ import annotations

import os
import random
import re
import signal
import threading
import time

import pytest

from relhelp import (EVAL_EVERY, STEPS, Train, assert_same_state, latest_state, make_config, run_train,
                      train_cmd)
from flexloc_jax.runtime import checkpointing
from flexloc_jax.runtime import interrupt
from flexloc_jax.train import trainer


def _ckpt_dir(workdir):
  return os.path.join(workdir, "checkpoints")


def _assert_nothing_partial_is_used(workdir):
  """Every step a reader would consider (manifest present) verifies; partial ones are not considered."""
  for kind in ("checkpoints", "best"):
    for step in checkpointing.intact_steps(os.path.join(workdir, kind)):
      assert checkpointing.verify(os.path.join(workdir, kind, str(step))) is None, (kind, step)


# slow: two bin/train runs each. By default tests/reliability/test_storage.py checks that partial and
# manifest-less checkpoints are never used; the slow sweep also kills at random moments.
@pytest.mark.slow
@pytest.mark.parametrize("phase", ["write", "manifest"])
def test_kill9_during_checkpoint_write_then_same_command_resumes(tiny_root, reference, tmp_path, phase):
  workdir = str(tmp_path / "run")
  kill = f"4:{phase}"  # SIGKILL inside step 4's save (train_kill_in_save.py), once per workdir
  first = run_train(workdir, tiny_root, kill_in_save=kill)
  assert first.returncode == -signal.SIGKILL, first.stderr[-2000:]
  names = sorted(os.listdir(_ckpt_dir(workdir)))
  # Killed inside the write of step 4: a temporary directory (write) or a step without a manifest.
  assert ("4" in names and not checkpointing.has_manifest(os.path.join(_ckpt_dir(workdir), "4"))) or any(
      n.startswith("4.orbax-checkpoint-tmp") for n in names), names
  assert checkpointing.intact_steps(_ckpt_dir(workdir)) == [2]
  _assert_nothing_partial_is_used(workdir)
  again = run_train(workdir, tiny_root, kill_in_save=kill)  # the very same command; the kill fires once per workdir
  assert again.returncode == 0, again.stderr[-3000:]
  assert "resume: " in again.stderr and "from step 2" in again.stderr
  assert re.search(r"checkpoint: .*(partial write of a killed process|has no MANIFEST)", again.stderr)
  assert_same_state(reference, workdir, make_config(tiny_root))


# slow: a bin/train run and an in-process resume. By default the second-signal test checks that SIGTERM starts
# the save and that nothing partial is left in use.
@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_exits_zero(tiny_root, reference, tmp_path):
  workdir = str(tmp_path / "run")
  run = Train(train_cmd(workdir, tiny_root))
  run.wait_for(lambda line: line.startswith("step 3/"))
  sent = run.signal(signal.SIGTERM)
  rc = run.finish(timeout=60)
  took = time.monotonic() - sent
  assert rc == 0, run.text()[-3000:]
  assert took < 30, took
  m = re.search(r"^interrupted: SIGTERM received: checkpoint saved at step (\d+) in (\S+);", run.text(), re.M)
  assert m, run.text()[-2000:]
  step = int(m.group(1))
  assert 3 <= step < STEPS and checkpointing.intact_steps(_ckpt_dir(workdir))[0] == step
  _, opt, _, meta = latest_state(workdir, make_config(tiny_root))
  # The signalled save, or (signal during a scheduled checkpoint's step) that checkpoint itself.
  assert int(opt["step"]) == step and (meta.get("interrupted") == "SIGTERM" or step % EVAL_EVERY == 0), meta
  assert not os.path.exists(os.path.join(workdir, "results.json"))  # stopped before the test stage
  # The same command resumes from the signalled checkpoint and ends where the uninterrupted run did.
  trainer.train_and_evaluate(make_config(tiny_root), workdir)
  assert_same_state(reference, workdir, make_config(tiny_root))


@pytest.mark.slow  # SIGTERM through bin/train is in the default suite; SIGINT is the second signal there
def test_sigint_in_process_saves_and_raises_interrupted(tiny_root, reference, tmp_path):
  """SIGINT (Ctrl-C) through train_and_evaluate itself: a checkpoint after the current step, Interrupted."""
  workdir = str(tmp_path / "run")
  first_ckpt = os.path.join(_ckpt_dir(workdir), str(EVAL_EVERY), checkpointing.MANIFEST)
  stop = threading.Event()

  def send_when_checkpointed():
    while not stop.is_set() and not os.path.exists(first_ckpt):
      time.sleep(0.01)
    if not stop.is_set():
      os.kill(os.getpid(), signal.SIGINT)

  sender = threading.Thread(target=send_when_checkpointed, daemon=True)
  sender.start()
  try:
    with pytest.raises(interrupt.Interrupted, match=r"SIGINT received: checkpoint saved at step (\d+)") as e:
      trainer.train_and_evaluate(make_config(tiny_root), workdir)
  finally:
    stop.set()
    sender.join()
  step = int(re.search(r"step (\d+)", str(e.value)).group(1))
  assert EVAL_EVERY <= step < STEPS and checkpointing.intact_steps(_ckpt_dir(workdir))[0] == step
  assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored afterwards
  trainer.train_and_evaluate(make_config(tiny_root), workdir)
  assert_same_state(reference, workdir, make_config(tiny_root))


def test_second_signal_exits_at_once_and_leaves_nothing_partial_in_use(tiny_root, tmp_path):
  workdir = str(tmp_path / "run")
  run = Train(train_cmd(workdir, tiny_root))
  run.wait_for(lambda line: line.startswith("step 3/"))
  run.signal(signal.SIGTERM)
  run.wait_for(lambda line: line.startswith("interrupted: SIGTERM received; saving"), timeout=60)
  sent = run.signal(signal.SIGINT)  # while the signalled checkpoint is (about to be) written
  rc = run.finish(timeout=30)
  took = time.monotonic() - sent
  assert rc in (-signal.SIGINT, -signal.SIGTERM), (rc, run.text()[-2000:])
  assert took < 5, took
  _assert_nothing_partial_is_used(workdir)
  ckpts = checkpointing.Checkpoints(workdir)  # what the next run sees: only intact steps
  try:
    assert ckpts.latest_step() is not None and ckpts.latest_step() >= EVAL_EVERY
    assert checkpointing.verify(os.path.join(_ckpt_dir(workdir), str(ckpts.latest_step()))) is None
    assert not [n for n in os.listdir(_ckpt_dir(workdir)) if "tmp" in n]
  finally:
    ckpts.close()


@pytest.mark.slow
def test_kill9_at_random_moments_sweep(tiny_root, reference, tmp_path):
  """kill -9 at random moments (random step lines, random delays, and the moment a checkpoint's temporary
  directory appears), then the same command until it finishes: the final state equals the reference."""
  rng = random.Random(8)
  kinds = {"random": 0, "in_checkpoint_write": 0}
  for trial in range(6):
    workdir = str(tmp_path / f"run{trial}")
    kills = 0
    while True:
      run = Train(train_cmd(workdir, tiny_root))
      if kills < 2:
        if trial % 2:  # poll for a checkpoint being written and kill right then
          deadline = time.monotonic() + 240
          while time.monotonic() < deadline and run.proc.poll() is None:
            d = _ckpt_dir(workdir)
            if os.path.isdir(d) and any("orbax-checkpoint-tmp" in n for n in os.listdir(d)):
              break
            time.sleep(0.002)
          kinds["in_checkpoint_write"] += 1
        else:
          target = rng.randint(1, STEPS)
          run.wait_for(lambda line, t=target: line.startswith(f"step {t}/") or line.startswith("test "))
          time.sleep(rng.uniform(0, 0.5))
          kinds["random"] += 1
        run.kill()
        run.finish()
        kills += 1
        _assert_nothing_partial_is_used(workdir)
        continue
      rc = run.finish(timeout=300)
      assert rc == 0, run.text()[-3000:]
      break
    assert_same_state(reference, workdir, make_config(tiny_root))
  print(f"\nkill -9 sweep: {kinds}")
