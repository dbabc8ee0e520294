"""Constant-velocity Kalman filter on the ground plane, with several observations per frame, in `jax.lax.scan`.

State [x, z, vx, vz] (cm, cm/s). Each frame t brings K Gaussian observations of the position (mean (K, 2),
covariance (K, 2, 2), availability (K,)); H selects the position. One step is

  predict over dt_t seconds:  x <- A x,  P <- A P A^T + Q      (dt_0 = 0: the first frame is not predicted)
  update with every available observation k, one after the other (Joseph form);

and the *filtered* (updated) position is the frame's estimate: a causal filter, no lookahead, no backward
smoothing. Sequential updates with independent observations equal the reference's stacked update
(`TorchMultiObsKalmanFilter`: stacked H, block-diagonal R) exactly, and masking an observation is skipping
it. Q is the white-acceleration (piecewise-constant) matrix, per axis std_acc^2 [[dt^4/4, dt^3/2],
[dt^3/2, dt^2]]. The reference runs with dt = 1 frame and std_acc = 1 (cm/frame^2), which on GDTM's 66 ms
frame grid is 1 / 0.066^2 = 230 cm/s^2, our default; we use the real timestamps, so a gap in a view's
frames widens the prediction instead of being ignored.

Differences from the reference (docs/DATA.md, "Reference evaluation scripts"), on purpose: the filter restarts at every view
(the reference runs one filter across the concatenated test sequence); the start is diffuse (x0 = 0 with
`init_pos_var` / `init_vel_var`, so the first estimate is the first observation; the reference uses P0 = I or
100 I, which pulls the first frames towards the origin); the filtered estimate is scored (batch_test.py
scores the one-step-ahead prediction against the current frame's truth); Joseph-form covariance updates
instead of (I - KH) P + 1e-5 I.

Shape letters: V views, T frames, K observations per frame.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_STD_ACC_CM_S2 = 1.0 / 0.066 ** 2  # The reference's 1 cm/frame^2 at 66 ms frames (230 cm/s^2).
INIT_POS_VAR_CM2 = 1e6                     # Diffuse start: 10 m position std ...
INIT_VEL_VAR_CM2_S2 = 1e4                  # ... and 1 m/s velocity std (the car drives well below 1 m/s).
H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]], np.float32)  # Position of the state.


def transition(dt, std_acc):
  """A (4, 4) and Q (4, 4) of the constant-velocity model over `dt` seconds (scalar, traceable)."""
  dt = jnp.asarray(dt, jnp.float32)
  eye2 = jnp.eye(2, dtype=jnp.float32)
  zero2 = jnp.zeros((2, 2), jnp.float32)
  a = jnp.block([[eye2, dt * eye2], [zero2, eye2]])
  q = jnp.square(jnp.asarray(std_acc, jnp.float32)) * jnp.array(
      [[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]], jnp.float32)
  return a, jnp.kron(q, eye2)  # kron(q, I2): state order x, z, vx, vz.


def _update(x, p, mean, cov, available):
  """One position observation N(mean (2,), cov (2, 2)) applied to state x (4,), P (4, 4), if `available`."""
  h = jnp.asarray(H)
  innovation = mean - x[:2]
  s = p[:2, :2] + cov                                       # H P H^T + R
  gain = jnp.linalg.solve(s, p[:2, :]).T                    # P H^T S^-1 (S symmetric), (4, 2)
  i_kh = jnp.eye(4, dtype=p.dtype) - gain @ h
  x_new = x + gain @ innovation
  p_new = i_kh @ p @ i_kh.T + gain @ cov @ gain.T           # Joseph form: stays symmetric PSD
  p_new = 0.5 * (p_new + p_new.T)
  return jnp.where(available, x_new, x), jnp.where(available, p_new, p)


def initial_state(init_pos_var=INIT_POS_VAR_CM2, init_vel_var=INIT_VEL_VAR_CM2_S2):
  """The diffuse start (x0 (4,), P0 (4, 4)): x0 = 0, so the first estimate is the first observation."""
  x0 = jnp.zeros(4, jnp.float32)
  p0 = jnp.diag(jnp.array([init_pos_var, init_pos_var, init_vel_var, init_vel_var], jnp.float32))
  return x0, p0


def step(state, obs_mean, obs_cov, obs_mask, dt, std_acc=DEFAULT_STD_ACC_CM_S2):
  """One frame of the filter (traceable): predict `state` = (x (4,), P (4, 4)) over `dt` seconds (0 at a
  sequence's first frame: A = I, Q = 0), then update it with every available observation, obs_mean (K, 2),
  obs_cov (K, 2, 2), obs_mask (K,). Returns (the new state, (filtered mean (2,), covariance (2, 2))). This is
  `filter_sequence`'s scan body, and the online filter of flexloc_jax.deploy calls it one frame at a time."""
  x, p = state
  a, q = transition(dt, std_acc)
  x, p = a @ x, a @ p @ a.T + q

  def observe(carry, obs):
    return _update(*carry, *obs), None

  (x, p), _ = jax.lax.scan(observe, (x, p), (obs_mean, obs_cov, obs_mask))
  return (x, p), (x[:2], p[:2, :2])


def filter_sequence(obs_mean, obs_cov, obs_mask, dt, std_acc=DEFAULT_STD_ACC_CM_S2,
                    init_pos_var=INIT_POS_VAR_CM2, init_vel_var=INIT_VEL_VAR_CM2_S2):
  """Filters one sequence; returns the filtered position mean (T, 2) and covariance (T, 2, 2).

  obs_mean (T, K, 2) cm, obs_cov (T, K, 2, 2) cm^2, obs_mask (T, K) bool, dt (T,) seconds since the
  previous frame (dt[0] is ignored: the first frame is not predicted). A frame without any available
  observation is predicted only.
  """
  dt = jnp.asarray(dt, jnp.float32).at[0].set(0.0)  # A = I, Q = 0: no prediction before the first frame.

  def scan_step(carry, frame):
    return step(carry, *frame, std_acc)

  frames = (jnp.asarray(obs_mean, jnp.float32), jnp.asarray(obs_cov, jnp.float32), jnp.asarray(obs_mask, bool), dt)
  _, (mean, cov) = jax.lax.scan(scan_step, initial_state(init_pos_var, init_vel_var), frames)
  return mean, cov


@jax.jit
def _filter_views(obs_mean, obs_cov, obs_mask, dt, std_acc):
  """filter_sequence over V padded sequences at once: (V, T, ...) -> (V, T, 2), (V, T, 2, 2)."""
  return jax.vmap(lambda m, c, k, d: filter_sequence(m, c, k, d, std_acc))(obs_mean, obs_cov, obs_mask, dt)


def filter_by_view(obs_mean, obs_cov, obs_mask, view, frame, timestamp_ms, std_acc=DEFAULT_STD_ACC_CM_S2):
  """Host helper: one filter per view, in frame order, over the rows of a whole split.

  obs_mean (F, K, 2), obs_cov (F, K, 2, 2), obs_mask (F, K) bool, view (F,), frame (F,), timestamp_ms (F,).
  The views are padded to one length (padding rows have no observation and are discarded) and filtered
  together in one jitted `vmap` of the scan. Returns (mean (F, 2), cov (F, 2, 2)) in the input row order.
  """
  obs_mean = np.asarray(obs_mean, np.float32)
  obs_cov = np.asarray(obs_cov, np.float32)
  obs_mask = np.asarray(obs_mask, bool)
  view, frame = np.asarray(view), np.asarray(frame)
  timestamp_ms = np.asarray(timestamp_ms, np.int64)
  views = np.unique(view)
  rows = [np.nonzero(view == v)[0] for v in views]
  rows = [r[np.argsort(frame[r], kind="stable")] for r in rows]
  length = max(len(r) for r in rows)
  k = obs_mean.shape[1]
  pm = np.zeros((len(views), length, k, 2), np.float32)
  pc = np.tile(np.eye(2, dtype=np.float32), (len(views), length, k, 1, 1))
  pk = np.zeros((len(views), length, k), bool)
  pdt = np.zeros((len(views), length), np.float32)
  for i, r in enumerate(rows):
    n = len(r)
    pm[i, :n], pc[i, :n], pk[i, :n] = obs_mean[r], obs_cov[r], obs_mask[r]
    pdt[i, 1:n] = np.diff(timestamp_ms[r]) / 1000.0
  mean, cov = jax.device_get(_filter_views(pm, pc, pk, pdt, jnp.float32(std_acc)))
  out_mean = np.zeros((len(view), 2), np.float32)
  out_cov = np.zeros((len(view), 2, 2), np.float32)
  for i, r in enumerate(rows):
    out_mean[r], out_cov[r] = mean[i, :len(r)], cov[i, :len(r)]
  return out_mean, out_cov
