"""bin/bench_malloc: one process per malloc setting, JSON lines out; bad settings exit non-zero."""
import json
import os
import subprocess
import sys

import pytest

from flexloc_jax.runtime import malloc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "bin", "bench_malloc")


def test_bad_setting_is_a_one_line_error():
  res = subprocess.run([sys.executable, BIN, "--settings=1,lots"], capture_output=True, text=True, timeout=120)
  assert res.returncode != 0
  assert res.stderr.strip().splitlines()[-1] == "--settings: 'lots' is not `default` or an arena count >= 1"
  assert not res.stdout.strip()


@pytest.mark.slow
@pytest.mark.skipif(malloc.glibc() is None, reason="arena counts need glibc malloc")
def test_two_settings_each_in_its_own_process():
  res = subprocess.run([sys.executable, BIN, "--size=tiny", "--settings=1,default", "--repeats=1", "--steps=3"],
                       capture_output=True, text=True, timeout=900)
  assert res.returncode == 0, res.stderr[-2000:]
  lines = [json.loads(x) for x in res.stdout.strip().splitlines()]
  rows, summary = lines[:-1], lines[-1]["summary"]
  assert [r["setting"] for r in rows] == ["1", "default"]
  for r in rows:
    assert r["train_samples_per_s"] > 0 and r["faults_per_step"] >= 0 and len(r["infer_batch1_ms"]) == 2
  assert summary["1"]["train_samples_per_s"] == [rows[0]["train_samples_per_s"]]
