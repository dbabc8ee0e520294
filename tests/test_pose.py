"""flexloc_jax.pose against scipy (independent) on random and edge-case rotations."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexloc_jax import pose


def _edge_rotations():
  mats = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
  for axis in "xyz":
    for deg in (90, 180, -90, 179.999, 0.001):
      mats.append(Rotation.from_euler(axis, deg, degrees=True).as_matrix())
  # Rotations by 180 degrees about diagonal axes make two diagonal entries tie.
  for ax in ([1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, -1, 0]):
    mats.append(Rotation.from_rotvec(np.pi * np.array(ax) / np.linalg.norm(ax)).as_matrix())
  return np.stack(mats)


@pytest.mark.parametrize("which", ["random", "edge"])
def test_quaternion_matches_scipy_including_sign_numpy(which):
  mats = Rotation.random(500, random_state=1).as_matrix() if which == "random" else _edge_rotations()
  ours = pose.matrix_to_quat(mats)
  ref = Rotation.from_matrix(mats).as_quat()  # scalar last, scipy's own sign
  np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_quaternion_matches_scipy_in_jax_float32():
  mats = np.concatenate([Rotation.random(500, random_state=1).as_matrix(), _edge_rotations()])
  ours = np.asarray(jax.jit(pose.matrix_to_quat)(jnp.asarray(mats, jnp.float32)))
  ref = Rotation.from_matrix(mats).as_quat()
  # float32 may pick the other branch only where two branch criteria tie within float32 precision;
  # then it returns -q (the same rotation). Everywhere else the sign matches scipy.
  r = mats
  crit = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2], np.trace(r, axis1=1, axis2=2)], -1)
  top2 = np.sort(crit, -1)[:, -2:]
  tie = (top2[:, 1] - top2[:, 0]) < 1e-6
  np.testing.assert_allclose(ours[~tie], ref[~tie], atol=2e-6)
  np.testing.assert_allclose(np.abs(np.sum(ours[tie] * ref[tie], -1)), 1.0, atol=1e-6)


def test_pose7_layout_and_batching():
  rots = Rotation.random(6, random_state=2).as_matrix().reshape(2, 3, 3, 3).astype(np.float32)
  pos = np.random.default_rng(0).normal(size=(2, 3, 3)).astype(np.float32)
  p = np.asarray(pose.pose7(rots, pos))
  assert p.shape == (2, 3, 7)
  np.testing.assert_allclose(p[..., :4], Rotation.from_matrix(rots.reshape(-1, 3, 3)).as_quat().reshape(2, 3, 4),
                             atol=2e-6)
  np.testing.assert_array_equal(p[..., 4:], pos)


def test_global_local_roundtrip_matches_definition():
  rng = np.random.default_rng(3)
  r = Rotation.random(1, random_state=3).as_matrix()[0]
  t = rng.normal(size=3)
  pts = rng.normal(size=(10, 3))
  local = np.asarray(pose.global_to_local(pts, r, t))
  np.testing.assert_allclose(local, (r @ (pts - t).T).T, atol=1e-5)  # p_local = R (p - T)
  np.testing.assert_allclose(np.asarray(pose.local_to_global(local, r, t)), pts, atol=1e-5)


@pytest.mark.parametrize("bad,match", [
    (np.eye(3) * 1.1, "not orthonormal"),
    (np.diag([1.0, 1.0, -1.0]), "determinant"),
    (np.full((3, 3), np.nan), "NaN"),
    (np.eye(4), "shape"),
])
def test_check_rotation_rejects_non_rotations(bad, match):
  with pytest.raises(pose.PoseError, match=match):
    pose.check_rotation(bad, name="node_1 rotation")


def test_check_rotation_accepts_rotations():
  pose.check_rotation(Rotation.random(20, random_state=4).as_matrix())
