"""Basic layers with the reference's (PyTorch) initialisation, and a mask-aware BatchNorm.

Letters used in shape comments across `flexloc_jax.nn`: B batch (samples, or samples x nodes once nodes are
folded in), T tokens, D width, H/W/C image height, width, channels, L conditioned norm layers.
"""
from __future__ import annotations

import math
from typing import Optional

import flax.linen as nn
import jax
import jax.extend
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

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    fan_in = x.shape[-1]
    kinit = nn.initializers.xavier_uniform() if self.xavier else torch_uniform(fan_in)
    binit = torch_uniform(fan_in)
    kernel = self.param("kernel", kinit, (fan_in, self.features))
    y = jnp.dot(x, kernel.astype(x.dtype))  # in x's dtype (the compute dtype), whatever the params'
    if self.use_bias:
      y = y + self.param("bias", binit, (self.features,)).astype(x.dtype)
    return y


def gelu(x: jax.Array) -> jax.Array:
  """Exact (erf) GELU, as `torch.nn.GELU()`."""
  return nn.gelu(x, approximate=False)


def wide_dtype(dtype) -> jnp.dtype:
  """At least float32 (a wider dtype is kept): what norms, softmaxes and Winograd's transforms compute in,
  since 8 mantissa bits lose too much in a mean, a variance, an exponential sum or a transform's sums."""
  return jnp.promote_types(dtype, jnp.float32)


def layer_norm(x: jax.Array, num_axes: int = 1, eps: float = LN_EPS) -> jax.Array:
  """Non-affine normalisation over the trailing `num_axes` axes (biased variance), per sample; computed in
  `wide_dtype`, returned in x's dtype."""
  axes = tuple(range(x.ndim - num_axes, x.ndim))
  xf = x.astype(wide_dtype(x.dtype))
  mean = jnp.mean(xf, axis=axes, keepdims=True)
  var = jnp.mean(jnp.square(xf - mean), axis=axes, keepdims=True)
  return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


DROPOUT_BITS = 16  # Uniform bits per element: four elements per threefry2x32 evaluation.


def _dropout_threshold(rate: float) -> int:
  """The 16-bit draw below which an element is dropped: rate rounded to a multiple of 1/65536."""
  return round(rate * (1 << DROPOUT_BITS))


def dropout_keep(key: jax.Array, rate: float, shape: tuple) -> jax.Array:
  """Bool keep mask of `shape`, each element kept with probability 1 - rate (rate rounded to 1/65536).

  Element e of the last axis takes 16 bits of threefry2x32(key, (i, 0)), where i counts the (row, e // 4)
  positions in row-major order: the hash's two 32-bit words give four 16-bit uniforms, kept where >=
  round(rate * 65536). `jax.random.bernoulli` (what `flax.linen.Dropout` draws) hashes once per element;
  this hashes once per four, which makes the train step faster on XLA's CPU backend (docs/PERFORMANCE.md).
  The counter is laid out like the mask, so the draw partitions over a sharded batch like any elementwise op.
  """
  if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.wrap_key_data(key)  # a raw uint32[2] (old-style) threefry key
  data = jax.random.key_data(key)
  if data.shape != (2,) or data.dtype != jnp.uint32:
    raise ValueError(f"dropout_keep: expected a threefry2x32 key (key data uint32[2]), got {data.dtype}{list(data.shape)}")
  shape = tuple(shape)
  last = shape[-1] if shape else 1
  lead = shape[:-1]
  words = (last + 3) // 4
  if math.prod(lead) * words >= 1 << 32:
    raise ValueError(f"dropout_keep: shape {shape} needs {math.prod(lead) * words} hashes; the uint32 counter "
                     f"holds fewer than 2^32")
  counter = jax.lax.broadcasted_iota(jnp.uint32, lead + (words,), len(lead))
  for axis in range(len(lead) - 1, -1, -1):  # row-major flat index of (row, word)
    stride = words * math.prod(lead[axis + 1:])
    counter = counter + jax.lax.broadcasted_iota(jnp.uint32, lead + (words,), axis) * jnp.uint32(stride)
  w1, w2 = jax.extend.random.threefry2x32_p.bind(data[0], data[1], counter, jnp.zeros_like(counter))
  u16 = jnp.stack([w1 & 0xFFFF, w1 >> 16, w2 & 0xFFFF, w2 >> 16], axis=-1).reshape(lead + (4 * words,))
  threshold = _dropout_threshold(rate)
  return (u16[..., :last] >= jnp.uint32(threshold)).reshape(shape)


class Dropout(nn.Module):
  """Inverted dropout like `flax.linen.Dropout` (same `rate`, `deterministic` and 'dropout' rng stream),
  with the cheaper mask of `dropout_keep`. Kept values are scaled by 1 / P(keep) of the rounded rate, so
  the output's expectation is the input's exactly."""
  rate: float

  @nn.compact
  def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
    if not 0.0 <= self.rate <= 1.0:
      raise ValueError(f"Dropout: rate {self.rate}; expected 0 <= rate <= 1")
    if deterministic or self.rate == 0.0:
      return x
    threshold = _dropout_threshold(self.rate)
    if threshold >= 1 << DROPOUT_BITS:
      return jnp.zeros_like(x)
    keep = dropout_keep(self.make_rng("dropout"), self.rate, x.shape)
    scale = (1 << DROPOUT_BITS) / ((1 << DROPOUT_BITS) - threshold)
    return jnp.where(keep, x * jnp.asarray(scale, x.dtype), jnp.zeros_like(x))


class BatchNorm(nn.Module):
  """BatchNorm over all axes but the last, PyTorch semantics, with optional per-sample weights.

  In training it normalises with the batch statistics and updates the running mean and (unbiased) variance
  with momentum 0.1, as `torch.nn.BatchNorm2d` does; in eval it uses the running statistics. `sample_weight`
  (B,) excludes rows (masked / missing inputs) from the statistics, so their values cannot leak into the
  other samples' outputs. Parameters are `scale`/`bias`, statistics `mean`/`var` in `batch_stats`.

  `groups` G > 1: the rows are G interleaved groups (row r belongs to group r % G: nodes folded into the batch
  node-minor), each normalised with its own batch statistics, and the running statistics updated once per
  group, group 0 first. That is what running each group through the layer in turn does: the reference runs
  each node's images through its ResNet separately (docs/ARCHITECTURE.md, "BatchNorm in training").

  The statistics, their running updates and the normalisation are computed in `wide_dtype` (float32 for a
  bfloat16 `x`); the output has x's dtype.
  """
  momentum: float = 0.1  # PyTorch convention: new = (1 - m) * old + m * batch.
  eps: float = LN_EPS
  groups: int = 1

  @nn.compact
  def __call__(self, x: jax.Array, train: bool, sample_weight: Optional[jax.Array] = None) -> jax.Array:
    c, out_dtype = x.shape[-1], x.dtype
    dtype = wide_dtype(x.dtype)
    x = x.astype(dtype)
    scale = self.param("scale", nn.initializers.ones, (c,)).astype(dtype)
    bias = self.param("bias", nn.initializers.zeros, (c,)).astype(dtype)
    ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
    ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
    if not train:
      return ((x - ra_mean.value) * jax.lax.rsqrt(ra_var.value + self.eps) * scale + bias).astype(out_dtype)
    g = self.groups
    if x.shape[0] % g:
      raise ValueError(f"BatchNorm: {x.shape[0]} rows do not divide into groups={g}")
    w = jnp.ones(x.shape[:1], x.dtype) if sample_weight is None else sample_weight.astype(x.dtype)
    # (R, ...) -> (R / G, G, ...): statistics over every axis but the group's and the channels'.
    xg = x.reshape((-1, g) + x.shape[1:]) if g > 1 else x
    wg = w.reshape((-1, g) + (1,) * (x.ndim - 1)) if g > 1 else w.reshape(x.shape[:1] + (1,) * (x.ndim - 1))
    axes = (0,) + tuple(range(2, xg.ndim - 1)) if g > 1 else tuple(range(x.ndim - 1))
    count = jnp.sum(wg, axis=axes) * math.prod(x.shape[1:-1])                 # (G, 1) or (1,)
    safe = jnp.maximum(count, 1.0)
    # One pass over x (E[x^2] - E[x]^2, as flax's BatchNorm by default): both sums come from one read of x
    # and, with the batch sharded, one all-reduce instead of two in sequence. Clamped at 0 against
    # rounding; float32 keeps ~1e-7 * (mean/std)^2 relative error, small for conv activations.
    mean = jnp.sum(wg * xg, axis=axes) / safe                                # (G, C) or (C,)
    var = jnp.maximum(jnp.sum(wg * jnp.square(xg), axis=axes) / safe - jnp.square(mean), 0.0)
    has_rows = count > 0
    r_mean, r_var = ra_mean.value, ra_var.value
    # An all-masked batch or group (a dropped modality, a missing node) leaves the running statistics as
    # they are. With no rows the batch statistics are 0/0; normalising by var = 0 would amplify every layer by
    # 1/sqrt(eps) until it overflows. Those outputs are masked downstream, but must stay finite: they use the
    # running statistics.
    m = self.momentum
    means, variances = [], []
    for i in range(g):  # the groups in order, as separate forward passes would update them
      mi, vi, ci, hi = (mean[i], var[i], count[i], has_rows[i]) if g > 1 else (mean, var, count, has_rows)
      means.append(jnp.where(hi, mi, r_mean))
      variances.append(jnp.where(hi, vi, r_var))
      unbiased = vi * ci / jnp.maximum(ci - 1.0, 1.0)
      r_mean = jnp.where(hi, (1 - m) * r_mean + m * mi, r_mean)
      r_var = jnp.where(hi, (1 - m) * r_var + m * unbiased, r_var)
    if not self.is_initializing():
      ra_mean.value, ra_var.value = r_mean, r_var
    if g == 1:
      return ((x - means[0]) * jax.lax.rsqrt(variances[0] + self.eps) * scale + bias).astype(out_dtype)
    mean, var = jnp.stack(means), jnp.stack(variances)                          # (G, C)
    bshape = (1, g) + (1,) * (x.ndim - 2) + (c,)
    y = (xg - mean.reshape(bshape)) * jax.lax.rsqrt(var.reshape(bshape) + self.eps) * scale + bias
    return y.reshape(x.shape).astype(out_dtype)
