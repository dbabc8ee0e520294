"""Pose-conditioned layers: CondConv (FlexLoc) and conditional normalisation (FlexLoc-light, CLN).

Both are pure functions of (params, inputs, pose); nothing is stored between calls (the reference's CLN pops
its scalars from a class-level queue, docs/ARCHITECTURE.md, "CLN scalars"; here they are passed in).

  >>> hyper = CondConvHyperNet()                   # pose7 -> K kernels of S taps and K biases
  >>> params = hyper.init(key, pose)               # pose: (B, 7)
  >>> kernels, biases = hyper.apply(params, pose)  # (B, K, S), (B, K)
  >>> tokens = cond_conv1d(x, kernels, biases)     # x: (B, D) -> (B, K, D)

  >>> expand = PoseExpand(num_layers=13)           # pose7 -> one (dgamma, dbeta) pair per norm layer
  >>> gb = expand.apply(expand.init(key, pose), pose)   # (B, 13, 2)
  >>> y = cond_norm(x, gb[:, 0], num_axes=1)       # layer 0, normalised over the last axis
"""
from __future__ import annotations

from typing import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.nn.layers import LN_EPS, Linear, gelu, layer_norm, wide_dtype


def _cond_conv1d_one(x: jax.Array, kernels: jax.Array, biases: jax.Array) -> jax.Array:
  """One sample: x (D,), kernels (K, S), biases (K,) -> (K, D) 'same' cross-correlation (no flip)."""
  d = x.shape[0]
  k, s = kernels.shape
  left = (s - 1) // 2  # PyTorch padding=(S-1)//2 on both sides for odd S; for even S pad the extra tap right.
  xpad = jnp.pad(x, (left, s - 1 - left))
  windows = jnp.stack([xpad[u:u + d] for u in range(s)], axis=-1)  # (D, S): windows[t, u] = xpad[t + u]
  return jnp.einsum("ds,ks->kd", windows, kernels) + biases[:, None]


def cond_conv1d(x: jax.Array, kernels: jax.Array, biases: jax.Array) -> jax.Array:
  """Per-sample 1-channel 1D convolution with 'same' padding: each sample uses its own kernels.

  `out[b, k, t] = sum_u xpad[b, t + u] * kernels[b, k, u] + biases[b, k]`, exactly the reference's
  `adaptive_conv` (docs/ARCHITECTURE.md, "CondConv").

  Args:
    x: (B, D) one feature vector per sample.
    kernels: (B, K, S) K kernels of S taps per sample.
    biases: (B, K).
  Returns:
    (B, K, D): K tokens per sample.
  """
  if x.ndim != 2 or kernels.ndim != 3 or biases.ndim != 2:
    raise ValueError(f"cond_conv1d: expected x (B, D), kernels (B, K, S), biases (B, K); got "
                     f"{x.shape}, {kernels.shape}, {biases.shape}")
  chex.assert_equal_shape_prefix((x, kernels, biases), 1)  # one set of kernels per sample
  chex.assert_equal_shape_prefix((kernels, biases), 2)     # one bias per kernel
  return jax.vmap(_cond_conv1d_one)(x, kernels, biases)


class CondConvHyperNet(nn.Module):
  """FlexLoc's AdaptKernel: pose7 -> per-sample conv kernels and biases.

  Trunk Linear(7->64), GELU, Linear(64->128); kernel head GELU, Linear(128->K*S); bias head GELU,
  Linear(128->K). With K=6, S=5: 13,476 parameters, four of them (one per modality) = 53,904.
  """
  num_kernels: int = 6
  kernel_size: int = 5
  hidden: Sequence[int] = (64, 128)

  @nn.compact
  def __call__(self, pose: jax.Array):
    chex.assert_axis_dimension(pose, -1, 7)  # (..., 7) pose7
    h = Linear(self.hidden[0], name="trunk_0")(pose)
    for i, width in enumerate(self.hidden[1:], start=1):
      h = Linear(width, name=f"trunk_{i}")(gelu(h))
    kernels = Linear(self.num_kernels * self.kernel_size, name="kernel_head")(gelu(h))
    biases = Linear(self.num_kernels, name="bias_head")(gelu(h))
    kernels = kernels.reshape(pose.shape[:-1] + (self.num_kernels, self.kernel_size))  # (B, K, S), k*S+u
    return kernels, biases


class PoseExpand(nn.Module):
  """FlexLoc-light's PoseExpand: pose7 -> (B, L, 2), one (dgamma, dbeta) scalar pair per CLN layer.

  Linear(7->16), GELU, Linear(16->16), GELU, Linear(16->2L). The reference builds out=int((2L'+1)*2) from a
  layer count L' (6 for the transformers, the hack 7.5 for ResNet-18); `num_layers` here is the real count
  of norms it feeds (13 and 16), giving the same widths 26 and 32.
  """
  num_layers: int
  hidden: int = 16

  @nn.compact
  def __call__(self, pose: jax.Array) -> jax.Array:
    chex.assert_axis_dimension(pose, -1, 7)  # (..., 7) pose7
    h = gelu(Linear(self.hidden, name="fc_0")(pose))
    h = gelu(Linear(self.hidden, name="fc_1")(h))
    out = Linear(2 * self.num_layers, name="fc_out")(h)
    return out.reshape(pose.shape[:-1] + (self.num_layers, 2))  # (B, L, 2): last axis (dgamma, dbeta)


def cond_affine(x: jax.Array, gamma_beta: jax.Array) -> jax.Array:
  """`(1 + dgamma) * x + dbeta` with ONE (dgamma, dbeta) scalar pair per sample (gamma_beta (B, 2)),
  broadcast over every other axis of x (B, ...): the conditional part of a conditional norm. Returned in
  x's dtype."""
  if gamma_beta.shape != (x.shape[0], 2):
    raise ValueError(f"conditional norm: gamma_beta must be (B, 2) = ({x.shape[0]}, 2), got {gamma_beta.shape}")
  bshape = (x.shape[0],) + (1,) * (x.ndim - 1)
  y = x * (1.0 + gamma_beta[:, 0].reshape(bshape)) + gamma_beta[:, 1].reshape(bshape)
  return y.astype(x.dtype)


def cond_norm(x: jax.Array, gamma_beta: jax.Array, num_axes: int, eps: float = LN_EPS) -> jax.Array:
  """Conditional normalisation: normalise each sample over the trailing `num_axes` axes, then
  `y = (1 + dgamma) * x_hat + dbeta` with ONE scalar pair per sample. Computed in `wide_dtype` (float32 for a
  bfloat16 `x`), returned in x's dtype.

  num_axes=1 on (B, T, D) is the reference's ConditionalLN(dim) in the transformers (per token); num_axes=3
  on (B, H, W, C) is ConditionalLN((1,1,1)) replacing ResNet's bn1/bn2 (per sample over C, H, W).

  Args:
    x: (B, ...) activations.
    gamma_beta: (B, 2) the (dgamma, dbeta) pair of this layer for each sample.
  """
  xf = x.astype(wide_dtype(x.dtype))
  return cond_affine(layer_norm(xf, num_axes, eps), gamma_beta.astype(xf.dtype)).astype(x.dtype)
