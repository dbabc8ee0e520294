"""Per-modality encoders shared by every model: a modality's host input -> backbone features -> fusion tokens.

  encode_features   masked input (B*N, ...) -> backbone feature (B*N, F)
  encode_slot       + the adapter and the modality's pose conditioning -> tokens (B*N, K, D)
  skip_if_absent    runs an encoder only when some sample of the batch has the modality (`lax.cond`)

These are functions, not modules, so that `flax.linen.cond` can lift them; each creates its submodules in the
calling module under fixed names (`<modality>_backbone`, `<modality>_adapter`, `cond_*`), which is what lets
pretrained backbones and ImageNet weights load into every model alike.

Shape letters: B samples, N nodes, K tokens per slot, D token width, F feature width.
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.models.spec import COND_PREFIX, IMAGE_MODALITIES, ModelSpec
from flexloc_jax.nn.backbones import AudioEncoder, ImageViT, RadarViT, ResNet18, SmallCNN
from flexloc_jax.nn.conditional import CondConvHyperNet, PoseExpand, cond_conv1d
from flexloc_jax.nn.heads import Adapter
from flexloc_jax.nn.layers import Linear, layer_norm
from flexloc_jax.nn.transformer import Attention


def prepare_input(modality: str, x: jax.Array, dtype=jnp.float32) -> jax.Array:
  """Host batch arrays -> backbone inputs in `dtype` (the compute dtype): images to float [0, 1] (uint8 / 255,
  scaled in float32 before the cast), depth to 3 channels."""
  if modality in IMAGE_MODALITIES:
    x = (x.astype(jnp.float32) / 255.0 if x.dtype == jnp.uint8 else x.astype(jnp.float32)).astype(dtype)
    if modality == "depth":
      x = jnp.repeat(x[..., None], 3, axis=-1)  # reference: unsqueeze + repeat to 3 channels
    return x
  return x.astype(dtype)


def _tokens(hw, patch) -> int:
  return (hw[0] // patch[0]) * (hw[1] // patch[1])


def make_backbone(spec: ModelSpec, modality: str) -> nn.Module:
  """The backbone of `modality`, named `<modality>_backbone`. Call it inside a compact method; every model
  (early fusion, late fusion) builds its backbones here, so pretrained and ImageNet weights share one layout."""
  name = f"{modality}_backbone"
  if modality in IMAGE_MODALITIES:
    if spec.image_backbone == "vit":
      hw = spec.camera_hw if modality == "camera" else spec.depth_hw
      return ImageViT(dataclasses.replace(spec.vit, pos_len=_tokens(hw, spec.image_patch) + 1), spec.image_patch,
                      embed_norm=spec.image_vit_embed_norm, out_norm=spec.image_vit_out_norm,
                      bn_groups=spec.bn_groups, name=name)
    if spec.image_backbone == "cnn":
      return SmallCNN(spec.cnn_widths, spec.cnn_features, spec.cnn_norm, spec.cnn_conv, spec.bn_groups, name=name)
    return ResNet18(spec.resnet_width, conv=spec.resnet_conv, bn_groups=spec.bn_groups, name=name)
  if modality == "radar":
    # pos_len = patches + 1: 65 at the reference's 256x16 map and 16x4 patches.
    return RadarViT(dataclasses.replace(spec.vit, pos_len=_tokens(spec.radar_hw, spec.radar_patch) + 1),
                    spec.radar_patch, name=name)
  return AudioEncoder(dataclasses.replace(spec.vit, pos_len=spec.audio_pos_len), spec.audio_window,
                      spec.audio_hop, name=name)


def encode_features(spec: ModelSpec, modality: str, x, avail, *, train: bool, **kw):
  """Masked host input of one modality (B*N, ...) -> backbone features (B*N, F). Masked rows become zeros
  before any layer (their values, even NaN, cannot reach the output) and stay out of BatchNorm statistics.
  Call inside a compact method: the backbone is created in the calling module."""
  x = jnp.where(avail.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.zeros((), x.dtype))
  x = prepare_input(modality, x, spec.dtype)
  if modality in IMAGE_MODALITIES:
    kw["sample_weight"] = avail
  return make_backbone(spec, modality)(x, train=train, **kw)


def skip_if_absent(mdl: nn.Module, spec: ModelSpec, modality: str, present, fn, out_shapes, *operands):
  """`fn(mdl, *operands)`, or zeros shaped like `out_shapes` without running `fn` when `present` (a traced
  bool scalar) is False: a modality that no sample of the batch has (dropped by per-batch modality dropout,
  or missing) costs nothing, forward and backward (`jax.lax.cond` through `flax.linen.cond`). Its outputs
  are masked downstream either way, so the result is the same as running `fn`. Initialisation always runs
  `fn` (it creates the parameters). `spec.skips(modality)` False: always runs `fn`."""
  if mdl.is_initializing() or not spec.skips(modality):
    return fn(mdl, *operands)
  zeros = lambda _mdl, *_: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), out_shapes)
  return nn.cond(present, fn, zeros, mdl, *operands)


def pose_tokens(spec: ModelSpec, pose, dim: int, name: str):
  """The pose (R, 7) embedded as `spec.pose_context_tokens` tokens (R, P, dim): one Linear(7 -> P * dim). The
  cross-attention baseline attends to them; with one token its softmax would be 1 whatever the query, and the
  block would only add a linear function of the pose."""
  p = spec.pose_context_tokens
  return Linear(p * dim, name=name)(pose).reshape(pose.shape[0], p, dim)


def encode_slot(spec: ModelSpec, modality: str, x, avail, pose, *, train: bool):
  """One modality of every (sample, node) -> its fusion tokens (B*N, slot_tokens, D): backbone, adapter and
  the modality's pose conditioning. Call inside a module method: submodules are created in that module
  under their usual names (a function, not a method, so that `flax.linen.cond` can lift it)."""
  s = spec
  kw = {}
  if s.cln:
    num = s.num_cln_layers(modality)
    kw["cln"] = PoseExpand(num, s.pose_expand_hidden, name=f"{COND_PREFIX}expand_{modality}")(pose)
  if s.token_backbone(modality) and s.conditioning == "pose_token":
    kw["pose_token"] = Linear(s.vit.dim, name=f"{COND_PREFIX}pose_embed_{modality}")(pose)  # (B*N, dim)
  if s.token_backbone(modality) and s.conditioning == "cross_attention":
    kw["pose_context"] = pose_tokens(s, pose, s.vit.dim, f"{COND_PREFIX}pose_embed_{modality}")
  feat = encode_features(s, modality, x, avail, train=train, **kw)
  tok = Adapter(s.adapter_hidden, s.token_dim, name=f"{modality}_adapter")(feat)  # (B*N, D)
  if not s.token_backbone(modality) and s.conditioning in ("pose_token", "cross_attention"):
    # ResNet backbones have no tokens to extend, so their pose enters at the adapter token instead:
    # one cross-attention to the pose embedding (cross_attention) or an extra fusion token (pose_token).
    if s.conditioning == "cross_attention":
      ctx = pose_tokens(s, pose, s.token_dim, f"{COND_PREFIX}pose_embed_{modality}")  # (B*N, P, D)
      tok = tok + Attention(s.fusion.heads, s.fusion.dim_head, s.fusion.dropout,
                            name=f"{COND_PREFIX}xattn_{modality}")(
                                layer_norm(tok[:, None]), train=train, context=ctx)[:, 0]
      return tok[:, None]
    emb = Linear(s.token_dim, name=f"{COND_PREFIX}pose_embed_{modality}")(pose)[:, None]  # (B*N, 1, D)
    return jnp.concatenate([tok[:, None], emb], axis=1)             # (B*N, 2, D)
  if s.condconv:
    kernels, biases = CondConvHyperNet(s.num_kernels, s.kernel_size, s.hyper_hidden,
                                       name=f"{COND_PREFIX}hyper_{modality}")(pose)
    return cond_conv1d(tok, kernels, biases)                        # (B*N, K, D)
  return tok[:, None]                                               # (B*N, 1, D)

