"""The online (causal) constant-velocity Kalman filter: eval/kalman.py's filter, one frame at a time.

  kf = OnlineKalman()
  mean, cov = kf.update(obs_mean, obs_cov, obs_mask, timestamp_ms)   # each frame as it arrives
  kf.reset()                                                          # the nodes moved: a new sequence

Each update predicts from the previous frame's time and applies the frame's observations (`kalman.step`), so
an estimate depends only on the frames so far; bin/evaluate's `--smooth` runs the same step in a scan over a
whole view, and the two agree frame by frame. A frame whose model had no input at all is predicted only
(`has_input` masks its observations): the model's output without inputs carries no information.
"""
from __future__ import annotations

import functools

import jax
import numpy as np

from flexloc_jax.eval import kalman


@functools.partial(jax.jit, static_argnames=("std_acc",))
def _step(state, obs_mean, obs_cov, obs_mask, dt, std_acc):
  return kalman.step(state, obs_mean, obs_cov, obs_mask, dt, std_acc)


class OnlineKalman:
  """eval/kalman.py's filter over frames given one at a time (module docstring). `std_acc` in cm/s^2."""

  def __init__(self, std_acc: float = kalman.DEFAULT_STD_ACC_CM_S2):
    self.std_acc = float(std_acc)
    self.reset()

  def reset(self) -> None:
    """Starts a new sequence from the diffuse prior (the next frame is not predicted, only observed)."""
    self.state = kalman.initial_state()
    self.last_ms = None

  def update(self, obs_mean, obs_cov, obs_mask, timestamp_ms: int) -> tuple[np.ndarray, np.ndarray]:
    """One frame's observations, obs_mean (K, 2) cm, obs_cov (K, 2, 2), obs_mask (K,), at `timestamp_ms` ->
    the filtered mean (2,) and covariance (2, 2), float32 numpy."""
    dt = 0.0 if self.last_ms is None else (int(timestamp_ms) - self.last_ms) / 1000.0
    if dt < 0:
      raise ValueError(f"timestamp {int(timestamp_ms)} ms is before the previous frame's {self.last_ms} ms; "
                       "frames must come in time order (reset() starts a new sequence)")
    self.last_ms = int(timestamp_ms)
    self.state, (mean, cov) = _step(self.state, np.asarray(obs_mean, np.float32), np.asarray(obs_cov, np.float32),
                                    np.asarray(obs_mask, bool), np.float32(dt), self.std_acc)
    return np.asarray(mean), np.asarray(cov)
