"""A careless user's faults, each one line and a non-zero exit: bad model widths and counts (before any compute),
bin/evaluate --batch_size=0, a read-only data root without a cache, a disk that fills up mid-run (the one line
without orbax's tracebacks, the last sealed checkpoint kept); and an interrupted bin/simulate leaves no
temporary directory behind on the next run."""
from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from relhelp import ROOT, UNSHARE, env, make_config, train_cmd
from flexloc_jax.eval import evaluate, runs
from flexloc_jax.runtime import checkpointing
from flexloc_jax.validation import validate_config


def _bin(name: str, *args, timeout: float = 120, **kwargs):
  return subprocess.run([sys.executable, os.path.join(ROOT, "bin", name), *args], capture_output=True, text=True,
                        env=env(), timeout=timeout, **kwargs)


def _one_line(proc) -> str:
  lines = proc.stderr.strip().splitlines()
  assert proc.returncode == 1 and len(lines) == 1, (proc.returncode, lines[-20:])
  return lines[0]




def test_bad_model_width_is_one_line_through_bin_summary_and_bin_train(tiny_root, tmp_path):
  """token_dim=-5 gave a traceback in bin/summary; fusion_heads=0 trained and died at the first save (the other
  widths and counts: the library test below)."""
  line = _one_line(_bin("summary", "--config=configs/condconv.py:tiny", "--config.model.token_dim=-5", cwd=ROOT))
  assert line == "error: config.model.token_dim: expected >= 1, got -5", line
  workdir = str(tmp_path / "run")
  out = subprocess.run(train_cmd(workdir, tiny_root) + ["--config.model.fusion_heads=0"], capture_output=True,
                       text=True, env=env(), timeout=120)
  assert _one_line(out) == "error: config.model.fusion_heads: expected >= 1, got 0"
  assert not os.path.exists(workdir)


@pytest.mark.parametrize("key, value", [
    ("model.token_dim", 0), ("model.cnn_widths", (16, 0, 64, 64)), ("model.cnn_widths", ()),
    ("model.cnn_features", -1), ("model.fusion_heads", 0), ("model.fusion_depth", 0), ("model.fusion_dim_head", 0),
    ("model.vit_dim", 0), ("model.vit_heads", 0), ("model.vit_depth", 0), ("model.vit_dim_head", -2),
    ("model.adapter_hidden", 0), ("model.num_kernels", 0), ("model.kernel_size", 0), ("model.hyper_hidden", (64, 0)),
    ("model.pose_expand_hidden", 0), ("model.pose_context_tokens", 0), ("model.resnet_width", 0), ("model.resnet_frozen_stages", 5),
    ("model.head_hidden", -1), ("model.image_patch", (16, 0)), ("model.fusion_mlp_ratio", 0),
    ("model.dropout", 1.0), ("model.mean_scale_cm", 0.0), ("model.late_mean_scale_cm", (400.0, 0.0, 600.0)),
    ("data.num_nodes", 0), ("data.audio_channels", 0), ("pretrain.frames", 0), ("pretrain.learning_rate", 0.0),
    ("train.cln_lr_scale", 0.0),
])
def test_every_width_and_count_is_checked_before_any_compute(key, value):
  cfg = make_config("unused")
  section, name = key.split(".")
  setattr(cfg[section], name, value)
  with pytest.raises(ValueError, match=rf"^config\.{key}: expected ") as e:
    validate_config(cfg)
  assert "\n" not in str(e.value)


def test_bin_evaluate_batch_size_zero_is_an_error(tmp_path):
  line = _one_line(_bin("evaluate", f"--workdir={tmp_path}", "--batch_size=0"))
  assert line == ("error: --batch_size: expected an integer >= 1 (or no flag: config.train.eval_batch_size), "
                  "got 0"), line
  with pytest.raises(ValueError, match="--batch_size: expected an integer >= 1"):
    evaluate.evaluate([str(tmp_path)], batch_size=-3)


@pytest.mark.skipif(not UNSHARE, reason="needs unshare (user + mount namespace) for a read-only bind mount")
def test_readonly_data_root_without_cache_says_to_set_the_cache_dir(tiny_root, tmp_path):
  """bin/train and bin/evaluate's split opening on a read-only copy of the dataset without its .cache."""
  src, ro = str(tmp_path / "src"), str(tmp_path / "ro")
  shutil.copytree(tiny_root, src, ignore=shutil.ignore_patterns(".cache"))
  os.makedirs(ro)
  workdir = str(tmp_path / "run")
  train = " ".join(train_cmd(workdir, ro))
  split = (f"{sys.executable} -c 'import sys, tiny; from flexloc_jax.eval import runs; "
           f"runs.open_eval_split(tiny.make_config(sys.argv[1]), \"test\")' {ro}")
  script = (f"mount --bind {src} {ro} && mount -o remount,bind,ro {ro} && "  # both at once: 2 cores
            f"{{ {{ {train} 2>{tmp_path}/train.err; echo $? >{tmp_path}/train.rc; }} & "
            f"PYTHONPATH={ROOT}:{ROOT}/tests {split} 2>{tmp_path}/eval.err; echo $? >{tmp_path}/eval.rc; wait; }}")
  subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script], env=env(), check=True,
                 timeout=300)
  for name, hint in (("train", "set data.cache_dir (--config.data.cache_dir=DIR) to a writable directory"),
                     ("eval", "set --cache_dir to a writable directory")):
    err = open(tmp_path / f"{name}.err").read().strip()
    assert int(open(tmp_path / f"{name}.rc").read()) == 1, (name, err)
    last = err.splitlines()[-1]
    assert hint in last and "no preprocessing cache yet" in last and f"{ro}/.cache cannot be created" in last, last
  assert len(open(tmp_path / "train.err").read().strip().splitlines()) == 1
  assert not os.path.exists(os.path.join(src, ".cache"))


def test_disk_full_inside_a_save_is_one_line_and_keeps_the_last_sealed_step(tmp_path, monkeypatch):
  """Orbax reports tensorstore's ENOSPC as a ValueError with the whole tensorstore spec; the save removes its
  partial write and raises one line naming the workdir and the kept step."""
  import orbax.checkpoint as ocp
  workdir = str(tmp_path / "run")
  latest = os.path.join(workdir, "checkpoints")
  ckpts = checkpointing.Checkpoints(workdir, keep=1)
  state = {"params": {"w": np.zeros(3, np.float32)}, "batch_stats": {}}
  ckpts.save(2, state, {"step": np.int32(2)}, {}, {"step": 2})

  def full(self, step, *args, **kwargs):
    os.makedirs(os.path.join(latest, f"{step}.orbax-checkpoint-tmp-1234", "model"))
    raise ValueError("RESOURCE_EXHAUSTED: Error opening \"zarr\" driver: Failed to write 195 bytes to file 77: No "
                     "space left on device [os_error_code='28'] [tensorstore_spec='{\"context\":{}}']\nmore")

  monkeypatch.setattr(ocp.CheckpointManager, "save", full)
  with pytest.raises(checkpointing.CheckpointWriteError) as e:
    ckpts.save(4, state, {"step": np.int32(4)}, {}, {"step": 4})
  msg = str(e.value)
  assert msg == (f"workdir {workdir}: no space left on device while writing checkpoint checkpoints/4; its partial "
                 "files were removed and the last sealed checkpoint (step 2) is kept; free space, then rerun the "
                 "same command to resume"), msg
  assert e.value.errno == 28 and os.listdir(latest) == ["2"] and checkpointing.intact_steps(latest) == [2]
  ckpts.wait()  # the trainer's cleanup after the failure: silent
  ckpts.close()


def _dead_pid() -> int:
  proc = subprocess.Popen(["true"])
  proc.wait()
  return proc.pid


def test_simulate_removes_stale_temporary_directories_of_dead_runs(tmp_path):
  out = tmp_path / "data"
  out.mkdir()  # the run below is refused (out exists): the removal comes first, and costs no simulation
  dead = tmp_path / f".data.tmp-{_dead_pid()}-0123abcd"
  live = tmp_path / f".data.tmp-{os.getpid()}-89abcdef"
  other = tmp_path / f".other.tmp-{_dead_pid()}-0123abcd"
  for d in (dead, live, other):
    (d / ".jobs").mkdir(parents=True)
  line = _one_line(_bin("simulate", f"--out={out}", "--preset=tiny"))
  assert "already exists" in line
  assert not dead.exists() and live.exists() and other.exists()  # a live run's and another dataset's stay


# slow: a bin/simulate run killed and one to the end. By default the test above removes a dead run's directory.
@pytest.mark.slow
def test_interrupted_simulate_leaves_no_temporary_directory_after_the_next_run(tmp_path):
  out = str(tmp_path / "data")
  cmd = [sys.executable, os.path.join(ROOT, "bin", "simulate"), f"--out={out}", "--preset=tiny"]
  proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env())
  deadline = time.monotonic() + 120
  while not glob.glob(f"{tmp_path}/.data.tmp-{proc.pid}-*/.jobs/*") and time.monotonic() < deadline:
    time.sleep(0.05)
  proc.kill()
  proc.wait()
  assert glob.glob(f"{tmp_path}/.data.tmp-{proc.pid}-*"), os.listdir(tmp_path)  # left behind by the kill
  again = _bin("simulate", f"--out={out}", "--preset=tiny", timeout=300)
  assert again.returncode == 0, again.stderr[-2000:]
  assert sorted(os.listdir(tmp_path)) == ["data"]
  assert sorted(os.listdir(out)) == ["test", "train", "val", "views.json"]


# slow: bin/train twice on a small tmpfs that a filler fills mid-run. By default the test above checks the save's
# one line on a (simulated) full disk.
@pytest.mark.slow
@pytest.mark.skipif(not UNSHARE, reason="needs unshare (user + mount namespace) to mount a small tmpfs")
def test_disk_full_mid_run_is_one_line_and_the_rerun_resumes(tiny_root, tmp_path):
  mnt = str(tmp_path / "mnt")
  os.makedirs(mnt)
  workdir = os.path.join(mnt, "run")
  train = " ".join(train_cmd(workdir, tiny_root))
  sealed = os.path.join(workdir, "checkpoints", "2", checkpointing.MANIFEST)
  script = (f"mount -t tmpfs -o size=20m none {mnt} && "
            f"{{ {train} 2>{tmp_path}/full.err & pid=$!; "
            f"while [ ! -f {sealed} ] && kill -0 $pid 2>/dev/null; do sleep 0.05; done; "
            f"dd if=/dev/zero of={mnt}/fill bs=64k 2>/dev/null; wait $pid; echo $? >{tmp_path}/full.rc; "
            f"ls -A {workdir}/checkpoints {workdir}/best >{tmp_path}/full.ls 2>&1; "
            f"rm {mnt}/fill; {train} 2>{tmp_path}/again.err; echo $? >{tmp_path}/again.rc; "
            f"ls -A {workdir}/checkpoints >{tmp_path}/again.ls; }}")
  subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script], env=env(), check=True,
                 timeout=600)
  err = open(tmp_path / "full.err").read()
  assert int(open(tmp_path / "full.rc").read()) == 1, err[-3000:]
  assert "Traceback" not in err and "orbax" not in err, err[-3000:]
  errors = [line for line in err.splitlines() if line.startswith("error:")]
  assert len(errors) == 1 and err.strip().splitlines()[-1] == errors[0], err[-3000:]
  assert (f"error: workdir {workdir}: no space left on device while writing checkpoint " in errors[0]
          and "the last sealed checkpoint (step 2) is kept" in errors[0]), errors[0]
  assert "orbax-checkpoint-tmp" not in open(tmp_path / "full.ls").read()  # the partial write was removed
  again = open(tmp_path / "again.err").read()
  assert int(open(tmp_path / "again.rc").read()) == 0, again[-3000:]
  assert "from step 2" in again
  assert open(tmp_path / "again.ls").read().split() == ["6", "8"]
