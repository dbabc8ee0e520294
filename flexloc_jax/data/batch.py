"""Which batch keys each consumer reads (the batch contract itself is in flexloc_jax/data/__init__.py)."""
from __future__ import annotations

from flexloc_jax.data import MODALITIES

# What the jitted train and eval steps read: the inputs, poses, masks and targets.
STEP_KEYS = MODALITIES + ("pose7", "modality_mask", "target", "valid", "node_rot", "node_pos")
# The host columns a prediction pass keeps for each frame (metrics, reports, trajectories).
FRAME_KEYS = ("target", "view", "frame", "timestamp", "modality_mask", "node_rot", "node_pos")
POSE_KEYS = ("pose7", "node_rot", "node_pos")  # (B, N, ...): every pose the model and its fusion are given


def host_inputs(batch: dict) -> dict:
  """The host arrays of a batch that the steps read."""
  return {k: v for k, v in batch.items() if k in STEP_KEYS}
