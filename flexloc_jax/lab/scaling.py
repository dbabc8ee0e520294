"""Scaling of the sharded train step over fake CPU devices (`python -m flexloc_jax.lab.scaling [COUNTS...]`).

Study code: it measures the SPMD overhead of the library's train step; the library never imports it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Sequence

import jax
import numpy as np

from flexloc_jax import config as config_lib
from flexloc_jax.data.batch import host_inputs
from flexloc_jax.runtime import sharding
from flexloc_jax.train import setup


def _random_batch(config, rows: int, seed: int = 0) -> dict:
  """A host batch of the configured shapes with finite random values (timing only)."""
  rng = np.random.default_rng(seed)
  d = config.data
  n, m = d.num_nodes, len(d.modalities)
  shapes = {"camera": (*d.camera_hw, 3), "depth": tuple(d.depth_hw), "audio": (d.audio_channels, d.audio_len),
            "radar": tuple(d.radar_hw)}
  batch = {k: rng.integers(0, 256, (rows, n) + shapes[k], np.uint8) if k in ("camera", "depth")
           else rng.standard_normal((rows, n) + shapes[k]).astype(np.float32) for k in d.modalities}
  quat = rng.standard_normal((rows, n, 4))
  quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
  batch["pose7"] = np.concatenate([quat, rng.uniform(-2, 2, (rows, n, 3))], -1).astype(np.float32)
  batch["node_rot"] = np.broadcast_to(np.eye(3, dtype=np.float32), (rows, n, 3, 3)).copy()
  batch["node_pos"] = rng.uniform(-200, 200, (rows, n, 3)).astype(np.float32)
  batch["modality_mask"] = np.ones((rows, n, m), bool)
  batch["target"] = rng.uniform(-150, 150, (rows, 2)).astype(np.float32)
  batch["valid"] = np.ones(rows, bool)
  return batch


def _bench_worker(variant: str, size: str, batch_size: int, steps: int) -> dict:
  """Samples/s of the sharded train step over all visible devices (run in a child with fake devices)."""
  cfg = config_lib.get_config(variant, size)
  cfg.train.batch_size = cfg.train.eval_batch_size = batch_size
  run = setup.create(cfg, sharding.make_mesh(cfg), seed=0)
  state, step = run.state, run.train_step
  batch = sharding.shard_batch(host_inputs(_random_batch(cfg, batch_size)), run.batch_sharding, batch_size)
  base = jax.random.key(0)
  t0 = time.perf_counter()
  state, metrics = step(state, batch, jax.random.fold_in(base, 0))
  jax.block_until_ready(metrics)
  compile_s = time.perf_counter() - t0
  times = []
  for i in range(steps):
    t0 = time.perf_counter()
    state, metrics = step(state, batch, jax.random.fold_in(base, i + 1))
    jax.block_until_ready((state, metrics))
    times.append(time.perf_counter() - t0)
  # The median step: robust to other jobs on a shared machine.
  step_s = float(np.median(times))
  return {"devices": jax.device_count(), "batch_size": batch_size, "median_step_s": step_s,
          "min_step_s": float(np.min(times)), "samples_per_s": batch_size / step_s, "first_step_s": compile_s}


def scaling_benchmark(device_counts: Sequence[int] = (1, 4), *, variant: str = "condconv", size: str = "tiny",
                      batch_size: int = 16, steps: int = 30, timeout_s: float = 900) -> dict:
  """Samples/s (median step) of the sharded train step on 1..4 fake CPU devices at one global batch; one
  child process per device count.

  The fake devices (`--xla_force_host_platform_device_count`) share this machine's cores, so the work per step
  is the same at every count and the ideal is no change: `efficiency` = samples/s on the most devices /
  samples/s on the fewest measures the SPMD overhead (partitioning, collectives), not a speedup. On real
  accelerators the same program gives up to `devices` times the throughput. `variant` is a config variant
  (`config.VARIANTS`).
  """
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository
  rows = []
  for n in device_counts:
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}",
               JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    code = ("import json; from flexloc_jax.lab import scaling; "
            f"print(json.dumps(scaling._bench_worker({variant!r}, {size!r}, {batch_size}, {steps})))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout_s)
    if out.returncode:
      raise RuntimeError(f"benchmark child ({n} devices) failed: {out.stderr.strip().splitlines()[-1:]}")
    rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
  lo, hi = rows[0], rows[-1]
  return {"benchmark": "sharded train step, fake CPU devices sharing the host's cores (overhead, not speedup)",
          "variant": variant, "size": size, "global_batch": batch_size, "cores": os.cpu_count(),
          "runs": rows, "efficiency": hi["samples_per_s"] / lo["samples_per_s"],
          "efficiency_definition": f"samples/s on {hi['devices']} devices / samples/s on {lo['devices']}; ideal 1.0"}


if __name__ == "__main__":
  counts = tuple(int(v) for v in sys.argv[1:]) or (1, 4)
  print(json.dumps(scaling_benchmark(counts), indent=1))
