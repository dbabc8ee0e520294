"""The train state and its optimizer: Adam as PyTorch's, frozen ResNet stages masked out, CLN's pose networks
at their own learning rate."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from flexloc_jax import models


class TrainState(struct.PyTreeNode):
  """Everything that changes during training, as one pytree."""
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any

  @classmethod
  def create(cls, variables: dict, tx: optax.GradientTransformation) -> "TrainState":
    """Step 0 of `variables` ({'params', 'batch_stats'}) with `tx`'s initial optimizer state."""
    return cls(jnp.int32(0), variables["params"], variables.get("batch_stats", {}), tx.init(variables["params"]))

  def model_variables(self):
    return {"params": self.params, "batch_stats": self.batch_stats}


def make_optimizer(config, params, spec: models.ModelSpec) -> optax.GradientTransformation:
  """Adam (PyTorch defaults) at `train.learning_rate`, optional global-norm clipping; frozen params masked."""
  t = config.train
  tx = optax.adam(t.learning_rate, b1=0.9, b2=0.999, eps=1e-8)
  if t.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(t.grad_clip_norm), tx)
  labels = jax.tree.map(lambda trainable: "train" if trainable else "frozen", models.frozen_mask(params, spec))
  transforms = {"train": tx, "frozen": optax.set_to_zero()}
  if not t.cln_lr_scale > 0:
    raise ValueError(f"config.train.cln_lr_scale: {t.cln_lr_scale}; expected a learning-rate multiplier > 0")
  if t.cln_lr_scale != 1.0:  # CLN's PoseExpand networks at their own learning rate.
    expand = models.pose_expand_mask(params)
    labels = jax.tree.map(lambda label, is_expand: "expand" if is_expand and label == "train" else label,
                          labels, expand)
    transforms["expand"] = optax.chain(tx, optax.scale(t.cln_lr_scale))
  return optax.multi_transform(transforms, labels)
