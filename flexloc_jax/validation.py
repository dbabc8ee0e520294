"""`validate_config`: config faults that would only show up later, as one clear line before any compute.

Every width and count of the model is checked here (a zero or negative one would otherwise fail inside a
layer's trace with a traceback, or, like a zero head count, train and fail at the first checkpoint save), as
are the training, data and pretraining counts and the values that must lie in a range. The model's names and
choices (backbone, conditioning, conv impls) are checked by `ModelSpec.from_config`, called last.
"""
from __future__ import annotations

import math

import numpy as np

from flexloc_jax.models.spec import IMAGE_MODALITIES, ModelSpec

# config.model fields that are a positive width or count (a tensor dimension, layers, heads, kernels).
MODEL_POSITIVE_INTS = ("cnn_features", "resnet_width", "vit_dim", "vit_depth", "vit_heads", "vit_dim_head",
                       "vit_mlp_ratio", "audio_window", "audio_hop", "audio_pos_len", "adapter_hidden", "token_dim",
                       "fusion_depth", "fusion_heads", "fusion_dim_head", "fusion_mlp_ratio", "num_kernels",
                       "kernel_size", "pose_expand_hidden", "pose_context_tokens")
RESNET_STAGES = 4  # model.resnet_frozen_stages: 0 (none) .. 4 (the stem and every stage frozen)


def _require(cond: bool, key: str, expected: str, got) -> None:
  if not cond:
    raise ValueError(f"config.{key}: expected {expected}, got {got!r}")


def _is_int(x) -> bool:
  return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _positive_ints(value, n=None) -> bool:
  """`value` is a sequence of positive ints: `n` of them, or at least one when `n` is None."""
  try:
    v = tuple(value)
  except TypeError:
    return False
  return (len(v) == n if n is not None else len(v) >= 1) and all(_is_int(x) and x > 0 for x in v)


def _finite(x, low: float, low_open: bool = False) -> bool:
  try:
    x = float(x)
  except (TypeError, ValueError):
    return False
  return math.isfinite(x) and (x > low if low_open else x >= low)


def validate_config(config) -> None:
  """Config faults that would only show up later: one clear line before any compute (and before the
  workdir is created)."""
  _validate_train(config.train)
  _validate_data(config.data, config.model)
  _validate_model(config.model)
  _validate_pretrain(config.pretrain, config.data, config.model)
  ModelSpec.from_config(config)


def _validate_train(t) -> None:
  for key in ("batch_size", "eval_batch_size", "log_every", "eval_every", "keep_checkpoints"):
    _require(_is_int(t[key]) and t[key] >= 1, f"train.{key}", ">= 1", t[key])
  _require(_is_int(t.num_steps) and t.num_steps >= 0, "train.num_steps", ">= 0", t.num_steps)
  _require(0 < t.modality_keep_prob <= 1, "train.modality_keep_prob", "in (0, 1]", t.modality_keep_prob)
  _require(_finite(t.learning_rate, 0, low_open=True), "train.learning_rate", "a finite value > 0", t.learning_rate)
  _require(_finite(t.cln_lr_scale, 0, low_open=True), "train.cln_lr_scale", "a learning-rate multiplier > 0",
           t.cln_lr_scale)
  _require(_finite(t.mse_weight, 0), "train.mse_weight", "a finite value >= 0", t.mse_weight)
  _require(_finite(t.grad_clip_norm, 0), "train.grad_clip_norm", ">= 0 (0 disables)", t.grad_clip_norm)
  _require(_finite(t.max_grad_norm, 0), "train.max_grad_norm", ">= 0 (0 disables)", t.max_grad_norm)


def _validate_data(d, m) -> None:
  _require(_is_int(d.num_nodes) and d.num_nodes >= 1, "data.num_nodes", ">= 1", d.num_nodes)
  for key in ("camera_hw", "depth_hw", "radar_hw"):
    _require(_positive_ints(d[key], 2), f"data.{key}", "two positive integers (H, W)", d[key])
  for key in ("audio_len", "audio_channels"):
    _require(_is_int(d[key]) and d[key] >= 1, f"data.{key}", ">= 1", d[key])
  _require(_finite(d.radar_mean, -math.inf), "data.radar_mean", "a finite value", d.radar_mean)
  _require(_finite(d.radar_std, 0, low_open=True), "data.radar_std", "a finite value > 0", d.radar_std)
  _require(_positive_ints(m.radar_patch, 2), "model.radar_patch", "two positive integers", m.radar_patch)
  r, dop = d.radar_hw
  p1, p2 = m.radar_patch
  if r % p1 or dop % p2:
    raise ValueError(f"config.model.radar_patch {tuple(m.radar_patch)} does not divide "
                     f"config.data.radar_hw {tuple(d.radar_hw)}")
  for key in ("audio_window", "audio_hop", "audio_pos_len"):
    _require(_is_int(m[key]) and m[key] >= 1, f"model.{key}", ">= 1", m[key])
  n_win = (d.audio_len - m.audio_window) // m.audio_hop + 1
  if m.audio_window > d.audio_len or n_win + 1 > m.audio_pos_len:
    raise ValueError(f"config.model.audio_pos_len {m.audio_pos_len} < {n_win + 1} audio tokens "
                     f"(audio_len {d.audio_len}, window {m.audio_window}, hop {m.audio_hop})")
  for name in ("camera_hw", "depth_hw"):
    h, w = d[name]
    if h < 8 or w < 8:
      raise ValueError(f"config.data.{name} {(h, w)}: ResNet-18 needs inputs of at least 8x8")


def _validate_model(m) -> None:
  for key in MODEL_POSITIVE_INTS:
    _require(_is_int(m[key]) and m[key] >= 1, f"model.{key}", ">= 1", m[key])
  _require(_positive_ints(m.cnn_widths), "model.cnn_widths", "one or more positive integers (channels per conv)",
           m.cnn_widths)
  _require(_positive_ints(m.hyper_hidden), "model.hyper_hidden", "one or more positive integers (trunk widths)",
           m.hyper_hidden)
  _require(_positive_ints(m.image_patch, 2), "model.image_patch", "two positive integers (H, W)", m.image_patch)
  _require(_is_int(m.head_hidden) and m.head_hidden >= 0, "model.head_hidden", ">= 0 (0: token_dim)",
           m.head_hidden)
  _require(_is_int(m.resnet_frozen_stages) and 0 <= m.resnet_frozen_stages <= RESNET_STAGES,
           "model.resnet_frozen_stages", f"one of 0..{RESNET_STAGES}", m.resnet_frozen_stages)
  for key in ("dropout", "emb_dropout"):
    _require(_finite(m[key], 0) and m[key] < 1, f"model.{key}", "a rate in [0, 1)", m[key])
  _require(_finite(m.mean_scale_cm, 0, low_open=True), "model.mean_scale_cm", "a finite value > 0", m.mean_scale_cm)
  _require(_finite(m.cov_init_std_cm, 0), "model.cov_init_std_cm", "a finite value >= 0 (0: the reference's init)",
           m.cov_init_std_cm)
  scale = tuple(m.late_mean_scale_cm)
  _require(len(scale) == 3 and all(_finite(v, 0, low_open=True) for v in scale), "model.late_mean_scale_cm",
           "three finite values > 0 (x, y, z)", m.late_mean_scale_cm)


def _validate_pretrain(p, d, m) -> None:
  bad = [x for x in p.modalities if x not in d.modalities] if p.enabled else []
  _require(not bad, "pretrain.modalities", f"modalities among config.data.modalities {tuple(d.modalities)}",
           tuple(p.modalities))
  _require(not (p.enabled and m.imagenet_weights and set(p.modalities) & set(IMAGE_MODALITIES)),
           "pretrain.modalities", "no camera/depth when model.imagenet_weights loads them", tuple(p.modalities))
  _require(_is_int(p.steps) and p.steps >= 0, "pretrain.steps", ">= 0", p.steps)
  _require(_is_int(p.frames) and p.frames >= 1, "pretrain.frames", ">= 1", p.frames)
  _require(_is_int(p.view) and p.view >= 0, "pretrain.view", ">= 0 (a train view index)", p.view)
  _require(_finite(p.learning_rate, 0, low_open=True), "pretrain.learning_rate", "a finite value > 0",
           p.learning_rate)
