"""Mixed precision (`train.compute_dtype`): under bfloat16 every matmul and convolution of the model runs on
bfloat16 operands, the params and the optimizer state stay float32, the model's outputs and the loss are
float32 and close to the float32 path's; an unknown dtype is refused."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend import core as jcore

from flexloc_jax import config as config_lib
from flexloc_jax import models
from flexloc_jax.data.batch import host_inputs
from flexloc_jax.eval.predict import make_eval_step
from flexloc_jax.lab.scaling import _random_batch
from flexloc_jax.nn import convs
from flexloc_jax.train import steps as steps_lib
from flexloc_jax.train.state import TrainState, make_optimizer

MATMULS = ("dot_general", "conv_general_dilated")


def _config(variant="condconv", backbone="cnn", dtype="bfloat16", modalities=None):
  cfg = config_lib.get_config(variant, "tiny")
  cfg.model.image_backbone = backbone
  cfg.train.compute_dtype = dtype
  if modalities is not None:
    cfg.data.modalities = modalities
  return cfg


def _equations(jaxpr):
  """Every equation of `jaxpr` and of the jaxprs in its equations' params (cond branches, jit, custom_jvp,
  custom_vjp, while bodies), recursively."""
  def inner(value):
    if isinstance(value, jcore.ClosedJaxpr):
      yield value.jaxpr
    elif isinstance(value, jcore.Jaxpr):
      yield value
    elif isinstance(value, (tuple, list)):
      for v in value:
        yield from inner(v)

  for eqn in jaxpr.eqns:
    yield eqn
    for value in eqn.params.values():
      for sub in inner(value):
        yield from _equations(sub)


def _gaussian_algebra(eqn) -> bool:
  """The head's float32 Cholesky product L L^T of 2x2 / 3x3 factors (the loss side, float32 by design)."""
  return all(v.aval.dtype == jnp.float32 and v.aval.shape[-2:] in ((2, 2), (3, 3)) for v in eqn.invars)


def _check_matmuls(jaxpr):
  found = [e for e in _equations(jaxpr) if e.primitive.name in MATMULS]
  wrong = [(e.primitive.name, [str(v.aval) for v in e.invars]) for e in found
           if not _gaussian_algebra(e) and any(v.aval.dtype != jnp.bfloat16 for v in e.invars)]
  assert len(found) > 10 and not wrong, wrong[:5]
  return {e.primitive.name for e in found}


def _apply_fn(model):
  def apply(variables, inputs, pose, mask):
    out, _ = model.apply(models.compute_variables(variables, model.spec), inputs, pose, mask, train=True,
                         rngs={"dropout": jax.random.key(0)}, mutable=["batch_stats"])
    return out
  return apply


@pytest.mark.parametrize("variant,backbone", [("condconv", "cnn"), ("cln", "cnn"), ("condconv+cln", "resnet18"),
                                             ("late", "cnn")])
def test_bfloat16_forward_runs_every_matmul_in_bfloat16(variant, backbone):
  """The train-mode forward, traced only: every dot_general and convolution (inside the lax.cond skips, the
  custom-vjp stem conv, the Winograd matmuls) has bfloat16 operands, and the outputs are float32."""
  cfg = _config(variant, backbone)
  model = models.build_model(cfg)
  variables = models.abstract_variables(model, cfg, 2)
  inputs, pose, mask = models.dummy_inputs(cfg, 2)
  closed = jax.make_jaxpr(_apply_fn(model))(variables, inputs, pose, mask)
  names = _check_matmuls(closed.jaxpr)
  if backbone == "resnet18":
    assert model.spec.resnet_conv == "winograd" and "conv_general_dilated" in names  # the stem, on the CPU
  assert {v.aval.dtype for v in closed.jaxpr.outvars} == {jnp.dtype(jnp.float32)}  # mean, cov


def test_bfloat16_gradient_runs_every_matmul_in_bfloat16():
  """The backward too: the gradient's matmuls (transposes of the forward's) have bfloat16 operands, and the
  gradient arrives in float32 for the float32 params."""
  cfg = _config()
  model = models.build_model(cfg)
  variables = models.abstract_variables(model, cfg, 2)
  inputs, pose, mask = models.dummy_inputs(cfg, 2)
  apply = _apply_fn(model)

  def grad(variables, inputs, pose, mask):
    loss = lambda p: jnp.sum(apply({**variables, "params": p}, inputs, pose, mask)[0])
    return jax.grad(loss)(variables["params"])

  closed = jax.make_jaxpr(grad)(variables, inputs, pose, mask)
  _check_matmuls(closed.jaxpr)
  assert {v.aval.dtype for v in closed.jaxpr.outvars} == {jnp.dtype(jnp.float32)}


def test_bfloat16_train_step_keeps_float32_state_and_loss():
  """One jitted bfloat16 step: params and optimizer state stay float32, the loss is float32, finite, and
  within 5% of the float32 model's loss on the same state and batch (the float32 path is the reference).
  The smallest model with a backbone, the fusion and the head (audio alone, no conditioning, nothing to skip,
  no dropout: the float32 loss is one forward) keeps the compiles short; the traces above cover the rest."""
  cfg = _config("none", dtype="float32", modalities=("audio",))
  cfg.train.modality_keep_prob = 1.0  # the step keeps every modality: its mask is the batch's
  cfg.model.skip_dropped = False
  cfg.model.dropout = cfg.model.emb_dropout = 0.0
  cfg.model.cov_init_std_cm = 50.0  # an NLL of cm-scale Gaussians, not of the reference's 0.7 cm start
  f32_model = models.build_model(cfg)
  variables = models.init_variables(f32_model, jax.random.key(0), cfg)
  batch = {k: jnp.asarray(v) for k, v in host_inputs(_random_batch(cfg, cfg.train.batch_size)).items()}

  def f32_loss(variables, batch):
    mask = batch["modality_mask"]
    inputs = {k: batch[k] for k in f32_model.spec.modalities}
    out, _ = f32_model.apply(variables, inputs, batch["pose7"], mask, train=True, mutable=["batch_stats"])
    weight = batch["valid"] & jnp.any(mask, axis=(1, 2))
    return f32_model.loss(out, batch, mask, weight, cfg.train.mse_weight)[0]

  reference = float(jax.jit(f32_loss)(variables, batch))
  cfg.train.compute_dtype = "bfloat16"
  model = models.build_model(cfg)
  tx = make_optimizer(cfg, variables["params"], model.spec)
  state, metrics = jax.jit(steps_lib.make_train_step(model, cfg, tx))(TrainState.create(variables, tx), batch,
                                                                      jax.random.key(1))
  floats = lambda tree: {a.dtype for a in jax.tree.leaves(tree) if jnp.issubdtype(a.dtype, jnp.floating)}
  assert floats(state.params) == floats(state.opt_state) == {jnp.dtype(jnp.float32)}
  assert floats(state.batch_stats) <= {jnp.dtype(jnp.float32)}  # none here; float32 where BatchNorm is
  assert bool(metrics["finite"]) and metrics["loss"].dtype == jnp.float32
  loss = float(metrics["loss"])
  assert np.isfinite(loss) and abs(loss - reference) < 5e-2 * abs(reference), (loss, reference)


def test_bfloat16_eval_outputs_are_float32():
  """The eval step's Gaussians (and the Kalman observations) are float32 under bfloat16, traced only."""
  cfg = _config()
  model = models.build_model(cfg)
  variables = models.abstract_variables(model, cfg, 2)
  batch = {k: jnp.asarray(v) for k, v in host_inputs(_random_batch(cfg, 2)).items()}
  keep = jnp.ones(len(cfg.data.modalities), bool)
  out = jax.eval_shape(make_eval_step(model), variables, batch, keep)
  for key in ("mean", "cov", "obs_mean", "obs_cov"):
    assert out[key].dtype == jnp.float32, key


def test_bfloat16_winograd_stays_near_the_direct_convolution():
  """Under bfloat16 the Winograd impl (the CPU's ResNet default) transforms in float32 and takes tile 2 at
  most: its error against the float32 convolution stays within a few times the direct bfloat16 one's."""
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((4, 16, 16, 8)), jnp.float32)  # tile 4 in float32 (winograd_tile)
  conv = lambda impl: convs.Conv2d(8, 3, 1, impl)
  variables = conv("xla").init(jax.random.key(0), x)
  run = jax.jit(lambda impl, v, x: conv(impl).apply(v, x), static_argnums=0)
  ref = run("xla", variables, x)
  rms = lambda a: float(jnp.sqrt(jnp.mean(jnp.square(a))))
  xb, vb = x.astype(jnp.bfloat16), jax.tree.map(lambda a: a.astype(jnp.bfloat16), variables)
  direct, wino = run("xla", vb, xb), run("winograd", vb, xb)
  assert wino.dtype == jnp.bfloat16
  err_direct, err_wino = rms(direct.astype(jnp.float32) - ref), rms(wino.astype(jnp.float32) - ref)
  assert err_wino < 3 * err_direct and err_wino < 1e-2 * rms(ref), (err_wino, err_direct)


def test_float32_default_leaves_params_as_they_are():
  cfg = config_lib.get_config("condconv", "tiny")
  assert cfg.train.compute_dtype == "float32"
  spec = models.ModelSpec.from_config(cfg)
  params = {"a": jnp.ones(3), "b": {"c": jnp.zeros((2, 2))}}
  assert models.compute_params(params, spec) is params
  bf16 = models.ModelSpec.from_config(_config())
  assert {a.dtype for a in jax.tree.leaves(models.compute_params(params, bf16))} == {jnp.dtype(jnp.bfloat16)}


@pytest.mark.parametrize("dtype", ["float16", "bf16", "float64"])
def test_unknown_compute_dtype_is_refused(dtype):
  with pytest.raises(ValueError, match=r"config\.train\.compute_dtype: expected one of .*'float32', 'bfloat16'"):
    models.build_model(_config(dtype=dtype))
