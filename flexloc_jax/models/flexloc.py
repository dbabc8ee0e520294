"""The FlexLoc early-fusion model: every (modality, node) input becomes fusion tokens, conditioned on the
node's pose; a transformer fuses them; a Gaussian head gives the car's position.

  >>> model = models.build_model(config)                        # config from configs/*.py, model.name 'flexloc'
  >>> variables = models.init_variables(model, jax.random.key(0), config)
  >>> mean, cov = model.apply(variables, inputs, pose7, modality_mask, train=False)

Inputs (B samples, N nodes, M modalities in `data.modalities` order; see flexloc_jax/data/__init__.py):
  inputs         dict: camera uint8/float (B, N, Hc, Wc, 3), depth (B, N, Hd, Wd), audio (B, N, 4, 1056),
                 radar (B, N, 256, 16)
  pose7          (B, N, 7)  [qx, qy, qz, qw, px, py, pz]
  modality_mask  (B, N, M)  True where the (node, modality) input is present and kept
Outputs: mean (B, 2) in cm (x, z), covariance (B, 2, 2) in cm^2, float32. The activations are in `spec.dtype`
(`config.train.compute_dtype`; apply with `models.compute_variables`).

`config.model.conditioning` picks how the pose enters (none, condconv, cln, condconv+cln, pose_token,
cross_attention; models/encoders.py). Token layout is static: every (modality, node) always owns its slots (K
per slot under CondConv, else 1); missing or dropped ones are masked in the fusion attention and in the pooling,
and their input values are replaced by zeros before any layer (so NaNs in a missing sensor cannot leak), and
excluded from BatchNorm statistics. This equals the reference's variable-length token list
(docs/ARCHITECTURE.md, "Token list").

The model owns its loss (`loss`) and its per-frame global Gaussian (`global_gaussian`, here its output), so the
trainer and the evaluation treat every model alike.

Shape letters: B samples, N nodes, M modalities, K tokens per slot, D token width, T tokens.
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.models.encoders import encode_slot, skip_if_absent
from flexloc_jax.models.spec import ModelSpec
from flexloc_jax.nn import heads
from flexloc_jax.nn.heads import GaussianHead
from flexloc_jax.nn.transformer import TransformerEncoder


def conditioning_input(spec: ModelSpec, pose7):
  """What the conditioning networks are given (B, N, 7) in the compute dtype: the poses, or under
  `spec.pose_input == 'node_id'` node k's one-hot index e_k in every sample, whatever the poses."""
  if spec.pose_input == "node_id":
    b, n = pose7.shape[:2]
    return jnp.broadcast_to(jnp.eye(n, 7, dtype=spec.dtype), (b, n, 7))
  return pose7.astype(spec.dtype)


def check_inputs(spec: ModelSpec, inputs, pose7, modality_mask) -> None:
  """Shape checks at a model's entry: pose7 (B, N, 7), modality_mask (B, N, M), each input (B, N, ...)."""
  chex.assert_rank(pose7, 3)
  b, n = pose7.shape[:2]
  chex.assert_shape(pose7, (b, n, 7))
  if modality_mask.shape != (b, n, len(spec.modalities)):
    raise ValueError(f"modality_mask: expected {(b, n, len(spec.modalities))}, got {modality_mask.shape}")
  for modality in spec.modalities:
    if modality not in inputs:
      raise ValueError(f"inputs: no {modality!r} array (expected one per modality of {tuple(spec.modalities)})")
    if inputs[modality].shape[:2] != (b, n):
      raise ValueError(f"inputs[{modality!r}]: expected leading (B, N) = {(b, n)}, got {inputs[modality].shape}")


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


class FlexLoc(nn.Module):
  """Early fusion of all (modality, node) inputs with optional pose conditioning (see module docstring)."""
  spec: ModelSpec

  @nn.compact
  def __call__(self, inputs, pose7, modality_mask, *, train: bool = False):
    s = self.spec
    check_inputs(s, inputs, pose7, modality_mask)
    b, n = pose7.shape[:2]
    pose = conditioning_input(s, pose7).reshape(b * n, 7)              # (B*N, 7) nodes folded into batch
    tokens, token_mask = [], []
    for mi, modality in enumerate(s.modalities):
      avail = modality_mask[:, :, mi].reshape(b * n)                    # (B*N,)
      x = inputs[modality]
      x = x.reshape((b * n,) + x.shape[2:])
      kt = s.slot_tokens(modality)
      encode = lambda mdl, x, avail, pose, modality=modality: encode_slot(mdl.spec, modality, x, avail, pose,
                                                                           train=train)
      tok = skip_if_absent(self, s, modality, jnp.any(avail), encode,
                           jax.ShapeDtypeStruct((b * n, kt, s.token_dim), s.dtype), x, avail, pose)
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
    w = token_mask.astype(jnp.float32)[..., None]                       # the pooling sums in float32
    pooled = jnp.sum(fused.astype(jnp.float32) * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
    pooled = pooled.astype(fused.dtype)                                 # masked mean (B, D)
    # The head's outputs are float32 whatever the compute dtype (heads.GaussianHead), so is the loss.
    return GaussianHead(s.head_hidden, s.mean_scale_cm, s.cov_init_std_cm, name="head")(pooled)

  # What the trainer and the evaluation ask of every model (late.LateFusion has the same methods). They use
  # no parameters, so they are called on the unbound module: `model.loss(...)`.

  HEADLINE = "frame"  # The estimator bin/evaluate reports first: the per-frame Gaussian.
  FRAME_ESTIMATOR = "the model's per-frame Gaussian"
  KALMAN_ESTIMATOR = "constant-velocity Kalman filter over the per-frame Gaussians (--smooth)"

  def loss(self, outputs, batch, modality_mask, weight, mse_weight):
    """The training loss of `outputs` on `batch` -> (loss, {term: value})."""
    mean, cov = outputs
    return gaussian_loss(mean, cov, batch["target"], weight, mse_weight)

  def global_gaussian(self, outputs, batch, modality_mask):
    """`outputs` -> the per-frame global Gaussian (mean (B, 2), cov (B, 2, 2)) in cm: the output itself."""
    return outputs

  def observations(self, outputs, batch, modality_mask):
    """The Gaussians a Kalman filter over time takes per frame: here the one per-frame output, always used
    (mean (B, 1, 2), cov (B, 1, 2, 2), available (B, 1))."""
    mean, cov = outputs
    return mean[:, None], cov[:, None], jnp.ones(mean.shape[:1] + (1,), bool)


