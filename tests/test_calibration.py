"""Late fusion's observer weights (flexloc_jax/eval/calibration.py), on synthetic observers with known noise."""
import json
import os

import numpy as np
import pytest

from flexloc_jax.eval import calibration, metrics

MODALITIES = ("camera", "radar")


def _observers(seed=0, views=4, frames=60, nodes=3, stds=(8.0, 40.0), stated_std=20.0):
  """Per frame, each node's camera and radar see the car with Gaussian error of std `stds` (cm, per axis), but
  every observer states the same covariance (stated_std^2 I): the weights must come from the val errors."""
  rng = np.random.default_rng(seed)
  f = views * frames
  t = np.arange(frames) * 0.066
  target = np.concatenate([np.stack([100 * np.cos(t / 3 + v), 100 * np.sin(t / 3 + v)], -1) for v in range(views)])
  k = nodes * len(MODALITIES)
  std = np.tile(np.asarray(stds), nodes)                               # (K,), node-major
  mean = target[:, None, :] + rng.normal(size=(f, k, 2)) * std[None, :, None]
  cov = np.tile(np.eye(2) * stated_std ** 2, (f, k, 1, 1))
  avail = rng.random((f, k)) > 0.2
  avail[:5] = False                                                    # frames without any observer
  frames_doc = {"target": target, "view": np.repeat(np.arange(views), frames),
                "frame": np.tile(np.arange(frames), views), "timestamp": np.tile(np.arange(frames) * 66, views)}
  return frames_doc, {"obs_mean": mean, "obs_cov": cov, "obs_mask": avail}


def test_weights_follow_each_modalitys_validation_error_and_calibrate_the_product():
  frames, out = _observers()
  doc = calibration.fit(frames, out, MODALITIES)
  w = doc["observer_cov_scale"]
  # The ideal covariance factor ratio is the error-variance ratio, (40 / 8)^2 = 25; the grid has powers of 2.
  assert 16 <= w["radar"] / w["camera"] <= 32
  assert doc["val_frames"] == len(frames["target"]) - 5
  # Independently: the per-frame product, one frame at a time in numpy, with the fitted factors.
  cal = calibration.loaded(doc, MODALITIES, step=7)
  applied = calibration.apply({**out, "mean": None, "cov": None}, cal, num_nodes=3)
  factors = np.tile([w[m] for m in MODALITIES], 3)
  rows = np.nonzero(np.any(out["obs_mask"], 1))[0]
  for i in rows[:20]:
    a = out["obs_mask"][i]
    prec = [np.linalg.inv(out["obs_cov"][i, k] * factors[k]) for k in np.nonzero(a)[0]]
    cov = np.linalg.inv(sum(prec))
    mean = cov @ sum(p @ out["obs_mean"][i, k] for p, k in zip(prec, np.nonzero(a)[0]))
    np.testing.assert_allclose(np.asarray(applied["mean"][i]), mean, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(applied["cov"][i]), cov, rtol=1e-4)
  np.testing.assert_allclose(np.asarray(applied["obs_cov"]),
                             out["obs_cov"] * factors[None, :, None, None] * doc["kalman_obs_cov_scale"], rtol=1e-5)
  # The product is calibrated on the frames fitted (2-D Gaussian errors: 1-sigma ellipse holds 68%) ...
  m = metrics.frame_metrics(np.asarray(applied["mean"])[rows], np.asarray(applied["cov"])[rows],
                            frames["target"][rows])
  assert 0.6 < np.mean(m["maha2"] <= metrics.COVERAGE_CHI2[0]) < 0.76
  # ... and better than the unweighted one, which over-trusts the radar.
  after, before = doc["val"]["after"], doc["val"]["before"]
  assert after["frame"]["mean_cm"] < 0.8 * before["frame"]["mean_cm"]
  assert after["frame"]["mean_cm"] == pytest.approx(float(np.mean(m["error"])), rel=1e-5)
  # The filter's factor is the one of its grid with the lowest val NLL, and it calibrates the filter.
  assert doc["kalman_obs_cov_scale"] in calibration.FILTER_GRID
  assert after["kalman"]["nll"] < before["kalman"]["nll"]
  assert 0.5 < after["kalman"]["coverage_1sigma"] < 0.85


def test_calibration_file_is_for_one_checkpoint_and_a_bad_one_is_named(tmp_path):
  frames, out = _observers(views=2, frames=30)
  doc = calibration.fit(frames, out, MODALITIES)
  workdir = str(tmp_path)
  assert calibration.read(workdir, 5, MODALITIES) is None              # none yet: unweighted
  path = calibration.write(workdir, doc, step=5)
  cal = calibration.read(workdir, 5, MODALITIES)
  assert cal == calibration.loaded(doc, MODALITIES, 5)
  assert calibration.read(workdir, 6, MODALITIES) is None              # fitted for another checkpoint
  assert not [n for n in os.listdir(workdir) if n != calibration.FILENAME]  # no temporary file left
  with pytest.raises(ValueError, match="modalities"):
    calibration.read(workdir, 5, ("camera", "depth"))
  bad = json.loads(open(path).read())
  bad["observer_cov_scale"]["radar"] = -1.0
  open(path, "w").write(json.dumps(bad))
  with pytest.raises(ValueError, match=f"{path}: not a calibration file"):
    calibration.read(workdir, 5, MODALITIES)
  open(path, "w").write("{")
  with pytest.raises(ValueError, match="not a calibration file"):
    calibration.read(workdir, 5, MODALITIES)


def test_no_observer_at_all_is_refused():
  frames, out = _observers(views=1, frames=10)
  out["obs_mask"][:] = False
  with pytest.raises(ValueError, match="no val frame has an available observer"):
    calibration.fit(frames, out, MODALITIES)
