"""The constant-velocity multi-observation Kalman filter against an independent numpy implementation."""
import numpy as np
import pytest
from scipy.linalg import block_diag

from flexloc_jax.eval import kalman


def numpy_kalman(obs_mean, obs_cov, obs_mask, dt, std_acc, p0_pos, p0_vel):
  """Textbook filter in float64: all of a frame's observations in ONE stacked update (block-diagonal R),
  Q = G G^T std_acc^2 with the white-acceleration input G, plain (I - KH) P covariance update."""
  x = np.zeros(4)
  p = np.diag([p0_pos, p0_pos, p0_vel, p0_vel]).astype(np.float64)
  h = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
  means, covs = [], []
  for t in range(len(dt)):
    if t > 0:
      d = dt[t]
      f = np.array([[1, 0, d, 0], [0, 1, 0, d], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
      g = np.array([[d * d / 2, 0], [0, d * d / 2], [d, 0], [0, d]])
      x = f @ x
      p = f @ p @ f.T + g @ g.T * std_acc ** 2
    idx = np.nonzero(obs_mask[t])[0]
    if len(idx):
      z = np.concatenate([obs_mean[t, k] for k in idx])
      hs = np.concatenate([h] * len(idx))
      r = block_diag(*[obs_cov[t, k] for k in idx])
      s = hs @ p @ hs.T + r
      gain = p @ hs.T @ np.linalg.inv(s)
      x = x + gain @ (z - hs @ x)
      p = (np.eye(4) - gain @ hs) @ p
    means.append(x[:2].copy())
    covs.append(p[:2, :2].copy())
  return np.array(means), np.array(covs)


def _random_observations(rng, t, k, mask_rate=0.3):
  truth = np.cumsum(rng.normal(0, 3, (t, 2)), 0) + rng.normal(0, 50, 2)
  a = rng.normal(0, 1, (t, k, 2, 2))
  cov = a @ np.swapaxes(a, -1, -2) * rng.uniform(5, 60) + 4 * np.eye(2)
  mean = truth[:, None] + rng.normal(0, 8, (t, k, 2))
  mask = rng.uniform(size=(t, k)) > mask_rate
  mask[5] = False  # A frame with no observation: predicted only.
  dt = rng.uniform(0.05, 0.1, t)
  dt[9] = 0.4      # A gap in the sequence.
  return mean, cov, mask, dt


@pytest.mark.parametrize("k", [1, 4])
def test_filter_sequence_matches_numpy(k):
  rng = np.random.default_rng(k)
  mean, cov, mask, dt = _random_observations(rng, 40, k)
  std_acc = 150.0
  got_m, got_c = kalman.filter_sequence(mean, cov, mask, dt, std_acc, init_pos_var=1e4, init_vel_var=1e3)
  want_m, want_c = numpy_kalman(mean, cov, mask, dt, std_acc, 1e4, 1e3)
  np.testing.assert_allclose(np.asarray(got_m), want_m, rtol=1e-4, atol=2e-3)
  np.testing.assert_allclose(np.asarray(got_c), want_c, rtol=1e-3, atol=1e-3)


def test_default_diffuse_start_adopts_the_first_observation():
  rng = np.random.default_rng(3)
  mean, cov, mask, dt = _random_observations(rng, 12, 1, mask_rate=0.0)
  mask[5] = True
  got_m, got_c = kalman.filter_sequence(mean, cov, mask, dt)
  want_m, want_c = numpy_kalman(mean, cov, mask, dt, kalman.DEFAULT_STD_ACC_CM_S2, kalman.INIT_POS_VAR_CM2,
                                kalman.INIT_VEL_VAR_CM2_S2)
  np.testing.assert_allclose(np.asarray(got_m), want_m, rtol=1e-4, atol=1e-2)
  np.testing.assert_allclose(np.asarray(got_m)[0], mean[0, 0], atol=0.05)
  np.testing.assert_allclose(np.asarray(got_c)[0], cov[0, 0], rtol=1e-3, atol=1e-2)


def test_filter_by_view_groups_orders_and_restores_rows():
  rng = np.random.default_rng(7)
  views = []
  for length in (17, 11):  # Different lengths: the shorter view is padded.
    mean, cov, mask, dt = _random_observations(rng, length, 2)
    ts = 1_683_000_000_000 + np.concatenate([[0], np.cumsum(np.round(dt[1:] * 1000))]).astype(np.int64)
    views.append((mean, cov, mask, ts))
  rows = [(v, f) for v, (m, _, _, _) in enumerate(views) for f in range(len(m))]
  perm = rng.permutation(len(rows))  # Shuffled rows of both views.
  view = np.array([rows[i][0] for i in perm])
  frame = np.array([rows[i][1] + 100 * rows[i][0] for i in perm])
  pick = lambda j: np.stack([views[rows[i][0]][j][rows[i][1]] for i in perm])
  got_m, got_c = kalman.filter_by_view(pick(0), pick(1), pick(2), view, frame, pick(3), std_acc=200.0)
  for v, (mean, cov, mask, ts) in enumerate(views):
    dt = np.concatenate([[0.0], np.diff(ts) / 1000.0])
    want_m, want_c = numpy_kalman(mean, cov, mask, dt, 200.0, kalman.INIT_POS_VAR_CM2, kalman.INIT_VEL_VAR_CM2_S2)
    sel = view == v
    order = np.argsort(frame[sel])
    np.testing.assert_allclose(got_m[sel][order], want_m, rtol=1e-4, atol=2e-2)
    np.testing.assert_allclose(got_c[sel][order], want_c, rtol=2e-3, atol=2e-2)


def test_transition_matches_white_acceleration_model():
  a, q = kalman.transition(0.2, 10.0)
  g = np.array([[0.02, 0], [0, 0.02], [0.2, 0], [0, 0.2]])
  np.testing.assert_allclose(np.asarray(q), g @ g.T * 100.0, rtol=1e-6, atol=1e-9)
  np.testing.assert_allclose(np.asarray(a) @ np.array([1.0, 2.0, 10.0, -5.0]), [3.0, 1.0, 10.0, -5.0], rtol=1e-6)
