"""The FlexLoc early-fusion model, assembled from a config.

  >>> model = build_model(config)                               # config from configs/*.py
  >>> variables = init_variables(model, jax.random.key(0), config)
  >>> mean, cov = model.apply(variables, inputs, pose7, modality_mask, train=False)

Inputs (B samples, N nodes, M modalities in `data.modalities` order; see flexloc_jax/data/__init__.py):
  inputs         dict: camera uint8/float (B, N, Hc, Wc, 3), depth (B, N, Hd, Wd), audio (B, N, 4, 1056),
                 radar (B, N, 256, 16)
  pose7          (B, N, 7)  [qx, qy, qz, qw, px, py, pz]
  modality_mask  (B, N, M)  True where the (node, modality) input is present and kept
Outputs: mean (B, 2) in cm (x, z), covariance (B, 2, 2) in cm^2.

Token layout is static: every (modality, node) always owns its slots (K per slot under CondConv, else 1);
missing or dropped ones are masked in the fusion attention and in the pooling, and their input values are
replaced by zeros before any layer (so NaNs in a missing sensor cannot leak), and excluded from BatchNorm
statistics. This equals the reference's variable-length token list (ARCHITECTURE_REFERENCE.md 10.8).

Shape letters: B samples, N nodes, M modalities, K tokens per slot, D token width.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.nn.backbones import (CONV_IMPLS, AudioEncoder, ImageViT, RadarViT, ResNet18, SmallCNN,
                                     TransformerSpec, resnet_frozen_prefixes)
from flexloc_jax.nn.conditional import CondConvHyperNet, PoseExpand, cond_conv1d
from flexloc_jax.nn import heads
from flexloc_jax.nn.heads import Adapter, GaussianHead
from flexloc_jax.nn.layers import Linear, layer_norm
from flexloc_jax.nn.transformer import Attention, TransformerEncoder

CONDITIONINGS = ("none", "condconv", "cln", "condconv+cln", "pose_token", "cross_attention")
IMAGE_MODALITIES = ("camera", "depth")
IMAGE_BACKBONES = ("resnet18", "cnn", "vit")
CNN_NORMS = ("batch", "layer")
COND_PREFIX = "cond_"  # Every pose network's module name starts with this (counted as conditioning params).


@dataclasses.dataclass(frozen=True)
class ModelSpec:
  """Everything the model needs from the config, hashable (a Flax module attribute)."""
  conditioning: str = "condconv"
  modalities: Sequence[str] = ("camera", "depth", "audio", "radar")
  image_backbone: str = "resnet18"   # camera/depth backbone: 'resnet18', 'cnn' (SmallCNN) or 'vit' (ImageViT)
  cnn_widths: Sequence[int] = (16, 32, 64, 64)
  cnn_features: int = 128
  cnn_norm: str = "batch"            # SmallCNN's norm, which CLN modulates: 'batch' or 'layer' (SmallCNN)
  cnn_conv: str = "patches"          # SmallCNN's convolution: 'patches' (one matmul) or 'xla' (same weights)
  image_patch: Sequence[int] = (16, 16)
  image_vit_embed_norm: bool = True
  image_vit_out_norm: bool = True
  camera_hw: Sequence[int] = (270, 480)
  depth_hw: Sequence[int] = (120, 160)
  radar_hw: Sequence[int] = (256, 16)
  resnet_width: int = 64
  resnet_frozen_stages: int = 2
  resnet_conv: str = "winograd"  # ResNet18's convolution (nn/backbones.py CONV_IMPLS; same weights)
  vit: TransformerSpec = TransformerSpec()
  audio_pos_len: int = 65
  radar_patch: Sequence[int] = (16, 4)
  audio_window: int = 88
  audio_hop: int = 44
  adapter_hidden: int = 512
  token_dim: int = 256
  fusion: TransformerSpec = TransformerSpec(dim=256, depth=3, heads=8, dim_head=16, mlp_dim=768)
  num_kernels: int = 6
  kernel_size: int = 5
  hyper_hidden: Sequence[int] = (64, 128)
  pose_expand_hidden: int = 16
  pose_expand_zero_init: bool = False
  head_hidden: int = 256
  mean_scale_cm: float = 200.0
  cov_init_std_cm: float = 0.0
  skip_dropped: bool = True  # Skip (lax.cond) a modality's encoder when no sample of the batch has it.
  skip_dropped_convs: bool = False  # ... also when its backbone is convolutional (see `skips`).

  @property
  def condconv(self) -> bool:
    return "condconv" in self.conditioning

  @property
  def cln(self) -> bool:
    return "cln" in self.conditioning

  @property
  def tokens_per_slot(self) -> int:
    return self.num_kernels if self.condconv else 1

  def token_backbone(self, modality: str) -> bool:
    """True when the modality's backbone is a transformer (has tokens a pose token / context can join)."""
    return modality not in IMAGE_MODALITIES or self.image_backbone == "vit"

  def skips(self, modality: str) -> bool:
    """True when a batch without `modality` skips its encoder (`skip_if_absent`). Convolutional backbones
    skip only with `skip_dropped_convs`: under XLA's CPU backend its own convolution's backward inside a
    conditional runs 7-16x slower than outside it (measured fwd+bwd at cpu shapes, 96 images: SmallCNN
    96 ms -> 1962 ms, ResNet-18 width 16 311 ms -> 4533 ms; paper-size ResNet-18, 3 images, 1.7 s -> 27 s),
    far more than the half of the steps it saves. The slow ops are XLA's convolutions: the SmallCNN's
    `patch_conv` (a matmul) is not affected (1.05x), nor is the ResNet's default 'winograd' impl (Winograd
    and patch_conv, the stem's forward XLA's: a paper condconv step with every modality no slower with
    skipping on, README Performance), so the configs turn it on for those. The
    ResNet's `conv_patch_grad` (XLA's convolution, its filter gradient a matmul) is 1.26x slower under
    `lax.cond` alone (12 paper-size images over 2 devices), a whole paper step with every modality 1.7x, so
    it stays off there (config.py gives the measurements)."""
    return self.skip_dropped and (self.token_backbone(modality) or self.skip_dropped_convs)

  def num_cln_layers(self, modality: str) -> int:
    """Conditional norms in the modality's backbone (each gets one (dgamma, dbeta) pair per sample)."""
    if self.token_backbone(modality):
      return TransformerEncoder.num_cln_layers(self.vit.depth)
    return len(self.cnn_widths) if self.image_backbone == "cnn" else ResNet18.NUM_CLN_LAYERS

  def feature_dim(self, modality: str) -> int:
    """Width of the modality's backbone feature."""
    if self.token_backbone(modality):
      return self.vit.dim
    return self.cnn_features if self.image_backbone == "cnn" else 8 * self.resnet_width

  def slot_tokens(self, modality: str) -> int:
    """Fusion tokens one (modality, node) slot contributes."""
    if self.condconv:
      return self.num_kernels
    if self.conditioning == "pose_token" and not self.token_backbone(modality):
      return 2
    return 1

  @classmethod
  def from_config(cls, config) -> "ModelSpec":
    m = config.model
    if m.conditioning not in CONDITIONINGS + ("late",):
      raise ValueError(f"config.model.conditioning: {m.conditioning!r} is not a known conditioning; "
                       f"expected one of {CONDITIONINGS + ('late',)}")
    unknown = set(config.data.modalities) - {"camera", "depth", "audio", "radar"}
    if unknown:
      raise ValueError(f"config.data.modalities: unknown {sorted(unknown)}; expected camera/depth/audio/radar")
    if m.image_backbone not in IMAGE_BACKBONES:
      raise ValueError(f"config.model.image_backbone: {m.image_backbone!r}; expected one of {IMAGE_BACKBONES}")
    if m.cnn_norm not in CNN_NORMS:
      raise ValueError(f"config.model.cnn_norm: {m.cnn_norm!r}; expected one of {CNN_NORMS}")
    for key in ("cnn_conv", "resnet_conv"):
      if m[key] not in CONV_IMPLS:
        raise ValueError(f"config.model.{key}: {m[key]!r}; expected one of {CONV_IMPLS}")
    d = config.data
    if m.image_backbone == "vit":
      for name, hw in (("camera_hw", d.camera_hw), ("depth_hw", d.depth_hw)):
        if hw[0] % m.image_patch[0] or hw[1] % m.image_patch[1]:
          raise ValueError(f"config.data.{name} {tuple(hw)} is not divisible by config.model.image_patch "
                           f"{tuple(m.image_patch)}")
    if d.radar_hw[0] % m.radar_patch[0] or d.radar_hw[1] % m.radar_patch[1]:
      raise ValueError(f"config.data.radar_hw {tuple(d.radar_hw)} is not divisible by config.model.radar_patch "
                       f"{tuple(m.radar_patch)}")
    vit = TransformerSpec(m.vit_dim, m.vit_depth, m.vit_heads, m.vit_dim_head, m.vit_mlp, m.dropout,
                          m.emb_dropout, pos_len=0)
    fusion = TransformerSpec(m.token_dim, m.fusion_depth, m.fusion_heads, m.fusion_dim_head, m.fusion_mlp,
                             m.dropout, 0.0, pos_len=0)
    return cls(conditioning=m.conditioning, modalities=tuple(config.data.modalities),
               image_backbone=m.image_backbone, image_patch=tuple(m.image_patch),
               cnn_widths=tuple(m.cnn_widths), cnn_features=int(m.cnn_features), cnn_norm=m.cnn_norm,
               cnn_conv=m.cnn_conv,
               image_vit_embed_norm=bool(m.image_vit_embed_norm), image_vit_out_norm=bool(m.image_vit_out_norm),
               camera_hw=tuple(d.camera_hw),
               depth_hw=tuple(d.depth_hw), radar_hw=tuple(d.radar_hw), skip_dropped=bool(m.skip_dropped),
               skip_dropped_convs=bool(m.skip_dropped_convs),
               resnet_width=m.resnet_width, resnet_frozen_stages=m.resnet_frozen_stages,
               resnet_conv=m.resnet_conv, vit=vit,
               audio_pos_len=m.audio_pos_len, radar_patch=tuple(m.radar_patch), audio_window=m.audio_window,
               audio_hop=m.audio_hop, adapter_hidden=m.adapter_hidden, token_dim=m.token_dim, fusion=fusion,
               num_kernels=m.num_kernels, kernel_size=m.kernel_size, hyper_hidden=tuple(m.hyper_hidden),
               pose_expand_hidden=m.pose_expand_hidden, pose_expand_zero_init=bool(m.pose_expand_zero_init),
               head_hidden=m.head_hidden,
               mean_scale_cm=m.mean_scale_cm, cov_init_std_cm=float(m.cov_init_std_cm))


def prepare_input(modality: str, x: jax.Array) -> jax.Array:
  """Host batch arrays -> backbone inputs: images to float [0, 1] (uint8 / 255), depth to 3 channels."""
  if modality in IMAGE_MODALITIES:
    x = x.astype(jnp.float32) / 255.0 if x.dtype == jnp.uint8 else x.astype(jnp.float32)
    if modality == "depth":
      x = jnp.repeat(x[..., None], 3, axis=-1)  # reference: unsqueeze + repeat to 3 channels
    return x
  return x.astype(jnp.float32)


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
                      embed_norm=spec.image_vit_embed_norm, out_norm=spec.image_vit_out_norm, name=name)
    if spec.image_backbone == "cnn":
      return SmallCNN(spec.cnn_widths, spec.cnn_features, spec.cnn_norm, spec.cnn_conv, name=name)
    return ResNet18(spec.resnet_width, conv=spec.resnet_conv, name=name)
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
  x = prepare_input(modality, x)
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


def encode_slot(spec: ModelSpec, modality: str, x, avail, pose, *, train: bool):
  """One modality of every (sample, node) -> its fusion tokens (B*N, slot_tokens, D): backbone, adapter and
  the modality's pose conditioning. Call inside a module method: submodules are created in that module
  under their usual names (a function, not a method, so that `flax.linen.cond` can lift it)."""
  s = spec
  kw = {}
  if s.cln:
    num = s.num_cln_layers(modality)
    kw["cln"] = PoseExpand(num, s.pose_expand_hidden, s.pose_expand_zero_init,
                           name=f"{COND_PREFIX}expand_{modality}")(pose)
  if s.token_backbone(modality) and s.conditioning in ("pose_token", "cross_attention"):
    emb = Linear(s.vit.dim, name=f"{COND_PREFIX}pose_embed_{modality}")(pose)  # (B*N, dim)
    kw["pose_token" if s.conditioning == "pose_token" else "pose_context"] = \
        emb if s.conditioning == "pose_token" else emb[:, None]
  feat = encode_features(s, modality, x, avail, train=train, **kw)
  tok = Adapter(s.adapter_hidden, s.token_dim, name=f"{modality}_adapter")(feat)  # (B*N, D)
  if not s.token_backbone(modality) and s.conditioning in ("pose_token", "cross_attention"):
    # ResNet backbones have no tokens to extend, so their pose enters at the adapter token instead:
    # one cross-attention to the pose embedding (cross_attention) or an extra fusion token (pose_token).
    emb = Linear(s.token_dim, name=f"{COND_PREFIX}pose_embed_{modality}")(pose)[:, None]  # (B*N, 1, D)
    if s.conditioning == "cross_attention":
      tok = tok + Attention(s.fusion.heads, s.fusion.dim_head, s.fusion.dropout,
                            name=f"{COND_PREFIX}xattn_{modality}")(
                                layer_norm(tok[:, None]), train=train, context=emb)[:, 0]
      return tok[:, None]
    return jnp.concatenate([tok[:, None], emb], axis=1)             # (B*N, 2, D)
  if s.condconv:
    kernels, biases = CondConvHyperNet(s.num_kernels, s.kernel_size, s.hyper_hidden,
                                       name=f"{COND_PREFIX}hyper_{modality}")(pose)
    return cond_conv1d(tok, kernels, biases)                        # (B*N, K, D)
  return tok[:, None]                                               # (B*N, 1, D)


class FlexLoc(nn.Module):
  """Early fusion of all (modality, node) inputs with optional pose conditioning (see module docstring)."""
  spec: ModelSpec

  @nn.compact
  def __call__(self, inputs, pose7, modality_mask, *, train: bool = False):
    s = self.spec
    b, n = pose7.shape[:2]
    if modality_mask.shape != (b, n, len(s.modalities)):
      raise ValueError(f"modality_mask: expected {(b, n, len(s.modalities))}, got {modality_mask.shape}")
    pose = pose7.reshape(b * n, 7).astype(jnp.float32)                 # (B*N, 7) nodes folded into batch
    tokens, token_mask = [], []
    for mi, modality in enumerate(s.modalities):
      avail = modality_mask[:, :, mi].reshape(b * n)                    # (B*N,)
      x = inputs[modality]
      x = x.reshape((b * n,) + x.shape[2:])
      kt = s.slot_tokens(modality)
      encode = lambda mdl, x, avail, pose, modality=modality: encode_slot(mdl.spec, modality, x, avail, pose,
                                                                           train=train)
      tok = skip_if_absent(self, s, modality, jnp.any(avail), encode,
                           jax.ShapeDtypeStruct((b * n, kt, s.token_dim), jnp.float32), x, avail, pose)
      tokens.append(tok.reshape(b, n * kt, s.token_dim))                # node-major, then kernel
      token_mask.append(jnp.repeat(modality_mask[:, :, mi], kt, axis=1))  # (B, N*kt)
    tokens = jnp.concatenate(tokens, axis=1)                            # (B, T, D), modality-major
    token_mask = jnp.concatenate(token_mask, axis=1)                    # (B, T)
    # Masked tokens are excluded by the attention mask and the pooling; zeroing them too guarantees that
    # no inf/NaN from a masked slot can reach the output through 0 * inf in the attention average.
    tokens = jnp.where(token_mask[..., None], tokens, 0.0)
    f = s.fusion
    fused = TransformerEncoder(f.depth, f.heads, f.dim_head, f.mlp_dim, f.dropout, affine_norm=True,
                               name="fusion")(tokens, train=train, key_mask=token_mask)
    w = token_mask.astype(fused.dtype)[..., None]
    pooled = jnp.sum(fused * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)  # masked mean (B, D)
    return GaussianHead(s.head_hidden, s.mean_scale_cm, s.cov_init_std_cm, name="head")(pooled)


def build_model(config) -> FlexLoc:
  """The FlexLoc model for `config` (an ml_collections ConfigDict from configs/*.py); the late-fusion
  baseline (`flexloc_jax.late.LateFusion`, same call signature) for conditioning 'late'."""
  spec = ModelSpec.from_config(config)
  if spec.conditioning == "late":
    from flexloc_jax import late
    return late.LateFusion(spec, mean_scale_cm=tuple(float(v) for v in config.model.late_mean_scale_cm))
  return FlexLoc(spec)


def dummy_inputs(config, batch_size: int = 1, dtype=jnp.float32):
  """Zero inputs of the configured shapes: (inputs dict, pose7, modality_mask), all modalities present."""
  d = config.data
  n = d.num_nodes
  shapes = {"camera": (*d.camera_hw, 3), "depth": tuple(d.depth_hw), "audio": (d.audio_channels, d.audio_len),
            "radar": tuple(d.radar_hw)}
  inputs = {m: jnp.zeros((batch_size, n) + shapes[m], dtype) for m in d.modalities}
  pose = jnp.tile(jnp.array([0, 0, 0, 1, 0, 0, 0], dtype), (batch_size, n, 1))
  mask = jnp.ones((batch_size, n, len(d.modalities)), bool)
  return inputs, pose, mask


def init_variables(model: FlexLoc, rng: jax.Array, config, batch_size: int = 2):
  """Initialises {'params', 'batch_stats'} (always both; batch_stats may be empty) from dummy inputs of the
  configured shapes.

  Jitted: one XLA compilation is much cheaper than compiling each of the hundreds of eager init ops.
  The init program runs once, so it is compiled with XLA's backend optimisations off, which cuts its
  compile time about 3x on CPU (38 s -> 14 s for the tiny cln model); values agree with the optimised
  build to float rounding (measured max abs difference 5e-7).
  """
  inputs, pose, mask = dummy_inputs(config, batch_size)

  def init(rng, inputs, pose, mask):
    v = model.init({"params": rng, "dropout": rng}, inputs, pose, mask, train=False)
    # Always both collections: a model with no BatchNorm anywhere (cpu-size CLN: the SmallCNNs' norms are
    # conditional, the radar/audio ViTs use LayerNorm) has no 'batch_stats', but the train state (and so every
    # checkpoint) holds an empty one, and a restore template must have the same structure.
    return {"params": v["params"], "batch_stats": v.get("batch_stats", {})}

  if isinstance(rng, jax.core.Tracer):  # under jax.eval_shape / jit: trace the init, do not compile it
    return init(rng, inputs, pose, mask)
  lowered = jax.jit(init).lower(rng, inputs, pose, mask)
  try:
    compiled = lowered.compile(compiler_options=INIT_COMPILER_OPTIONS)
  except Exception:  # a backend that rejects the options: compile normally
    compiled = lowered.compile()
  return compiled(rng, inputs, pose, mask)


def abstract_variables(model: FlexLoc, config, batch_size: int = 1):
  """Shapes and dtypes of {'params', 'batch_stats'} (jax.ShapeDtypeStruct leaves), without compiling."""
  return jax.eval_shape(lambda rng: init_variables(model, rng, config, batch_size), jax.random.key(0))


INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _path_names(path) -> list[str]:
  return [str(getattr(p, "key", p)) for p in path]


def frozen_mask(params, spec: ModelSpec):
  """Pytree of bools, True for parameters that train (the ResNets' frozen stem/stages are False)."""
  prefixes = resnet_frozen_prefixes(spec.resnet_frozen_stages)

  def trainable(path, _):
    names = _path_names(path)
    if len(names) >= 2 and names[0] in ("camera_backbone", "depth_backbone"):
      return not any(names[1].startswith(p) for p in prefixes)
    return True

  return jax.tree_util.tree_map_with_path(trainable, params)


def pose_expand_mask(params):
  """Pytree of bools, True for the parameters of CLN's PoseExpand networks (`cond_expand_<modality>`)."""
  return jax.tree_util.tree_map_with_path(
      lambda path, _: any(n.startswith(f"{COND_PREFIX}expand_") for n in _path_names(path)), params)


def count_params(params, predicate=None) -> int:
  """Number of parameters, optionally only those whose path satisfies `predicate(names)`."""
  total = 0
  for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
    if predicate is None or predicate(_path_names(path)):
      total += int(leaf.size)
  return total


def gaussian_loss(mean, cov, target, weight, mse_weight):
  """Mean over rows with `weight` of NLL + mse_weight * MSE (the reference loss), and per-term means.

  The reference sums over the batch and divides by the constant 64 (a short batch is down-weighted);
  we average over the rows that count (training batches are full, so this is the same up to scale).
  """
  nll = heads.gaussian_nll(mean, cov, target)
  mse = heads.squared_error(mean, target)
  dist = jnp.sqrt(jnp.sum(jnp.square(mean - target), axis=-1) + 1e-12)
  denom = jnp.maximum(jnp.sum(weight.astype(jnp.float32)), 1.0)
  avg = lambda x: jnp.sum(jnp.where(weight, x, 0.0)) / denom
  return avg(nll + mse_weight * mse), {"nll": avg(nll), "mse": avg(mse), "dist_cm": avg(dist)}


def training_loss(spec, outputs, batch, modality_mask, weight, mse_weight):
  """The training loss of a model's raw `outputs` on `batch` -> (loss, {term: value})."""
  if spec.conditioning == "late":
    from flexloc_jax import late
    return late.training_loss(outputs, batch, modality_mask, weight, mse_weight)
  mean, cov = outputs
  return gaussian_loss(mean, cov, batch["target"], weight, mse_weight)


def global_gaussian(spec, outputs, batch, modality_mask):
  """A model's raw `outputs` -> the per-frame global Gaussian (mean (B, 2), cov (B, 2, 2)) in cm."""
  if spec.conditioning == "late":
    from flexloc_jax import late
    return late.global_gaussian(outputs, batch, modality_mask)
  return outputs


def is_conditioning(names) -> bool:
  """True for parameters of the pose networks (any module named `cond_*`)."""
  return any(n.startswith(COND_PREFIX) for n in names)
