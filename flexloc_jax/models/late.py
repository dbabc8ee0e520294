"""Late-fusion baseline with known poses (`configs/late.py`, `config.model.name` 'late'), after GDTM's `KFDETR`.

Every (node, modality) is one observer. Its input goes through the modality's backbone and adapter (the
same modules as the early-fusion model, shared across nodes, so pretrained backbones and ImageNet weights
load unchanged) and a small head of its modality that predicts a 3-D Gaussian of the car in the node's
local frame (cm):

  local target      p_local = R (p - T)        R global->local (batch `node_rot`), T node position (cm)
  to global         mu_g = R^T mu + T,  S_g = R^T S R,  then reduced to the ground plane (x, z)
  per frame         product of the available observers' (x, z) Gaussians   (`global_gaussian`)
  over time         a multi-observation constant-velocity Kalman filter  (flexloc_jax.eval.kalman; bin/evaluate)

The networks see no pose: the pose enters only through the known transform (docs/ARCHITECTURE.md, "Late fusion").

Target choice: 3-D, as GDTM's KFDETR does. The batch carries the car's ground-plane (x, z); its height is
the constant `CAR_HEIGHT_CM` (the simulator's car centre, `sim_scene.CAR_CENTRE_HEIGHT` = 0.06 m; GDTM's
mocap marker sits at a similar few cm). The node-local axes are +z forward (optical axis), +y up, +x left;
nodes are pitched down, so the local y and z of a car on the floor both vary, and the 3-D Gaussian keeps
the pitch exact when mapped back. The local means are bounded by `config.model.late_mean_scale_cm`.

Loss (training): per observer, the 3-D local Gaussian NLL + mse_weight * MSE (mean over the 3 local
coordinates), averaged over the available observers (`modality_mask`, after modality dropout) of the
counted samples. The logged `dist_cm` is the per-frame fused (x, z) distance.

Shape letters: B samples, N nodes, M modalities, K = N * M observers.
"""
from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.models.encoders import encode_features, skip_if_absent
from flexloc_jax.models.flexloc import check_inputs
from flexloc_jax.models.spec import ModelSpec
from flexloc_jax.nn.heads import Adapter, cov_logit_offset, cov_scale
from flexloc_jax.nn.layers import Linear, gelu

CAR_HEIGHT_CM = 6.0          # Car (mocap) height above the floor; the batch has only its (x, z).
NO_OBSERVATION_VAR_CM2 = 1e6  # A frame with no available observer: mean (0, 0), 10 m std (uninformative).
XZ = (0, 2)                   # Ground-plane components of a 3-D position.


def local_gaussian_from_logits(mean_logits, cov_logits, mean_scale, scale: float = 1.0):
  """mean = (sigmoid(m) - 0.5) * 2 * scale (3,); cov = L L^T + I, L lower-triangular (softplus diagonal), its
  entries in units of `scale` cm (heads.cov_scale; 1 the reference).

  mean_logits (..., 3), cov_logits (..., 6): 3 diagonal then (1,0), (2,0), (2,1) entries of L. The `+ I`
  is the early-fusion head's 1 cm^2 floor.
  """
  mean = (jax.nn.sigmoid(mean_logits) - 0.5) * 2.0 * jnp.asarray(mean_scale, mean_logits.dtype)
  diag = scale * jax.nn.softplus(cov_logits[..., :3])
  off = scale * cov_logits[..., 3:]
  zero = jnp.zeros_like(diag[..., 0])
  rows = [jnp.stack([diag[..., 0], zero, zero], -1),
          jnp.stack([off[..., 0], diag[..., 1], zero], -1),
          jnp.stack([off[..., 1], off[..., 2], diag[..., 2]], -1)]
  chol = jnp.stack(rows, -2)                                           # (..., 3, 3)
  return mean, chol @ jnp.swapaxes(chol, -1, -2) + jnp.eye(3, dtype=chol.dtype)


class LocalGaussianHead(nn.Module):
  """Adapter token (R, D) -> local 3-D Gaussian: mean (R, 3) cm within +-mean_scale, covariance (R, 3, 3).
  The logits are cast to float32 before the Gaussian is built: the outputs and the loss are float32 under
  every compute dtype."""
  hidden: int
  mean_scale: Sequence[float]
  cov_init_std_cm: float = 0.0  # as heads.GaussianHead: the starting standard deviations (0: no offset)

  @nn.compact
  def __call__(self, x):
    h = gelu(Linear(self.hidden, xavier=True, name="hidden")(x))
    cov_logits = Linear(6, name="cov")(h).astype(jnp.float32) + cov_logit_offset(self.cov_init_std_cm, 3, 3)
    mean_logits = Linear(3, name="mean")(h).astype(jnp.float32)
    return local_gaussian_from_logits(mean_logits, cov_logits, tuple(self.mean_scale),
                                      cov_scale(self.cov_init_std_cm))


class LateFusion(nn.Module):
  """Per-(node, modality) local Gaussians; same call signature as `flexloc.FlexLoc` (pose7 unused).

  Returns {'local_mean': (B, N, M, 3), 'local_cov': (B, N, M, 3, 3)} in each node's local frame (cm); the local
  means are bounded by `spec.late_mean_scale_cm`.
  """
  spec: ModelSpec

  @nn.compact
  def __call__(self, inputs, pose7, modality_mask, *, train: bool = False):
    s = self.spec
    check_inputs(s, inputs, pose7, modality_mask)
    b, n = modality_mask.shape[:2]
    means, covs = [], []
    for mi, modality in enumerate(s.modalities):
      avail = modality_mask[:, :, mi].reshape(b * n)                   # (B*N,)
      x = inputs[modality]
      x = x.reshape((b * n,) + x.shape[2:])

      def observe(mdl, x, avail, modality=modality):
        # The same backbone modules and names as the early model (masked inputs zeroed before any layer).
        feat = encode_features(mdl.spec, modality, x, avail, train=train)
        tok = Adapter(s.adapter_hidden, s.token_dim, name=f"{modality}_adapter")(feat)  # (B*N, D)
        return LocalGaussianHead(s.head_hidden, tuple(s.late_mean_scale_cm), s.cov_init_std_cm,
                                 name=f"{modality}_head")(tok)

      # The heads' outputs are float32 under every compute dtype (LocalGaussianHead).
      shapes = (jax.ShapeDtypeStruct((b * n, 3), jnp.float32), jax.ShapeDtypeStruct((b * n, 3, 3), jnp.float32))
      mean, cov = skip_if_absent(self, s, modality, jnp.any(avail), observe, shapes, x, avail)
      means.append(mean.reshape(b, n, 3))
      covs.append(cov.reshape(b, n, 3, 3))
    return {"local_mean": jnp.stack(means, 2), "local_cov": jnp.stack(covs, 2)}

  # The model interface the trainer and the evaluation use (as flexloc.FlexLoc's); no parameters involved.

  HEADLINE = "kalman"  # The late-fusion baseline's own number is its Kalman filter over time.
  # The evaluation fuses the observers, so their weights are fitted on the val views (eval/calibration.py).
  CALIBRATED_OBSERVERS = True
  FRAME_ESTIMATOR = "static product-of-Gaussians fusion of the (node, modality) observers, per frame"
  KALMAN_ESTIMATOR = "multi-observation constant-velocity Kalman filter over all available (node, modality) observers"

  def loss(self, outputs, batch, modality_mask, weight, mse_weight):
    return training_loss(outputs, batch, modality_mask, weight, mse_weight)

  def global_gaussian(self, outputs, batch, modality_mask):
    return global_gaussian(outputs, batch, modality_mask)

  def observations(self, outputs, batch, modality_mask):
    return observations(outputs, batch, modality_mask)


# ------------------------------------------------------------------------------------------ transforms


def local_target(target_xz, node_rot, node_pos):
  """The car in each node's frame, R (p - T): target (B, 2) cm, node_rot (B, N, 3, 3), node_pos (B, N, 3) cm
  -> (B, N, 3) cm, with the car at height CAR_HEIGHT_CM."""
  height = jnp.full(target_xz.shape[:-1] + (1,), CAR_HEIGHT_CM, target_xz.dtype)
  p = jnp.concatenate([target_xz[..., :1], height, target_xz[..., 1:]], -1)    # (B, 3)
  return jnp.einsum("bnij,bnj->bni", node_rot, p[:, None, :] - node_pos)


def to_global(local_mean, local_cov, node_rot, node_pos):
  """Local Gaussians (..., 3), (..., 3, 3) of nodes with R (..., 3, 3), T (..., 3) -> global (x, z) Gaussians
  (..., 2), (..., 2, 2): mean R^T mu + T and covariance R^T S R, keeping the x and z components."""
  mean = jnp.einsum("...ji,...j->...i", node_rot, local_mean) + node_pos
  cov = jnp.einsum("...ji,...jk,...kl->...il", node_rot, local_cov, node_rot)
  xz = jnp.asarray(XZ)
  return mean[..., xz], cov[..., xz[:, None], xz[None, :]]


def observations(outputs, batch, modality_mask):
  """Every observer's global (x, z) Gaussian: mean (B, K, 2), cov (B, K, 2, 2), available (B, K); K node-major."""
  rot = batch["node_rot"][:, :, None]                                  # (B, N, 1, 3, 3)
  pos = batch["node_pos"][:, :, None]                                  # (B, N, 1, 3)
  mean, cov = to_global(outputs["local_mean"], outputs["local_cov"], rot, pos)   # (B, N, M, 2), (B, N, M, 2, 2)
  b, n, m = modality_mask.shape
  return mean.reshape(b, n * m, 2), cov.reshape(b, n * m, 2, 2), modality_mask.reshape(b, n * m)


def fuse_static(mean, cov, available):
  """Product of the available Gaussians per row: mean (B, K, 2), cov (B, K, 2, 2), available (B, K) ->
  (B, 2), (B, 2, 2). A row without any is N(0, NO_OBSERVATION_VAR_CM2 I)."""
  eye = jnp.eye(2, dtype=cov.dtype)
  cov = jnp.where(available[..., None, None], cov, eye)               # masked slots: any SPD, weight 0
  precision = jnp.linalg.inv(cov) * available[..., None, None]         # (B, K, 2, 2)
  info = jnp.einsum("bkij,bkj->bi", precision, mean)                   # sum_k S_k^-1 mu_k
  total = jnp.sum(precision, axis=1)                                   # (B, 2, 2)
  any_obs = jnp.any(available, axis=1)
  total = jnp.where(any_obs[:, None, None], total, eye)
  fused_cov = jnp.linalg.inv(total)
  fused_cov = 0.5 * (fused_cov + jnp.swapaxes(fused_cov, -1, -2))
  fused_mean = jnp.einsum("bij,bj->bi", fused_cov, info)
  return (jnp.where(any_obs[:, None], fused_mean, 0.0),
          jnp.where(any_obs[:, None, None], fused_cov, NO_OBSERVATION_VAR_CM2 * eye))


# ------------------------------------------------------------------------------------------ fusion and loss


def global_gaussian(outputs, batch, modality_mask):
  """The per-frame global Gaussian: static product-of-Gaussians fusion of the available observers."""
  return fuse_static(*observations(outputs, batch, modality_mask))


def gaussian_nll_3d(mean, cov, target):
  """-log N(target; mean, cov) for 3-D Gaussians (..., 3), (..., 3, 3), including the log(2 pi) terms."""
  chol = jnp.linalg.cholesky(cov)
  z = jax.scipy.linalg.solve_triangular(chol, (target - mean)[..., None], lower=True)[..., 0]
  log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)
  return 0.5 * (jnp.sum(z * z, -1) + log_det) + 1.5 * math.log(2 * math.pi)


def training_loss(outputs, batch, modality_mask, weight, mse_weight):
  """Mean over available observers of counted rows of local NLL + mse_weight * MSE -> (loss, terms)."""
  observed = modality_mask & weight[:, None, None]                    # (B, N, M)
  target = local_target(batch["target"], batch["node_rot"], batch["node_pos"])[:, :, None]  # (B, N, 1, 3)
  mean = outputs["local_mean"]
  cov = jnp.where(observed[..., None, None], outputs["local_cov"], jnp.eye(3))  # no NaN from unused slots
  nll = gaussian_nll_3d(mean, cov, target)                             # (B, N, M)
  mse = jnp.mean(jnp.square(mean - target), -1)
  denom = jnp.maximum(jnp.sum(observed.astype(jnp.float32)), 1.0)
  avg = lambda x: jnp.sum(jnp.where(observed, x, 0.0)) / denom
  fused, _ = global_gaussian(jax.lax.stop_gradient(outputs), batch, modality_mask)
  dist = jnp.sqrt(jnp.sum(jnp.square(fused - batch["target"]), -1) + 1e-12)
  rows = jnp.maximum(jnp.sum(weight.astype(jnp.float32)), 1.0)
  return avg(nll + mse_weight * mse), {"nll": avg(nll), "mse": avg(mse),
                                       "dist_cm": jnp.sum(jnp.where(weight, dist, 0.0)) / rows,
                                       "observers": denom / rows}
