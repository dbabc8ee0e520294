"""CondConv and CLN layers against independent computations (lax conv loop, numpy formula)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexloc_jax import models
from flexloc_jax.nn import conditional as cond


def _lax_conv_one(x, kernels, biases):
  """One sample through jax.lax.conv_general_dilated: 1 in-channel, K out-channels, 'same' padding."""
  s = kernels.shape[-1]
  lhs = x[None, None, :]                       # (N=1, C=1, W)
  rhs = kernels[:, None, :]                    # (O=K, I=1, S)
  out = jax.lax.conv_general_dilated(lhs, rhs, window_strides=(1,), padding=[((s - 1) // 2, s // 2)],
                                     dimension_numbers=("NCH", "OIH", "NCH"))
  return out[0] + biases[:, None]              # (K, W)


@pytest.mark.parametrize("d,k,s", [(256, 6, 5), (17, 3, 3), (8, 2, 1)])
def test_cond_conv1d_equals_per_sample_lax_conv_loop(d, k, s):
  rng = np.random.default_rng(0)
  b = 5
  x = rng.normal(size=(b, d)).astype(np.float32)
  kernels = rng.normal(size=(b, k, s)).astype(np.float32)
  biases = rng.normal(size=(b, k)).astype(np.float32)
  ours = np.asarray(cond.cond_conv1d(x, kernels, biases))
  loop = np.stack([np.asarray(_lax_conv_one(x[i], kernels[i], biases[i])) for i in range(b)])
  assert ours.shape == (b, k, d)
  np.testing.assert_allclose(ours, loop, rtol=1e-5, atol=1e-5)


def test_cond_conv1d_matches_reference_formula():
  # out[b,k,t] = sum_u xpad[b,t+u] W[b,k,u] + bias[b,k] with xpad = x zero-padded by 2 (reference adaptive_conv).
  rng = np.random.default_rng(1)
  x, w, bias = rng.normal(size=(2, 12)), rng.normal(size=(2, 6, 5)), rng.normal(size=(2, 6))
  xpad = np.pad(x, ((0, 0), (2, 2)))
  ref = np.zeros((2, 6, 12))
  for bi in range(2):
    for ki in range(6):
      for t in range(12):
        ref[bi, ki, t] = sum(xpad[bi, t + u] * w[bi, ki, u] for u in range(5)) + bias[bi, ki]
  np.testing.assert_allclose(np.asarray(cond.cond_conv1d(x, w, bias)), ref, atol=1e-4)


def test_hypernet_and_pose_expand_parameter_counts():
  pose = jnp.zeros((3, 7))
  hyper = cond.CondConvHyperNet()
  p = hyper.init(jax.random.key(0), pose)
  assert models.count_params(p) == 13_476  # 512 + 8320 + 3870 + 774
  kernels, biases = hyper.apply(p, pose)
  assert kernels.shape == (3, 6, 5) and biases.shape == (3, 6)
  for layers, expected in ((13, 842), (16, 944)):
    pe = cond.PoseExpand(layers)
    pp = pe.init(jax.random.key(0), pose)
    assert models.count_params(pp) == expected
    assert pe.apply(pp, pose).shape == (3, layers, 2)


@pytest.mark.parametrize("shape,num_axes", [((4, 9, 16), 1), ((4, 5, 6, 8), 3)])
def test_cond_norm_equals_numpy_formula(shape, num_axes):
  rng = np.random.default_rng(2)
  x = rng.normal(2.0, 3.0, size=shape).astype(np.float32)
  gb = rng.normal(size=(shape[0], 2)).astype(np.float32)
  axes = tuple(range(len(shape) - num_axes, len(shape)))
  mu = x.mean(axis=axes, keepdims=True)
  var = ((x - mu) ** 2).mean(axis=axes, keepdims=True)  # biased, as torch
  bshape = (shape[0],) + (1,) * (len(shape) - 1)
  ref = (x - mu) / np.sqrt(var + 1e-5) * (1 + gb[:, 0].reshape(bshape)) + gb[:, 1].reshape(bshape)
  np.testing.assert_allclose(np.asarray(cond.cond_norm(x, gb, num_axes)), ref, rtol=1e-4, atol=1e-4)


def test_cond_norm_rejects_wrong_pair_shape():
  with pytest.raises(ValueError, match="gamma_beta"):
    cond.cond_norm(jnp.zeros((2, 3, 4)), jnp.zeros((2, 3)), 1)


@pytest.mark.parametrize("make", ["hyper", "expand"])
def test_pose_networks_are_per_sample(make):
  net = cond.CondConvHyperNet() if make == "hyper" else cond.PoseExpand(13)
  rng = np.random.default_rng(3)
  p1, p2 = rng.normal(size=7), rng.normal(size=7)
  pose = jnp.asarray(np.stack([p1, p2, p1]), jnp.float32)
  params = net.init(jax.random.key(1), pose)
  out = net.apply(params, pose)
  out = out[0] if make == "hyper" else out
  assert not np.allclose(out[0], out[1])          # different poses -> different kernels/scalars
  np.testing.assert_array_equal(out[0], out[2])   # identical poses -> identical
