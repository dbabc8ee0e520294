"""train.keep_checkpoints=1 and a kill inside a save: the previous step is deleted only after the new one is sealed
by its manifest, so the rerun resumes from the last sealed step (it once started again from step 0)."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from relhelp import assert_same_state, make_config, run_train
from flexloc_jax.runtime import checkpointing


class _Killed(BaseException):
  """Stands for a SIGKILL inside the save: nothing of the process's cleanup runs (not an Exception)."""


def _state(value: float):
  return {"params": {"w": np.full(3, value, np.float32)}, "batch_stats": {}}


def _save(ckpts, step: int) -> None:
  ckpts.save(step, _state(step), {"step": np.int32(step)}, {"position": step}, {"step": step})


def test_keep_one_keeps_the_sealed_step_until_its_successor_is_sealed(tmp_path, monkeypatch):
  workdir = str(tmp_path / "run")
  latest = os.path.join(workdir, "checkpoints")
  ckpts = checkpointing.Checkpoints(workdir, keep=1)
  _save(ckpts, 2)
  _save(ckpts, 4)
  assert sorted(os.listdir(latest)) == ["4"]  # keep=1: step 2 deleted once step 4 was sealed
  real = checkpointing.write_manifest

  def killed_at_6(step_dir):
    if step_dir.endswith(os.sep + "6"):
      raise _Killed()  # orbax's files of step 6 are complete, its manifest not yet written
    return real(step_dir)

  monkeypatch.setattr(checkpointing, "write_manifest", killed_at_6)
  with pytest.raises(_Killed):
    _save(ckpts, 6)
  monkeypatch.setattr(checkpointing, "write_manifest", real)
  ckpts.close()
  assert sorted(os.listdir(latest)) == ["4", "6"] and checkpointing.intact_steps(latest) == [4]
  # The rerun's view: step 6 quarantined, step 4 restored.
  again = checkpointing.Checkpoints(workdir, keep=1)
  try:
    assert again.latest_step() == 4 and os.listdir(latest) == ["4"]
    model, opt, data, meta = again.restore(_state(0.0), {"step": np.int32(0)})
    assert int(opt["step"]) == 4 and data == {"position": 4} and meta["step"] == 4
    np.testing.assert_array_equal(model["params"]["w"], np.full(3, 4.0))
  finally:
    again.close()
  assert any(q.startswith("checkpoints-6-incomplete-") for q in os.listdir(os.path.join(workdir, "quarantine")))


# slow: two bin/train runs per phase. By default the test above kills (in-process) inside a keep=1 save.
@pytest.mark.slow
@pytest.mark.parametrize("phase", ["write", "manifest"])
def test_kill9_inside_a_save_with_keep_one_resumes_from_the_last_sealed_step(tiny_root, reference, tmp_path, phase):
  workdir = str(tmp_path / "run")
  latest = os.path.join(workdir, "checkpoints")
  kill = f"4:{phase}"  # SIGKILL inside step 4's save (train_kill_in_save.py), once per workdir
  first = run_train(workdir, tiny_root, kill_in_save=kill, keep_checkpoints=1)
  assert first.returncode == -signal.SIGKILL, first.stderr[-2000:]
  names = sorted(os.listdir(latest))
  assert "2" in names and checkpointing.verify(os.path.join(latest, "2")) is None, names  # sealed, intact
  assert checkpointing.intact_steps(latest) == [2], names
  again = run_train(workdir, tiny_root, kill_in_save=kill, keep_checkpoints=1)
  assert again.returncode == 0, again.stderr[-3000:]
  assert "resume: " in again.stderr and "from step 2" in again.stderr
  assert sorted(os.listdir(latest)) == ["8"] and len(os.listdir(os.path.join(workdir, "best"))) == 1
  assert_same_state(reference, workdir, make_config(tiny_root))
