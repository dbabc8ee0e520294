"""Node pose: rotation matrix -> quaternion, the 7-value pose vector, and global <-> local transforms.

Conventions (docs/DATA.md, "Poses and frames"): a node's stored `rotation` R is global->local, so a global point p
is seen by the node at `p_local = R (p - T)`, with T the node position. The pose vector is
`pose7 = [qx, qy, qz, qw, px, py, pz]`: the scalar-last quaternion of R itself, with the sign that scipy's
`Rotation.from_matrix(R).as_quat()` gives (the reference feeds exactly that to its networks), and the
position in metres.

All functions work on jnp arrays (and so inside `jit`) and broadcast over leading axes (..., 3, 3).
`check_rotation` is a host-side guard for concrete inputs; it raises on a matrix that is not a rotation.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

ORTHONORMAL_TOL = 1e-3


class PoseError(ValueError):
  """A rotation matrix that is not orthonormal, or a pose of the wrong shape."""


def check_rotation(rotation, *, tol: float = ORTHONORMAL_TOL, name: str = "rotation") -> None:
  """Raises `PoseError` unless every (..., 3, 3) matrix is a proper rotation within `tol`.

  Checks finiteness, `R R^T = I` (max abs deviation) and `det R = +1`. Only for concrete arrays.
  """
  r = np.asarray(rotation, dtype=np.float64)
  if r.shape[-2:] != (3, 3):
    raise PoseError(f"{name}: expected shape (..., 3, 3), got {r.shape}")
  if not np.all(np.isfinite(r)):
    raise PoseError(f"{name}: contains NaN or inf")
  dev = np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3)).max(initial=0.0)
  if dev > tol:
    raise PoseError(f"{name}: not orthonormal (max |R R^T - I| = {dev:.3g} > {tol:g})")
  det = np.linalg.det(r)
  if np.any(np.abs(det - 1.0) > tol):
    raise PoseError(f"{name}: determinant {det.min():.3g} is not +1 (a reflection, not a rotation)")


def matrix_to_quat(rotation: jax.Array) -> jax.Array:
  """Scalar-last unit quaternion (..., 4) of rotation matrices (..., 3, 3), signed as scipy does.

  This is the branch rule of scipy's `Rotation.from_matrix` (Markley's method): choose the largest of
  (R00, R11, R22, trace) and build the quaternion from the column that is best conditioned for it, then
  normalise. scipy does not canonicalise the sign (w may be negative), and neither do we.

  A numpy input is computed in numpy float64 (the data pipeline's path), which reproduces scipy's sign
  exactly. A jax input (e.g. under jit) is computed in its own dtype; where two branch criteria tie within
  float32 precision (e.g. a 90-degree rotation about one axis, R00 = trace = 1), float32 may take the other
  branch and return -q, the same rotation.
  """
  xp = np if isinstance(rotation, np.ndarray) else jnp
  r = np.asarray(rotation, np.float64) if xp is np else jnp.asarray(rotation)
  r00, r11, r22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
  trace = r00 + r11 + r22
  decision = xp.stack([r00, r11, r22, trace], axis=-1)
  choice = xp.argmax(decision, axis=-1)  # First maximum on ties, like numpy.

  def at(i, j):
    return r[..., i, j]

  # Candidate quaternions, one per branch; each is (..., 4) in (x, y, z, w) order.
  q0 = xp.stack([1 - trace + 2 * r00, at(1, 0) + at(0, 1), at(2, 0) + at(0, 2), at(2, 1) - at(1, 2)], -1)
  q1 = xp.stack([at(0, 1) + at(1, 0), 1 - trace + 2 * r11, at(2, 1) + at(1, 2), at(0, 2) - at(2, 0)], -1)
  q2 = xp.stack([at(0, 2) + at(2, 0), at(1, 2) + at(2, 1), 1 - trace + 2 * r22, at(1, 0) - at(0, 1)], -1)
  q3 = xp.stack([at(2, 1) - at(1, 2), at(0, 2) - at(2, 0), at(1, 0) - at(0, 1), 1 + trace], -1)
  candidates = xp.stack([q0, q1, q2, q3], axis=-2)  # (..., 4 branches, 4)
  q = xp.take_along_axis(candidates, choice[..., None, None], axis=-2)[..., 0, :]
  return q / xp.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_matrix(quat) -> np.ndarray:
  """Rotation matrices (..., 3, 3) of scalar-last quaternions (..., 4) [qx, qy, qz, qw], numpy float64.

  The inverse of `matrix_to_quat` (scipy's `Rotation.from_quat(q).as_matrix()`): q and -q give the same
  matrix. The quaternion must be of unit norm within `ORTHONORMAL_TOL` (`PoseError` otherwise); it is
  normalised before use.
  """
  q = np.asarray(quat, np.float64)
  if q.shape[-1:] != (4,):
    raise PoseError(f"quaternion: expected shape (..., 4) [qx, qy, qz, qw], got {q.shape}")
  if not np.all(np.isfinite(q)):
    raise PoseError("quaternion: contains NaN or inf")
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  if np.any(np.abs(norm - 1.0) > ORTHONORMAL_TOL):
    raise PoseError(f"quaternion: not of unit norm (|q| = {float(norm.reshape(-1)[0]):.4g}; expected 1 within "
                    f"{ORTHONORMAL_TOL:g})")
  x, y, z, w = np.moveaxis(q / norm, -1, 0)
  rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
  return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def pose7(rotation: jax.Array, position_m: jax.Array) -> jax.Array:
  """The 7-value pose `[qx, qy, qz, qw, px, py, pz]` from R (..., 3, 3) and the position in metres (..., 3).

  numpy in -> numpy float32 out (quaternion computed in float64); jax in -> jax out.
  """
  if isinstance(rotation, np.ndarray):
    position_m = np.asarray(position_m, np.float64)
    xp = np
  else:
    position_m = jnp.asarray(position_m)
    xp = jnp
  if position_m.shape[-1:] != (3,):
    raise PoseError(f"position: expected shape (..., 3), got {position_m.shape}")
  q = matrix_to_quat(rotation)
  out = xp.concatenate([q, position_m.astype(q.dtype)], axis=-1)
  return out.astype(np.float32) if xp is np else out


def global_to_local(points: jax.Array, rotation: jax.Array, position: jax.Array) -> jax.Array:
  """`p_local = R (p - T)` for points (..., 3), R (..., 3, 3) global->local, T (..., 3) in the points' unit."""
  return jnp.einsum("...ij,...j->...i", rotation, points - position)


def local_to_global(points: jax.Array, rotation: jax.Array, position: jax.Array) -> jax.Array:
  """Inverse of `global_to_local`: `p = R^T p_local + T`."""
  return jnp.einsum("...ji,...j->...i", rotation, points) + position
