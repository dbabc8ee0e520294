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
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.nn.conditional import cond_affine, cond_norm
from flexloc_jax.nn.convs import Conv2d, max_pool
from flexloc_jax.nn.layers import BatchNorm, Dropout, Linear, layer_norm
from flexloc_jax.nn.transformer import TransformerEncoder

CNN_CONVS = ("patches", "xla")     # SmallCNN convolutions (config.model.cnn_conv)
RESNET_CONVS = ("winograd", "xla")  # ResNet18 convolutions (config.model.resnet_conv)


def _conv(features: int, kernel: int, stride: int, name: str, impl: str = "xla") -> nn.Module:
  # torch pads symmetrically; Flax 'SAME' would pad asymmetrically for stride 2.
  return Conv2d(features, kernel, stride, impl, name=name)


class BasicBlock(nn.Module):
  """ResNet basic block; bn1/bn2 are BatchNorm, or CLN when `cln_pairs` (two (B, 2) arrays) is given."""
  features: int
  stride: int = 1
  conv: str = "winograd"
  bn_groups: int = 1  # BatchNorm statistics per group of rows (per node: BatchNorm.groups)

  @nn.compact
  def __call__(self, x, *, train: bool, cln_pairs=None, sample_weight=None):
    def norm(y, i):
      if cln_pairs is not None:
        return cond_norm(y, cln_pairs[i], num_axes=3)  # per sample over (H, W, C), scalar affine
      return BatchNorm(groups=self.bn_groups, name=f"bn{i + 1}")(y, train, sample_weight)

    y = nn.relu(norm(_conv(self.features, 3, self.stride, "conv1", self.conv)(x), 0))
    y = norm(_conv(self.features, 3, 1, "conv2", self.conv)(y), 1)
    if self.stride != 1 or x.shape[-1] != self.features:
      x = _conv(self.features, 1, self.stride, "downsample_conv", self.conv)(x)
      # Kept as BatchNorm under CLN, as the reference.
      x = BatchNorm(groups=self.bn_groups, name="downsample_bn")(x, train, sample_weight)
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
  bn_groups: int = 1  # BatchNorm statistics per group of rows (per node: BatchNorm.groups)

  NUM_CLN_LAYERS = 16  # 8 blocks x (bn1, bn2)

  @nn.compact
  def __call__(self, x, *, train: bool, cln: Optional[jax.Array] = None, sample_weight=None):
    x = _conv(self.width, 7, 2, "conv1", self.conv)(x)              # (B, H/2, W/2, w)
    x = nn.relu(BatchNorm(groups=self.bn_groups, name="bn1")(x, train, sample_weight))
    x = max_pool(x, 3, 2, 1)                                        # (B, H/4, W/4, w)
    layer = 0
    for stage, blocks in enumerate(self.stage_sizes):
      for j in range(blocks):
        pairs = None if cln is None else (cln[:, layer], cln[:, layer + 1])
        layer += 2
        x = BasicBlock(self.width * 2 ** stage, 2 if (j == 0 and stage > 0) else 1, self.conv, self.bn_groups,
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
  conv: str = "patches"  # CNN_CONVS: 'patches' is one matmul per conv, 'xla' XLA's convolution; the same weights
  bn_groups: int = 1     # BatchNorm statistics per group of rows (per node: BatchNorm.groups)

  @nn.compact
  def __call__(self, x, *, train: bool, cln: Optional[jax.Array] = None, sample_weight=None):
    if self.conv not in CNN_CONVS:
      raise ValueError(f"SmallCNN: conv {self.conv!r}; expected one of {CNN_CONVS}")
    for i, w in enumerate(self.widths):
      x = _conv(w, 3, 2, f"conv{i + 1}", self.conv)(x)
      if self.norm == "batch":
        x = BatchNorm(groups=self.bn_groups, name=f"bn{i + 1}")(x, train, sample_weight)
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
    cls = self.param("cls", nn.initializers.normal(1.0), (1, 1, s.dim)).astype(x.dtype)
    pos = self.param("pos", nn.initializers.normal(1.0), (1, s.pos_len, s.dim)).astype(x.dtype)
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
  bn_groups: int = 1  # out_bn's statistics per group of rows (per node: BatchNorm.groups)

  @nn.compact
  def __call__(self, x, *, train: bool, sample_weight=None, **kw):
    y = TokenBackbone(self.spec, input_norm=False, embed_norm=self.embed_norm, name="vit")(
        image_patches(x, self.patch), train=train, **kw)
    return BatchNorm(groups=self.bn_groups, name="out_bn")(y, train, sample_weight) if self.out_norm else y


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
