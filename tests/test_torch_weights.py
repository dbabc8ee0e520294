"""Numerical parity of the torchvision ResNet-18 loader (flexloc_jax.torch_weights) against torch itself.

A torchvision-style ResNet-18 in plain torch (flexloc_jax.torch_resnet) (torchvision is not a dependency), with the exact
torchvision state-dict key names. Its random weights and randomised BatchNorm statistics/affine are saved as
.safetensors (written by hand with struct + json + numpy, so no `safetensors` package is needed) and as .pth,
loaded into our Flax ResNet18 and compared on the same input: eval mode (running statistics) and one
train-mode step (batch statistics, running-statistics update). Needs CPU torch: `pip install -e '.[torch]'`.
"""
from __future__ import annotations

import json
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
tnn = torch.nn

from flexloc_jax import config as config_lib  # noqa: E402
from flexloc_jax import models  # noqa: E402
from flexloc_jax.models import weights as torch_weights  # noqa: E402
from flexloc_jax.nn.backbones import ResNet18  # noqa: E402
from flexloc_jax.lab.torch_resnet import TorchResNet18  # noqa: E402

INPUT_NCHW = (2, 3, 64, 96)
RTOL = 1e-4  # max |ours - torch| / max |torch|


def _torch_model(seed=0):
  """Random conv weights (torch default init) and randomised BN affine + running statistics."""
  torch.manual_seed(seed)
  model = TorchResNet18()
  g = torch.Generator().manual_seed(seed + 1)
  with torch.no_grad():
    for m in model.modules():
      if isinstance(m, tnn.BatchNorm2d):
        c = m.num_features
        m.weight.copy_(0.5 + torch.rand(c, generator=g))
        m.bias.copy_(0.2 * torch.randn(c, generator=g))
        m.running_mean.copy_(0.2 * torch.randn(c, generator=g))
        m.running_var.copy_(0.5 + 1.5 * torch.rand(c, generator=g))
        m.num_batches_tracked.fill_(int(torch.randint(1, 1000, (1,), generator=g)))
  return model.eval()


_TORCH_TO_ST = {torch.float32: "F32", torch.float64: "F64", torch.float16: "F16", torch.bfloat16: "BF16",
                torch.int64: "I64", torch.int32: "I32"}


def write_safetensors(path, state_dict, dtype=None):
  """The safetensors format by hand: u64 LE header length, JSON header (space-padded to 8), raw LE bytes.

  `dtype` (a torch float dtype) converts every floating tensor first, e.g. torch.bfloat16.
  """
  header, chunks, offset = {"__metadata__": {"format": "pt"}}, [], 0
  for name, t in state_dict.items():
    t = t.detach().cpu().contiguous()
    if dtype is not None and t.is_floating_point():
      t = t.to(dtype)
    data = (t.view(torch.int16).numpy() if t.dtype == torch.bfloat16 else t.numpy())
    data = data.astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
    header[name] = {"dtype": _TORCH_TO_ST[t.dtype], "shape": list(t.shape),
                    "data_offsets": [offset, offset + len(data)]}
    chunks.append(data)
    offset += len(data)
  head = json.dumps(header).encode()
  head += b" " * (-len(head) % 8)
  with open(path, "wb") as fh:
    fh.write(struct.pack("<Q", len(head)) + head + b"".join(chunks))


def _save_both(tmp_path, state_dict, stem="resnet18"):
  st, pth = str(tmp_path / f"{stem}.safetensors"), str(tmp_path / f"{stem}.pth")
  write_safetensors(st, state_dict)
  torch.save(state_dict, pth)
  return st, pth


# ---------------------------------------------------------------- our side
BB = "bb"  # The standalone module's variables are nested under one backbone name, as in FlexLoc.


@pytest.fixture(scope="module")
def ours():
  """(module, variables nested under BB) of a standalone width-64 ResNet18 (random init, to be overwritten)."""
  module = ResNet18(64)
  x = jnp.zeros((1, INPUT_NCHW[2], INPUT_NCHW[3], 3), jnp.float32)
  v = jax.jit(lambda k: module.init(k, x, train=False))(jax.random.key(0))
  return module, {"params": {BB: v["params"]}, "batch_stats": {BB: v["batch_stats"]}}


def _unwrap(variables):
  return {"params": variables["params"][BB], "batch_stats": variables["batch_stats"][BB]}


@pytest.fixture(scope="module")
def torch_model():
  return _torch_model()


@pytest.fixture(scope="module")
def files(tmp_path_factory, torch_model):
  return _save_both(tmp_path_factory.mktemp("weights"), torch_model.state_dict())


@pytest.fixture(scope="module")
def x_nchw():
  return np.random.default_rng(0).standard_normal(INPUT_NCHW).astype(np.float32)


def _rel(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30)), float(np.max(np.abs(a - b)))


@pytest.mark.parametrize("fmt", ["safetensors", "pth"])
def test_eval_parity(ours, torch_model, files, x_nchw, fmt):
  module, variables = ours
  path = files[0] if fmt == "safetensors" else files[1]
  loaded = torch_weights.load_resnet18_into(variables, path, (BB,))
  with torch.no_grad():
    want = torch_model.eval().features(torch.from_numpy(x_nchw)).numpy()
  got = np.asarray(jax.jit(lambda v, x: module.apply(v, x, train=False))(
      _unwrap(loaded), jnp.asarray(x_nchw.transpose(0, 2, 3, 1))))
  assert got.shape == want.shape == (INPUT_NCHW[0], 512)
  assert np.std(want) > 1e-3 and np.all(np.isfinite(want))  # a non-degenerate comparison
  rel, abs_ = _rel(got, want)
  print(f"eval parity ({fmt}): max abs {abs_:.3g}, max rel {rel:.3g} (|torch| max {np.max(np.abs(want)):.3g})")
  assert rel < RTOL, (rel, abs_)


def test_train_step_parity(ours, files, x_nchw):
  """One train-mode forward: batch-statistics outputs and the updated running statistics match torch."""
  module, variables = ours
  tm = _torch_model()  # fresh copy: train mode mutates its running statistics
  loaded = torch_weights.load_resnet18_into(variables, files[0], (BB,))
  tm.train()
  with torch.no_grad():
    want = tm.features(torch.from_numpy(x_nchw)).numpy()
  got, updates = jax.jit(lambda v, x: module.apply(v, x, train=True, mutable=["batch_stats"]))(
      _unwrap(loaded), jnp.asarray(x_nchw.transpose(0, 2, 3, 1)))
  rel, abs_ = _rel(got, want)
  print(f"train parity: features max abs {abs_:.3g}, max rel {rel:.3g}")
  assert rel < RTOL, (rel, abs_)
  # Updated running statistics, compared through the loader's own key mapping.
  after = {"params": loaded["params"], "batch_stats": {BB: updates["batch_stats"]}}
  worst = 0.0
  for key, value in tm.state_dict().items():
    if not key.endswith(("running_mean", "running_var")):
      continue
    collection, sub = torch_weights._flax_name(key)
    node = after[collection][BB]
    for name in sub:
      node = node[name]
    r, _ = _rel(node, value.numpy())
    worst = max(worst, r)
    assert r < RTOL, (key, r)
  print(f"train parity: running statistics max rel {worst:.3g}")


def test_mapping_places_every_tensor(ours, torch_model, files):
  """Kernels are (O, I, kh, kw) -> (kh, kw, I, O); BN affine -> scale/bias; stats -> mean/var."""
  _, variables = ours
  loaded = torch_weights.load_resnet18_into(variables, files[0], (BB,))
  sd = torch_model.state_dict()
  p, s = loaded["params"][BB], loaded["batch_stats"][BB]
  np.testing.assert_array_equal(p["conv1"]["kernel"], sd["conv1.weight"].numpy().transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(p["layer2_0"]["downsample_conv"]["kernel"],
                                sd["layer2.0.downsample.0.weight"].numpy().transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(p["layer2_0"]["downsample_bn"]["scale"], sd["layer2.0.downsample.1.weight"])
  np.testing.assert_array_equal(s["layer4_1"]["bn2"]["var"], sd["layer4.1.bn2.running_var"])
  np.testing.assert_array_equal(s["bn1"]["mean"], sd["bn1.running_mean"])
  n_loaded = sum(1 for k in sd if torch_weights._flax_name(k) is not None)
  n_ours = len(jax.tree.leaves(variables))
  assert n_loaded == n_ours  # every one of our leaves has exactly one tensor (fc, num_batches_tracked skipped)
  # The input tree is not modified in place.
  assert not np.array_equal(np.asarray(variables["params"][BB]["conv1"]["kernel"]), p["conv1"]["kernel"])


def test_shape_mismatch_names_the_key(tmp_path, files):
  module = ResNet18(32)
  v = jax.eval_shape(lambda: module.init(jax.random.key(0), jnp.zeros((1, 32, 32, 3)), train=False))
  v = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), v)
  v = {"params": {BB: v["params"]}, "batch_stats": {BB: v["batch_stats"]}}
  for path in files:
    with pytest.raises(ValueError, match=r"conv1\.weight has shape \(64, 3, 7, 7\).*bb/conv1/kernel .*"
                                         r"\(32, 3, 7, 7\) in torch layout"):
      torch_weights.load_resnet18_into(v, path, (BB,))


@pytest.mark.parametrize("drop", ["layer3.1.bn2.running_var", "layer2.0.downsample.0.weight", "bn1.weight"])
def test_missing_key_raises(tmp_path, ours, torch_model, drop):
  _, variables = ours
  sd = {k: v for k, v in torch_model.state_dict().items() if k != drop}
  for path in _save_both(tmp_path, sd):
    with pytest.raises(ValueError, match="no tensor for"):
      torch_weights.load_resnet18_into(variables, path, (BB,))


def test_absent_backbone_raises(ours, files):
  _, variables = ours
  with pytest.raises(ValueError, match="camera_backbone"):
    torch_weights.load_resnet18_into(variables, files[0], ("camera_backbone",))


def test_cln_model_keeps_stem_and_downsample_bn(files, torch_model):
  """Under CLN the blocks' bn1/bn2 do not exist; the file loads and fills the stem and downsample BNs."""
  cfg = config_lib.get_config("cln", "tiny")
  cfg.model.resnet_width = 64
  model = models.build_model(cfg)
  shapes = jax.eval_shape(lambda: models.init_variables(model, jax.random.key(0), cfg, 1))
  variables = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), shapes)
  loaded = torch_weights.load_resnet18_into(variables, files[0], ("camera_backbone", "depth_backbone"))
  assert jax.tree.structure(loaded) == jax.tree.structure(variables)
  sd = torch_model.state_dict()
  for bb in ("camera_backbone", "depth_backbone"):
    p, s = loaded["params"][bb], loaded["batch_stats"][bb]
    assert "bn1" not in p["layer1_0"] and "bn2" not in p["layer3_1"]
    np.testing.assert_array_equal(p["bn1"]["scale"], sd["bn1.weight"])
    np.testing.assert_array_equal(s["layer3_0"]["downsample_bn"]["mean"], sd["layer3.0.downsample.1.running_mean"])
    np.testing.assert_array_equal(p["layer4_1"]["conv2"]["kernel"],
                                  sd["layer4.1.conv2.weight"].numpy().transpose(2, 3, 1, 0))
  # Everything outside the two backbones is untouched.
  for name in loaded["params"]:
    if name not in ("camera_backbone", "depth_backbone"):
      for a, b in zip(jax.tree.leaves(loaded["params"][name]), jax.tree.leaves(variables["params"][name])):
        np.testing.assert_array_equal(a, b)


def test_safetensors_bf16_and_int(tmp_path, torch_model):
  """BF16 tensors are widened to float32 exactly (as torch's bf16 -> f32); int64 stays int64."""
  sd = torch_model.state_dict()
  path = str(tmp_path / "bf16.safetensors")
  write_safetensors(path, sd, dtype=torch.bfloat16)
  got = torch_weights.read_safetensors(path)
  assert set(got) == set(sd)
  for k, v in sd.items():
    if v.is_floating_point():
      want = v.to(torch.bfloat16).float().numpy()
      assert got[k].dtype == np.float32
      np.testing.assert_array_equal(got[k], want, err_msg=k)
    else:
      assert got[k].dtype == np.int64 and got[k].shape == () and int(got[k]) == int(v)


def test_bf16_file_loads_and_stays_close(tmp_path, ours, torch_model, x_nchw):
  """A bf16 checkpoint loads and gives outputs within bf16 rounding of the float32 model."""
  module, variables = ours
  path = str(tmp_path / "bf16.safetensors")
  write_safetensors(path, torch_model.state_dict(), dtype=torch.bfloat16)
  loaded = torch_weights.load_resnet18_into(variables, path, (BB,))
  with torch.no_grad():
    want = torch_model.eval().features(torch.from_numpy(x_nchw)).numpy()
  got = np.asarray(module.apply(_unwrap(loaded), jnp.asarray(x_nchw.transpose(0, 2, 3, 1)), train=False))
  assert _rel(got, want)[0] < 0.1


def test_bad_files(tmp_path, ours):
  _, variables = ours
  with pytest.raises(FileNotFoundError):
    torch_weights.load_resnet18_into(variables, str(tmp_path / "absent.safetensors"), (BB,))
  short = tmp_path / "short.safetensors"
  short.write_bytes(b"\x01\x02")
  with pytest.raises(ValueError, match="not a safetensors file"):
    torch_weights.read_safetensors(str(short))
  trunc = tmp_path / "trunc.safetensors"
  write_safetensors(str(trunc), {"w": torch.ones(4, 4)})
  trunc.write_bytes(trunc.read_bytes()[:-4])
  with pytest.raises(ValueError, match="do not fit"):
    torch_weights.read_safetensors(str(trunc))
