"""Synthetic GDTM scene: the room, the race track, the car, node poses and the two cameras (ray cast).

Part of the simulator (`flexloc_jax.sim.simulate`); pure numpy + cv2, no randomness of its own except
what the caller passes in as a `numpy.random.Generator`.

World frame (as GDTM's OptiTrack): metres, right-handed, **y up**, ground plane x-z, origin at the track
centre. The room is the box |x| <= ROOM_HALF_X, 0 <= y <= ROOM_HEIGHT, |z| <= ROOM_HALF_Z.

Node-local frame (every sensor of a node shares it; right-handed):
  +z  forward: the optical axis of both cameras and the radar boresight
  +y  up (in the image: towards the top row)
  +x  left (in the image: towards column 0)
`x-right, y-up, z-forward` would be left-handed, so x points left; with this choice a node with zero
yaw, pitch and roll has R = I (it looks along world +z, upright). The stored rotation R is global->local
(`p_local = R (p - T)`, flexloc_jax.pose); `node_rotation(yaw, pitch, roll)` builds it:
  R = (Ry(yaw) Rx(pitch) Rz(roll))^T,
yaw about world +y (0 looks along +z, +90 deg along +x), pitch about local +x (positive looks down),
roll about the optical axis. All of a node's sensors sit at its position T (optical centre of both
cameras, radar phase centre, centre of the microphone square).

Pinhole cameras (`CameraModel`): square pixels, focal f = (W/2) / tan(hfov/2), principal point at the image
centre; a local point (x, y, z) with z > 0 lands at column u = (W-1)/2 - f x/z and row v = (H-1)/2 - f y/z
(integer u, v are pixel centres). Rays are kept unnormalised with local z = 1, so a ray parameter t *is*
the z-depth that a depth camera reports.

Speed: `NodeRenderer` ray casts the static room once per (view, node) - colour at 2x2 supersampling and
z-depth - and per frame only intersects the car box with the rays inside the car's screen bounding box.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import cv2
import numpy as np

# ------------------------------------------------------------------------------------------- the world
ROOM_HALF_X = 3.4      # Walls at x = +-3.4 m ("about 3 m out" from the track).
ROOM_HALF_Z = 3.7      # Walls at z = +-3.7 m.
ROOM_HEIGHT = 3.0      # Ceiling height (m).
TRACK_HALF = (1.5, 1.8)  # The mat area: 3.0 m (x) x 3.6 m (z), centred at the origin.
MAT_TILE = 0.6         # Foam mats are 0.6 m squares; seams between them.
TAPE_WIDTH = 0.05      # White tape, 5 cm.
# Lane centre line: a rounded rectangle (half extents x, z, corner radius); the two tape loops are its
# offsets by +-LANE_HALF_WIDTH, so the car drives between them.
LANE_CENTRE = (1.05, 1.35, 0.55)
LANE_HALF_WIDTH = 0.25
START_LINE_Z = 0.0     # A tape line across the lane on the +x straight: breaks the track's symmetry.

# The car: a box (length along heading, width, height) in metres, standing on the floor.
CAR_SIZE = (0.30, 0.15, 0.12)
CAR_CENTRE_HEIGHT = CAR_SIZE[2] / 2
CAR_COLOURS_BGR = {"red": (0.16, 0.14, 0.78), "green": (0.20, 0.62, 0.18)}

# Surface ids of the ray cast.
FLOOR, CEILING, WALL_NEG_X, WALL_POS_X, WALL_NEG_Z, WALL_POS_Z, CAR = range(7)

# Sensor intrinsics (ZED 2i left camera, RealSense L515 depth).
CAMERA_HFOV_DEG = 100.0
DEPTH_HFOV_DEG = 70.0
DEPTH_RANGE_M = (0.25, 6.5)  # Clipped to this, then colour-mapped (near blue, far red, invalid black).

LIGHTING = ("good", "poor")
# Exposure (scene brightness) and per-pixel noise sigma (grey levels) of the two lighting conditions: in
# poor light the image is dark and the sensor gain makes it noisy, so the camera becomes weak (GDTM).
EXPOSURE = {"good": 1.0, "poor": 0.28}
CAMERA_NOISE_SIGMA = {"good": 2.5, "poor": 9.0}


# ---------------------------------------------------------------------------------------- node poses
def _rx(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float64)


def _ry(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float64)


def _rz(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float64)


def node_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
  """Global->local rotation R (3, 3) float64 of a node with these angles (radians; see module docstring).

  The local->global matrix Ry(yaw) Rx(pitch) Rz(roll) has the node's local axes as its columns; R is its
  transpose. Re-orthonormalised (polar decomposition via SVD) so that R R^T = I to machine precision.
  """
  m = _ry(yaw) @ _rx(pitch) @ _rz(roll)
  u, _, vt = np.linalg.svd(m)
  return (u @ vt).T


@dataclasses.dataclass(frozen=True)
class NodePose:
  """One sensor node: position T (world metres) and global->local rotation R."""
  position: np.ndarray  # (3,) float64
  rotation: np.ndarray  # (3, 3) float64, global->local

  def to_local(self, points):
    """`R (p - T)` for world points (..., 3)."""
    return (np.asarray(points, np.float64) - self.position) @ self.rotation.T

  def to_world_dirs(self, local_dirs):
    """World directions R^T d of local directions (..., 3)."""
    return np.asarray(local_dirs) @ self.rotation


# ------------------------------------------------------------------------------------- pinhole camera
@dataclasses.dataclass(frozen=True)
class CameraModel:
  """Pinhole intrinsics of an (H, W) image with horizontal field of view `hfov_deg` (square pixels)."""
  height: int
  width: int
  hfov_deg: float

  @property
  def focal(self) -> float:
    return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

  @property
  def centre(self) -> tuple[float, float]:
    """(cu, cv): the principal point in pixel-index coordinates (integer = pixel centre)."""
    return (self.width - 1) / 2.0, (self.height - 1) / 2.0

  def local_rays(self, u, v) -> np.ndarray:
    """Local ray directions (..., 3) with z = 1 through continuous pixel coordinates u (column), v (row)."""
    cu, cv = self.centre
    f = self.focal
    u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    return np.stack([-(u - cu) / f, -(v - cv) / f, np.ones_like(u)], axis=-1)

  def world_grid_rays(self, pose: "NodePose", v0: int, v1: int, u0: int, u1: int, ss: int = 1) -> np.ndarray:
    """World rays (h*ss, w*ss, 3) of `grid_rays` for a camera with this pose: R^T d as a broadcast sum
    of the three rows of R (cheaper per frame than building local rays and multiplying)."""
    cu, cv = self.centre
    f = self.focal
    su = u0 + (np.arange((u1 - u0) * ss) + 0.5) / ss - 0.5
    sv = v0 + (np.arange((v1 - v0) * ss) + 0.5) / ss - 0.5
    r = pose.rotation
    across = np.multiply.outer(-(su - cu) / f, r[0]) + r[2]  # (w*ss, 3)
    down = np.multiply.outer(-(sv - cv) / f, r[1])           # (h*ss, 3)
    return down[:, None, :] + across[None, :, :]

  def grid_rays(self, v0: int, v1: int, u0: int, u1: int, ss: int = 1) -> np.ndarray:
    """Local rays (h*ss, w*ss, 3) through the ss x ss sub-pixel centres of pixels [v0:v1, u0:u1]."""
    su = u0 + (np.arange((u1 - u0) * ss) + 0.5) / ss - 0.5
    sv = v0 + (np.arange((v1 - v0) * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(su, sv)
    return self.local_rays(uu, vv)

  def project(self, local_points):
    """(u, v, z) of local points (..., 3); u, v are meaningful only where z > 0."""
    p = np.asarray(local_points, np.float64)
    cu, cv = self.centre
    z = p[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    return cu - self.focal * p[..., 0] / zs, cv - self.focal * p[..., 1] / zs, z


# ------------------------------------------------------------------------------------------ ray cast
def cast_room(origin, dirs):
  """Where rays from `origin` (3,) along world `dirs` (..., 3) leave the room box.

  Returns (t, surface): the ray parameter (hit = origin + t * dir) and the surface id, both (...).
  """
  o = np.asarray(origin, np.float64)
  d = np.asarray(dirs, np.float64)
  lo = np.array([-ROOM_HALF_X, 0.0, -ROOM_HALF_Z])
  hi = np.array([ROOM_HALF_X, ROOM_HEIGHT, ROOM_HALF_Z])
  with np.errstate(divide="ignore", invalid="ignore"):
    t_pos = (hi - o) / d
    t_neg = (lo - o) / d
  t_axis = np.where(d > 0, t_pos, np.where(d < 0, t_neg, np.inf))  # (..., 3)
  axis = np.argmin(t_axis, axis=-1)
  t = np.take_along_axis(t_axis, axis[..., None], axis=-1)[..., 0]
  positive = np.take_along_axis(d, axis[..., None], axis=-1)[..., 0] > 0
  # axis 0 -> walls x, 1 -> floor/ceiling, 2 -> walls z.
  surface = np.select(
      [(axis == 1) & ~positive, (axis == 1) & positive, (axis == 0) & ~positive, (axis == 0) & positive,
       (axis == 2) & ~positive],
      [FLOOR, CEILING, WALL_NEG_X, WALL_POS_X, WALL_NEG_Z], WALL_POS_Z)
  return t, surface.astype(np.uint8)


def car_box_hit(origin, dirs, car_xz, heading):
  """Slab intersection of rays with the car box. Returns (hit (...), t (...), face (...), local (..., 3)).

  `heading` is the yaw of the car's forward axis (same convention as a node's yaw: 0 = +z). `local` holds
  the hit point in car coordinates (lateral, height above the car centre, along the heading); `face` is
  0 = side, 1 = top/bottom, 2 = front/back.
  """
  ch, sh = math.cos(heading), math.sin(heading)
  fwd = np.array([sh, 0.0, ch])
  lat = np.array([ch, 0.0, -sh])
  up = np.array([0.0, 1.0, 0.0])
  axes = np.stack([lat, up, fwd])  # (3, 3): rows are the car axes in world coordinates
  centre = np.array([car_xz[0], CAR_CENTRE_HEIGHT, car_xz[1]])
  o = axes @ (np.asarray(origin, np.float64) - centre)  # (3,)
  d = np.asarray(dirs, np.float64) @ axes.T  # (..., 3)
  d = np.where(d == 0.0, 1e-12, d)  # A ray exactly parallel to a slab: no 0 * inf = NaN below.
  half = (CAR_SIZE[1] / 2, CAR_SIZE[2] / 2, CAR_SIZE[0] / 2)
  # Per axis (columns, not reductions over a length-3 axis: this runs per frame and numpy is slow there).
  t_lo, t_hi = [], []
  for k in range(3):
    inv = 1.0 / d[..., k]
    a = (-half[k] - o[k]) * inv
    b = (half[k] - o[k]) * inv
    t_lo.append(np.minimum(a, b))
    t_hi.append(np.maximum(a, b))
  t_near = np.maximum(np.maximum(t_lo[0], t_lo[1]), t_lo[2])
  t_far = np.minimum(np.minimum(t_hi[0], t_hi[1]), t_hi[2])
  face = np.where(t_lo[1] == t_near, 1, np.where(t_lo[2] == t_near, 2, 0))
  hit = (t_near <= t_far) & (t_near > 1e-6)
  local = o + np.where(hit, t_near, 0.0)[..., None] * d
  return hit, t_near, face, local


# --------------------------------------------------------------------------------------- textures
def _hash01(i, j, salt=0.0):
  """Deterministic pseudo-random value in [0, 1) per integer cell (the room is the same in every view)."""
  x = np.sin(i * 12.9898 + j * 78.233 + salt * 37.719) * 43758.5453
  return x - np.floor(x)


def _blotch(a, b):
  """Smooth low-frequency variation in about [-1, 1] (floor stains, wall paint unevenness)."""
  return (np.sin(1.7 * a + 0.3) * np.sin(1.3 * b + 1.1) + 0.5 * np.sin(4.1 * a - 2.3 * b)
          + 0.25 * np.sin(9.7 * a + 7.3 * b + 0.7)) / 1.75


def rounded_rect_sdf(x, z, half_x, half_z, radius):
  """Signed distance (m) from (x, z) to a rounded rectangle centred at the origin (negative inside)."""
  qx = np.abs(x) - (half_x - radius)
  qz = np.abs(z) - (half_z - radius)
  outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qz, 0.0))
  return outside + np.minimum(np.maximum(qx, qz), 0.0) - radius


def _rect(a, b, a0, a1, b0, b1):
  return (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1)


def floor_albedo(x, z):
  """BGR albedo (..., 3) in [0, 1] of the floor at (x, z): concrete, dark mats with seams, white tape."""
  x = np.asarray(x, np.float64)
  z = np.asarray(z, np.float64)
  concrete = np.array([0.60, 0.63, 0.66]) * (1.0 + 0.06 * _blotch(x, z))[..., None]
  on_mat = (np.abs(x) <= TRACK_HALF[0]) & (np.abs(z) <= TRACK_HALF[1])
  ti = np.floor((x + TRACK_HALF[0]) / MAT_TILE)
  tj = np.floor((z + TRACK_HALF[1]) / MAT_TILE)
  tile = 0.9 + 0.2 * _hash01(ti, tj)
  mat = np.array([0.22, 0.19, 0.17])[None] * tile[..., None] * (1.0 + 0.03 * _blotch(3 * x, 3 * z))[..., None]
  # Seams: 8 mm lighter gaps on the tile grid (anti-aliased by the 2x2 supersampling).
  fx = (x + TRACK_HALF[0]) / MAT_TILE
  fz = (z + TRACK_HALF[1]) / MAT_TILE
  seam_d = np.minimum(np.abs(fx - np.round(fx)), np.abs(fz - np.round(fz))) * MAT_TILE
  seam = seam_d < 0.004
  mat = np.where(seam[..., None], np.array([0.34, 0.33, 0.32]), mat)
  colour = np.where(on_mat[..., None], mat, concrete)
  # Tape: two loops at +-LANE_HALF_WIDTH around the lane centre line, plus the start line.
  hx, hz, r = LANE_CENTRE
  sd = rounded_rect_sdf(x, z, hx, hz, r)
  tape = (np.abs(sd - LANE_HALF_WIDTH) < TAPE_WIDTH / 2) | (np.abs(sd + LANE_HALF_WIDTH) < TAPE_WIDTH / 2)
  tape |= (np.abs(z - START_LINE_Z) < TAPE_WIDTH / 2) & (np.abs(sd) < LANE_HALF_WIDTH) & (x > 0)
  tape &= on_mat
  white = np.array([0.90, 0.91, 0.92]) * (1.0 + 0.02 * _blotch(5 * x, 5 * z))[..., None]
  return np.where(tape[..., None], white, colour)


def wall_albedo(surface, x, y, z):
  """BGR albedo (..., 3) of the walls and ceiling; `surface` selects which one each point is on."""
  x, y, z = (np.asarray(a, np.float64) for a in (x, y, z))
  out = np.empty(x.shape + (3,))
  paint = (1.0 + 0.03 * _blotch(x + z, y))[..., None]
  # Each wall its own tint, so a camera's yaw shows in the colours it sees.
  tints = {WALL_NEG_X: (0.80, 0.82, 0.84), WALL_POS_X: (0.74, 0.76, 0.72), WALL_NEG_Z: (0.70, 0.74, 0.78),
           WALL_POS_Z: (0.66, 0.75, 0.80)}
  for sid, tint in tints.items():
    m = surface == sid
    if np.any(m):
      out[m] = (np.array(tint) * paint[m])
  # Along-wall coordinate a (m) and height y for the features.
  a = np.where((surface == WALL_NEG_X) | (surface == WALL_POS_X), z, x)
  feat = out
  # Skirting board: 10 cm dark strip at the bottom of every wall.
  feat = np.where((y < 0.10)[..., None], np.array([0.25, 0.26, 0.27]), feat)
  # +z wall: a wooden door with a light frame and a handle, and a notice board.
  on = surface == WALL_POS_Z
  door_frame = on & _rect(a, y, -2.0, -0.9, 0.0, 2.15)
  door = on & _rect(a, y, -1.95, -0.95, 0.0, 2.10)
  feat = np.where(door_frame[..., None], np.array([0.80, 0.82, 0.83]), feat)
  feat = np.where(door[..., None], np.array([0.17, 0.28, 0.44]) * (1 + 0.05 * np.sin(40 * a))[..., None], feat)
  feat = np.where((on & _rect(a, y, -1.10, -1.02, 0.98, 1.06))[..., None], np.array([0.1, 0.1, 0.1]), feat)
  feat = np.where((on & _rect(a, y, 0.8, 2.2, 1.0, 1.9))[..., None], np.array([0.35, 0.55, 0.75]), feat)
  # -x wall: a large whiteboard with an aluminium frame.
  on = surface == WALL_NEG_X
  feat = np.where((on & _rect(a, y, -1.25, 1.25, 0.85, 2.15))[..., None], np.array([0.55, 0.56, 0.58]), feat)
  feat = np.where((on & _rect(a, y, -1.20, 1.20, 0.90, 2.10))[..., None], np.array([0.95, 0.95, 0.96]), feat)
  # -z wall: two dark blue acoustic panels.
  on = surface == WALL_NEG_Z
  for a0, a1 in ((-2.3, -0.9), (0.5, 1.9)):
    feat = np.where((on & _rect(a, y, a0, a1, 0.6, 2.3))[..., None], np.array([0.42, 0.22, 0.12]), feat)
  # +x wall: a dark window / screen and a tall green cabinet.
  on = surface == WALL_POS_X
  feat = np.where((on & _rect(a, y, -0.6, 1.6, 1.0, 2.1))[..., None], np.array([0.12, 0.11, 0.10]), feat)
  feat = np.where((on & _rect(a, y, -2.9, -2.0, 0.0, 1.9))[..., None], np.array([0.22, 0.45, 0.20]), feat)
  # Ceiling: grey tiles with a grid of bright light panels.
  on = surface == CEILING
  ceil = np.array([0.50, 0.52, 0.53]) * (0.95 + 0.1 * _hash01(np.floor(x / 0.6), np.floor(z / 0.6), 3.0))[..., None]
  lx = np.abs(((x + 0.6) % 2.4) - 1.2) < 0.3
  lz = np.abs(((z + 0.6) % 2.4) - 1.2) < 0.3
  ceil = np.where((lx & lz)[..., None], np.array([1.0, 1.0, 1.0]), ceil)
  feat = np.where(on[..., None], ceil, feat)
  return feat


def illumination(x, y, z):
  """Scalar light level (...) at world points: ceiling lights brighten the centre, corners fall off."""
  r2 = x * x + z * z
  return 0.62 + 0.38 * np.exp(-r2 / (2 * 2.6 ** 2)) + 0.05 * (y / ROOM_HEIGHT)


def shade_room(origin, dirs, t, surface):
  """Lit BGR colour (..., 3) in [0, 1] of the room surfaces hit by the rays."""
  hit = np.asarray(origin) + t[..., None] * dirs
  x, y, z = hit[..., 0], hit[..., 1], hit[..., 2]
  colour = np.empty(t.shape + (3,))
  floor = surface == FLOOR  # Textures evaluated only where they are seen (this runs once per node).
  colour[floor] = floor_albedo(x[floor], z[floor])
  colour[~floor] = wall_albedo(surface[~floor], x[~floor], y[~floor], z[~floor])
  light = illumination(x, y, z)
  light = np.where(surface == CEILING, 1.0, light)  # The light panels are the light.
  return colour * light[..., None]


def shade_car(face, local, colour_bgr, d_car):
  """BGR colour (..., 3) of car-box hits: body colour shaded per face, dark wheels, a black cabin on top.

  `d_car` are the ray directions in car coordinates (for a little view-dependent shading).
  """
  base = np.asarray(colour_bgr, np.float64)
  shade = np.select([face == 1, face == 0], [1.0, 0.78], 0.62)[..., None]
  col = base * shade
  lat, h, along = local[..., 0], local[..., 1], local[..., 2]
  top = (face == 1) & (h > 0)
  # Cabin: a dark rectangle on the rear half of the top (tells front from back).
  cabin = top & (along < 0.02) & (along > -0.11) & (np.abs(lat) < 0.055)
  col = np.where(cabin[..., None], np.array([0.08, 0.08, 0.09]), col)
  # Headlights: two light squares on the front face.
  front = (face == 2) & (along > 0)
  lights = front & (np.abs(np.abs(lat) - 0.045) < 0.015) & (h > -0.01) & (h < 0.03)
  col = np.where(lights[..., None], np.array([0.85, 0.95, 0.98]), col)
  # Wheels: the bottom 4 cm of the sides are black tyres.
  wheels = (face != 1) & (h < -CAR_SIZE[2] / 2 + 0.04)
  col = np.where(wheels[..., None], np.array([0.05, 0.05, 0.05]), col)
  return col


# ------------------------------------------------------------------------------------- the renderer
def _car_corner_offsets(margin: float) -> np.ndarray:
  """(12, 3) corner offsets in car coordinates (along heading, up, lateral): 8 box corners + 4 shadow."""
  hl, hw, hh = CAR_SIZE[0] / 2, CAR_SIZE[1] / 2, CAR_SIZE[2]
  m = 0.06 + margin
  box = [(sa * hl, y, sb * hw) for sa in (-1, 1) for sb in (-1, 1) for y in (0.0, hh)]
  shadow = [(sa * (hl + m), 0.0, sb * (hw + m)) for sa in (-1, 1) for sb in (-1, 1)]
  return np.array(box + shadow)


_CAR_CORNERS = _car_corner_offsets(0.0)


def car_points(car_xz, heading, margin: float = 0.0):
  """World corners (12, 3) bounding the car box (8) and its shadow footprint on the floor (4)."""
  ch, sh = math.cos(heading), math.sin(heading)
  off = _CAR_CORNERS if margin == 0.0 else _car_corner_offsets(margin)
  # Columns of the car->world map: forward (sin, 0, cos), up, lateral (cos, 0, -sin).
  basis = np.array([[sh, 0.0, ch], [0.0, 1.0, 0.0], [ch, 0.0, -sh]])
  return off @ basis + np.array([car_xz[0], 0.0, car_xz[1]])


@dataclasses.dataclass
class CarState:
  """The car at one instant: position (x, z) of its centre on the floor, heading (yaw, rad), colour."""
  xz: tuple[float, float]
  heading: float
  colour: str = "red"


class NodeRenderer:
  """Camera and depth images of one node in one view: static room rendered once, car composited per frame.

  camera: CameraModel of the colour camera; depth: CameraModel of the depth camera; ss: supersampling of
  the colour image (the depth image is point-sampled, as a ToF sensor samples per pixel).
  """

  def __init__(self, pose: NodePose, camera: CameraModel, depth: CameraModel, lighting: str = "good",
               ss: int = 2):
    if lighting not in LIGHTING:
      raise ValueError(f"lighting: expected one of {LIGHTING}, got {lighting!r}")
    self.pose = pose
    self.camera = camera
    self.depth = depth
    self.lighting = lighting
    self.ss = int(ss)
    self.noise_sigma = CAMERA_NOISE_SIGMA[lighting]
    h, w = camera.height, camera.width
    # Colour at ss x ss, then area-averaged: seams and tape edges alias less.
    rays = pose.to_world_dirs(camera.grid_rays(0, h, 0, w, self.ss))  # (h*ss, w*ss, 3)
    t, surface = cast_room(pose.position, rays)
    colour = shade_room(pose.position, rays, t, surface)
    colour *= self._vignette(h * self.ss, w * self.ss)[..., None] * EXPOSURE[lighting] * 255.0
    self._bg_fine = colour.astype(np.float32)                     # (h*ss, w*ss, 3) BGR 0..255
    # Floor hit points (x, z) per fine pixel for the car's contact shadow; far away where no floor is seen.
    hit = pose.position + t[..., None] * rays
    floor = surface == FLOOR
    self._bg_fine_floor_x = np.where(floor, hit[..., 0], 1e3).astype(np.float32)
    self._bg_fine_floor_z = np.where(floor, hit[..., 2], 1e3).astype(np.float32)
    self.background = self._downsample(self._bg_fine)             # (h, w, 3) float32
    self._background_i16 = np.clip(np.rint(self.background), 0, 255).astype(np.int16)
    drays = pose.to_world_dirs(depth.grid_rays(0, depth.height, 0, depth.width))
    dt, _ = cast_room(pose.position, drays)
    self.depth_background = dt.astype(np.float32)                  # (hd, wd) z-depth in metres
    self._noise_bank = None

  # -- helpers
  @staticmethod
  def _vignette(h, w):
    v = (np.arange(h) + 0.5) / h * 2 - 1
    u = (np.arange(w) + 0.5) / w * 2 - 1
    return 1.0 - 0.22 * (u[None] ** 2 * 0.8 + v[:, None] ** 2 * 0.5)

  def _downsample(self, fine):
    s = self.ss
    if s == 1:
      return fine
    if s == 2:  # Per frame on small regions: four strided adds beat a reshape-mean.
      return (fine[0::2, 0::2] + fine[1::2, 0::2] + fine[0::2, 1::2] + fine[1::2, 1::2]) * 0.25
    h, w = fine.shape[0] // s, fine.shape[1] // s
    return fine.reshape(h, s, w, s, -1).mean(axis=(1, 3))

  def _bbox(self, cam: CameraModel, car: CarState, scale: int = 1):
    """Pixel box [v0, v1) x [u0, u1) holding the car and its shadow, or None when it is out of view."""
    uu, vv, zz = cam.project(self.pose.to_local(car_points(car.xz, car.heading)))
    if np.all(zz <= 0.02):
      return None
    if np.any(zz <= 0.02):  # Straddles the image plane (car right below the node): use the whole image.
      return 0, cam.height, 0, cam.width
    u0 = max(int(math.floor(uu.min())) - 1, 0)
    u1 = min(int(math.ceil(uu.max())) + 2, cam.width)
    v0 = max(int(math.floor(vv.min())) - 1, 0)
    v1 = min(int(math.ceil(vv.max())) + 2, cam.height)
    if u0 >= u1 or v0 >= v1:
      return None
    return v0, v1, u0, u1

  def _car_fine(self, car: CarState, box):
    """Fine (ss) colour of the car region with the car and its shadow; None if the car is not visible."""
    v0, v1, u0, u1 = box
    s = self.ss
    region = self._bg_fine[v0 * s:v1 * s, u0 * s:u1 * s].copy()
    rays = self.camera.world_grid_rays(self.pose, v0, v1, u0, u1, s)
    # Soft contact shadow on the floor under the car (ambient occlusion; the lights are overhead). Pixels
    # that do not see the floor have their hit point far away, so they stay unshaded.
    ch, sh = math.cos(car.heading), math.sin(car.heading)
    dx = self._bg_fine_floor_x[v0 * s:v1 * s, u0 * s:u1 * s] - np.float32(car.xz[0])
    dz = self._bg_fine_floor_z[v0 * s:v1 * s, u0 * s:u1 * s] - np.float32(car.xz[1])
    along = np.maximum(np.abs(dx * np.float32(sh) + dz * np.float32(ch)) - np.float32(CAR_SIZE[0] / 2), 0)
    lat = np.maximum(np.abs(dx * np.float32(ch) - dz * np.float32(sh)) - np.float32(CAR_SIZE[1] / 2), 0)
    region *= (1.0 - 0.55 * np.exp((along * along + lat * lat) * np.float32(-1 / 0.035 ** 2)))[..., None]
    hit, _, face, local = car_box_hit(self.pose.position, rays, car.xz, car.heading)
    if np.any(hit):
      col = shade_car(face[hit], local[hit], CAR_COLOURS_BGR[car.colour], None)
      light = illumination(car.xz[0], CAR_CENTRE_HEIGHT, car.xz[1])
      region[hit] = (col * light * EXPOSURE[self.lighting] * 255.0).astype(np.float32)
    return region

  def _noise(self, rng: np.random.Generator):
    """Per-frame sensor noise (h, w, 3) int16: a random shifted crop of a bank drawn once per node."""
    h, w = self.camera.height, self.camera.width
    pad = 16
    if self._noise_bank is None:
      bank_rng = np.random.default_rng(rng.integers(2 ** 63))
      self._noise_bank = np.rint(bank_rng.normal(0.0, self.noise_sigma, (4, h + pad, w + pad, 3))).astype(np.int16)
    b, dy, dx = rng.integers(4), rng.integers(pad), rng.integers(pad)
    return self._noise_bank[b, dy:dy + h, dx:dx + w]

  # -- public
  def camera_image(self, car: CarState | None, rng: np.random.Generator | None = None) -> np.ndarray:
    """BGR uint8 (H, W, 3) camera frame with the car (None: empty room); noise-free when rng is None."""
    img = self._background_i16.copy()
    if car is not None:
      box = self._bbox(self.camera, car)
      if box is not None:
        v0, v1, u0, u1 = box
        img[v0:v1, u0:u1] = np.rint(self._downsample(self._car_fine(car, box)))
    if rng is not None:
      img += self._noise(rng)
    return np.clip(img, 0, 255).astype(np.uint8)

  def depth_metres(self, car: CarState | None, rng: np.random.Generator | None = None) -> np.ndarray:
    """z-depth (Hd, Wd) float32 metres of the depth camera, with the car; ToF-like noise when rng is given."""
    z = self.depth_background.copy()
    if car is not None:
      box = self._bbox(self.depth, car)
      if box is not None:
        v0, v1, u0, u1 = box
        rays = self.depth.world_grid_rays(self.pose, v0, v1, u0, u1)
        hit, t, _, _ = car_box_hit(self.pose.position, rays, car.xz, car.heading)
        sub = z[v0:v1, u0:u1]
        sub[hit] = t[hit]
    if rng is not None:
      # Noise grows with distance (ToF phase noise), plus a few mm of floor.
      z = z + (0.006 * z + 0.004) * rng.standard_normal(z.shape, dtype=np.float32)
    return z

  def depth_image(self, car: CarState | None, rng: np.random.Generator | None = None) -> np.ndarray:
    """BGR uint8 (Hd, Wd, 3): clipped z-depth colour-mapped with JET (near blue, far red) as the RealSense
    viewer shows it, invalid pixels black; with rng, occasional dark vertical dropout strips."""
    z = self.depth_metres(car, rng)
    return colour_map_depth(z, rng)


@functools.lru_cache(maxsize=1)
def _jet_lut() -> np.ndarray:
  """(257, 3) uint8 BGR table: OpenCV's JET colour map (0 = dark blue ... 255 = dark red), then black."""
  jet = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(256, 1), cv2.COLORMAP_JET)[:, 0, :]
  return np.concatenate([jet, np.zeros((1, 3), np.uint8)])


def colour_map_depth(z, rng: np.random.Generator | None = None) -> np.ndarray:
  """JET colour map of a z-depth image (metres) clipped to DEPTH_RANGE_M; out-of-range and strips black."""
  near, far = DEPTH_RANGE_M
  # Invalid (out of range) pixels -> level 256, a black entry appended to the table.
  level = np.where((z >= near) & (z <= far), np.clip((z - near) * (255.0 / (far - near)), 0, 255), 256)
  bgr = np.take(_jet_lut(), level.astype(np.intp), axis=0)  # == applyColorMap(JET), table built once
  if rng is not None and rng.random() < 0.08:
    w = z.shape[1]
    for _ in range(int(rng.integers(1, 4))):
      width = int(rng.integers(1, max(2, w // 40) + 1))
      u = int(rng.integers(0, w - width + 1))
      bgr[:, u:u + width] = 0
  return bgr
