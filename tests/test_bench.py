"""bin/bench's measurement helpers (flexloc_jax.lab.bench). The benchmark prints figures; these tests only check
that what it measures is what it says, never a speed."""
import jax
import numpy as np
import pytest

from flexloc_jax.lab import bench
from flexloc_jax.train.steps import draw_modality_keep


def test_full_keep_keys_keep_every_modality():
  keys = bench.full_keep_keys(4, 0.5, 3)
  for k in keys:  # the train step's own draw, from the same rng split
    keep = draw_modality_keep(jax.random.split(k)[0], 1, 4, 0.5)
    assert bool(np.all(np.asarray(keep)))


def test_matmul_peak_is_a_rate():
  peak = bench.matmul_peak(n=256, reps=2)
  assert np.isfinite(peak) and peak > 1e6  # FLOP/s of a 256^3 matmul: anything real is above 1 MFLOP/s


@pytest.mark.slow
def test_bench_runs_at_tiny_size():
  # Two sizes in one run, as --size=all does (the tiny size twice: the second pass is the second size's loop).
  seen = []
  out = bench.run(("tiny", "tiny"), peer=False, pipeline_check=False, variants=("early", "condconv"),
                  on_partial=lambda o: seen.append(sorted(o)))
  # The partial results after the peak and after each size, so a run that dies late keeps what it measured.
  assert seen == [["machine", "matmul_peak_flops"]] + [["machine", "matmul_peak_flops", "tiny"]] * 2
  t = out["tiny"]
  assert t["compiles_per_100_steps"] == 1  # varied masks and dropout draws never recompile
  for v in ("early", "condconv"):
    assert t["train"][v]["samples_per_s"] > 0 and 0 < t["train"][v]["mfu"] < 1
  assert t["overhead"]["condconv_over_early"] > 0
  for key in ("infer", "infer_in_bench_process"):
    assert t[key]["batch1_ms"] > 0 and t[key]["batch64_samples_per_s"] > 0
  parts = t["profile"]["condconv"]
  assert {"backbone_camera", "fusion", "head_and_loss", "optimizer_update"} <= set(parts)
  rates = parts["achieved_gflops_per_s"]
  assert set(rates) == set(parts) - {"sum_of_parts", "achieved_gflops_per_s"} and all(r > 0 for r in rates.values())
  assert out["peak_rss_mb"] > 0 and out["matmul_peak_flops"] > 0


@pytest.mark.slow  # ~25 s (two tiny compiles in a subprocess); bench.run at tiny size (slow too) covers it as well
def test_fresh_process_inference_reports_both_batches():
  """bench.bench_infer_fresh runs the eval step in a subprocess and returns its JSON line."""
  out = bench.bench_infer_fresh("tiny", reps=1)
  assert out["batch1_ms"] > 0 and out["batch64_samples_per_s"] > 0


def test_conv_impl_times_both_convolutions():
  """bench.conv_impl: the SmallCNN's fwd + bwd with XLA's convolution and with patch_conv (same weights)."""
  import types
  from flexloc_jax import config as config_lib
  from flexloc_jax import models
  cfg = config_lib.get_config("condconv", "tiny")
  cfg.model.image_backbone = "cnn"
  v = types.SimpleNamespace(cfg=cfg, model=types.SimpleNamespace(spec=models.ModelSpec.from_config(cfg)))
  out = bench.conv_impl(v, reps=1)
  assert out["images"] == bench.BATCH["tiny"] * cfg.data.num_nodes
  assert out["xla_s"] > 0 and out["patches_s"] > 0
  assert out["xla_over_patches"] == pytest.approx(out["xla_s"] / out["patches_s"])


@pytest.mark.slow
def test_skip_dropped_times_both_settings(monkeypatch):
  """bench.skip_dropped: condconv steps running and skipping the dropped encoders, at tiny size with the
  SmallCNN (the config restored afterwards)."""
  from flexloc_jax import config as config_lib
  orig = config_lib.get_config

  def cnn(cond, size):
    c = orig(cond, size)
    c.model.image_backbone = "cnn"
    return c
  monkeypatch.setattr(config_lib, "get_config", cnn)
  out = bench.skip_dropped("tiny", steps=3)
  assert config_lib.get_config is cnn
  assert out["run_s"] > 0 and out["skip_s"] > 0
  assert out["run_over_skip"] == pytest.approx(out["run_s"] / out["skip_s"])


@pytest.mark.slow  # two tiny compiles
def test_resnet_conv_times_winograd_and_xla():
  """bench.resnet_conv at tiny size (ResNet-18 camera/depth backbones): both conv impls stepped in turn."""
  out = bench.resnet_conv("tiny", steps=3)
  assert out["xla_s"] > 0 and out["winograd_s"] > 0
  assert out["xla_over_winograd"] == pytest.approx(out["xla_s"] / out["winograd_s"])


def test_resnet18_conv_ops_times_the_three_convolutions():
  """bench.resnet18_conv_ops on one small layer: forward, input gradient and filter gradient, each as ms and
  as 2 * MACs / time."""
  mesh = jax.make_mesh((1,), ("data",), devices=jax.devices()[:1])
  out = bench.resnet18_conv_ops(mesh, reps=1, convs=(("small", 9, 11, 3, 4, 3, 2),))
  row = out["small"]
  macs = 5 * 6 * 9 * 3 * 4 * 4  # output 5x6 (stride 2, pad 1) x kernel taps x Cin x Cout x batch 4
  for op in ("fwd", "dx", "dk", "dk_patches"):
    assert row[f"{op}_ms"] > 0
    assert row[f"{op}_gflops"] == pytest.approx(2 * macs / (row[f"{op}_ms"] / 1e3) / 1e9)


def test_winograd_layers_times_every_tile_of_3x3_stride_1_layers():
  """bench.winograd_layers on small layers and two batches: each 3x3 stride-1 layer gets tiles 0
  (patch_conv), 2 and 4 and conv_patch_grad timed, and the rule's pick; other layers are left out."""
  mesh = jax.make_mesh((1,), ("data",), devices=jax.devices()[:1])
  out = bench.winograd_layers(mesh, batches=(2, 1), reps=1,
                              convs=(("s1", 8, 10, 3, 4, 3, 1), ("s2", 8, 10, 3, 4, 3, 2)))
  assert list(out) == ["s1_b2", "s1_b1"]
  assert out["s1_b1"]["winograd_tile"] == 4 and out["s1_b1"]["patch_grad_ms"] > 0
  row = out["s1_b2"]
  assert all(row[f"tile{t}_ms"] > 0 for t in (0, 2, 4))
  assert row["fastest_tile"] in (0, 2, 4) and row["winograd_tile"] == 4  # 2 * 8 * 10 / 3 >= 16


def test_max_pool_grad_times_both_pools():
  mesh = jax.make_mesh((1,), ("data",), devices=jax.devices()[:1])
  out = bench.max_pool_grad(mesh, reps=1, shape=(2, 9, 12, 4))
  assert out["flax_ms"] > 0 and out["ours_ms"] > 0
  assert out["flax_over_ours"] == pytest.approx(out["flax_ms"] / out["ours_ms"])


def test_flops_of_a_sharded_program_count_every_device():
  """bench._flops: XLA's cost analysis of an SPMD program is one device's share; summed over the devices it
  is the dense 2*M*K*N of a matmul whose rows are split over 2 host devices (a subprocess, for the 2 devices)."""
  import os
  import subprocess
  import sys
  code = """
import jax, jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec as P
from flexloc_jax.lab import bench
mesh = jax.make_mesh((2,), ('data',))
a = jax.device_put(jnp.ones((256, 128)), NamedSharding(mesh, P('data')))
b = jax.device_put(jnp.ones((128, 64)), NamedSharding(mesh, P()))
compiled = jax.jit(lambda a, b: a @ b).lower(a, b).compile()
print(bench._flops(compiled), bench._flops(compiled, mesh.size))
"""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2", "PYTHONPATH": root}
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
  assert res.returncode == 0, res.stderr[-2000:]
  one_device, total = (float(x) for x in res.stdout.split())
  assert total == 2 * 256 * 128 * 64 and one_device == total / 2


def test_the_accelerator_section_says_why_it_is_skipped_on_a_cpu():
  assert bench.accelerator() == {"skipped": "no accelerator: jax's backend is cpu"}


@pytest.mark.slow  # five tiny train-step compiles
def test_the_accelerator_section_measures_both_dtypes_when_forced_on_a_cpu():
  out = bench.accelerator("tiny", batch=4, steps=2, force=True)
  assert set(out["train"]) == {"condconv_float32", "condconv_bfloat16", "early_float32", "early_bfloat16",
                               "condconv_float32_winograd"}
  for key, t in out["train"].items():
    assert t["samples_per_s"] > 0 and t["flops_per_step"] > 0 and t["compile_s"] > 0
    assert t["compute_dtype"] == ("bfloat16" if "bfloat16" in key else "float32")
  assert out["train"]["condconv_float32_winograd"]["resnet_conv"] == "winograd"
  assert out["bfloat16_over_float32"]["condconv"] > 0 and out["winograd_over_default"] > 0
