"""Adapters, the Gaussian output head, and the Gaussian losses.

Reference quirks fixed here (docs/ARCHITECTURE.md, "Output head"): the reference head applies the same
`linear1` twice and never uses `linear2`, and it skips the covariance head's first output (slice 3:6 of 6).
Our head has two distinct hidden layers and a covariance head of exactly three outputs, all used.
"""
from __future__ import annotations

import math

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.nn.layers import Linear, gelu


class Adapter(nn.Module):
  """Linear(in -> hidden), LeakyReLU(0.01), Linear(hidden -> out); Xavier weights (reference adapters.py)."""
  hidden: int = 512
  out: int = 256

  @nn.compact
  def __call__(self, x):
    h = nn.leaky_relu(Linear(self.hidden, xavier=True, name="fc1")(x), 0.01)
    return Linear(self.out, xavier=True, name="fc2")(h)


def gaussian_from_logits(mean_logits, cov_logits, mean_scale, cov_scale: float = 1.0):
  """mean = (sigmoid(m) - 0.5) * 2 * scale; cov = L L^T + I with L = cov_scale * [[sp(c0), 0], [c2, sp(c1)]].

  Args: mean_logits (..., 2), cov_logits (..., 3), mean_scale scalar or (2,), cov_scale the unit of L in cm
  (1: the reference). Returns mean (..., 2), cov (..., 2, 2), in the units of `mean_scale` (cm). The `+ I`
  keeps cov positive definite (1 cm^2 floor).
  """
  mean = (jax.nn.sigmoid(mean_logits) - 0.5) * 2.0 * jnp.asarray(mean_scale, mean_logits.dtype)
  d0, d1 = cov_scale * jax.nn.softplus(cov_logits[..., 0]), cov_scale * jax.nn.softplus(cov_logits[..., 1])
  off = cov_scale * cov_logits[..., 2]
  zero = jnp.zeros_like(d0)
  chol = jnp.stack([jnp.stack([d0, zero], -1), jnp.stack([off, d1], -1)], -2)  # (..., 2, 2) lower
  cov = chol @ jnp.swapaxes(chol, -1, -2) + jnp.eye(2, dtype=chol.dtype)
  return mean, cov


def inverse_softplus(y: float) -> float:
  """x with softplus(x) = y (y > 0)."""
  return float(y + math.log(-math.expm1(-y)))


def cov_scale(std_cm: float) -> float:
  """The unit (cm) of the Cholesky factor's entries: `std_cm` when it is set, else 1 cm (the reference).

  A head that starts its standard deviations at `std_cm` expresses them in units of `std_cm`, so that Adam,
  whose steps move a logit by about the learning rate whatever its scale, changes a std by a fraction of
  itself per step. With an additive offset instead (std = softplus(logit + ~std_cm), in cm), a step moves
  the std by about lr x (the layer's input size) cm: hundreds of steps for a few cm, and the std stays at its
  start for a whole cpu-size run."""
  return float(std_cm) if std_cm > 0 else 1.0


def cov_logit_offset(std_cm: float, num_diag: int, num_off: int) -> jax.Array:
  """Constant added to the covariance logits so that at initialisation (logits ~ 0) each diagonal entry of
  the Cholesky factor, in units of `cov_scale(std_cm)`, is 1 (a std of ~`std_cm`); 0 (no offset, the
  reference) when `std_cm` is 0."""
  o = inverse_softplus(1.0) if std_cm > 0 else 0.0
  return jnp.array([o] * num_diag + [0.0] * num_off, jnp.float32)


class GaussianHead(nn.Module):
  """Fused feature (B, D) -> 2-D Gaussian: mean (B, 2) in cm within +-mean_scale, covariance (B, 2, 2), both
  float32 for any dtype of the feature.

  `cov_init_std_cm` > 0 starts the predicted standard deviations near that value instead of ~0.7 cm: with
  the reference's start the NLL first spends hundreds of Adam steps growing the covariance (its logits move
  ~lr per step and must reach ~100 for cm-scale errors), during which no model learns from its inputs. The
  covariance is then expressed in units of that value (`cov_scale`), so it keeps learning from there.
  """
  hidden: int = 256
  mean_scale: float = 200.0
  cov_init_std_cm: float = 0.0

  @nn.compact
  def __call__(self, x):
    chex.assert_rank(x, 2)  # (B, D) pooled fused feature
    h = gelu(Linear(self.hidden, xavier=True, name="hidden_0")(x))
    h = gelu(Linear(self.hidden, xavier=True, name="hidden_1")(h))
    # float32 logits: the Gaussian, and so the loss, are float32 whatever the compute dtype of `x`.
    cov_logits = Linear(3, name="cov")(h).astype(jnp.float32) + cov_logit_offset(self.cov_init_std_cm, 2, 1)
    mean_logits = Linear(2, name="mean")(h).astype(jnp.float32)
    return gaussian_from_logits(mean_logits, cov_logits, self.mean_scale, cov_scale(self.cov_init_std_cm))


def gaussian_nll(mean, cov, target):
  """Full 2-D Gaussian negative log-likelihood -log N(target; mean, cov), including log(2 pi). (...,)"""
  diff = target - mean
  a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
  det = a * c - b * b
  # Closed-form 2x2 inverse quadratic form: [dx dz] cov^-1 [dx dz]^T.
  quad = (c * diff[..., 0] ** 2 - 2 * b * diff[..., 0] * diff[..., 1] + a * diff[..., 1] ** 2) / det
  return 0.5 * (quad + jnp.log(det)) + math.log(2 * math.pi)


def squared_error(mean, target):
  """Per-sample MSE averaged over the 2 coordinates (cm^2), as the reference's MSELoss. (...,)"""
  return jnp.mean(jnp.square(mean - target), axis=-1)
