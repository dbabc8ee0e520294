"""`ModelSpec`: everything a model needs from `config.model`, `config.data` and `config.train.compute_dtype`,
checked, with the values derived from them computed here. The config files hold every default; what follows
from them (which encoders may be skipped, transformer sizes, token counts) is derived in
`ModelSpec.from_config` and the methods below, so an override on the command line
(`--config.model.cnn_conv=xla`) changes what depends on it too.

Shape letters: B samples, N nodes, M modalities, K tokens per slot, D token width.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax
import jax.numpy as jnp

from flexloc_jax.nn.backbones import CNN_CONVS, RESNET_CONVS, ResNet18, TransformerSpec
from flexloc_jax.nn.transformer import TransformerEncoder

MODEL_NAMES = ("flexloc", "late")  # config.model.name: early fusion with pose conditioning | late fusion
CONDITIONINGS = ("none", "condconv", "cln", "condconv+cln", "pose_token", "cross_attention")
MODALITIES = ("camera", "depth", "audio", "radar")
IMAGE_MODALITIES = ("camera", "depth")
IMAGE_BACKBONES = ("resnet18", "cnn", "vit")
CNN_NORMS = ("batch", "layer")
POSE_INPUTS = ("pose", "node_id")  # config.model.pose_input
POSE_DIM = 7  # pose7: [qx, qy, qz, qw, px, py, pz]
COND_PREFIX = "cond_"  # Every pose network's module name starts with this (counted as conditioning params).
COMPUTE_DTYPES = ("float32", "bfloat16")  # config.train.compute_dtype: the activations' dtype (params stay f32)


def resolve_convs(cnn_conv: str, resnet_conv: str, backend: Optional[str] = None) -> tuple[str, str]:
  """The (SmallCNN, ResNet) conv impls for `auto`: on XLA's CPU backend the matmul forms (XLA's CPU convolution
  backward is the slow part of a step, docs/PERFORMANCE.md); on every other backend XLA's own convolution, the
  accelerators' established fast path (nothing here has measured the matmul forms there). An explicit impl is
  kept. `backend` defaults to jax's default backend."""
  if "auto" in (cnn_conv, resnet_conv):
    cpu = (backend or jax.default_backend()) == "cpu"
    cnn_conv = ("patches" if cpu else "xla") if cnn_conv == "auto" else cnn_conv
    resnet_conv = ("winograd" if cpu else "xla") if resnet_conv == "auto" else resnet_conv
  return cnn_conv, resnet_conv


def convs_skippable(image_backbone: str, cnn_conv: str, resnet_conv: str) -> bool:
  """Whether a convolutional image encoder may run inside `lax.cond` (skipped when absent) at no cost.

  XLA's CPU backend runs the backward of its own convolution far slower inside a conditional than outside
  it (docs/PERFORMANCE.md), so an encoder is skipped only when none of its convolutions' gradients is XLA's:
  the SmallCNN's 'patches' impl (one matmul) and the ResNet's 'winograd' impl (Winograd and patch matmuls; the
  stem's filter gradient is a matmul too)."""
  return ((image_backbone == "cnn" and cnn_conv == "patches")
          or (image_backbone == "resnet18" and resnet_conv == "winograd"))


@dataclasses.dataclass(frozen=True)
class ModelSpec:
  """Everything the model needs from the config, hashable (a Flax module attribute)."""
  name: str = "flexloc"
  conditioning: str = "condconv"
  modalities: Sequence[str] = MODALITIES
  image_backbone: str = "resnet18"   # camera/depth backbone: 'resnet18', 'cnn' (SmallCNN) or 'vit' (ImageViT)
  cnn_widths: Sequence[int] = (16, 32, 64, 64)
  cnn_features: int = 128
  cnn_norm: str = "batch"            # SmallCNN's norm, which CLN modulates: 'batch' or 'layer'
  cnn_conv: str = "patches"          # SmallCNN's convolution, resolved: 'patches' (one matmul) or 'xla'
  image_patch: Sequence[int] = (16, 16)
  image_vit_embed_norm: bool = True
  image_vit_out_norm: bool = True
  camera_hw: Sequence[int] = (270, 480)
  depth_hw: Sequence[int] = (120, 160)
  radar_hw: Sequence[int] = (256, 16)
  resnet_width: int = 64
  resnet_frozen_stages: int = 2
  resnet_conv: str = "winograd"      # ResNet18's convolution, resolved: 'winograd' or 'xla' (same weights)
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
  pose_context_tokens: int = 4  # cross_attention: the tokens a pose is embedded into (encoders.pose_tokens)
  pose_input: str = "pose"      # what the conditioning sees: 'pose' (pose7) or 'node_id' (a one-hot node index)
  head_hidden: int = 256
  mean_scale_cm: float = 200.0
  cov_init_std_cm: float = 0.0
  late_mean_scale_cm: Sequence[float] = (400.0, 250.0, 600.0)
  skip_dropped: bool = True  # Skip (lax.cond) a modality's encoder when no sample of the batch has it.
  bn_groups: int = 1  # Image backbones' BatchNorm statistics per node (N) or over all rows (1).
  compute_dtype: str = "float32"  # COMPUTE_DTYPES: activations and the params' apply-time copy (`dtype`)

  @property
  def dtype(self) -> jnp.dtype:
    """The activations' dtype: inputs, the params' copy at apply time (`models.compute_params`) and every
    layer's output. Statistics (norms, softmax), batch_stats and the model's outputs stay float32."""
    return jnp.dtype(self.compute_dtype)

  @property
  def condconv(self) -> bool:
    return "condconv" in self.conditioning

  @property
  def cln(self) -> bool:
    return "cln" in self.conditioning

  @property
  def tokens_per_slot(self) -> int:
    return self.num_kernels if self.condconv else 1

  @property
  def skip_dropped_convs(self) -> bool:
    """Convolutional image encoders are skipped too (`convs_skippable`)."""
    return convs_skippable(self.image_backbone, self.cnn_conv, self.resnet_conv)

  def token_backbone(self, modality: str) -> bool:
    """True when the modality's backbone is a transformer (has tokens a pose token / context can join)."""
    return modality not in IMAGE_MODALITIES or self.image_backbone == "vit"

  def skips(self, modality: str) -> bool:
    """True when a batch without `modality` skips its encoder (`encoders.skip_if_absent`): always for the
    transformer backbones, for the convolutional ones when `convs_skippable`."""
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
    m, d = config.model, config.data
    _check(m.name in MODEL_NAMES, "model.name", f"one of {MODEL_NAMES}", m.name)
    _check(m.conditioning in CONDITIONINGS, "model.conditioning", f"one of {CONDITIONINGS}", m.conditioning)
    _check(m.name == "flexloc" or m.conditioning == "none", "model.conditioning",
           f"'none' for model.name {m.name!r} (pose conditioning is an option of the flexloc model)",
           m.conditioning)
    pose_input = m.get("pose_input", "pose")
    _check(pose_input in POSE_INPUTS, "model.pose_input", f"one of {POSE_INPUTS}", pose_input)
    _check(pose_input == "pose" or m.conditioning != "none", "model.pose_input",
           f"'pose' for model.conditioning 'none' and model.name {m.name!r} (no network is given the pose)",
           pose_input)
    _check(pose_input == "pose" or d.num_nodes <= POSE_DIM, "model.pose_input",
           f"'pose' for {d.num_nodes} nodes (a node index is one-hot in the pose's {POSE_DIM} slots)", pose_input)
    unknown = set(d.modalities) - set(MODALITIES)
    if unknown:
      raise ValueError(f"config.data.modalities: unknown {sorted(unknown)} in {tuple(d.modalities)}; expected "
                       f"names from {MODALITIES}")
    _check(m.image_backbone in IMAGE_BACKBONES, "model.image_backbone", f"one of {IMAGE_BACKBONES}",
           m.image_backbone)
    _check(m.cnn_norm in CNN_NORMS, "model.cnn_norm", f"one of {CNN_NORMS}", m.cnn_norm)
    _check(m.cnn_conv in CNN_CONVS + ("auto",), "model.cnn_conv", f"one of {CNN_CONVS + ('auto',)}", m.cnn_conv)
    _check(m.resnet_conv in RESNET_CONVS + ("auto",), "model.resnet_conv", f"one of {RESNET_CONVS + ('auto',)}",
           m.resnet_conv)
    _check(config.train.compute_dtype in COMPUTE_DTYPES, "train.compute_dtype", f"one of {COMPUTE_DTYPES}",
           config.train.compute_dtype)
    cnn_conv, resnet_conv = resolve_convs(m.cnn_conv, m.resnet_conv)
    if m.image_backbone == "vit":
      for name, hw in (("camera_hw", d.camera_hw), ("depth_hw", d.depth_hw)):
        if hw[0] % m.image_patch[0] or hw[1] % m.image_patch[1]:
          raise ValueError(f"config.data.{name} {tuple(hw)} is not divisible by config.model.image_patch "
                           f"{tuple(m.image_patch)}")
    if d.radar_hw[0] % m.radar_patch[0] or d.radar_hw[1] % m.radar_patch[1]:
      raise ValueError(f"config.data.radar_hw {tuple(d.radar_hw)} is not divisible by config.model.radar_patch "
                       f"{tuple(m.radar_patch)}")
    vit = TransformerSpec(m.vit_dim, m.vit_depth, m.vit_heads, m.vit_dim_head, m.vit_mlp_ratio * m.vit_dim,
                          m.dropout, m.emb_dropout, pos_len=0)
    fusion = TransformerSpec(m.token_dim, m.fusion_depth, m.fusion_heads, m.fusion_dim_head,
                             m.fusion_mlp_ratio * m.token_dim, m.dropout, 0.0, pos_len=0)
    return cls(name=m.name, conditioning=m.conditioning, modalities=tuple(d.modalities),
               image_backbone=m.image_backbone, image_patch=tuple(m.image_patch),
               cnn_widths=tuple(m.cnn_widths), cnn_features=int(m.cnn_features), cnn_norm=m.cnn_norm,
               cnn_conv=cnn_conv, image_vit_embed_norm=bool(m.image_vit_embed_norm),
               image_vit_out_norm=bool(m.image_vit_out_norm), camera_hw=tuple(d.camera_hw),
               depth_hw=tuple(d.depth_hw), radar_hw=tuple(d.radar_hw), skip_dropped=bool(m.skip_dropped),
               resnet_width=m.resnet_width, resnet_frozen_stages=m.resnet_frozen_stages,
               resnet_conv=resnet_conv, vit=vit, audio_pos_len=m.audio_pos_len, radar_patch=tuple(m.radar_patch),
               audio_window=m.audio_window, audio_hop=m.audio_hop, adapter_hidden=m.adapter_hidden,
               token_dim=m.token_dim, fusion=fusion, num_kernels=m.num_kernels, kernel_size=m.kernel_size,
               hyper_hidden=tuple(m.hyper_hidden), pose_expand_hidden=m.pose_expand_hidden,
               pose_context_tokens=int(m.pose_context_tokens), pose_input=pose_input,
               head_hidden=m.head_hidden or m.token_dim, mean_scale_cm=m.mean_scale_cm,
               cov_init_std_cm=float(m.cov_init_std_cm),
               late_mean_scale_cm=tuple(float(v) for v in m.late_mean_scale_cm),
               bn_groups=int(d.num_nodes) if m.batchnorm_per_node else 1,
               compute_dtype=str(config.train.compute_dtype))


def _check(ok: bool, key: str, expected: str, got) -> None:
  if not ok:
    raise ValueError(f"config.{key}: expected {expected}, got {got!r}")
