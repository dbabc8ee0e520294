"""`validate_config`: config faults that would only show up later, as one clear line before any compute."""
from __future__ import annotations

import math

import numpy as np

from flexloc_jax.models.spec import IMAGE_MODALITIES, ModelSpec


def _require(cond: bool, key: str, expected: str, got) -> None:
  if not cond:
    raise ValueError(f"config.{key}: expected {expected}, got {got!r}")


def _positive_ints(value, n: int) -> bool:
  try:
    v = tuple(value)
  except TypeError:
    return False
  return len(v) == n and all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0 for x in v)


def validate_config(config) -> None:
  """Config faults that would only show up later: one clear line before any compute (and before the
  workdir is created)."""
  t, d, m, p = config.train, config.data, config.model, config.pretrain
  _require(t.batch_size >= 1, "train.batch_size", ">= 1", t.batch_size)
  _require(t.eval_batch_size >= 1, "train.eval_batch_size", ">= 1", t.eval_batch_size)
  _require(t.num_steps >= 0, "train.num_steps", ">= 0", t.num_steps)
  _require(0 < t.modality_keep_prob <= 1, "train.modality_keep_prob", "in (0, 1]", t.modality_keep_prob)
  _require(t.log_every >= 1, "train.log_every", ">= 1", t.log_every)
  _require(t.eval_every >= 1, "train.eval_every", ">= 1", t.eval_every)
  _require(t.keep_checkpoints >= 1, "train.keep_checkpoints", ">= 1", t.keep_checkpoints)
  _require(math.isfinite(t.learning_rate) and t.learning_rate > 0, "train.learning_rate", "a finite value > 0",
           t.learning_rate)
  _require(t.grad_clip_norm >= 0, "train.grad_clip_norm", ">= 0 (0 disables)", t.grad_clip_norm)
  _require(t.max_grad_norm >= 0, "train.max_grad_norm", ">= 0 (0 disables)", t.max_grad_norm)
  _require(d.num_nodes >= 1, "data.num_nodes", ">= 1", d.num_nodes)
  for key in ("camera_hw", "depth_hw", "radar_hw"):
    _require(_positive_ints(d[key], 2), f"data.{key}", "two positive integers (H, W)", d[key])
  _require(_positive_ints(m.radar_patch, 2), "model.radar_patch", "two positive integers", m.radar_patch)
  for key in ("audio_len", "audio_channels"):
    _require(d[key] >= 1, f"data.{key}", ">= 1", d[key])
  for key in ("audio_window", "audio_hop", "audio_pos_len"):
    _require(m[key] >= 1, f"model.{key}", ">= 1", m[key])
  _require(d.radar_std > 0, "data.radar_std", "> 0", d.radar_std)
  r, dop = d.radar_hw
  p1, p2 = m.radar_patch
  if r % p1 or dop % p2:
    raise ValueError(f"config.model.radar_patch {tuple(m.radar_patch)} does not divide "
                     f"config.data.radar_hw {tuple(d.radar_hw)}")
  n_win = (d.audio_len - m.audio_window) // m.audio_hop + 1
  if m.audio_window > d.audio_len or n_win + 1 > m.audio_pos_len:
    raise ValueError(f"config.model.audio_pos_len {m.audio_pos_len} < {n_win + 1} audio tokens "
                     f"(audio_len {d.audio_len}, window {m.audio_window}, hop {m.audio_hop})")
  for name in ("camera_hw", "depth_hw"):
    h, w = d[name]
    if h < 8 or w < 8:
      raise ValueError(f"config.data.{name} {(h, w)}: ResNet-18 needs inputs of at least 8x8")
  bad = [x for x in p.modalities if x not in d.modalities] if p.enabled else []
  _require(not bad, "pretrain.modalities", f"modalities among config.data.modalities {tuple(d.modalities)}",
           tuple(p.modalities))
  _require(not (p.enabled and m.imagenet_weights and set(p.modalities) & set(IMAGE_MODALITIES)),
           "pretrain.modalities", "no camera/depth when model.imagenet_weights loads them", tuple(p.modalities))
  _require(p.steps >= 0, "pretrain.steps", ">= 0", p.steps)
  ModelSpec.from_config(config)
