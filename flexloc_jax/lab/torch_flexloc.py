"""The reference FlexLoc CondConv model (nesl/FlexLoc `CondConvResNet`: `GTDM_Early` with conditional
convolution) in plain PyTorch, as the peer of `bin/bench` (`peer.reference_over_ours`).

A port of the reference's train step as it runs, for timing and for independent parameter counts:

  - per node, each kept modality's backbone runs on that node's batch alone (three backbone calls per
    modality, BatchNorm statistics per call), then the modality's adapter and its pose-generated 1-D
    convolution (`adaptive_conv`, ported with its window stack) give K tokens per (modality, node);
  - the node poses are turned into quaternions with scipy inside the forward, and the audio is windowed in
    numpy inside it, as the reference does;
  - the fusion transformer (affine LayerNorm) is mean-pooled into the Gaussian head, whose one hidden
    Linear is applied twice and whose covariance head has 4 outputs of which 3 are read;
  - the loss is the reference's per-sample loop over `MultivariateNormal`s: NLL + mse_weight * MSE, summed
    and divided by the constant batch size of the reference config (64);
  - modality dropout is per batch: a dropped modality's backbone, adapter and hypernetwork output take no
    part in the loss, so their parameters get `.grad is None` and `torch.optim.Adam` skips them.

Sizes come from our config (`TorchFlexLoc.from_config`), so that the paper config gives the reference's
model and smaller configs the same structure at their widths. Pretrained weights (the reference's
ImageNet ResNets and its transformer pretrain file) are not loaded: initial weights only. Inputs come in the
layout of `torch_batch` (torch NCHW, one tensor per node). Study code: the library never imports it. Needs
the optional torch extra: `pip install -e '.[torch]'`.
"""
from __future__ import annotations

import dataclasses
import random
from typing import Sequence

import numpy as np
import torch
import torch.distributions as D
import torch.nn.functional as F
from torch import nn as tnn

from flexloc_jax.lab.torch_resnet import TorchBasicBlock, TorchResNet18

MODALITIES = ("camera", "depth", "audio", "radar")  # the reference's order: camera, depth, mic, mmWave
REFERENCE_BATCH_SIZE = 64  # the reference's loss divisor (its configs/train_configs.py batch_size)


@dataclasses.dataclass(frozen=True)
class TorchSpec:
  """The sizes of the port, read from one of our configs (`from_config`)."""
  modalities: tuple = MODALITIES
  num_nodes: int = 3
  resnet_width: int = 64
  resnet_frozen_stages: int = 2
  vit_dim: int = 128
  vit_depth: int = 6
  vit_heads: int = 8
  vit_dim_head: int = 16
  vit_mlp: int = 384
  dropout: float = 0.2
  emb_dropout: float = 0.2
  radar_hw: tuple = (256, 16)
  radar_patch: tuple = (16, 4)
  audio_channels: int = 4
  audio_len: int = 1056
  audio_window: int = 88
  audio_hop: int = 44
  audio_pos_len: int = 65
  adapter_hidden: int = 512
  token_dim: int = 256
  fusion_depth: int = 3
  fusion_heads: int = 8
  fusion_dim_head: int = 16
  fusion_mlp: int = 768
  num_kernels: int = 6
  kernel_size: int = 5
  hyper_hidden: tuple = (64, 128)
  mean_scale: float = 200.0
  mse_weight: float = 0.05
  learning_rate: float = 5e-4

  @classmethod
  def from_config(cls, config) -> "TorchSpec":
    m, d, t = config.model, config.data, config.train
    if m.conditioning != "condconv" or m.image_backbone != "resnet18":
      raise ValueError(f"torch_flexloc ports the reference's CondConv model with ResNet-18 image backbones, "
                       f"not conditioning={m.conditioning!r} with image_backbone={m.image_backbone!r}")
    if m.get("pose_input", "pose") != "pose":
      raise ValueError(f"torch_flexloc conditions on the pose, as the reference does, not on "
                       f"model.pose_input={m.pose_input!r}")
    head_hidden = m.head_hidden or m.token_dim
    if head_hidden != m.token_dim:
      raise ValueError(f"the reference's head is token_dim wide ({m.token_dim}), not {head_hidden}")
    return cls(modalities=tuple(d.modalities), num_nodes=d.num_nodes, resnet_width=m.resnet_width,
               resnet_frozen_stages=m.resnet_frozen_stages, vit_dim=m.vit_dim, vit_depth=m.vit_depth,
               vit_heads=m.vit_heads, vit_dim_head=m.vit_dim_head, vit_mlp=m.vit_mlp_ratio * m.vit_dim,
               dropout=m.dropout, emb_dropout=m.emb_dropout, radar_hw=tuple(d.radar_hw),
               radar_patch=tuple(m.radar_patch), audio_channels=d.audio_channels, audio_len=d.audio_len,
               audio_window=m.audio_window, audio_hop=m.audio_hop, audio_pos_len=m.audio_pos_len,
               adapter_hidden=m.adapter_hidden, token_dim=m.token_dim, fusion_depth=m.fusion_depth,
               fusion_heads=m.fusion_heads, fusion_dim_head=m.fusion_dim_head,
               fusion_mlp=m.fusion_mlp_ratio * m.token_dim, num_kernels=m.num_kernels, kernel_size=m.kernel_size,
               hyper_hidden=tuple(m.hyper_hidden), mean_scale=m.mean_scale_cm, mse_weight=t.mse_weight,
               learning_rate=t.learning_rate)

  @property
  def audio_windows(self) -> int:
    return (self.audio_len - self.audio_window) // self.audio_hop + 1

  @property
  def radar_patches(self) -> int:
    return (self.radar_hw[0] // self.radar_patch[0]) * (self.radar_hw[1] // self.radar_patch[1])


# ---------------------------------------------------------------------------------------------- backbones

class _NarrowResNet18(TorchResNet18):
  """TorchResNet18's module tree with stem width `width` (stages width x 1, 2, 4, 8), for configs smaller
  than the paper's (width 64 is TorchResNet18 itself)."""

  def __init__(self, width: int):
    tnn.Module.__init__(self)
    self.conv1 = tnn.Conv2d(3, width, 7, 2, 3, bias=False)
    self.bn1 = tnn.BatchNorm2d(width)
    self.relu = tnn.ReLU(inplace=True)
    self.maxpool = tnn.MaxPool2d(3, 2, 1)
    self.inplanes = width
    self.layer1 = self._make_layer(width, 1)
    self.layer2 = self._make_layer(2 * width, 2)
    self.layer3 = self._make_layer(4 * width, 2)
    self.layer4 = self._make_layer(8 * width, 2)
    self.avgpool = tnn.AdaptiveAvgPool2d((1, 1))


def resnet18_trunk(width: int = 64, frozen_stages: int = 2) -> TorchResNet18:
  """ResNet-18 without its fc (the reference keeps torchvision's children up to the average pool), with the
  stem and layer1..layer`frozen_stages` set requires_grad=False (the reference freezes its first 6
  children: conv1, bn1, relu, maxpool, layer1, layer2). In train mode their BatchNorms still use batch
  statistics and update their running ones, as the reference's do."""
  net = TorchResNet18() if width == 64 else _NarrowResNet18(width)
  if hasattr(net, "fc"):
    del net.fc
  frozen = [net.conv1, net.bn1] + [getattr(net, f"layer{k}") for k in range(1, frozen_stages + 1)]
  for module in (frozen if frozen_stages > 0 else []):
    for p in module.parameters():
      p.requires_grad = False
  return net


class NonAffineNorm(tnn.Module):
  """The reference's ConditionalLN with `rescale=False` (what GTDM_Early sets): mean and biased variance
  over the last axis, (x - mean) / sqrt(var + eps), no parameters."""

  def __init__(self, eps: float = 1e-5):
    super().__init__()
    self.eps = eps

  def forward(self, x):
    mean = torch.mean(x, dim=(-1,), keepdim=True)
    var = torch.var(x, dim=(-1,), keepdim=True, unbiased=False)
    return (x - mean) / torch.sqrt(var + self.eps)


class SelfAttention(tnn.Module):
  """Pre-norm multi-head self-attention: qkv without bias, softmax(q k^T * dim_head^-0.5), dropout on the
  probabilities, output projection + dropout."""

  def __init__(self, dim, heads, dim_head, dropout, norm: tnn.Module):
    super().__init__()
    inner = heads * dim_head
    self.heads, self.scale = heads, dim_head ** -0.5
    self.norm = norm
    self.dropout = tnn.Dropout(dropout)
    self.to_qkv = tnn.Linear(dim, 3 * inner, bias=False)
    self.to_out = tnn.Sequential(tnn.Linear(inner, dim), tnn.Dropout(dropout))

  def forward(self, x):
    x = self.norm(x)
    b, n, _ = x.shape
    q, k, v = (t.reshape(b, n, self.heads, -1).transpose(1, 2) for t in self.to_qkv(x).chunk(3, dim=-1))
    attn = self.dropout(torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * self.scale, dim=-1))
    out = torch.matmul(attn, v).transpose(1, 2).reshape(b, n, -1)
    return self.to_out(out)


class FeedForward(tnn.Module):
  def __init__(self, dim, hidden, dropout, norm: tnn.Module):
    super().__init__()
    self.norm = norm
    self.net = tnn.Sequential(tnn.Linear(dim, hidden), tnn.GELU(), tnn.Dropout(dropout), tnn.Linear(hidden, dim),
                              tnn.Dropout(dropout))

  def forward(self, x):
    return self.net(self.norm(x))


class TransformerEnc(tnn.Module):
  """Pre-norm blocks x = x + Attn(Norm(x)); x = x + FF(Norm(x)), then a final Norm. `affine`: nn.LayerNorm
  (the fusion encoder, OrdinaryTransformerEnc); otherwise the non-affine norm (the backbones'
  TransformerEnc)."""

  def __init__(self, dim, depth, heads, dim_head, mlp, dropout, affine: bool):
    super().__init__()
    norm = (lambda: tnn.LayerNorm(dim)) if affine else NonAffineNorm
    self.layers = tnn.ModuleList([tnn.ModuleList([SelfAttention(dim, heads, dim_head, dropout, norm()),
                                                  FeedForward(dim, mlp, dropout, norm())]) for _ in range(depth)])
    self.norm = norm()

  def forward(self, x):
    for attn, ff in self.layers:
      x = attn(x) + x
      x = ff(x) + x
    return self.norm(x)


class _TokenEncoder(tnn.Module):
  """Token embedding (non-affine LN, Linear, non-affine LN), an N(0,1) cls token and positional table,
  embedding dropout, the transformer; output the cls token (B, dim)."""

  def __init__(self, spec: TorchSpec, token_in: int, pos_len: int):
    super().__init__()
    s = spec
    self.embed = tnn.Linear(token_in, s.vit_dim)
    self.pos_embedding = tnn.Parameter(torch.randn(1, pos_len, s.vit_dim))
    self.cls_token = tnn.Parameter(torch.randn(1, 1, s.vit_dim))
    self.dropout = tnn.Dropout(s.emb_dropout)
    self.transformer = TransformerEnc(s.vit_dim, s.vit_depth, s.vit_heads, s.vit_dim_head, s.vit_mlp, s.dropout,
                                      affine=False)

  def encode(self, tokens):
    x = F.layer_norm(tokens, tokens.shape[-1:], eps=1e-5)
    x = self.embed(x)
    x = F.layer_norm(x, x.shape[-1:], eps=1e-5)
    b, n, _ = x.shape
    x = torch.cat((self.cls_token.expand(b, -1, -1), x), dim=1)
    x = x + self.pos_embedding[:, :n + 1]
    return self.transformer(self.dropout(x))[:, 0]


class RadarViT(_TokenEncoder):
  """The mmWave ViT: (B, 1, H, W) cut into p1 x p2 patches flattened in (p1 p2 c) order."""

  def __init__(self, spec: TorchSpec):
    self.patch = spec.radar_patch
    super().__init__(spec, spec.radar_patch[0] * spec.radar_patch[1], spec.radar_patches + 1)

  def forward(self, img):
    b, c, h, w = img.shape
    p1, p2 = self.patch
    x = img.reshape(b, c, h // p1, p1, w // p2, p2).permute(0, 2, 4, 3, 5, 1).reshape(b, -1, p1 * p2 * c)
    return self.encode(x)


class AudioEncoder(_TokenEncoder):
  """The LIMU-BERT-style audio encoder on windowed audio (B, windows, window, channels), flattened in
  (l c) order per window."""

  def __init__(self, spec: TorchSpec):
    super().__init__(spec, spec.audio_window * spec.audio_channels, spec.audio_pos_len)

  def forward(self, sig):
    b, n, l, c = sig.shape
    return self.encode(sig.reshape(b, n, l * c))


def window_audio(sig: torch.Tensor, window: int, hop: int) -> torch.Tensor:
  """The reference's audio windowing, in numpy on the host as it does: (B, C, L) -> (B, windows, window, C)."""
  a = sig.cpu().numpy()
  w = np.array([a[:, :, i:i + window] for i in range(0, a.shape[-1] - window + 1, hop)])  # (W, B, C, window)
  return torch.tensor(w.transpose(1, 0, 3, 2)).float()  # "w b c l -> b w l c"


# ------------------------------------------------------------------------------- adapters, hypernetworks

class Adapter(tnn.Module):
  """Linear(in -> hidden), LeakyReLU(0.01), Linear(hidden -> token_dim), Xavier-uniform weights."""

  def __init__(self, in_dim, hidden, out_dim):
    super().__init__()
    self.fc1, self.fc2 = tnn.Linear(in_dim, hidden), tnn.Linear(hidden, out_dim)
    tnn.init.xavier_uniform_(self.fc1.weight)
    tnn.init.xavier_uniform_(self.fc2.weight)
    self.activation = tnn.LeakyReLU()

  def forward(self, x):
    return self.fc2(self.activation(self.fc1(x)))


class AdaptKernel(tnn.Module):
  """The pose hypernetwork: 7 -> h0 -> GELU -> h1; kernels GELU -> Linear(h1, K*S) as (K, 1, S); biases
  GELU -> Linear(h1, K)."""

  def __init__(self, num_kernels=6, kernel_size=5, hidden=(64, 128)):
    super().__init__()
    self.num_kernels, self.kernel_size = num_kernels, kernel_size
    self.intermediate_net = tnn.Sequential(tnn.Linear(7, hidden[0]), tnn.GELU(), tnn.Linear(hidden[0], hidden[1]))
    self.kernel_net = tnn.Sequential(tnn.GELU(), tnn.Linear(hidden[1], num_kernels * kernel_size))
    self.bias_net = tnn.Sequential(tnn.GELU(), tnn.Linear(hidden[1], num_kernels))

  def forward(self, pose):
    h = self.intermediate_net(pose)
    return (self.kernel_net(h).reshape(-1, self.num_kernels, 1, self.kernel_size), self.bias_net(h))


def adaptive_conv(x, kernels, biases):
  """The reference's per-sample conditional 1-D convolution, as it computes it: x (B, L) zero-padded 'same',
  the stack of its L windows of S taps, times each of the K kernels (B, K, S), summed, plus the biases
  (B, K) -> (B, K, L). Cross-correlation (no flip)."""
  b, _ = x.shape
  _, k, s = kernels.shape
  pad = torch.zeros((b, (s - 1) // 2), dtype=x.dtype)
  x = torch.cat((pad, x, pad), dim=1)
  windows = torch.stack([x[..., i:i + s] for i in range(x.shape[1] - s + 1)])  # (L, B, S)
  windows = windows.unsqueeze(2).expand(-1, -1, k, -1)                           # "n b k -> n b w k"
  out = torch.sum(windows * kernels, dim=3) + biases                             # (L, B, K)
  return out.permute(1, 2, 0)                                                    # "n b c -> b c n"


class GaussianHead(tnn.Module):
  """The reference's OutputHead: linear1 -> GELU -> linear1 (the same layer) -> GELU, a mean head (2) and a
  covariance head (4, of which outputs 1..3 are read); mean = (sigmoid - 0.5) * 2 * scale, covariance
  L L^T + I with L = [[softplus, 0], [off, softplus]]."""

  def __init__(self, dim=256, mean_scale=200.0):
    super().__init__()
    self.linear1 = tnn.Linear(dim, dim)
    tnn.init.xavier_uniform_(self.linear1.weight)
    self.mean_head, self.cov_head = tnn.Linear(dim, 2), tnn.Linear(dim, 4)
    self.mean_scale = mean_scale

  def forward(self, x):
    x = F.gelu(self.linear1(F.gelu(self.linear1(x))))
    out = torch.cat([self.mean_head(x), self.cov_head(x)], dim=-1)
    mean = (out[..., 0:2].sigmoid() - 0.5) * 2 * self.mean_scale
    cov_logits = out[..., 3:6]
    cov = torch.diag_embed(F.softplus(cov_logits[..., 0:2]))
    cov[..., -1, 0] += cov_logits[..., -1]
    cov = torch.bmm(cov, cov.transpose(-2, -1)) + torch.eye(2)
    return mean, cov


# ------------------------------------------------------------------------------------------------ model

def quat_pose(node_rot: torch.Tensor, node_pos_cm: torch.Tensor) -> torch.Tensor:
  """(B, N, 9 or 3x3) rotations and (B, N, 3) cm positions -> (B, N, 7) [scipy quaternion, position m], in a
  host loop over the B*N matrices as the reference's forward computes it."""
  from scipy.spatial.transform import Rotation
  b, n = node_pos_cm.shape[:2]
  rot = node_rot.reshape(b * n, 9).cpu()
  quat = torch.tensor(np.array([Rotation.from_matrix(r.reshape(3, 3)).as_quat() for r in rot.numpy()]))
  return torch.cat((quat.reshape(b, n, 4), node_pos_cm * 0.01), dim=2).float()


class TorchFlexLoc(tnn.Module):
  """GTDM_Early with conditional convolution. `forward(data, keep)` -> (mean (B, 2), cov (B, 2, 2)) in cm.

  `data` is `torch_batch`'s dict; `keep` the modalities to run (train mode: drawn per batch by
  `draw_keep` if None; eval mode: all of them)."""

  def __init__(self, spec: TorchSpec = TorchSpec()):
    super().__init__()
    s = self.spec = spec
    self.backbone = tnn.ModuleDict()
    self.adapter = tnn.ModuleDict()
    for m in s.modalities:
      if m in ("camera", "depth"):
        self.backbone[m], feat = resnet18_trunk(s.resnet_width, s.resnet_frozen_stages), 8 * s.resnet_width
      elif m == "audio":
        self.backbone[m], feat = AudioEncoder(s), s.vit_dim
      elif m == "radar":
        self.backbone[m], feat = RadarViT(s), s.vit_dim
      else:
        raise ValueError(f"unknown modality {m!r}")
      self.adapter[m] = Adapter(feat, s.adapter_hidden, s.token_dim)
    self.hypernet = tnn.ModuleDict({m: AdaptKernel(s.num_kernels, s.kernel_size, s.hyper_hidden)
                                    for m in s.modalities})
    self.fusion = TransformerEnc(s.token_dim, s.fusion_depth, s.fusion_heads, s.fusion_dim_head, s.fusion_mlp,
                                 s.emb_dropout, affine=True)
    self.head = GaussianHead(s.token_dim, s.mean_scale)

  @classmethod
  def from_config(cls, config) -> "TorchFlexLoc":
    return cls(TorchSpec.from_config(config))

  def _features(self, m, x):
    if m == "camera":
      return torch.flatten(self.backbone[m].features(x), 1)
    if m == "depth":  # (B, H, W) -> 3 channels
      return torch.flatten(self.backbone[m].features(x.unsqueeze(1).repeat(1, 3, 1, 1)), 1)
    if m == "audio":
      return self.backbone[m](window_audio(x, self.spec.audio_window, self.spec.audio_hop))
    return self.backbone[m](x.unsqueeze(1))  # radar (B, H, W) -> (B, 1, H, W)

  def forward(self, data: dict, keep: Sequence[str] | None = None):
    s = self.spec
    pose = data["pose7"] if "pose7" in data else quat_pose(data["node_rot"], data["node_pos"])
    b, n = pose.shape[:2]
    flat_pose = pose.reshape(b * n, 7)
    # The hypernetworks run for every modality (the reference's forward does, kept or not).
    conv = {m: tuple(t.reshape(b, n, *t.shape[1:]) for t in self.hypernet[m](flat_pose)) for m in s.modalities}
    if keep is None:
      keep = draw_keep(s.modalities) if self.training else s.modalities
    tokens = []
    for m in s.modalities:
      if m not in keep:
        continue
      kernels, biases = conv[m]
      for node in range(n):
        feat = self.adapter[m](self._features(m, data[m][node]))
        tokens.append(adaptive_conv(feat, kernels[:, node, :, 0, :], biases[:, node]))
    x = torch.stack(tokens, dim=1)                      # (B, kept * N, K, D)
    x = x.reshape(b, -1, x.shape[-1])                   # (B, kept * N * K, D)
    return self.head(torch.mean(self.fusion(x), dim=1))


def draw_keep(modalities: Sequence[str] = MODALITIES, rng=random) -> tuple:
  """The reference's per-batch modality dropout: each modality kept when uniform(0, 1) > 0.5, the whole draw
  repeated while it keeps none (a uniform draw over the non-empty subsets)."""
  while True:
    kept = tuple(m for m in modalities if rng.uniform(0, 1) > 0.5)
    if kept:
      return kept


def reference_loss(mean, cov, target, mse_weight: float = 0.05, divisor: int = REFERENCE_BATCH_SIZE):
  """The reference's train loss: per sample, -MultivariateNormal(mean, cov).log_prob(target) + mse_weight *
  MSELoss(mean, target), summed over the batch in a Python loop and divided by the constant `divisor`."""
  mse = tnn.MSELoss()
  loss = 0.0
  for i in range(len(mean)):
    dist = D.MultivariateNormal(mean[i], cov[i])
    loss = loss + (-dist.log_prob(target[i]) + mse_weight * mse(dist.mean, target[i]))
  return loss / divisor


class ReferenceTrainer:
  """The reference's train step: zero_grad, forward (modality dropout per batch), its loss, backward,
  torch.optim.Adam (defaults, constant lr) over every parameter; the ones without a gradient are skipped."""

  def __init__(self, model: TorchFlexLoc, lr: float | None = None):
    self.model = model
    self.optimizer = torch.optim.Adam(model.parameters(), lr=model.spec.learning_rate if lr is None else lr)

  def step(self, data: dict, target: torch.Tensor, keep: Sequence[str] | None = None) -> float:
    self.model.train()
    self.optimizer.zero_grad()
    mean, cov = self.model(data, keep)
    loss = reference_loss(mean, cov, target, self.model.spec.mse_weight)
    loss.backward()
    self.optimizer.step()
    return float(loss.detach())


def torch_batch(batch: dict, modalities: Sequence[str] = MODALITIES) -> tuple[dict, torch.Tensor]:
  """One of our host batches (numpy, (B, N, ...) per modality; camera NHWC, images uint8 or float) -> the
  port's inputs: per modality a list of N contiguous torch tensors (camera NCHW, depth (B, H, W), audio
  (B, C, L), radar (B, H, W)), images scaled to [0, 1]; `node_rot`/`node_pos` (or `pose7`); and the target."""
  def images(a):
    a = np.asarray(a)
    return a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
  n = np.asarray(batch[modalities[0]]).shape[1]
  data = {}
  for m in modalities:
    a = images(batch[m]) if m in ("camera", "depth") else np.asarray(batch[m], np.float32)
    if m == "camera":
      a = a.transpose(0, 1, 4, 2, 3)  # (B, N, H, W, 3) -> (B, N, 3, H, W)
    data[m] = [torch.from_numpy(np.ascontiguousarray(a[:, k])) for k in range(n)]
  if "node_rot" in batch and "node_pos" in batch:
    data["node_rot"] = torch.from_numpy(np.asarray(batch["node_rot"], np.float32))
    data["node_pos"] = torch.from_numpy(np.asarray(batch["node_pos"], np.float32))
  else:
    data["pose7"] = torch.from_numpy(np.asarray(batch["pose7"], np.float32))
  return data, torch.from_numpy(np.asarray(batch["target"], np.float32))


def count_params(module: tnn.Module) -> int:
  return sum(p.numel() for p in module.parameters())


def subtree_counts(model: TorchFlexLoc) -> dict:
  """Parameter counts under our parameter tree's top-level names (`camera_backbone`, `camera_adapter`,
  `cond_hyper_camera`, ..., `fusion`, `head`)."""
  out = {}
  for m in model.spec.modalities:
    out[f"{m}_backbone"] = count_params(model.backbone[m])
    out[f"{m}_adapter"] = count_params(model.adapter[m])
    out[f"cond_hyper_{m}"] = count_params(model.hypernet[m])
  out["fusion"] = count_params(model.fusion)
  out["head"] = count_params(model.head)
  return out
