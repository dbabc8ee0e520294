"""Basic layers with the reference's (PyTorch) initialisation, and a mask-aware BatchNorm.

Letters used in shape comments across `flexloc_jax.nn`: B batch (samples, or samples x nodes once nodes are
folded in), T tokens, D width, H/W/C image height, width, channels, L conditioned norm layers.
"""
from __future__ import annotations

import math
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

LN_EPS = 1e-5  # PyTorch LayerNorm/BatchNorm default (Flax defaults to 1e-6).


def torch_uniform(fan_in: int):
  """PyTorch's default Linear init for weight and bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
  bound = 1.0 / math.sqrt(max(fan_in, 1))

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


class Linear(nn.Module):
  """A dense layer initialised as `torch.nn.Linear` (or Xavier-uniform weights where the reference says so).

  Parameter names (`kernel` (in, out), `bias` (out,)) follow Flax, so the layer drops into Flax code.
  """
  features: int
  use_bias: bool = True
  xavier: bool = False  # Reference adapters and head use Xavier-uniform weights, default biases.
  zero_init: bool = False  # Kernel and bias start at zero (the layer outputs 0 until it has trained).

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    fan_in = x.shape[-1]
    kinit = nn.initializers.xavier_uniform() if self.xavier else torch_uniform(fan_in)
    binit = torch_uniform(fan_in)
    if self.zero_init:
      kinit = binit = nn.initializers.zeros
    kernel = self.param("kernel", kinit, (fan_in, self.features))
    y = jnp.dot(x, kernel)
    if self.use_bias:
      y = y + self.param("bias", binit, (self.features,))
    return y


def gelu(x: jax.Array) -> jax.Array:
  """Exact (erf) GELU, as `torch.nn.GELU()`."""
  return nn.gelu(x, approximate=False)


def layer_norm(x: jax.Array, num_axes: int = 1, eps: float = LN_EPS) -> jax.Array:
  """Non-affine normalisation over the trailing `num_axes` axes (biased variance), per sample."""
  axes = tuple(range(x.ndim - num_axes, x.ndim))
  mean = jnp.mean(x, axis=axes, keepdims=True)
  var = jnp.mean(jnp.square(x - mean), axis=axes, keepdims=True)
  return (x - mean) * jax.lax.rsqrt(var + eps)


class BatchNorm(nn.Module):
  """BatchNorm over all axes but the last, PyTorch semantics, with optional per-sample weights.

  In training it normalises with the batch statistics and updates the running mean and (unbiased) variance
  with momentum 0.1, as `torch.nn.BatchNorm2d` does; in eval it uses the running statistics. `sample_weight`
  (B,) excludes rows (masked / missing inputs) from the statistics, so their values cannot leak into the
  other samples' outputs. Parameters are `scale`/`bias`, statistics `mean`/`var` in `batch_stats`.
  """
  momentum: float = 0.1  # PyTorch convention: new = (1 - m) * old + m * batch.
  eps: float = LN_EPS

  @nn.compact
  def __call__(self, x: jax.Array, train: bool, sample_weight: Optional[jax.Array] = None) -> jax.Array:
    c = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (c,))
    bias = self.param("bias", nn.initializers.zeros, (c,))
    ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
    ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
    if train:
      axes = tuple(range(x.ndim - 1))
      if sample_weight is None:
        w = jnp.ones(x.shape[:1] + (1,) * (x.ndim - 1), x.dtype)
      else:
        w = sample_weight.astype(x.dtype).reshape(x.shape[:1] + (1,) * (x.ndim - 1))
      per_row = math.prod(x.shape[1:-1])
      count = jnp.sum(w) * per_row
      safe = jnp.maximum(count, 1.0)
      mean = jnp.sum(w * x, axis=axes) / safe
      var = jnp.sum(w * jnp.square(x - mean), axis=axes) / safe
      has_rows = count > 0
      if not self.is_initializing():
        unbiased = var * count / jnp.maximum(count - 1.0, 1.0)
        # An all-masked batch (a dropped modality) leaves the running statistics unchanged.
        m = self.momentum
        ra_mean.value = jnp.where(has_rows, (1 - m) * ra_mean.value + m * mean, ra_mean.value)
        ra_var.value = jnp.where(has_rows, (1 - m) * ra_var.value + m * unbiased, ra_var.value)
      # With no rows the batch statistics are 0/0; normalising by var = 0 would amplify every layer by
      # 1/sqrt(eps) until it overflows. Those outputs are masked downstream, but must stay finite.
      mean = jnp.where(has_rows, mean, ra_mean.value)
      var = jnp.where(has_rows, var, ra_var.value)
    else:
      mean, var = ra_mean.value, ra_var.value
    return (x - mean) * jax.lax.rsqrt(var + self.eps) * scale + bias
