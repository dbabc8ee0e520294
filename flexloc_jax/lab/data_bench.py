"""Data-path benchmark: SplitWriter speed, cache build frames/s, batches/s, and peak RSS vs dataset size.

  bin/bench_data --frames=1000 --workdir=/tmp/flexloc-bench     # prints one JSON object

It writes a synthetic split (random but valid GDTM content, real GDTM sizes: 270x480 camera JPEGs,
120x160 colour-mapped depth, (1056, 6) audio, (256, 16) radar held for 4 frames) with `gdtm.SplitWriter`
at 1x and 4x the frame count, and preprocesses it with the `cpu` size data config. Every measurement that
reports memory runs in a fresh subprocess (`--child=...`), whose peak RSS is VmHWM of /proc/self/status,
so the measurements do not contaminate each other. These are benchmarks, not timed tests.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import cv2
import numpy as np

T0_MS = 1_700_000_000_000
STEP_MS = 66
RADAR_HOLD = 4  # The radar runs at ~4 Hz on a 15 Hz grid: each heatmap is written under ~4 timestamps.


def _rss_mb() -> tuple:
  """(current RSS, peak RSS) of this process in MB, from /proc/self/status."""
  cur = peak = float("nan")
  with open("/proc/self/status") as fh:
    for line in fh:
      if line.startswith("VmRSS:"):
        cur = int(line.split()[1]) / 1024
      elif line.startswith("VmHWM:"):
        peak = int(line.split()[1]) / 1024
  return cur, peak


def _random_rotation(rng) -> np.ndarray:
  q = rng.standard_normal(4)
  x, y, z, w = q / np.linalg.norm(q)
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def write_synthetic_split(split_dir: str, num_frames: int, seed: int = 0) -> dict:
  """Writes a split of `num_frames` frames with SplitWriter; returns {'seconds', 'frames_per_s'}."""
  from flexloc_jax.data import gdtm
  rng = np.random.default_rng(seed)
  nodes = [{"id": i, "position": [2.5 * np.cos(2.1 * i), 1.0, 2.5 * np.sin(2.1 * i)],
            "rotation": _random_rotation(rng).reshape(-1).tolist()} for i in range(3)]
  yy, xx = np.mgrid[0:270, 0:480].astype(np.float32)
  # One smooth background per node; frames shift it and draw the car, so JPEG sizes are realistic.
  bases = [np.clip(np.stack([110 + 70 * np.sin(xx / rng.uniform(20, 60) + c) + 30 * np.cos(yy / rng.uniform(15, 40))
                             for c in range(3)], -1), 0, 255).astype(np.uint8) for _ in range(3)]
  depth_bases = [cv2.applyColorMap(np.clip(yy[:120, :160] * 2 + rng.uniform(0, 40), 0, 255).astype(np.uint8),
                                   cv2.COLORMAP_JET) for _ in range(3)]
  noise = rng.integers(-6, 7, (8, 270, 480, 3), dtype=np.int16)
  t = time.perf_counter()
  with gdtm.SplitWriter(split_dir) as w:
    radar = {}
    for k in range(num_frames):
      ts = T0_MS + STEP_MS * k
      a = 2 * np.pi * k / 300
      car = [1.2 * np.cos(a), 0.06, 1.4 * np.sin(a)]
      if rng.random() < 0.003 and k > 0:
        car = [float("nan")] * 3  # Rare mocap dropout.
      w.write_mocap(ts, nodes, car)
      for n in (1, 2, 3):
        img = np.roll(bases[n - 1], k % 480, axis=1)
        img = np.clip(img + noise[k % 8], 0, 255).astype(np.uint8)
        cx, cy = int(240 + 200 * np.cos(a + n)), int(150 + 80 * np.sin(a + n))
        cv2.rectangle(img, (cx - 20, cy - 10), (cx + 20, cy + 10), (30, 30, 200), -1)
        w.write_zed(ts, n, img)
        dep = depth_bases[n - 1].copy()
        cv2.circle(dep, (cx // 3, cy // 2), 8, (0, 0, 0), -1)
        w.write_realsense_depth(ts, n, dep)
        w.write_respeaker(ts, n, (0.1 * rng.standard_normal((1056, 6))).astype(np.float32), direction=int(k % 360))
        if k % RADAR_HOLD == 0:
          radar[n] = (4353 + 705 * rng.standard_normal((256, 16))).astype(np.float32)
        w.write_mmwave(ts, n, radar[n])
  dt = time.perf_counter() - t
  return {"seconds": dt, "frames_per_s": num_frames / dt}


def _data_config():
  from flexloc_jax import config as config_lib
  return config_lib.get_config("cln", "cpu").data


def child_build(split_dir: str, cache_root: str) -> dict:
  from flexloc_jax.data import pipeline
  base = _rss_mb()[0]
  t = time.perf_counter()
  split = pipeline.open_split(split_dir, _data_config(), cache_root=cache_root, progress=False)
  dt = time.perf_counter() - t
  cur, peak = _rss_mb()
  return {"frames": len(split), "seconds": dt, "frames_per_s": len(split) / dt, "rss_base_mb": base,
          "peak_rss_mb": peak}


def child_iterate(split_dir: str, cache_root: str, batch_size: int, epochs: int) -> dict:
  from flexloc_jax.data import pipeline
  split = pipeline.open_split(split_dir, _data_config(), cache_root=cache_root, progress=False)
  base = _rss_mb()[0]
  it = pipeline.BatchIterator(split, batch_size, shuffle=True, seed=0)
  n = epochs * len(it)
  next(it)  # Warm-up (first page faults of the mappings).
  t = time.perf_counter()
  checksum = 0.0
  for _ in range(n):
    b = next(it)
    checksum += float(b["target"][0, 0])
  dt = time.perf_counter() - t
  cur, peak = _rss_mb()
  return {"frames": len(split), "batches": n, "batches_per_s": n / dt, "frames_per_s": n * batch_size / dt,
          "rss_base_mb": base, "peak_rss_mb": peak, "cache_mb": _dir_mb(split.cache_dir)}


def _dir_mb(path: str) -> float:
  return sum(e.stat().st_size for e in os.scandir(path)) / 2 ** 20


def _run_child(*args) -> dict:
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository
  env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
  out = subprocess.run([sys.executable, "-m", "flexloc_jax.lab.data_bench", *args], check=True, capture_output=True,
                       text=True, env=env)
  return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--frames", type=int, default=1000, help="frames of the 1x split (the 4x split has 4 times more)")
  p.add_argument("--batch_size", type=int, default=32, help="batch size of the batches/s measurement (cpu size)")
  p.add_argument("--epochs", type=int, default=1, help="shuffled epochs iterated per RSS measurement")
  p.add_argument("--workdir", default="/tmp/flexloc-data-bench", help="scratch directory (removed first)")
  p.add_argument("--keep", action="store_true", help="keep the workdir afterwards")
  p.add_argument("--child", choices=["build", "iterate"], help=argparse.SUPPRESS)
  p.add_argument("--split", help=argparse.SUPPRESS)
  p.add_argument("--cache_root", help=argparse.SUPPRESS)
  a = p.parse_args(argv)
  if a.child == "build":
    print(json.dumps(child_build(a.split, a.cache_root)))
    return
  if a.child == "iterate":
    print(json.dumps(child_iterate(a.split, a.cache_root, a.batch_size, a.epochs)))
    return

  shutil.rmtree(a.workdir, ignore_errors=True)
  os.makedirs(a.workdir)
  result = {"config_size": "cpu", "batch_size": a.batch_size}
  try:
    for scale in (1, 4):
      split_dir = os.path.join(a.workdir, f"x{scale}", "train")
      cache_root = os.path.join(a.workdir, f"x{scale}", ".cache")
      w = write_synthetic_split(split_dir, scale * a.frames, seed=scale)
      b = _run_child("--child=build", f"--split={split_dir}", f"--cache_root={cache_root}")
      i = _run_child("--child=iterate", f"--split={split_dir}", f"--cache_root={cache_root}",
                     f"--batch_size={a.batch_size}", f"--epochs={a.epochs}")
      result[f"x{scale}"] = {"frames": scale * a.frames, "writer_frames_per_s": round(w["frames_per_s"], 1),
                             "build_frames_per_s": round(b["frames_per_s"], 1),
                             "build_peak_rss_mb": round(b["peak_rss_mb"], 1),
                             "iterate_batches_per_s": round(i["batches_per_s"], 1),
                             "iterate_peak_rss_mb": round(i["peak_rss_mb"], 1),
                             "iterate_rss_after_open_mb": round(i["rss_base_mb"], 1),
                             "cache_mb": round(i["cache_mb"], 1)}
    result["pipeline.batches_per_s"] = result["x1"]["iterate_batches_per_s"]
    result["cache_build_frames_per_s"] = result["x1"]["build_frames_per_s"]
    result["peak_rss_mb"] = {"x1": result["x1"]["iterate_peak_rss_mb"], "x4": result["x4"]["iterate_peak_rss_mb"]}
  finally:
    if not a.keep:
      shutil.rmtree(a.workdir, ignore_errors=True)
  print(json.dumps(result))


if __name__ == "__main__":
  main()
