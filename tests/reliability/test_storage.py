"""Storage faults: a read-only or full workdir is refused before training; a partial, corrupt or incomplete
checkpoint is never used; training falls back to the previous intact checkpoint and says so."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import jax
import pytest

from relhelp import ROOT, UNSHARE, assert_same_state, env, make_config, train_cmd
from flexloc_jax import models
from flexloc_jax.runtime import checkpointing
from flexloc_jax.train import preflight, trainer




@pytest.mark.skipif(not UNSHARE, reason="needs unshare (user + mount namespace) to mount a small tmpfs")
def test_readonly_and_full_workdir_detected_before_training(tiny_root, tmp_path):
  """bin/train on a read-only tmpfs, a 512 KiB tmpfs (the 1 MiB write probe fails) and a 4 MiB tmpfs (writable, but
  too small for the checkpoints): one line each, exit 1, no training step."""
  mounts = {name: str(tmp_path / name) for name in ("ro", "one", "four")}
  for d in mounts.values():
    os.makedirs(d)
  runs = " ; ".join(
      f"{' '.join(train_cmd(os.path.join(d, 'run'), tiny_root))} 2>{tmp_path}/{name}.err; echo $? > {tmp_path}/{name}.rc"
      for name, d in mounts.items())
  script = (f"mount -t tmpfs -o ro,size=1m none {mounts['ro']} && mount -t tmpfs -o size=512k none {mounts['one']} && "
            f"mount -t tmpfs -o size=4m none {mounts['four']} && {runs}")
  subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script], env=env(), check=True,
                 timeout=600)
  expect = {"ro": "cannot be created (Read-only file system)", "one": "not writable (No space left on device)",
            "four": "MiB free, but checkpoints need about"}
  for name, needle in expect.items():
    err = open(tmp_path / f"{name}.err").read().strip()
    rc = int(open(tmp_path / f"{name}.rc").read())
    assert rc == 1, (name, err)
    assert len(err.splitlines()) == 1 and err.startswith("error: workdir ") and needle in err, (name, err)
    assert "train:" not in err and "step " not in err


def test_full_disk_simulated_without_tmpfs(tiny_root, tmp_path, monkeypatch):
  """Where no tmpfs can be mounted: a filesystem reporting 2 MiB free is refused before training."""
  real = os.statvfs

  class Tiny:
    def __init__(self, st):
      self.f_frsize, self.f_bavail = st.f_frsize, (2 << 20) // st.f_frsize

  monkeypatch.setattr(preflight.os, "statvfs", lambda p: Tiny(real(p)))
  workdir = str(tmp_path / "run")
  with pytest.raises(OSError, match=r"MiB free, but checkpoints need about") as e:
    trainer.train_and_evaluate(make_config(tiny_root), workdir)
  assert "\n" not in str(e.value)
  assert not os.path.exists(os.path.join(workdir, "checkpoints", "2")) and not os.path.exists(
      os.path.join(workdir, "metrics.jsonl"))


def test_readonly_workdir_without_namespaces(tiny_root, tmp_path):
  if os.geteuid() == 0:
    pytest.skip("root ignores directory permissions (the tmpfs test covers a read-only filesystem)")
  parent = tmp_path / "ro"
  parent.mkdir()
  os.chmod(parent, 0o555)
  try:
    out = subprocess.run(train_cmd(str(parent / "run"), tiny_root), capture_output=True, text=True, env=env())
  finally:
    os.chmod(parent, 0o755)
  assert out.returncode == 1 and out.stderr.strip().startswith("error: workdir ")
  assert len(out.stderr.strip().splitlines()) == 1


def _largest_file(step_dir: str, under: str) -> str:
  files = [os.path.join(dp, n) for dp, _, ns in os.walk(os.path.join(step_dir, under)) for n in ns]
  return max(files, key=os.path.getsize)


def _flip(path: str, count: int = 8) -> None:
  with open(path, "r+b") as fh:
    data = bytearray(fh.read())
    for i in range(count):
      data[(len(data) // 2 + 97 * i) % len(data)] ^= 0xFF
    fh.seek(0)
    fh.write(data)


# slow: a training run each. By default the other tests here check that a corrupt checkpoint is never used
# (every-checkpoint-corrupt, partial and incomplete ones) and that evaluation falls back past a corrupt best.
@pytest.mark.slow
@pytest.mark.parametrize("damage", ["flipped bytes", "missing file"])
def test_corrupt_latest_checkpoint_falls_back_and_says_so(tiny_root, reference, copy_of, capfd, damage):
  workdir = copy_of(reference)
  step_dir = os.path.join(workdir, "checkpoints", "8")
  victim = _largest_file(step_dir, "opt" if damage == "missing file" else "model")
  if damage == "flipped bytes":
    _flip(victim)
  else:
    os.remove(victim)
  capfd.readouterr()
  trainer.train_and_evaluate(make_config(tiny_root), workdir)  # the same command: resumes from step 6
  err = capfd.readouterr().err
  rel = os.path.relpath(victim, step_dir)
  want = "does not match its sha256" if damage == "flipped bytes" else "missing file"
  line = next(x for x in err.splitlines() if "is corrupt" in x)
  assert f"{step_dir} is corrupt" in line and rel in line and want in line and "falling back to step 6" in line
  assert "resume: " in err and "from step 6" in err
  quarantined = os.listdir(os.path.join(workdir, checkpointing.QUARANTINE))
  assert any(q.startswith("checkpoints-8-corrupt-") for q in quarantined), quarantined
  assert_same_state(reference, workdir, make_config(tiny_root))  # retrained 6 -> 8 to the same state


def test_every_checkpoint_corrupt_is_one_clear_error(tiny_root, reference, copy_of):
  workdir = copy_of(reference)
  for step in (6, 8):
    _flip(_largest_file(os.path.join(workdir, "checkpoints", str(step)), "model"))
  with pytest.raises(checkpointing.CheckpointError, match="no intact checkpoint") as e:
    trainer.train_and_evaluate(make_config(tiny_root), workdir)
  assert "\n" not in str(e.value) and "step 8" in str(e.value) and "step 6" in str(e.value)
  assert checkpointing.intact_steps(os.path.join(workdir, "checkpoints")) == []  # both quarantined, kept
  assert len(os.listdir(os.path.join(workdir, checkpointing.QUARANTINE))) == 2


def test_partial_and_incomplete_checkpoints_are_never_latest_or_best(tiny_root, reference, copy_of, capfd):
  """A step directory without its manifest (killed before sealing) and an orbax temporary directory, in
  both checkpoints/ and best/, with higher step numbers than any complete checkpoint."""
  workdir = copy_of(reference)
  latest, best = os.path.join(workdir, "checkpoints"), os.path.join(workdir, "best")
  best_step = checkpointing.intact_steps(best)[0]
  shutil.copytree(os.path.join(latest, "8"), os.path.join(latest, "10"))
  os.remove(os.path.join(latest, "10", checkpointing.MANIFEST))
  shutil.copytree(os.path.join(best, str(best_step)), os.path.join(best, "12"))
  os.remove(os.path.join(best, "12", checkpointing.MANIFEST))
  shutil.copytree(os.path.join(latest, "8"), os.path.join(latest, "14.orbax-checkpoint-tmp-123"))
  cfg = make_config(tiny_root)
  init = models.init_variables(models.build_model(cfg), jax.random.key(0), cfg)
  # Evaluation (read-only): skips them, changes nothing.
  _, _, step = checkpointing.restore_model(workdir, init, which="best")
  assert step == best_step
  _, _, step = checkpointing.restore_model(workdir, init, which="latest")
  assert step == 8 and os.path.isdir(os.path.join(latest, "10"))
  # Training: removes the temporary directory, quarantines the incomplete steps, says so.
  capfd.readouterr()
  ckpts = checkpointing.Checkpoints(workdir)
  try:
    assert ckpts.latest_step() == 8 and ckpts.best_step() == best_step
  finally:
    ckpts.close()
  err = capfd.readouterr().err
  assert "partial write of a killed process" in err and err.count("has no MANIFEST.json") == 2
  assert sorted(os.listdir(latest)) == ["6", "8"]


def test_corrupt_best_checkpoint_evaluation_falls_back(tiny_root, reference, copy_of, capfd):
  workdir = copy_of(reference)
  best = os.path.join(workdir, "best")
  best_step = checkpointing.intact_steps(best)[0]
  _flip(_largest_file(os.path.join(best, str(best_step)), "model"))
  cfg = make_config(tiny_root)
  init = models.init_variables(models.build_model(cfg), jax.random.key(0), cfg)
  capfd.readouterr()
  _, _, step = checkpointing.restore_model(workdir, init, which="best")
  assert step == 8  # the newest intact latest checkpoint
  assert "is corrupt" in capfd.readouterr().err and os.path.isdir(os.path.join(best, str(best_step)))


def test_killed_between_latest_and_best_write_rewrites_best(tiny_root, reference, copy_of, capfd):
  """meta says the latest step was the best, but best/ lacks it (killed between the two writes)."""
  workdir = copy_of(reference)
  best = os.path.join(workdir, "best")
  best_step = checkpointing.intact_steps(best)[0]
  latest = os.path.join(workdir, "checkpoints")
  # Make the newest latest checkpoint the one whose best copy went missing.
  shutil.rmtree(os.path.join(latest, "8"))
  for s in checkpointing.intact_steps(latest):
    if s != best_step:
      shutil.rmtree(os.path.join(latest, str(s)))
  if not os.path.isdir(os.path.join(latest, str(best_step))):
    shutil.copytree(os.path.join(best, str(best_step)), os.path.join(latest, str(best_step)))
  shutil.rmtree(os.path.join(best, str(best_step)))
  cfg = make_config(tiny_root)
  cfg.train.num_steps = best_step  # nothing to train: only the resume and the test stage
  capfd.readouterr()
  results = trainer.train_and_evaluate(cfg, workdir)
  assert "its best/ copy was not written" in capfd.readouterr().err
  assert checkpointing.intact_steps(best) == [best_step] and results["best_step"] == best_step


def test_a_figure_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
  """save_figure: a PNG at the path and nothing else; a write that fails leaves the previous file as it was, no
  temporary file, and the figure closed."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt
  from matplotlib.figure import Figure
  from flexloc_jax.runtime.figures import save_figure
  path = tmp_path / "sub" / "fig.png"
  fig, ax = plt.subplots()
  ax.plot([0, 1], [1, 0])
  assert save_figure(fig, str(path)) == str(path)
  assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and os.listdir(path.parent) == ["fig.png"]
  assert not plt.fignum_exists(fig.number)
  before = path.read_bytes()

  def broken(self, fname, **kw):
    with open(fname, "wb") as fh:
      fh.write(b"\x89PNG half")
    raise OSError(28, "No space left on device")

  monkeypatch.setattr(Figure, "savefig", broken)
  fig2, _ = plt.subplots()
  with pytest.raises(OSError, match="No space left"):
    save_figure(fig2, str(path))
  assert path.read_bytes() == before and os.listdir(path.parent) == ["fig.png"]
  assert not plt.fignum_exists(fig2.number)
