"""Per-modality backbones: ResNet-18 (camera, depth), a ViT over the range-Doppler map, and the audio encoder.

Every backbone maps one (sample, node) input to one feature vector; the model folds nodes into the batch.
  ResNet18     (B, H, W, 3) float      -> (B, 8 * width)      torchvision resnet18 without fc
  ImageViT     (B, H, W, 3) float      -> (B, dim)            p1xp2 patches -> (H/p1)(W/p2) tokens + cls
  SmallCNN     (B, H, W, 3) float      -> (B, features)       stride-2 3x3 convs, flattened (keeps position)
  RadarViT     (B, 256, 16) float      -> (B, dim)            16x4 patches -> 64 tokens + cls
  AudioEncoder (B, 4, 1056) float      -> (B, dim)            23 windows of 88 samples, hop 44 + cls
`cln` arguments carry the per-sample (dgamma, dbeta) pairs of every conditioned norm, (B, L, 2).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P

from flexloc_jax.nn.conditional import cond_affine, cond_norm
from flexloc_jax.nn.layers import BatchNorm, Dropout, Linear, layer_norm
from flexloc_jax.nn.transformer import TransformerEncoder

# torchvision's conv init: kaiming_normal_(mode='fan_out', nonlinearity='relu').
_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")  # jax: plain normal, like torch


def _conv(features: int, kernel: int, stride: int, name: str, impl: str = "xla") -> nn.Module:
  # torch pads symmetrically; Flax 'SAME' would pad asymmetrically for stride 2.
  return Conv2d(features, kernel, stride, impl, name=name)


CONV_IMPLS = ("patches", "xla", "xla_patch_grad", "winograd")


def patch_conv(x: jax.Array, kernel: jax.Array, stride: int, pad: int) -> jax.Array:
  """2D cross-correlation as one matmul: x (B, H, W, C), kernel (kh, kw, C, O), symmetric zero padding `pad`.

  The kh*kw shifted, strided views of the padded input are concatenated on the channel axis, (B, Ho, Wo,
  kh*kw*C) in (i, j, c) order, which is kernel.reshape(kh*kw*C, O)'s row order. Same result as
  `lax.conv_general_dilated` (tests/test_backbones.py); on XLA's CPU backend it is faster for the SmallCNN's
  few-channel convolutions (bin/bench conv_impl: 1.38x on the cpu camera SmallCNN's forward + backward).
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
  convolution is the slow one of the three (bin/bench peer.conv_ops: ResNet-18's 7x7 stem ~4x slower than
  the matmul), so this is what ResNet18 uses by default (`conv='xla_patch_grad'`). Same values and gradients
  as `lax.conv_general_dilated` up to float rounding (tests/test_models.py).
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
  """
  if tile not in _WINOGRAD:
    raise ValueError(f"winograd_conv: tile {tile}; expected one of {WINOGRAD_TILES}")
  if x.ndim != 4 or kernel.shape[:2] != (3, 3) or kernel.shape[2] != x.shape[-1]:
    raise ValueError(f"winograd_conv: expected x (B, H, W, C) and kernel (3, 3, C, O), got {x.shape} and "
                     f"{kernel.shape}")
  b, h, w, c = x.shape
  o, m, alpha = kernel.shape[-1], tile, tile + 2
  th, tw = -(-h // m), -(-w // m)
  xp = jnp.pad(x, ((0, 0), (1, 1 + m * th - h), (1, 1 + m * tw - w), (0, 0)))

  def input_transform(a, axis, tiles):  # the alpha windows (stride m) along `axis` -> (alpha, ...) B^T d
    return _combine(_WINOGRAD_BT[m], _strided_views(a, axis, alpha, tiles, m))

  def kernel_transform(g, axis):  # G g along `axis` -> (alpha, ...)
    return _combine(_WINOGRAD_G[m], [jax.lax.index_in_dim(g, i, axis, keepdims=False) for i in range(3)])

  # Both transformed operands are laid out (column point, row point, ...), the tiles' (b, i, j) flattened.
  v = input_transform(input_transform(xp, 1, th), 3, tw)
  v = _reshape_carrying(v, (alpha * alpha, b * th * tw, c), 2, 1)
  u = kernel_transform(kernel_transform(kernel, 0), 1).reshape(alpha * alpha, c, o)
  prod = jax.lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))))      # (alpha^2, tiles, O)
  prod = _reshape_carrying(prod, (alpha, alpha, b, th, tw, o), 1, 2)
  rows = _combine(_WINOGRAD[m], [prod[:, i] for i in range(alpha)])   # (m rows, alpha cols, b, th, tw, O)
  y = _combine(_WINOGRAD[m], [rows[:, i] for i in range(alpha)])      # (m cols, m rows, b, th, tw, O)
  y = _reshape_carrying(y.transpose(2, 3, 1, 4, 0, 5), (b, m * th, m * tw, o), 0, 0)
  return y[:, :h, :w]


def winograd_tile(batch: int, h: int, w: int, c: int) -> int:
  """The Winograd tile `Conv2d(impl='winograd')` uses for a 3x3 stride-1 conv of a (batch, h, w, c) input;
  0 for none (`patch_conv` instead). The matmuls shrink with the tile, but the kernel transform and the
  filter gradient's (tile + 2)^2 x C x O intermediate cost per channel pair, not per pixel, so a map small
  against its channels takes a smaller tile or none. The thresholds on batch * h * w / c come from timing
  tiles 0, 2 and 4 on ResNet-18's layers at 3x270x480, batches 4 and 12, fwd + bwd with the batch over 2
  host devices on a 2-core CPU (bin/bench peer.winograd_layers times them)."""
  r = batch * h * w / c
  return 4 if r >= 16 else 2 if r >= 4 else 0


def max_pool(x: jax.Array, window: int = 3, stride: int = 2, pad: int = 1) -> jax.Array:
  """Max pooling of x (B, H, W, C) over window x window, torch's symmetric -inf padding: `nn.max_pool`'s
  values, as a running maximum of strided views (over W, then H). Its gradient is then elementwise selects
  that XLA fuses, where `nn.max_pool`'s reduce_window backward is a select_and_scatter, 4.3x slower on XLA
  CPU for ResNet-18's stem pool (fwd + bwd, bin/bench peer.max_pool). At a tie inside a window the gradient is split
  between the tied inputs (`nn.max_pool` gives it all to one); after ReLU, ties at 0 carry no gradient."""
  b, h, w, c = x.shape
  ho, wo = (h + 2 * pad - window) // stride + 1, (w + 2 * pad - window) // stride + 1
  xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)), constant_values=-jnp.inf)
  def running_max(a, axis, n):
    return functools.reduce(jnp.maximum, _strided_views(a, axis, window, n, stride))
  return running_max(running_max(xp, 2, wo), 1, ho)


class Conv2d(nn.Module):
  """Bias-free square convolution with torch's symmetric padding. `impl` picks how it is computed: 'xla'
  (`lax.conv_general_dilated`), 'patches' (`patch_conv`, one matmul forward and backward), 'xla_patch_grad'
  (`conv_patch_grad`, XLA's convolution with a matmul filter gradient) or 'winograd' (3x3 stride-1 convs by
  `winograd_conv` at `winograd_tile`'s tile for the input's shape, the other 3x3 and 1x1 convs as 'patches'
  and larger kernels (the stem) as 'xla_patch_grad': no XLA convolution backward except the stem's input
  gradient, which nothing needs, so the ResNet is about as fast inside `lax.cond`, see ModelSpec.skips).
  Its parameter is `kernel` (k, k, C, O), torchvision's init, so every impl has the same weights as
  nn.Conv's."""
  features: int
  kernel_size: int
  stride: int
  impl: str = "xla"

  @nn.compact
  def __call__(self, x):
    if self.impl not in CONV_IMPLS:
      raise ValueError(f"{self.name}: conv impl {self.impl!r}; expected one of {CONV_IMPLS}")
    k = self.kernel_size
    kernel = self.param("kernel", _conv_init, (k, k, x.shape[-1], self.features))
    if self.impl == "winograd":
      tile = winograd_tile(*x.shape) if (k, self.stride) == (3, 1) else 0
      if tile:
        return winograd_conv(x, kernel, tile)
      # Kernels over 3x3 (the ResNet stem) as conv_patch_grad: their patch matrix would be k^2 C / stride^2
      # times the input (37x the image for the 7x7/2 stem, 3.7 GB at a paper eval batch).
      fn = conv_patch_grad if k > 3 else patch_conv
    else:
      fn = {"xla": _xla_conv, "patches": patch_conv, "xla_patch_grad": conv_patch_grad}[self.impl]
    return fn(x, kernel, self.stride, (k - 1) // 2)


class BasicBlock(nn.Module):
  """ResNet basic block; bn1/bn2 are BatchNorm, or CLN when `cln_pairs` (two (B, 2) arrays) is given."""
  features: int
  stride: int = 1
  conv: str = "winograd"

  @nn.compact
  def __call__(self, x, *, train: bool, cln_pairs=None, sample_weight=None):
    def norm(y, i):
      if cln_pairs is not None:
        return cond_norm(y, cln_pairs[i], num_axes=3)  # per sample over (H, W, C), scalar affine
      return BatchNorm(name=f"bn{i + 1}")(y, train, sample_weight)

    y = nn.relu(norm(_conv(self.features, 3, self.stride, "conv1", self.conv)(x), 0))
    y = norm(_conv(self.features, 3, 1, "conv2", self.conv)(y), 1)
    if self.stride != 1 or x.shape[-1] != self.features:
      x = _conv(self.features, 1, self.stride, "downsample_conv", self.conv)(x)
      x = BatchNorm(name="downsample_bn")(x, train, sample_weight)  # kept as BatchNorm under CLN, as the reference
    return nn.relu(x + y)


class ResNet18(nn.Module):
  """torchvision ResNet-18 trunk (fc removed, ends at global average pooling), with a width multiplier.

  `width` is the stem width (64 in torchvision); the stages are width x (1, 2, 4, 8). With `cln` (B, 16, 2)
  every block's bn1/bn2 is a conditional norm (FlexLoc-light); the stem BN and the downsample BNs stay
  BatchNorm. `sample_weight` (B,) keeps masked rows out of the BatchNorm statistics. `conv` is the
  convolutions' `Conv2d` impl; the default runs the 3x3 stride-1 ones by Winograd (`winograd_conv`), the
  other 3x3 and 1x1 ones as one matmul each (`patch_conv`) and the stem as `conv_patch_grad`. The stem's max
  pool is `max_pool` (nn.max_pool's values, a cheaper gradient).
  """
  width: int = 64
  stage_sizes: Sequence[int] = (2, 2, 2, 2)
  conv: str = "winograd"

  NUM_CLN_LAYERS = 16  # 8 blocks x (bn1, bn2)

  @nn.compact
  def __call__(self, x, *, train: bool, cln: Optional[jax.Array] = None, sample_weight=None):
    x = _conv(self.width, 7, 2, "conv1", self.conv)(x)              # (B, H/2, W/2, w)
    x = nn.relu(BatchNorm(name="bn1")(x, train, sample_weight))
    x = max_pool(x, 3, 2, 1)                                        # (B, H/4, W/4, w)
    layer = 0
    for stage, blocks in enumerate(self.stage_sizes):
      for j in range(blocks):
        pairs = None if cln is None else (cln[:, layer], cln[:, layer + 1])
        layer += 2
        x = BasicBlock(self.width * 2 ** stage, 2 if (j == 0 and stage > 0) else 1, self.conv,
                       name=f"layer{stage + 1}_{j}")(x, train=train, cln_pairs=pairs,
                                                     sample_weight=sample_weight)
    return jnp.mean(x, axis=(1, 2))                                  # (B, 8w)


class SmallCNN(nn.Module):
  """A small strided CNN (the `cpu` size's camera and depth backbone): 3x3 stride-2 convolutions of `widths`
  channels, each followed by a norm and ReLU, then the final map flattened into a dense `features` layer.

  Unlike ResNet-18's global average pooling, the flatten keeps where in the image each activation is, which is
  what localization needs: at cpu size the car is a few pixels, and a pooled backbone has to recover its image
  position from padding effects (the ResNet and cls-token ViT stayed on the input-independent plateau for
  hundreds of steps). Each conv's norm is `norm`: "batch" (BatchNorm; `sample_weight` (B,) keeps masked rows
  out of its statistics) or "layer" (per-sample LayerNorm over H, W, C without affine, the reference's
  ConditionalLN((1,1,1)) form). With `cln` (B, len(widths), 2) the pose's scalar pair of each layer scales and
  shifts that norm's output per sample, `(1 + dgamma) * norm(x) + dbeta`: with "batch" a conditional
  BatchNorm, which at the (0, 0) pair is exactly the unconditioned backbone (see ModelSpec.cnn_norm).
  """
  widths: Sequence[int] = (16, 32, 64, 64)
  features: int = 128
  norm: str = "batch"
  conv: str = "patches"  # a `Conv2d` impl (CONV_IMPLS): 'patches' is one matmul per conv; the same weights

  @nn.compact
  def __call__(self, x, *, train: bool, cln: Optional[jax.Array] = None, sample_weight=None):
    if self.conv not in CONV_IMPLS:
      raise ValueError(f"SmallCNN: conv {self.conv!r}; expected one of {CONV_IMPLS}")
    for i, w in enumerate(self.widths):
      x = _conv(w, 3, 2, f"conv{i + 1}", self.conv)(x)
      if self.norm == "batch":
        x = BatchNorm(name=f"bn{i + 1}")(x, train, sample_weight)
      elif self.norm == "layer":
        x = layer_norm(x, num_axes=3)
      else:
        raise ValueError(f"SmallCNN: norm {self.norm!r}; expected 'batch' or 'layer'")
      if cln is not None:
        x = cond_affine(x, cln[:, i])
      x = nn.relu(x)
    x = x.reshape(x.shape[0], -1)
    return nn.relu(Linear(self.features, name="fc")(x))


def resnet_frozen_prefixes(frozen_stages: int) -> tuple[str, ...]:
  """Parameter-name prefixes that are frozen when the stem and layer1..layer`frozen_stages` are frozen."""
  if frozen_stages <= 0:
    return ()
  return ("conv1", "bn1") + tuple(f"layer{s}_" for s in range(1, frozen_stages + 1))


@dataclasses.dataclass(frozen=True)
class TransformerSpec:
  """Sizes of a transformer backbone (hashable, so it can be a Flax module attribute)."""
  dim: int = 128         # Token width.
  depth: int = 6         # Blocks.
  heads: int = 8
  dim_head: int = 16     # Inner attention width = heads * dim_head.
  mlp_dim: int = 384
  dropout: float = 0.2
  emb_dropout: float = 0.2
  pos_len: int = 65      # Positional table rows (>= tokens + 1).


class TokenBackbone(nn.Module):
  """Shared tail of the transformer backbones: embed tokens, prepend cls, add positions, encode, take cls.

  Embedding = non-affine LN, Linear(-> dim), non-affine LN (reference `ViT`/`LIMUBertEnc`); cls token and
  positional table ~ N(0, 1). `pose_token` (B, dim) is appended as one extra token (the `pose_token`
  baseline); `pose_context` (B, Tc, dim) is attended to in every block (the `cross_attention` baseline).
  """
  spec: TransformerSpec
  input_norm: bool = True  # Normalise each raw token before the embedding (the reference's radar and audio).
  embed_norm: bool = True  # Normalise each embedded token (the reference's radar and audio).

  @nn.compact
  def __call__(self, tokens, *, train: bool, cln=None, pose_token=None, pose_context=None):
    s = self.spec
    b, n, _ = tokens.shape
    if n + 1 > s.pos_len:
      raise ValueError(f"{self.name}: {n} tokens need a positional table of {n + 1} rows, have {s.pos_len}")
    x = layer_norm(tokens) if self.input_norm else tokens
    x = Linear(s.dim, name="embed")(x)                                # (B, T, dim)
    x = layer_norm(x) if self.embed_norm else x
    cls = self.param("cls", nn.initializers.normal(1.0), (1, 1, s.dim))
    pos = self.param("pos", nn.initializers.normal(1.0), (1, s.pos_len, s.dim))
    x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, s.dim)), x], axis=1) + pos[:, : n + 1]
    if pose_token is not None:
      x = jnp.concatenate([x, pose_token[:, None, :]], axis=1)
    x = Dropout(s.emb_dropout)(x, deterministic=not train)
    x = TransformerEncoder(s.depth, s.heads, s.dim_head, s.mlp_dim, s.dropout,
                           name="encoder")(x, train=train, cln=cln, pose_context=pose_context)
    return x[:, 0]                                                     # (B, dim): the cls token


def radar_patches(x: jax.Array, patch: Sequence[int]) -> jax.Array:
  """(B, R, D) range-Doppler -> (B, (R/p1)(D/p2), p1*p2) patches, flattened in (p1 p2 c) order."""
  b, r, d = x.shape
  p1, p2 = patch
  if r % p1 or d % p2:
    raise ValueError(f"radar input {r}x{d} is not divisible by the patch {p1}x{p2}")
  x = x.reshape(b, r // p1, p1, d // p2, p2).transpose(0, 1, 3, 2, 4)
  return x.reshape(b, (r // p1) * (d // p2), p1 * p2)


def audio_windows(x: jax.Array, window: int, hop: int) -> jax.Array:
  """(B, C, L) waveform -> (B, num_windows, window * C) tokens, flattened in (l c) order, by a strided gather.

  With L=1056, window 88 and hop 44 the starts are 0, 44, ..., 968: 23 windows (the reference's comment says
  64; its numpy loop makes 23).
  """
  b, c, length = x.shape
  if length < window:
    raise ValueError(f"audio length {length} is shorter than one window ({window})")
  num = (length - window) // hop + 1
  idx = hop * jnp.arange(num)[:, None] + jnp.arange(window)[None, :]   # (num, window)
  w = x[:, :, idx]                                                      # (B, C, num, window)
  return w.transpose(0, 2, 3, 1).reshape(b, num, window * c)            # (B, num, window*C)


def image_patches(x: jax.Array, patch: Sequence[int]) -> jax.Array:
  """(B, H, W, C) image -> (B, (H/p1)(W/p2), p1*p2*C) patches in row-major patch order, flattened (p1 p2 c)."""
  b, h, w, c = x.shape
  p1, p2 = patch
  if h % p1 or w % p2:
    raise ValueError(f"image input {h}x{w} is not divisible by the patch {p1}x{p2}")
  x = x.reshape(b, h // p1, p1, w // p2, p2, c).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, (h // p1) * (w // p2), p1 * p2 * c)


class ImageViT(nn.Module):
  """All-transformer image backbone (the `cpu` size's camera and depth backbone, chosen for speed; the paper
  also evaluates transformer backbones): p1 x p2 patches -> tokens + cls -> the cls feature (B, dim), then
  (`out_norm`) a BatchNorm over the batch, which plays the ResNet's BatchNorm role of scaling between-sample
  differences to unit size (`sample_weight` keeps masked rows out of its statistics, as in the ResNet).

  Its norms are the transformer's, so CLN conditions them exactly as in the radar and audio backbones. Unlike
  those (the reference's design), the raw patches are not normalised per token (`embed_norm` picks whether
  the embedded ones are): per-patch normalisation stretches every flat floor patch's noise to unit variance.
  """
  spec: TransformerSpec
  patch: Sequence[int] = (16, 16)
  embed_norm: bool = True
  out_norm: bool = True

  @nn.compact
  def __call__(self, x, *, train: bool, sample_weight=None, **kw):
    y = TokenBackbone(self.spec, input_norm=False, embed_norm=self.embed_norm, name="vit")(
        image_patches(x, self.patch), train=train, **kw)
    return BatchNorm(name="out_bn")(y, train, sample_weight) if self.out_norm else y


class RadarViT(nn.Module):
  """ViT over the (256, 16) range-Doppler map with 16x4 patches; returns the cls feature (B, dim)."""
  spec: TransformerSpec
  patch: Sequence[int] = (16, 4)

  @nn.compact
  def __call__(self, x, *, train: bool, **kw):
    return TokenBackbone(self.spec, name="vit")(radar_patches(x, self.patch), train=train, **kw)


class AudioEncoder(nn.Module):
  """Transformer over 23 windows of the 4-mic waveform (reference `LIMUBertEnc`); returns (B, dim)."""
  spec: TransformerSpec
  window: int = 88
  hop: int = 44

  @nn.compact
  def __call__(self, x, *, train: bool, **kw):
    return TokenBackbone(self.spec, name="enc")(audio_windows(x, self.window, self.hop), train=train, **kw)
