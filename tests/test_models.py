"""The FlexLoc model: parameter arithmetic, masking, per-sample conditioning, tracing, gradients, MACs."""
import json
import os
import subprocess
import sys

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexloc_jax import config as config_lib
from flexloc_jax import models
from flexloc_jax.models import summary
from flexloc_jax.nn import heads

VARIANTS = ("none", "condconv", "cln", "condconv+cln", "pose_token", "cross_attention")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
B = 3  # One batch size for every forward here, so each variant's jitted forward compiles once.


def _param_counts(conditioning, size="paper"):
  cfg = config_lib.get_config(conditioning, size)
  model = models.build_model(cfg)
  params = jax.eval_shape(lambda: models.init_variables(model, jax.random.key(0), cfg, 1))["params"]
  return models.count_params(params), models.count_params(params, models.is_conditioning)


def test_paper_size_parameter_arithmetic():
  early, early_cond = _param_counts("none")
  condconv, condconv_cond = _param_counts("condconv")
  cln, cln_cond = _param_counts("cln")
  assert early_cond == 0
  assert condconv_cond == 53_904 and condconv - early == 53_904
  assert cln_cond == 3_572 and early - cln == 11_788
  # Reference total 27,227,526 plus our head fix: a second hidden Linear(256, 256) (+65,792) and a cov head
  # of 3 outputs instead of 4 (-257).
  assert early == 27_227_526 + 65_792 - 257


def _random_batch(cfg, b=B, seed=0):
  rng = np.random.default_rng(seed)
  inputs, pose, mask = models.dummy_inputs(cfg, b)
  inputs = {k: jnp.asarray(rng.uniform(0, 255, v.shape).astype(np.uint8)) if k in ("camera", "depth")
            else jnp.asarray(rng.normal(size=v.shape), jnp.float32) for k, v in inputs.items()}
  pose = jnp.asarray(rng.normal(size=pose.shape), jnp.float32)
  return inputs, pose, mask


class _Lazy(dict):
  """Builds each tiny variant (config, model, variables) on first use, once per module: `tiny[cond]` with the
  SmallCNN camera/depth backbone (these tests are about the conditioning, the masks and the head, and the
  SmallCNN compiles in a fraction of the tiny ResNet-18's time), `tiny[cond, "resnet18"]` with the paper's."""

  def __missing__(self, key):
    cond, backbone = (key, "cnn") if isinstance(key, str) else key
    cfg = config_lib.get_config(cond, "tiny")
    cfg.model.image_backbone = backbone
    model = models.build_model(cfg)
    self[key] = (cfg, model, models.init_variables(model, jax.random.key(0), cfg))
    return self[key]


_FORWARDS = {}


def _forward(model, train=False):
  """A jitted apply per (model, train): eager apply would compile each of hundreds of ops separately."""
  key = (model, train)
  if key not in _FORWARDS:
    def fwd(variables, inputs, pose, mask, rng):
      out, _ = model.apply(variables, inputs, pose, mask, train=train, rngs={"dropout": rng},
                           mutable=["batch_stats"])
      return out
    _FORWARDS[key] = jax.jit(fwd)
  return _FORWARDS[key]


@pytest.fixture(scope="module")
def tiny():
  return _Lazy()


@pytest.mark.parametrize("cond", ("none", "condconv", "cln") + tuple(
    pytest.param(v, marks=pytest.mark.slow) for v in ("condconv+cln", "pose_token", "cross_attention")) + (
    pytest.param(("condconv", "resnet18"), id="condconv-resnet18", marks=pytest.mark.slow),))
def test_outputs_are_valid_gaussians(tiny, cond):
  cfg, model, variables = tiny[cond]
  inputs, pose, mask = _random_batch(cfg)
  mean, cov = _forward(model)(variables, inputs, pose, mask, jax.random.key(0))
  assert mean.shape == (B, 2) and cov.shape == (B, 2, 2)
  assert np.all(np.abs(mean) < cfg.model.mean_scale_cm)
  np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-5)
  assert np.all(np.linalg.eigvalsh(np.asarray(cov)) >= 1.0 - 1e-4)  # L L^T + I


@pytest.mark.parametrize("cond", ["none", "condconv", "cln"])
@pytest.mark.parametrize("train", [False, True])
def test_masked_inputs_do_not_change_the_output(tiny, cond, train):
  cfg, model, variables = tiny[cond]
  inputs, pose, mask = _random_batch(cfg)
  mask = np.array(mask)
  mask[:, :, 0] = False          # camera dropped for every node
  mask[1, 2, 2] = False          # audio missing on node 3 of sample 1
  mask = jnp.asarray(mask)
  changed = dict(inputs)
  changed["camera"] = jnp.full_like(inputs["camera"], 7)
  audio = np.array(inputs["audio"])
  audio[1, 2] = np.nan           # a missing sensor may hold garbage, even NaN
  changed["audio"] = jnp.asarray(audio)

  forward = _forward(model, train)
  (m1, c1), (m2, c2) = (forward(variables, x, pose, mask, jax.random.key(5)) for x in (inputs, changed))
  assert np.all(np.isfinite(m2)) and np.all(np.isfinite(c2))
  np.testing.assert_allclose(m1, m2, atol=1e-5)
  np.testing.assert_allclose(c1, c2, atol=1e-4)


@pytest.mark.parametrize("cond", ["condconv", "cln", pytest.param("condconv+cln", marks=pytest.mark.slow),
                                  pytest.param("pose_token", marks=pytest.mark.slow),
                                  pytest.param("cross_attention", marks=pytest.mark.slow)])
def test_conditioning_is_per_sample(tiny, cond):
  cfg, model, variables = tiny[cond]
  inputs, pose, mask = _random_batch(cfg, b=1)
  inputs = {k: jnp.concatenate([v] * 3) for k, v in inputs.items()}    # three identical samples
  pose2 = jnp.concatenate([pose, pose + 0.5, pose])                     # sample 1 has another pose
  mask = jnp.concatenate([mask] * 3)
  mean, cov = _forward(model)(variables, inputs, pose2, mask, jax.random.key(0))
  assert not np.allclose(mean[0], mean[1], atol=1e-4)
  np.testing.assert_array_equal(mean[0], mean[2])
  np.testing.assert_array_equal(cov[0], cov[2])


def test_unconditioned_model_ignores_pose(tiny):
  cfg, model, variables = tiny["none"]
  inputs, pose, mask = _random_batch(cfg)
  m1, _ = _forward(model)(variables, inputs, pose, mask, jax.random.key(0))
  m2, _ = _forward(model)(variables, inputs, pose + 1.0, mask, jax.random.key(0))
  np.testing.assert_allclose(m1, m2, atol=1e-6)


def test_node_id_input_is_the_pose_model_given_one_hot_node_indices(tiny):
  """model.pose_input='node_id': the same parameters as the pose model, the poses ignored, node k given e_k
  (independently: the pose model applied to an explicit one-hot pose)."""
  cfg, model, variables = tiny["condconv"]
  cfg_id = config_lib.get_config("condconv", "tiny")
  cfg_id.model.image_backbone, cfg_id.model.pose_input = "cnn", "node_id"
  model_id = models.build_model(cfg_id)
  inputs, pose, mask = _random_batch(cfg)
  one_hot = np.zeros(pose.shape, np.float32)
  for k in range(pose.shape[1]):
    one_hot[:, k, k] = 1.0
  m_id, c_id = _forward(model_id)(variables, inputs, pose, mask, jax.random.key(0))
  m_id2, _ = _forward(model_id)(variables, inputs, pose + 1.0, mask, jax.random.key(0))
  m_ref, c_ref = _forward(model)(variables, inputs, jnp.asarray(one_hot), mask, jax.random.key(0))
  np.testing.assert_array_equal(m_id, m_id2)
  np.testing.assert_allclose(m_id, m_ref, atol=1e-5)
  np.testing.assert_allclose(c_id, c_ref, atol=1e-4)
  m_pose, _ = _forward(model)(variables, inputs, pose, mask, jax.random.key(0))
  assert not np.allclose(m_id, m_pose, atol=1e-3)


@pytest.mark.parametrize("variant, value, match", [
    ("condconv", "nope", r"config.model.pose_input: expected one of \('pose', 'node_id'\), got 'nope'"),
    ("none", "node_id", r"config.model.pose_input: expected 'pose' for model.conditioning 'none'"),
    ("late", "node_id", r"config.model.pose_input: expected 'pose' for model.conditioning 'none' and model.name 'late'")])
def test_pose_input_is_checked(variant, value, match):
  cfg = config_lib.get_config(variant, "tiny")
  cfg.model.pose_input = value
  with pytest.raises(ValueError, match=match):
    models.ModelSpec.from_config(cfg)


def test_pretraining_a_node_id_model_pretrains_the_backbone_alone():
  """The backbones of a node_id run are pretrained as every run's are (no conditioning, pose_input 'pose'), so
  they share its pretraining cache entries; the stage's model must build."""
  from flexloc_jax.train import pretrain
  cfg = config_lib.get_config("condconv", "tiny")
  cfg.model.pose_input = "node_id"
  ref = pretrain.backbone_config(config_lib.get_config("condconv", "tiny"), "audio")
  got = pretrain.backbone_config(cfg, "audio")
  models.ModelSpec.from_config(got)  # what the stage builds: refused before, with pose_input left at node_id
  assert got.model.conditioning == "none" and got.model.pose_input == "pose" and got.data.modalities == ("audio",)
  assert pretrain._pretrain_key(got, 1000, [0, 1]) == pretrain._pretrain_key(ref, 1000, [0, 1])


def test_forward_compiles_once(tiny):
  cfg, model, variables = tiny["condconv"]

  @jax.jit
  @chex.assert_max_traces(n=1)
  def forward(v, inputs, pose, mask):
    return model.apply(v, inputs, pose, mask, train=False)

  for seed in range(3):
    inputs, pose, mask = _random_batch(cfg, seed=seed)
    mask = jnp.asarray(np.random.default_rng(seed).random(mask.shape) > 0.3)
    forward(variables, inputs, pose, mask)


# condconv in the default tier (its model is built for the tests above); the others in the slow suite.
@pytest.mark.parametrize("cond", ["condconv",
                                  pytest.param("condconv+cln", marks=pytest.mark.slow),
                                  pytest.param("none", marks=pytest.mark.slow),
                                  pytest.param("cln", marks=pytest.mark.slow),
                                  pytest.param("pose_token", marks=pytest.mark.slow),
                                  pytest.param("cross_attention", marks=pytest.mark.slow)])
def test_gradients_are_finite(tiny, cond):
  cfg, model, variables = tiny[cond]
  inputs, pose, mask = _random_batch(cfg)
  target = jnp.array([[10.0, -20.0], [50.0, 30.0], [-80.0, 5.0]])

  def loss(params):
    (mean, cov), _ = model.apply({**variables, "params": params}, inputs, pose, mask, train=True,
                                 rngs={"dropout": jax.random.key(1)}, mutable=["batch_stats"])
    return jnp.mean(heads.gaussian_nll(mean, cov, target) + 0.05 * heads.squared_error(mean, target))

  grads = jax.jit(jax.grad(loss))(variables["params"])
  leaves = jax.tree.leaves(grads)
  assert all(np.all(np.isfinite(g)) for g in leaves)
  assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0


def test_gaussian_nll_matches_closed_form():
  from scipy.stats import multivariate_normal
  rng = np.random.default_rng(0)
  a = rng.normal(size=(4, 2, 2))
  cov = a @ np.swapaxes(a, -1, -2) + np.eye(2)
  mean, target = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
  ref = [-multivariate_normal(mean[i], cov[i]).logpdf(target[i]) for i in range(4)]
  np.testing.assert_allclose(heads.gaussian_nll(mean, cov, target), ref, rtol=1e-5)


def test_macs_match_hand_count_on_small_conv_dense_model():
  class Small(nn.Module):
    @nn.compact
    def __call__(self, x):                                          # x (1, 12, 10, 3)
      x = nn.Conv(8, (3, 3), padding="SAME", use_bias=False)(x)      # 12*10*8 outputs x 27 MACs
      x = nn.Conv(4, (1, 1), strides=(2, 2), use_bias=False)(x)      # 6*5*4 outputs x 8 MACs
      return nn.Dense(5, use_bias=False)(x.reshape(1, -1))          # 120 x 5 MACs

  x = jnp.ones((1, 12, 10, 3))
  params = Small().init(jax.random.key(0), x)
  flops = summary.compiled_flops(lambda p, x: Small().apply(p, x), params, x)
  # XLA counts only taps that fall inside the input (zero padding is not multiplied): for a 3-tap 'same'
  # axis of length n that is 3n - 2 (row, tap) pairs. So conv1 = (3*12-2) * (3*10-2) * 3 in * 8 out.
  conv1 = (3 * 12 - 2) * (3 * 10 - 2) * 3 * 8
  hand = conv1 + 6 * 5 * 4 * 8 + 120 * 5
  assert flops / 2 == hand


def test_summary_binary_prints_json():
  env = dict(os.environ, PYTHONPATH=ROOT)
  # The suite's SmallCNN model (tests/tiny.py; bin/evaluate's test runs the same summary: one compile).
  out = subprocess.run([sys.executable, os.path.join(ROOT, "bin", "summary"),
                        f"--config={os.path.join(ROOT, 'configs', 'condconv.py')}:tiny",
                        "--config.model.image_backbone=cnn"], capture_output=True, text=True, env=env, check=True)
  s = json.loads(out.stdout.strip().splitlines()[-1])
  assert s["conditioning_params"] == 53_904
  assert s["params"] > s["conditioning_params"] > 0 and s["macs_per_sample"] > 0
  bad = subprocess.run([sys.executable, os.path.join(ROOT, "bin", "summary"),
                        f"--config={os.path.join(ROOT, 'configs', 'condconv.py')}:tiny", "--config.nope=1"],
                       capture_output=True, text=True, env=env)
  assert bad.returncode != 0 and "unknown config key nope" in bad.stderr
  assert len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("cond,image_backbone", [
    pytest.param("condconv", "resnet18", marks=pytest.mark.slow), pytest.param("cln", "vit", marks=pytest.mark.slow),
    pytest.param("cln", "cnn", marks=pytest.mark.slow),
    pytest.param("late", "vit", marks=pytest.mark.slow)])
def test_skipping_dropped_modalities_changes_nothing(cond, image_backbone):
  """lax.cond-skipped encoders (model.skip_dropped) give the same loss, gradients and BatchNorm updates as
  running every encoder on zeroed inputs, when whole modalities are dropped from the batch."""
  results = []
  for skip in (True, False):
    cfg = config_lib.get_config(cond, "tiny")
    cfg.model.skip_dropped, cfg.model.image_backbone, cfg.model.image_patch = skip, image_backbone, (8, 8)
    # The conv path under cond too: the matmul conv impls, whose encoders are skippable (ModelSpec.skip_dropped_convs
    # is derived from them), on any backend.
    cfg.model.cnn_conv, cfg.model.resnet_conv = "patches", "winograd"
    model = models.build_model(cfg)
    assert model.spec.skips("camera") == model.spec.skips("depth") == skip
    variables = models.init_variables(model, jax.random.key(0), cfg)
    inputs, pose, mask = _random_batch(cfg)
    mask = mask.at[:, :, 1].set(False).at[:, :, 2].set(False)  # depth and audio dropped for the whole batch
    n = cfg.data.num_nodes
    batch = {"target": jnp.ones((B, 2)) * 30.0, "node_rot": jnp.broadcast_to(jnp.eye(3), (B, n, 3, 3)),
             "node_pos": jnp.ones((B, n, 3)) * 100.0}

    def loss(p):
      out, upd = model.apply({**variables, "params": p}, inputs, pose, mask, train=True,
                             rngs={"dropout": jax.random.key(1)}, mutable=["batch_stats"])
      value, _ = model.loss(out, batch, mask, jnp.ones(B, bool), 0.05)
      return value, (model.global_gaussian(out, batch, mask), upd)

    results.append(jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"]))
  # Two programs that sum in different orders: equal up to float32 rounding of sums of terms as large as the
  # largest value (a gradient that cancels to zero, e.g. a bias before a BatchNorm, is that rounding alone).
  scale = max(1.0, max(float(np.abs(np.asarray(b)).max()) for b in jax.tree.leaves(results[1])))
  for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5 * scale)


def test_image_vit_backbone_rejects_indivisible_patch():
  cfg = config_lib.get_config("condconv", "tiny")
  cfg.model.image_backbone, cfg.model.image_patch = "vit", (5, 8)
  with pytest.raises(ValueError, match="camera_hw .* not divisible by config.model.image_patch"):
    models.build_model(cfg)


def test_head_starts_at_the_configured_std():
  """GaussianHead(cov_init_std_cm=s): with zero weights the predicted std per axis is sqrt(s^2 + 1) (the
  Cholesky diagonal softplus(offset) = s, plus the 1 cm^2 floor); with s = 0 it is the reference's start."""
  x = jnp.ones((2, 8))
  for std, want in ((50.0, np.sqrt(50.0 ** 2 + 1)), (0.0, np.sqrt(np.log(2.0) ** 2 + 1))):
    head = heads.GaussianHead(hidden=8, cov_init_std_cm=std)
    params = head.init(jax.random.key(0), x)
    params = jax.tree.map(jnp.zeros_like, params)
    _, cov = head.apply(params, x)
    np.testing.assert_allclose(np.sqrt(np.asarray(cov)[:, [0, 1], [0, 1]]), want, rtol=1e-5)


def test_head_std_moves_in_units_of_its_starting_std():
  """The covariance is expressed in units of cov_init_std_cm: d(std)/d(cov bias) at the start is
  s * sigmoid(inverse_softplus(1)) = s * (1 - 1/e), so an Adam step of ~lr on the bias moves the std by a
  fraction of s (an additive offset in cm moved it by ~lr cm: the std stayed at its start)."""
  x = jnp.ones((1, 8))
  for std in (50.0, 10.0):
    head = heads.GaussianHead(hidden=8, cov_init_std_cm=std)
    params = jax.tree.map(jnp.zeros_like, head.init(jax.random.key(0), x))

    def chol00(bias):
      p = jax.tree.map(lambda a: a, params)
      p["params"]["cov"]["bias"] = p["params"]["cov"]["bias"].at[0].set(bias)
      return jnp.sqrt(head.apply(p, x)[1][0, 0, 0] - 1.0)  # cov = L L^T + I; L[0,0] = std along x

    np.testing.assert_allclose(float(jax.grad(chol00)(0.0)), std * (1 - np.exp(-1.0)), rtol=1e-5)


def _np_conv3x3_s2(x, w):
  """Independent reference: (B, H, W, Ci) * (3, 3, Ci, Co), pad 1, stride 2, by explicit taps in numpy."""
  xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  h, w_ = (x.shape[1] + 2 - 3) // 2 + 1, (x.shape[2] + 2 - 3) // 2 + 1
  out = np.zeros((x.shape[0], h, w_, w.shape[-1]))
  for i in range(3):
    for j in range(3):
      out += np.einsum("bhwc,co->bhwo", xp[:, i:i + 2 * h:2, j:j + 2 * w_:2], w[i, j])
  return out


@pytest.mark.parametrize("conditioned", [False, True])
@pytest.mark.parametrize("norm,conv", [("batch", "patches"), ("layer", "patches"), ("batch", "xla"),
                                       ("layer", "xla")])
def test_small_cnn_matches_numpy(norm, conv, conditioned):
  """SmallCNN (the cpu image backbone) against a numpy loop: 3x3 stride-2 convs, then train-mode BatchNorm
  (batch statistics, biased variance, eps 1e-5, per-channel affine) or the per-sample layer norm over H, W, C,
  then (conditioned) each sample's scalar pair (1 + dgamma) x + dbeta, ReLU; flatten, dense, ReLU."""
  from flexloc_jax.nn.backbones import SmallCNN
  rng = np.random.default_rng(0)
  x = rng.normal(size=(3, 16, 24, 3)).astype(np.float32)
  widths = (4, 6)
  cln = rng.normal(size=(3, len(widths), 2)).astype(np.float32) * 0.5 if conditioned else None
  mdl = SmallCNN(widths, 5, norm, conv)
  variables = mdl.init(jax.random.key(0), x, train=False, cln=cln)
  p = jax.tree.map(np.asarray, variables["params"])
  assert ("bn1" in p) == (norm == "batch")
  if norm == "batch":  # non-trivial BatchNorm affine
    p = {**p, **{f"bn{i + 1}": {"scale": rng.uniform(0.5, 1.5, w).astype(np.float32),
                                  "bias": rng.normal(size=w).astype(np.float32)} for i, w in enumerate(widths)}}
  out, _ = mdl.apply({"params": p, "batch_stats": variables.get("batch_stats", {})}, x, train=True, cln=cln,
                     mutable=["batch_stats"])
  y = x.astype(np.float64)
  for i in range(len(widths)):
    y = _np_conv3x3_s2(y, p[f"conv{i + 1}"]["kernel"])
    if norm == "layer":
      mu = y.mean(axis=(1, 2, 3), keepdims=True)
      var = y.var(axis=(1, 2, 3), keepdims=True)
      y = (y - mu) / np.sqrt(var + 1e-5)
    else:
      mu, var = y.mean(axis=(0, 1, 2)), y.var(axis=(0, 1, 2))
      y = (y - mu) / np.sqrt(var + 1e-5) * p[f"bn{i + 1}"]["scale"] + p[f"bn{i + 1}"]["bias"]
    if conditioned:
      y = y * (1 + cln[:, i, 0, None, None, None]) + cln[:, i, 1, None, None, None]
    y = np.maximum(y, 0)
  y = y.reshape(3, -1) @ p["fc"]["kernel"] + p["fc"]["bias"]
  np.testing.assert_allclose(np.asarray(out), np.maximum(y, 0), rtol=1e-4, atol=1e-4)
  assert out.shape == (3, 5)


def _lax_conv(x, w, stride, pad):
  """XLA's own convolution at HIGHEST precision, NHWC x HWIO, symmetric padding: the reference of the conv tests."""
  return jax.lax.conv_general_dilated(x, w, (stride, stride), ((pad, pad), (pad, pad)),
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=jax.lax.Precision.HIGHEST)


@pytest.mark.parametrize("shape,kernel,stride", [((2, 9, 13, 3), 7, 2), ((2, 8, 8, 5), 3, 1), ((1, 7, 6, 4), 1, 2),
                                                 ((3, 10, 11, 4), 3, 2)])
def test_conv_patch_grad_matches_numpy(shape, kernel, stride):
  """conv_patch_grad (XLA's convolution, filter gradient as a patch matmul): values and input gradient against
  XLA's convolution at HIGHEST precision, the filter gradient against an explicit per-tap numpy sum, on the
  ResNet's kernel/stride pairs (7x7/2, 3x3/1, 1x1/2, 3x3/2) at odd sizes; and a Conv2d of each impl gives
  the same output from the same parameters."""
  from flexloc_jax.nn.convs import CONV_IMPLS, Conv2d, conv_patch_grad
  rng = np.random.default_rng(2)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  w = jnp.asarray(rng.normal(size=(kernel, kernel, shape[-1], 5)), jnp.float32)
  pad = (kernel - 1) // 2
  ref = lambda x, w: _lax_conv(x, w, stride, pad)
  y = ref(x, w)
  np.testing.assert_allclose(jax.jit(conv_patch_grad, static_argnums=(2, 3))(x, w, stride, pad), y, rtol=1e-4,
                             atol=1e-4)
  g = rng.normal(size=y.shape)
  dx, dk = jax.jit(jax.grad(lambda x, w: jnp.sum(conv_patch_grad(x, w, stride, pad) * g), (0, 1)))(x, w)
  np.testing.assert_allclose(dx, jax.grad(lambda x: jnp.sum(ref(x, w) * g))(x), rtol=1e-4, atol=1e-3)
  xp = np.pad(np.asarray(x, np.float64), ((0, 0), (pad, pad), (pad, pad), (0, 0)))
  ho, wo = y.shape[1:3]
  want = np.stack([np.stack([np.einsum("bhwc,bhwo->co", xp[:, i:i + stride * ho:stride, j:j + stride * wo:stride], g)
                             for j in range(kernel)]) for i in range(kernel)])
  np.testing.assert_allclose(dk, want, rtol=1e-4, atol=1e-3)
  for impl in CONV_IMPLS:
    conv = Conv2d(5, kernel, stride, impl)
    np.testing.assert_allclose(conv.apply({"params": {"kernel": w}}, x), y, rtol=1e-4, atol=1e-4)
  with pytest.raises(ValueError, match="conv impl 'nope'"):
    Conv2d(5, kernel, stride, "nope").init(jax.random.key(0), x)


def _numpy_conv3x3(x, w):
  """Direct 3x3 stride-1 zero-pad-1 cross-correlation in float64 numpy, one tap at a time."""
  b, h, wd, c = x.shape
  xp = np.pad(np.asarray(x, np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
  return sum(np.einsum("bhwc,co->bhwo", xp[:, i:i + h, j:j + wd], np.asarray(w, np.float64)[i, j])
             for i in range(3) for j in range(3))


@pytest.mark.parametrize("tile", [2, 4])
@pytest.mark.parametrize("shape", [(2, 8, 8, 3), (1, 7, 10, 4), (3, 9, 13, 2), (1, 1, 3, 3), (2, 5, 4, 6)])
def test_winograd_conv_matches_numpy_and_xla(tile, shape):
  """winograd_conv: values against a float64 numpy direct convolution, both gradients against XLA's own
  convolution's (HIGHEST precision), on sizes that are and are not multiples of the tile (border tiles
  cropped), down to a 1x3 map."""
  from flexloc_jax.nn.convs import winograd_conv
  rng = np.random.default_rng(tile)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  w = jnp.asarray(rng.normal(size=(3, 3, shape[-1], 5)), jnp.float32)
  y = jax.jit(winograd_conv, static_argnums=2)(x, w, tile)  # jitted: one compile, not one per eager op
  want = _numpy_conv3x3(x, w)
  assert y.shape == want.shape and y.dtype == jnp.float32
  np.testing.assert_allclose(y, want, rtol=0, atol=2e-5 * np.abs(want).max())
  g = rng.normal(size=want.shape).astype(np.float32)
  ours = jax.jit(jax.grad(lambda x, w: jnp.sum(winograd_conv(x, w, tile) * g), (0, 1)))(x, w)
  ref = jax.jit(jax.grad(lambda x, w: jnp.sum(_lax_conv(x, w, 1, 1) * g), (0, 1)))(x, w)
  for a, b in zip(ours, ref):
    np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 * np.abs(np.asarray(b)).max())


def test_winograd_conv_is_exact_in_float64():
  """In float64 the transforms' rounding vanishes: both tiles agree with the direct numpy convolution to
  ~1e-12, which only the right (A^T, G, B^T) matrices give."""
  from flexloc_jax.nn.convs import winograd_conv
  rng = np.random.default_rng(0)
  x, w = rng.normal(size=(2, 11, 9, 4)), rng.normal(size=(3, 3, 4, 3))
  with jax.enable_x64(True):
    for tile in (2, 4):
      y = winograd_conv(jnp.asarray(x), jnp.asarray(w), tile)
      assert y.dtype == jnp.float64
      np.testing.assert_allclose(np.asarray(y), _numpy_conv3x3(x, w), rtol=0, atol=1e-11)


def test_winograd_conv_rejects_bad_tile_and_shapes():
  from flexloc_jax.nn.convs import winograd_conv
  x, w = jnp.zeros((1, 4, 4, 3)), jnp.zeros((3, 3, 3, 2))
  with pytest.raises(ValueError, match="winograd_conv: tile 3; expected one of"):
    winograd_conv(x, w, 3)
  with pytest.raises(ValueError, match=r"winograd_conv: expected x \(B, H, W, C\) and kernel \(3, 3, C, O\)"):
    winograd_conv(x, jnp.zeros((5, 5, 3, 2)))
  with pytest.raises(ValueError, match="winograd_conv: expected"):
    winograd_conv(x[..., :2], w)


def test_conv2d_winograd_runs_winograd_only_for_3x3_stride_1(monkeypatch):
  """Conv2d(impl='winograd'): a 3x3 stride-1 conv of a shape winograd_tile gives a tile goes through
  winograd_conv at that tile; 3x3 stride-2 and 1x1 convs (and a map too small against its channels) are
  patch_conv's (no XLA convolution), a 7x7 conv conv_patch_grad's (XLA's forward convolution)."""
  from flexloc_jax.nn import convs
  calls = []
  real = convs.winograd_conv
  monkeypatch.setattr(convs, "winograd_conv", lambda x, k, tile: calls.append(tile) or real(x, k, tile))

  def run(k, stride, shape):
    calls.clear()
    x = jnp.asarray(np.random.default_rng(0).normal(size=shape), jnp.float32)
    mdl = convs.Conv2d(4, k, stride, "winograd")
    v = mdl.init(jax.random.key(0), x)
    assert ("conv_general_dilated" in str(jax.make_jaxpr(lambda x: mdl.apply(v, x))(x))) == (k > 3)
    np.testing.assert_allclose(mdl.apply(v, x), _lax_conv(x, v["params"]["kernel"], stride, (k - 1) // 2),
                               rtol=1e-4, atol=1e-4)
    return list(calls)
  assert convs.winograd_tile(2, 16, 16, 3) == 4 and convs.winograd_tile(4, 9, 15, 512) == 0
  assert run(3, 1, (2, 16, 16, 3))[0] == 4
  assert run(3, 1, (1, 4, 4, 3))[0] == 2   # 16 / 3 = 5.3: tile 2
  assert run(3, 2, (2, 16, 16, 3)) == [] and run(1, 1, (2, 16, 16, 3)) == [] and run(7, 2, (2, 16, 16, 3)) == []
  assert run(3, 1, (1, 2, 2, 64)) == []    # batch * h * w / c = 1/16: tile 0


@pytest.mark.parametrize("shape", [(2, 9, 12, 3), (1, 10, 7, 2), (1, 2, 2, 1)])
def test_max_pool_matches_flax_and_numpy_gradient(shape):
  """max_pool: nn.max_pool's values (3x3/2 and 2x2/2, -inf padding); its gradient routes each output's
  cotangent to its window's maximum (a numpy loop over windows, continuous data: no ties), and at a tie
  it splits it between the tied inputs (the total is kept)."""
  from flexloc_jax.nn.convs import max_pool
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  for window, stride, pad in [(3, 2, 1), (2, 2, 0), (3, 1, 1)]:
    y = jax.jit(max_pool, static_argnums=(1, 2, 3))(x, window, stride, pad)
    np.testing.assert_array_equal(y, nn.max_pool(x, (window, window), (stride, stride),
                                                 padding=((pad, pad), (pad, pad))))
    g = rng.normal(size=y.shape)
    dx = jax.jit(jax.grad(lambda x: jnp.sum(max_pool(x, window, stride, pad) * g)))(x)
    want = np.zeros(shape)
    xp = np.pad(np.asarray(x, np.float64), ((0, 0), (pad, pad), (pad, pad), (0, 0)), constant_values=-np.inf)
    for bi in range(shape[0]):
      for i in range(y.shape[1]):
        for j in range(y.shape[2]):
          for ch in range(shape[3]):
            win = xp[bi, i * stride:i * stride + window, j * stride:j * stride + window, ch]
            a, c = np.unravel_index(np.argmax(win), win.shape)
            want[bi, i * stride + a - pad, j * stride + c - pad, ch] += g[bi, i, j, ch]
    np.testing.assert_allclose(dx, want, rtol=1e-6, atol=1e-6)
  tie = jnp.zeros((1, 4, 4, 1))
  dx = jax.grad(lambda x: jnp.sum(max_pool(x, 3, 2, 1)))(tie)
  np.testing.assert_allclose(float(dx.sum()), 4.0, rtol=1e-6)  # 4 outputs, each cotangent 1, split in its window


def test_conv_patch_grad_with_the_batch_sharded_over_explicit_and_auto_meshes():
  """conv_patch_grad's and winograd_conv's filter gradients contract over the batch: with the batch split over 2 host devices (a
  subprocess), on a mesh of Auto axes (the train step's) and of Explicit axes (jax.make_mesh's default), both
  gradients equal the unsharded ones."""
  code = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P
from flexloc_jax.nn.convs import conv_patch_grad, winograd_conv
rng = np.random.default_rng(0)
x, w = rng.normal(size=(4, 9, 10, 3)).astype(np.float32), rng.normal(size=(3, 3, 3, 5)).astype(np.float32)
for conv in (lambda x, w: conv_patch_grad(x, w, 2, 1), lambda x, w: winograd_conv(x, w, 4),
             lambda x, w: winograd_conv(x, w, 2)):
  grad = jax.jit(jax.grad(lambda x, w: jnp.sum(conv(x, w) ** 2), (0, 1)))
  want = grad(x, w)
  for t in (AxisType.Auto, AxisType.Explicit):
    mesh = jax.make_mesh((2,), ('data',), axis_types=(t,))
    got = grad(jax.device_put(x, NamedSharding(mesh, P('data'))), jax.device_put(w, NamedSharding(mesh, P())))
    for a, b in zip(got, want):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5 * np.abs(np.asarray(b)).max())
print('ok')
"""
  env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2", "PYTHONPATH": ROOT}
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
  assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-2000:]


@pytest.mark.parametrize("shape,kernel,stride", [((2, 9, 13, 3), 3, 2), ((2, 8, 8, 5), 3, 1), ((1, 7, 6, 4), 1, 2),
                                                 ((2, 11, 10, 2), 5, 2), ((3, 16, 24, 3), 3, 2)])
def test_patch_conv_matches_lax_conv(shape, kernel, stride):
  """patch_conv (shifted views + one matmul) against XLA's own convolution, values and both gradients, on odd
  sizes, strides 1 and 2 and kernels 1, 3 and 5 with torch's symmetric padding."""
  from flexloc_jax.nn.convs import patch_conv
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  w = jnp.asarray(rng.normal(size=(kernel, kernel, shape[-1], 6)), jnp.float32)
  pad = (kernel - 1) // 2
  ref = lambda x, w: _lax_conv(x, w, stride, pad)

  ours = lambda x, w: patch_conv(x, w, stride, pad)
  np.testing.assert_allclose(jax.jit(ours)(x, w), ref(x, w), rtol=1e-4, atol=1e-4)
  g = rng.normal(size=ref(x, w).shape).astype(np.float32)
  loss = lambda f: lambda x, w: jnp.sum(f(x, w) * g)
  for a, b in zip(jax.jit(jax.grad(loss(ours), (0, 1)))(x, w), jax.jit(jax.grad(loss(ref), (0, 1)))(x, w)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-3)
  with pytest.raises(ValueError, match="patch_conv"):
    patch_conv(x[..., :1], w, stride, pad) if shape[-1] > 1 else patch_conv(x[0], w, stride, pad)


@pytest.mark.parametrize("key", ["cnn_conv", "resnet_conv"])
def test_unknown_conv_impl_is_a_config_error(key):
  cfg = config_lib.get_config("condconv", "tiny")
  cfg.model[key] = "nope"
  with pytest.raises(ValueError, match=rf"config.model.{key}: expected one of \(.*\), got 'nope'"):
    models.ModelSpec.from_config(cfg)


@pytest.mark.slow  # an eager apply of a fresh model (~15 s)
def test_cross_attention_attends_over_several_pose_tokens_with_weights_that_vary(tiny):
  """The cross_attention baseline's queries (backbone tokens, adapter tokens) attend to P pose tokens: its
  weights sum to 1 over the P keys and differ between queries and samples. With one key they would be 1."""
  cfg, _, variables = tiny["cross_attention"]
  cfg = config_lib.get_config("cross_attention", "tiny")
  cfg.model.image_backbone, cfg.model.skip_dropped = "cnn", False  # sown values cannot leave a lax.cond branch
  model = models.build_model(cfg)
  inputs, pose, mask = _random_batch(cfg)
  _, state = model.apply(variables, inputs, pose, mask, train=False, mutable=["intermediates"])
  weights = [np.asarray(w) for w in jax.tree.leaves(state["intermediates"])]
  p = cfg.model.pose_context_tokens
  # One cross-attention per transformer block of the radar and audio backbones, one per camera / depth adapter.
  assert len(weights) == 2 * cfg.model.vit_depth + 2 and p > 1
  for w in weights:                                            # (B*N, H, T, P)
    assert w.shape[-1] == p
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-5)
    assert w.std(axis=0).max() > 1e-3                          # across samples (their poses differ)
    assert np.abs(w - 1.0 / p).max() > 1e-3                    # not the uniform average
  assert max(w.std(axis=2).max() for w in weights if w.shape[2] > 1) > 1e-4  # across queries of one sample
