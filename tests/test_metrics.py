"""R^2 and the constant baseline of eval/metrics.py against direct numpy formulas."""
import numpy as np
import pytest

from flexloc_jax.eval import metrics


def test_r_squared_matches_the_coefficient_of_determination_summed_over_both_coordinates():
  rng = np.random.default_rng(0)
  truth = rng.normal(0, 80, (200, 2))
  pred = truth * 0.7 + rng.normal(0, 20, (200, 2))
  m = metrics.frame_metrics(pred, np.broadcast_to(np.eye(2) * 100, (200, 2, 2)), truth)
  sse = sum(np.sum((truth[:, k] - pred[:, k]) ** 2) for k in range(2))
  sst = sum(np.sum((truth[:, k] - truth[:, k].mean()) ** 2) for k in range(2))
  assert metrics.error_stats(m)["r2"] == pytest.approx(1 - sse / sst, rel=1e-12)


def test_a_constant_at_the_truth_mean_has_r2_zero_and_a_perfect_prediction_one():
  rng = np.random.default_rng(1)
  truth = rng.normal(0, 50, (100, 2))
  cov = np.broadcast_to(np.eye(2), (100, 2, 2))
  const = np.broadcast_to(truth.mean(0), truth.shape)
  assert metrics.error_stats(metrics.frame_metrics(const, cov, truth))["r2"] == pytest.approx(0.0, abs=1e-12)
  assert metrics.error_stats(metrics.frame_metrics(truth, cov, truth))["r2"] == pytest.approx(1.0)
  assert metrics.r_squared(np.zeros(1), truth[:1]) is None


def test_constant_prediction_is_the_train_mean_and_covariance_ignoring_missing_truth():
  rng = np.random.default_rng(2)
  train = rng.normal([10, -20], [30, 60], (500, 2))
  with_nan = np.concatenate([train, np.full((3, 2), np.nan)])
  mean, cov = metrics.constant_prediction(with_nan, 7)
  assert mean.shape == (7, 2) and cov.shape == (7, 2, 2)
  np.testing.assert_allclose(mean[3], train.mean(0), rtol=1e-12)
  centred = train - train.mean(0)
  np.testing.assert_allclose(cov[0], centred.T @ centred / (len(train) - 1) + np.eye(2), rtol=1e-12)
  with pytest.raises(ValueError, match="constant baseline"):
    metrics.constant_prediction(np.full((4, 2), np.nan), 2)


def test_observer_errors_match_a_loop_over_frames_nodes_and_modalities():
  rng = np.random.default_rng(0)
  f, n, mods = 40, 3, ("camera", "depth", "radar", "audio")
  k = n * len(mods)
  obs = rng.normal(0, 50, (f, k, 2))
  mask = rng.random((f, k)) < 0.6
  mask[:, 1 * len(mods) + 2] = False  # node 1 never has radar
  target = rng.normal(0, 50, (f, 2))
  got = metrics.observer_errors(obs, mask, target, mods)
  for j, m in enumerate(mods):
    pooled = []
    for node in range(n):
      errs = [float(np.hypot(*(obs[t, node * len(mods) + j] - target[t]))) for t in range(f)
              if mask[t, node * len(mods) + j]]  # K is node-major
      pooled += errs
      assert got[m]["frames"][node] == len(errs)
      if errs:
        assert got[m]["nodes"][node] == pytest.approx(np.mean(errs))
      else:
        assert got[m]["nodes"][node] is None
    assert got[m]["mean_cm"] == pytest.approx(np.mean(pooled))
  assert got["radar"]["nodes"][1] is None and got["radar"]["frames"][1] == 0
  # One observer (the early-fusion family's per-frame Gaussian): nothing to split.
  assert metrics.observer_errors(obs[:, :1], mask[:, :1], target, mods) is None
  with pytest.raises(ValueError, match="not nodes x 4 modalities"):
    metrics.observer_errors(obs[:, :5], mask[:, :5], target, mods)
