"""The data layer's silent-wrong-result cases through bin/train and bin/evaluate (slow tier: each starts jax in a
subprocess). Library-level checks of the same rules, with independent expected values, are in
test_data_integrity.py."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from relhelp import ROOT, env, run_train, train_cmd
from test_data_integrity import _jitter_mocap, _shift_node_clocks

pytestmark = pytest.mark.slow


def _copy_root(tiny_root: str, dst: str, with_cache: bool = False) -> str:
  shutil.copytree(tiny_root, dst, ignore=None if with_cache else shutil.ignore_patterns(".cache"))
  return dst


def _no_training(workdir: str) -> None:
  ckpt = os.path.join(workdir, "checkpoints")
  assert not os.path.isdir(ckpt) or not [n for n in os.listdir(ckpt) if n.isdigit()]
  assert not os.path.exists(os.path.join(workdir, "results.json"))


def test_train_refuses_node_clocks_an_hour_off(tiny_root, tmp_path):
  root = _copy_root(tiny_root, str(tmp_path / "data"))
  _shift_node_clocks(os.path.join(root, "train"), -3_600_000)
  out = run_train(str(tmp_path / "run"), root)
  err = out.stderr.strip().splitlines()
  assert out.returncode == 1, out.stderr[-2000:]
  assert err[-1].startswith("error: ") and "frames (0.0%) have any sensor" in err[-1], err[-3:]
  assert "data.min_sensor_fraction=0.9" in err[-1] and os.path.join(root, "train") in err[-1]
  assert not [line for line in err if line.startswith("Traceback")]
  _no_training(str(tmp_path / "run"))


def test_train_names_a_renamed_dataset(tiny_root, tmp_path):
  import h5py
  root = _copy_root(tiny_root, str(tmp_path / "data"))
  path = os.path.join(root, "val", "node_1", "mmwave.hdf5")
  with h5py.File(path, "a") as f:
    for key in f.keys():
      f.move(f"{key}/node_1/range_doppler", f"{key}/node_1/range_doppler2")
  out = run_train(str(tmp_path / "run"), root)
  last = out.stderr.strip().splitlines()[-1]
  assert out.returncode == 1 and last.startswith("error: ") and path in last and "'node_1/range_doppler'" in last, last
  _no_training(str(tmp_path / "run"))


def _evaluate(workdir: str, root: str, out: str) -> subprocess.CompletedProcess:
  cmd = [sys.executable, os.path.join(ROOT, "bin", "evaluate"), f"--workdir={workdir}", f"--data_root={root}",
         f"--out={out}", "--nosubsets", "--nosummary"]
  return subprocess.run(cmd, capture_output=True, text=True, env=env(), timeout=600)


def test_evaluate_rebuilds_a_corrupted_cache_and_reports_the_intact_numbers(tiny_root, reference, tmp_path):
  root = _copy_root(tiny_root, str(tmp_path / "data"))
  first = _evaluate(reference, root, str(tmp_path / "eval1"))
  assert first.returncode == 0, first.stderr[-2000:]
  (cache,) = [d for d in os.listdir(os.path.join(root, ".cache")) if d.startswith("test-")]
  target = os.path.join(root, ".cache", cache, "target.npy")
  offset = np.load(target, mmap_mode="r").offset
  with open(target, "r+b") as fh:  # the low mantissa byte of every fourth float32 target
    data = bytearray(fh.read())
    for i in range(offset, len(data), 16):
      data[i] ^= 0xA5
    fh.seek(0)
    fh.write(data)
  second = _evaluate(reference, root, str(tmp_path / "eval2"))
  assert second.returncode == 0, second.stderr[-2000:]
  lines = [line for line in second.stderr.splitlines() if "rebuilding" in line]
  assert len(lines) == 1 and target in lines[0] and "checksum mismatch" in lines[0], lines
  a = json.load(open(tmp_path / "eval1" / "report.json"))
  b = json.load(open(tmp_path / "eval2" / "report.json"))
  assert a["aggregate"] == b["aggregate"]


def test_pretraining_groups_jittered_mocap_into_views(tiny_root, tmp_path):
  """The tiny train split's mocap with OptiTrack-like noise (0.2 mm, 0.02 degrees per frame): pretraining finds its
  view 0 whole (it refused with "view 0 has 1 frames" when every frame was its own view)."""
  root = _copy_root(tiny_root, str(tmp_path / "data"))
  _jitter_mocap(os.path.join(root, "train"), 0.0002, 0.02, seed=3)
  cmd = train_cmd(str(tmp_path / "run"), root) + ["--config.pretrain.enabled=True"]
  out = subprocess.run(cmd, capture_output=True, text=True, env=env(), timeout=900)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "backbone, 4 steps on 24 frames of train view 0" in out.stderr  # tiny: 24 frames per view
  cache = os.path.join(root, ".cache")
  meta = [json.load(open(os.path.join(cache, d, "meta.json"))) for d in os.listdir(cache) if d.startswith("train-")]
  assert len(meta) == 1 and meta[0]["num_views"] == 4, meta[0]["view_names"]  # tiny: 4 train views
  assert meta[0]["view_names"] == sorted(meta[0]["view_names"])  # named from views.json despite the noise
