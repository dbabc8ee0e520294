"""Convolution kernels for the image backbones, each with the same weights as `lax.conv_general_dilated`:

  patch_conv       2-D cross-correlation as one matmul over shifted views (forward and backward)
  conv_patch_grad  XLA's convolution whose filter gradient is one matmul
  winograd_conv    3x3 stride-1 convolution by Winograd minimal filtering F(m x m, 3 x 3)
  max_pool         torch's max pool as a running maximum of strided views (a cheap gradient)
  Conv2d           the bias-free convolution layer that picks one of them (`impl`)

Why there are several: on XLA's CPU backend the convolution's backward (the filter gradient above all) is slow,
and far slower inside `lax.cond`; the matmul forms are as fast or faster there (docs/PERFORMANCE.md). `impl='xla'`
is XLA's own convolution, the canonical form and the fast path on accelerators.
"""
from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P

from flexloc_jax.nn.layers import wide_dtype

CONV_IMPLS = ("xla", "patches", "winograd")  # Conv2d impls; every one has the same parameters.

# torchvision's conv init: kaiming_normal_(mode='fan_out', nonlinearity='relu').
conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")  # jax: plain normal, like torch



def patch_conv(x: jax.Array, kernel: jax.Array, stride: int, pad: int) -> jax.Array:
  """2D cross-correlation as one matmul: x (B, H, W, C), kernel (kh, kw, C, O), symmetric zero padding `pad`.

  The kh*kw shifted, strided views of the padded input are concatenated on the channel axis, (B, Ho, Wo,
  kh*kw*C) in (i, j, c) order, which is kernel.reshape(kh*kw*C, O)'s row order. Same result as
  `lax.conv_general_dilated` (tests/test_models.py); on XLA's CPU backend it is faster for the SmallCNN's
  few-channel convolutions (docs/PERFORMANCE.md).
  """
  kh, kw, c, o = kernel.shape
  if x.ndim != 4 or x.shape[-1] != c:
    raise ValueError(f"patch_conv: expected x (B, H, W, {c}), got {x.shape}")
  b, h, w, _ = x.shape
  ho, wo = (h + 2 * pad - kh) // stride + 1, (w + 2 * pad - kw) // stride + 1
  patches = _patches(x, kh, kw, ho, wo, stride, pad)
  return jnp.dot(patches.reshape(b * ho * wo, kh * kw * c), kernel.reshape(kh * kw * c, o)).reshape(b, ho, wo, o)


def _patches(x: jax.Array, kh: int, kw: int, ho: int, wo: int, stride: int, pad: int) -> jax.Array:
  """The kh*kw shifted, strided views of x (B, H, W, C), zero-padded by `pad`, concatenated on the channel
  axis in (i, j, c) order: (B, Ho, Wo, kh*kw*C)."""
  xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
  views = [xp[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride, :]
           for i in range(kh) for j in range(kw)]
  return jnp.concatenate(views, axis=-1) if len(views) > 1 else views[0]


def _xla_conv(x, kernel, stride: int, pad: int):
  return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((pad, pad), (pad, pad)),
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv_patch_grad(x: jax.Array, kernel: jax.Array, stride: int, pad: int) -> jax.Array:
  """XLA's convolution (NHWC x HWIO, symmetric zero padding `pad`) whose filter gradient is one matmul.

  Forward and input gradient are XLA's own convolutions; the kernel's gradient is patches(x)^T @ dy, the
  patch matrix of `patch_conv` against the output gradient. On XLA's CPU backend the filter-gradient
  convolution is the slow one of the three, so the Winograd impl runs the ResNet stem this way. Same values
  and gradients as `lax.conv_general_dilated` up to float rounding (tests/test_models.py).
  """
  return _xla_conv(x, kernel, stride, pad)


def _conv_patch_grad_fwd(x, kernel, stride, pad):
  return _xla_conv(x, kernel, stride, pad), (x, kernel)


def _conv_patch_grad_bwd(stride, pad, res, dy):
  x, kernel = res
  kh, kw, c, o = kernel.shape
  b, ho, wo, _ = dy.shape
  dx = jax.vjp(lambda x: _xla_conv(x, kernel, stride, pad), x)[1](dy)[0]  # dropped by XLA when unused
  patches = _patches(x, kh, kw, ho, wo, stride, pad).reshape(b * ho * wo, kh * kw * c)
  # The contraction runs over the batch: with the batch sharded over a mesh of Explicit axes, jax needs the
  # (replicated) output sharding spelled out; under Auto axes or no mesh XLA places it.
  mesh = _explicit_mesh(patches)
  kw = {"out_sharding": NamedSharding(mesh, P())} if mesh is not None else {}
  dk = jnp.dot(patches.T, dy.reshape(b * ho * wo, o), **kw).reshape(kernel.shape).astype(kernel.dtype)
  return dx, dk


def _explicit_mesh(a: jax.Array):
  """The mesh `a` is typed on when it has Explicit axes (jax then needs some output shardings spelled out),
  else None (Auto axes or no mesh: XLA places them)."""
  mesh = jax.typeof(a).sharding.mesh
  return mesh if any(t == AxisType.Explicit for t in getattr(mesh, "axis_types", ())) else None


def _reshape_carrying(a: jax.Array, shape, src: int, dst: int) -> jax.Array:
  """a.reshape(shape), where axis `src` of `a` becomes the major part of axis `dst` of the result. On a mesh
  of Explicit axes the result's sharding is spelled out: `src`'s (the batch's) on `dst`, nothing elsewhere."""
  mesh = _explicit_mesh(a)
  if mesh is None:
    return a.reshape(shape)
  spec = [None] * len(shape)
  spec[dst] = jax.typeof(a).sharding.spec[src]
  return jax.lax.reshape(a, shape, out_sharding=NamedSharding(mesh, P(*spec)))


conv_patch_grad.defvjp(_conv_patch_grad_fwd, _conv_patch_grad_bwd)


# Winograd minimal filtering F(m x m, 3 x 3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks",
# 2016): (A^T, G, B^T) for output tiles of m; input tiles are m + 2 wide, overlapping by 2.
_WINOGRAD = {
    2: ((1, 1, 1, 0), (0, 1, -1, -1)),
    4: ((1, 1, 1, 1, 1, 0), (0, 1, -1, 2, -2, 0), (0, 1, 1, 4, 4, 0), (0, 1, -1, 8, -8, 1)),
}
_WINOGRAD_G = {
    2: ((1, 0, 0), (.5, .5, .5), (.5, -.5, .5), (0, 0, 1)),
    4: ((1 / 4, 0, 0), (-1 / 6, -1 / 6, -1 / 6), (-1 / 6, 1 / 6, -1 / 6), (1 / 24, 1 / 12, 1 / 6),
        (1 / 24, -1 / 12, 1 / 6), (0, 0, 1)),
}
_WINOGRAD_BT = {
    2: ((1, 0, -1, 0), (0, 1, 1, 0), (0, -1, 1, 0), (0, 1, 0, -1)),
    4: ((4, 0, -5, 0, 1, 0), (0, -4, -4, 1, 1, 0), (0, 4, -4, -1, 1, 0), (0, -2, -1, 2, 1, 0),
        (0, 2, -1, -2, 1, 0), (0, 4, 0, -5, 0, 1)),
}
WINOGRAD_TILES = tuple(_WINOGRAD)


def _strided_views(a: jax.Array, axis: int, count: int, n: int, stride: int) -> list:
  """The `count` views of `a` along `axis` that start at 0, 1, ..., count - 1, each `n` long with `stride`
  (view k, element i is a[k + stride * i]): the windows of a pool or of Winograd's input tiles."""
  return [jax.lax.slice_in_dim(a, k, k + stride * (n - 1) + 1, stride, axis) for k in range(count)]


def _combine(matrix, parts: Sequence[jax.Array]) -> jax.Array:
  """Stack of `matrix @ parts` rows: row r is sum_k matrix[r][k] * parts[k], zero terms skipped, +-1 unscaled
  (elementwise, so XLA fuses a whole transform into one loop)."""
  rows = []
  for coeffs in matrix:
    acc = None
    for cf, part in zip(coeffs, parts):
      if cf == 0:
        continue
      term = part if cf == 1 else -part if cf == -1 else part * jnp.asarray(cf, part.dtype)
      acc = term if acc is None else acc + term
    rows.append(acc)
  return jnp.stack(rows)


def winograd_conv(x: jax.Array, kernel: jax.Array, tile: int = 4) -> jax.Array:
  """3x3, stride-1, zero-padding-1 cross-correlation by Winograd's F(tile x tile, 3 x 3): x (B, H, W, C),
  kernel (3, 3, C, O) -> (B, H, W, O), the values of `lax.conv_general_dilated` up to float rounding.

  Each (tile + 2)^2 input tile and the kernel are transformed (B^T d B and G g G^T, elementwise sums of
  shifted views), multiplied as (tile + 2)^2 batched matmuls over the channels and transformed back
  (A^T m A): 16 / 4 = 4 (tile 2) or 36 / 16 = 2.25 (tile 4) multiplies per output pixel and channel pair
  against the direct form's 9, so 2.25x or 4x fewer matmul FLOPs. The gradients are jax's transposes of
  the same ops (transforms and batched matmuls again). Float32 error against the direct convolution is ~1e-6
  (tile 2) and ~1e-5 (tile 4) of the output's scale; in float64 it is exact to rounding
  (tests/test_models.py). H and W need not be multiples of the tile: the padded border tiles are cropped.
  For a bfloat16 x the transforms run in float32 and only the matmuls in bfloat16; tile 4's transformed
  operands still lose too much in 8 mantissa bits, so `Conv2d` takes tile 2 at most there.
  """
  if tile not in _WINOGRAD:
    raise ValueError(f"winograd_conv: tile {tile}; expected one of {WINOGRAD_TILES}")
  if x.ndim != 4 or kernel.shape[:2] != (3, 3) or kernel.shape[2] != x.shape[-1]:
    raise ValueError(f"winograd_conv: expected x (B, H, W, C) and kernel (3, 3, C, O), got {x.shape} and "
                     f"{kernel.shape}")
  b, h, w, c = x.shape
  o, m, alpha = kernel.shape[-1], tile, tile + 2
  th, tw = -(-h // m), -(-w // m)
  # The transforms run in float32 at least, the batched matmuls in x's dtype (the compute dtype).
  dtype, wide = x.dtype, wide_dtype(x.dtype)
  xp = jnp.pad(x.astype(wide), ((0, 0), (1, 1 + m * th - h), (1, 1 + m * tw - w), (0, 0)))

  def input_transform(a, axis, tiles):  # the alpha windows (stride m) along `axis` -> (alpha, ...) B^T d
    return _combine(_WINOGRAD_BT[m], _strided_views(a, axis, alpha, tiles, m))

  def kernel_transform(g, axis):  # G g along `axis` -> (alpha, ...)
    return _combine(_WINOGRAD_G[m], [jax.lax.index_in_dim(g, i, axis, keepdims=False) for i in range(3)])

  # Both transformed operands are laid out (column point, row point, ...), the tiles' (b, i, j) flattened.
  v = input_transform(input_transform(xp, 1, th), 3, tw)
  v = _reshape_carrying(v, (alpha * alpha, b * th * tw, c), 2, 1).astype(dtype)
  u = kernel_transform(kernel_transform(kernel.astype(wide), 0), 1).reshape(alpha * alpha, c, o).astype(dtype)
  prod = jax.lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,)))).astype(wide)  # (alpha^2, tiles, O)
  prod = _reshape_carrying(prod, (alpha, alpha, b, th, tw, o), 1, 2)
  rows = _combine(_WINOGRAD[m], [prod[:, i] for i in range(alpha)])   # (m rows, alpha cols, b, th, tw, O)
  y = _combine(_WINOGRAD[m], [rows[:, i] for i in range(alpha)])      # (m cols, m rows, b, th, tw, O)
  y = _reshape_carrying(y.transpose(2, 3, 1, 4, 0, 5), (b, m * th, m * tw, o), 0, 0)
  return y[:, :h, :w].astype(dtype)


def winograd_tile(batch: int, h: int, w: int, c: int) -> int:
  """The Winograd tile `Conv2d(impl='winograd')` uses for a 3x3 stride-1 conv of a (batch, h, w, c) input;
  0 for none (`patch_conv` instead). The matmuls shrink with the tile, but the kernel transform and the
  filter gradient's (tile + 2)^2 x C x O intermediate cost per channel pair, not per pixel, so a map small
  against its channels takes a smaller tile or none. The thresholds on batch * h * w / c come from timing
  tiles 0, 2 and 4 on ResNet-18's layers at 3x270x480, batches 4 and 12, fwd + bwd with the batch over 2
  host devices on a 2-core CPU (bin/bench peer.winograd_layers times them; docs/PERFORMANCE.md).
  A symbolic batch (jax.export's shape polymorphism, bin/export) takes one sample's tile: every tile is the
  same convolution, and one sample is what a streaming deployment runs."""
  if not isinstance(batch, int):  # a symbolic dimension of jax.export, not a number
    batch = 1
  r = batch * h * w / c
  return 4 if r >= 16 else 2 if r >= 4 else 0


def max_pool(x: jax.Array, window: int = 3, stride: int = 2, pad: int = 1) -> jax.Array:
  """Max pooling of x (B, H, W, C) over window x window, torch's symmetric -inf padding: `nn.max_pool`'s
  values, as a running maximum of strided views (over W, then H). Its gradient is then elementwise selects
  that XLA fuses, where `nn.max_pool`'s reduce_window backward is a select_and_scatter, slower on XLA CPU
  (bin/bench peer.max_pool, docs/PERFORMANCE.md). At a tie inside a window the gradient is split
  between the tied inputs (`nn.max_pool` gives it all to one); after ReLU, ties at 0 carry no gradient."""
  b, h, w, c = x.shape
  ho, wo = (h + 2 * pad - window) // stride + 1, (w + 2 * pad - window) // stride + 1
  xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)), constant_values=-jnp.inf)
  def running_max(a, axis, n):
    return functools.reduce(jnp.maximum, _strided_views(a, axis, window, n, stride))
  return running_max(running_max(xp, 2, wo), 1, ho)


class Conv2d(nn.Module):
  """Bias-free square convolution with torch's symmetric padding. `impl` picks how it is computed: 'xla'
  (`lax.conv_general_dilated`), 'patches' (`patch_conv`, one matmul forward and backward) or 'winograd' (3x3
  stride-1 convs by `winograd_conv` at `winograd_tile`'s tile for the input's shape, the other 3x3 and 1x1
  convs as 'patches' and larger kernels (the stem) as `conv_patch_grad`: no XLA convolution backward except
  the stem's input gradient, which nothing needs, so the ResNet runs as fast inside `lax.cond`).
  Its parameter is `kernel` (k, k, C, O), torchvision's init, so every impl has the same weights as
  nn.Conv's. It computes in x's dtype (the compute dtype)."""
  features: int
  kernel_size: int
  stride: int
  impl: str = "xla"

  @nn.compact
  def __call__(self, x):
    if self.impl not in CONV_IMPLS:
      raise ValueError(f"{self.name}: conv impl {self.impl!r}; expected one of {CONV_IMPLS}")
    k = self.kernel_size
    kernel = self.param("kernel", conv_init, (k, k, x.shape[-1], self.features)).astype(x.dtype)
    if self.impl == "winograd":
      tile = winograd_tile(*x.shape) if (k, self.stride) == (3, 1) else 0
      if jnp.finfo(x.dtype).bits < 32:
        tile = min(tile, 2)  # tile 4 amplifies bfloat16's rounding many times over (winograd_conv)
      if tile:
        return winograd_conv(x, kernel, tile)
      # Kernels over 3x3 (the ResNet stem) as conv_patch_grad: their patch matrix would be k^2 C / stride^2
      # times the input (37x the image for the 7x7/2 stem, 3.7 GB at a paper eval batch).
      fn = conv_patch_grad if k > 3 else patch_conv
    else:
      fn = {"xla": _xla_conv, "patches": patch_conv}[self.impl]
    return fn(x, kernel, self.stride, (k - 1) // 2)


