"""Model summary without data: parameter counts and MACs per sample from XLA's cost analysis.

  >>> summarize(config)
  {'params': ..., 'trainable_params': ..., 'conditioning_params': ..., 'macs_per_sample': ..., ...}

`macs_per_sample` is the model's dense arithmetic, the paper's convention, whatever convolution implementation
the config runs: FLOPs / 2 of the compiled eval forward on ONE sample (all nodes and modalities present) with
every convolution as XLA's direct convolution (`conv_impl='xla'`), as XLA's `cost_analysis()` counts them: a
multiply-add is 2 FLOPs; a convolution counts only the taps that fall inside the input (zero padding is not
multiplied, unlike layer-wise counters such as thop); each elementwise op (bias add, norm, activation) counts as
one FLOP, i.e. half a MAC here. Winograd's transforms do fewer multiplies for the same result, so what the
configured implementation executes is reported apart, as `executed_flops_per_sample` (for performance work).
"""
from __future__ import annotations

import jax
import ml_collections

from flexloc_jax import config as config_lib
from flexloc_jax import models


def compiled_flops(fn, *args) -> float:
  """FLOPs of `jax.jit(fn)(*args)` according to XLA's cost analysis of the compiled program."""
  cost = jax.jit(fn).lower(*args).compile().cost_analysis()
  if isinstance(cost, (list, tuple)):  # older jax returned one dict per device program
    cost = cost[0]
  return float(cost["flops"])


def forward_flops(config, variables=None) -> float:
  """FLOPs of the eval forward for one sample of all nodes and modalities."""
  model = models.build_model(config)
  if variables is None:
    variables = models.abstract_variables(model, config)
  inputs, pose, mask = models.dummy_inputs(config, 1)

  def forward(v, inputs, pose, mask):
    return model.apply(v, inputs, pose, mask, train=False)

  return compiled_flops(forward, variables, inputs, pose, mask)


def canonical_config(config) -> ml_collections.ConfigDict:
  """`config` with every convolution as XLA's direct convolution, in float32: the same model and parameters,
  counted by the direct-convolution convention (and without a reduced compute dtype's casts)."""
  canonical = ml_collections.ConfigDict(config.to_dict())
  canonical.model.cnn_conv = canonical.model.resnet_conv = "xla"
  canonical.train.compute_dtype = "float32"
  return canonical


def summarize(config) -> dict:
  """Parameter counts (total, trainable, conditioning) and MACs/FLOPs per sample for `config`."""
  model = models.build_model(config)
  spec = models.ModelSpec.from_config(config)
  variables = models.abstract_variables(model, config)
  params = variables["params"]
  trainable = models.frozen_mask(params, spec)
  flops = forward_flops(canonical_config(config), variables)
  executed = forward_flops(config, variables)
  return {
      "conditioning": config_lib.variant_name(config),  # the variant (a conditioning, or late)
      "size": config.size,
      "params": models.count_params(params),
      "trainable_params": sum(int(p.size) for p, t in zip(jax.tree.leaves(params), jax.tree.leaves(trainable))
                              if t),
      "conditioning_params": models.count_params(params, models.is_conditioning),
      "macs_per_sample": int(round(flops / 2)),
      "flops_per_sample": int(round(flops)),
      "executed_flops_per_sample": int(round(executed)),  # what the configured conv impls execute
  }
