"""Synthetic GDTM car motions: following the track, or a random smooth path inside the track area.

Part of the simulator (`flexloc_jax.sim.simulate`). A motion is a `Trajectory` sampled at MOTION_RATE_HZ
(world metres on the x-z floor plane, seconds from the view start); `Trajectory.at(t)` interpolates it at
any times (camera/mocap ticks, radar frames, audio samples). Heading follows the velocity with the node
yaw convention of `sim_scene`: forward = (sin heading, cos heading) in (x, z).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from flexloc_jax.sim import scene as sim_scene

MOTION_RATE_HZ = 200.0
MOTIONS = ("track", "random")
TRACK_SPEED_MPS = (0.5, 1.2)      # Track following: speed varies smoothly in this range.
TRACK_WOBBLE_M = 0.09             # Lateral wobble around the lane centre (the lane is +-0.25 m).
RANDOM_AREA_HALF = (1.25, 1.55)   # Random paths keep the car centre inside this box (the mats are 1.5 x 1.8).
RANDOM_SPEED_MPS = (0.3, 1.1)
RANDOM_TURN_RATE = 2.5            # rad/s, the steering limit of the random paths.


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """Car motion sampled on a uniform time grid: times (M,), xz (M, 2), velocity (M, 2), heading (M,)."""
  times: np.ndarray
  xz: np.ndarray
  velocity: np.ndarray
  heading: np.ndarray  # unwrapped, so linear interpolation never jumps by 2 pi

  @property
  def speed(self) -> np.ndarray:
    return np.hypot(self.velocity[:, 0], self.velocity[:, 1])

  def at(self, t):
    """(xz (..., 2), velocity (..., 2), heading (...)) at times t (seconds), linearly interpolated."""
    t = np.asarray(t, np.float64)
    cols = [np.interp(t, self.times, c) for c in (self.xz[:, 0], self.xz[:, 1], self.velocity[:, 0],
                                                  self.velocity[:, 1], self.heading)]
    return np.stack(cols[:2], -1), np.stack(cols[2:4], -1), cols[4]

  def xyz(self, t) -> np.ndarray:
    """World positions (..., 3) of the car centre at times t."""
    xz, _, _ = self.at(t)
    return np.stack([xz[..., 0], np.full(xz.shape[:-1], sim_scene.CAR_CENTRE_HEIGHT), xz[..., 1]], -1)


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, periods_s=(2.0, 12.0), terms: int = 5) -> np.ndarray:
  """A smooth random signal in [-1, 1]: a sum of sinusoids with random periods and phases, normalised."""
  x = np.zeros_like(t)
  for _ in range(terms):
    period = rng.uniform(*periods_s)
    x += rng.uniform(0.5, 1.0) * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
  return x / max(float(np.max(np.abs(x))), 1e-9)


def _from_positions(times: np.ndarray, xz: np.ndarray) -> Trajectory:
  vel = np.gradient(xz, times, axis=0)
  heading = np.unwrap(np.arctan2(vel[:, 0], vel[:, 1]))
  return Trajectory(times, xz, vel, heading)


def lane_centre_polyline(step_m: float = 0.002):
  """Closed polyline (n, 2) of the lane centre line, in the direction of increasing atan2(z, x), and its
  cumulative arc length (n,): straight edges and quarter-circle corners of the rounded rectangle."""
  hx, hz, r = sim_scene.LANE_CENTRE
  cx, cz = hx - r, hz - r
  pieces = []
  # (start point, end point) of the four edges, each followed by the corner arc (centre, start angle).
  edges = [((hx, -cz), (hx, cz), (cx, cz), 0.0), ((cx, hz), (-cx, hz), (-cx, cz), 0.5 * np.pi),
           ((-hx, cz), (-hx, -cz), (-cx, -cz), np.pi), ((-cx, -hz), (cx, -hz), (cx, -cz), 1.5 * np.pi)]
  for p0, p1, c, a0 in edges:
    n = max(int(np.hypot(p1[0] - p0[0], p1[1] - p0[1]) / step_m), 1)
    f = np.arange(n) / n
    pieces.append(np.stack([p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1])], -1))
    n = max(int(0.5 * np.pi * r / step_m), 1)
    a = a0 + 0.5 * np.pi * np.arange(n) / n
    pieces.append(np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], -1))
  p = np.concatenate(pieces + [pieces[0][:1]])
  s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
  return p, s


def track_motion(rng: np.random.Generator, duration_s: float) -> Trajectory:
  """The car follows the lane (either direction) at 0.5-1.2 m/s with a smooth lateral wobble."""
  times = np.arange(0.0, duration_s + 1.0, 1.0 / MOTION_RATE_HZ)
  poly, s_poly = lane_centre_polyline()
  perimeter = s_poly[-1]
  lo, hi = TRACK_SPEED_MPS
  speed = lo + (hi - lo) * 0.5 * (1.0 + _smooth_noise(rng, times, (3.0, 15.0)))
  direction = 1.0 if rng.random() < 0.5 else -1.0
  s = np.mod(rng.uniform(0, perimeter) + direction * np.cumsum(speed) / MOTION_RATE_HZ, perimeter)
  x = np.interp(s, s_poly, poly[:, 0])
  z = np.interp(s, s_poly, poly[:, 1])
  # Outward normal of the centre line (it runs with increasing atan2(z, x)): the tangent turned by -90 deg.
  ds = 1e-3
  tx = np.interp(np.mod(s + ds, perimeter), s_poly, poly[:, 0]) - np.interp(np.mod(s - ds, perimeter), s_poly, poly[:, 0])
  tz = np.interp(np.mod(s + ds, perimeter), s_poly, poly[:, 1]) - np.interp(np.mod(s - ds, perimeter), s_poly, poly[:, 1])
  norm = np.maximum(np.hypot(tx, tz), 1e-12)
  nx, nz = tz / norm, -tx / norm
  wobble = TRACK_WOBBLE_M * _smooth_noise(rng, times, (1.0, 4.0))
  xz = np.stack([x + wobble * nx, z + wobble * nz], -1)
  return _from_positions(times, xz)


def random_motion(rng: np.random.Generator, duration_s: float) -> Trajectory:
  """A random smooth path: pursue random waypoints in the track area with a limited turn rate."""
  dt = 1.0 / MOTION_RATE_HZ
  times = np.arange(0.0, duration_s + 1.0, dt)
  ax, az = RANDOM_AREA_HALF
  xz = np.empty((len(times), 2))
  x, z = rng.uniform(-ax, ax) * 0.7, rng.uniform(-az, az) * 0.7
  h = rng.uniform(-math.pi, math.pi)
  v = 0.5 * RANDOM_SPEED_MPS[0]  # Moving from the start, so the heading (from the velocity) is defined.
  # Waypoints keep a turning-circle margin from the edge, so the clamp below (a wall) is almost never hit.
  wx, wz = ax - 0.35, az - 0.35
  wp = (rng.uniform(-wx, wx), rng.uniform(-wz, wz))
  v_goal = rng.uniform(*RANDOM_SPEED_MPS)
  for k in range(len(times)):
    xz[k] = x, z
    dx, dz = wp[0] - x, wp[1] - z
    if dx * dx + dz * dz < 0.25 ** 2:
      wp = (rng.uniform(-wx, wx), rng.uniform(-wz, wz))
      v_goal = rng.uniform(*RANDOM_SPEED_MPS)
    err = (math.atan2(dx, dz) - h + math.pi) % (2 * math.pi) - math.pi
    h += max(-RANDOM_TURN_RATE, min(RANDOM_TURN_RATE, 3.0 * err)) * dt
    # Slow down for sharp turns, so the turning circle stays small; accelerate gently (1 m/s^2).
    target = v_goal * max(0.3, math.cos(err))
    v += max(-1.0 * dt, min(1.0 * dt, target - v))
    x = min(max(x + v * math.sin(h) * dt, -ax), ax)
    z = min(max(z + v * math.cos(h) * dt, -az), az)
  return _from_positions(times, xz)


def make_motion(kind: str, rng: np.random.Generator, duration_s: float) -> Trajectory:
  """`track` or `random` motion of `duration_s` seconds (the grid runs 1 s past it)."""
  if kind == "track":
    return track_motion(rng, duration_s)
  if kind == "random":
    return random_motion(rng, duration_s)
  raise ValueError(f"motion: expected one of {MOTIONS}, got {kind!r}")
