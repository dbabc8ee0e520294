"""Models, built from a config by name (`config.model.name`):

  flexloc   early fusion of every (modality, node) with pose conditioning (`config.model.conditioning`)
  late      per-(node, modality) local Gaussians fused through the known poses (the late-fusion baseline)

  >>> model = models.build_model(config)
  >>> variables = models.init_variables(model, jax.random.key(0), config)
  >>> cvars = models.compute_variables(variables, model.spec)  # params in train.compute_dtype
  >>> outputs = model.apply(cvars, inputs, pose7, modality_mask, train=False)
  >>> mean, cov = model.global_gaussian(outputs, batch, modality_mask)     # (B, 2), (B, 2, 2) cm
  >>> loss, terms = model.loss(outputs, batch, modality_mask, weight, mse_weight)

`compute_variables` casts the float32 params to `config.train.compute_dtype` for the apply (the outputs are
float32 either way). Every model has the same call signature and the same methods (`loss`, `global_gaussian`,
`observations`, `HEADLINE`), so the trainer and the evaluation never ask which model they hold.
"""
from __future__ import annotations

from flexloc_jax.models.flexloc import FlexLoc, gaussian_loss
from flexloc_jax.models.late import LateFusion
from flexloc_jax.models.spec import (COMPUTE_DTYPES, COND_PREFIX, CONDITIONINGS, IMAGE_MODALITIES, MODEL_NAMES,
                                     ModelSpec, convs_skippable)
from flexloc_jax.models.variables import (abstract_variables, compute_params, compute_variables, count_params,
                                          dummy_inputs, frozen_mask, init_variables, is_conditioning,
                                          pose_expand_mask)

REGISTRY = {"flexloc": FlexLoc, "late": LateFusion}  # config.model.name -> model class (MODEL_NAMES)


def build_model(config):
  """The model `config.model.name` names, from `ModelSpec.from_config(config)` (which checks the config)."""
  spec = ModelSpec.from_config(config)
  return REGISTRY[spec.name](spec)


__all__ = ["REGISTRY", "build_model", "FlexLoc", "LateFusion", "ModelSpec", "gaussian_loss", "abstract_variables",
           "compute_params", "compute_variables", "count_params", "dummy_inputs", "frozen_mask", "init_variables",
           "is_conditioning", "pose_expand_mask", "COMPUTE_DTYPES", "COND_PREFIX", "CONDITIONINGS",
           "IMAGE_MODALITIES", "MODEL_NAMES", "convs_skippable"]
