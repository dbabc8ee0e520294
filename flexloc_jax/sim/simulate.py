"""Synthetic GDTM simulator: multi-view, multimodal recordings of one car on a race track, in GDTM's format.

  from flexloc_jax.sim import simulate
  summary = simulate.simulate_dataset("data/synthetic-cpu", preset="cpu", seed=0)
  views = simulate.sample_views("cpu", seed=0)     # the view plan alone (poses, splits), no rendering
  simulate.simulate_dataset("data/synthetic-cpu-uniform", preset="cpu", placement="uniform")
  simulate.benchmark("cpu", frames=150)           # prints {"simulator.frames_per_s": ...}

or `bin/simulate --out=DIR [--preset=tiny|cpu|paper] [--placement=sectors|uniform] [--seed=N]`. The dataset root holds `train/`, `val/`,
`test/` (GDTM splits, written with `flexloc_jax.data.gdtm.SplitWriter`) and `views.json`.

What is simulated (DESIGN.md "Synthetic GDTM simulator"; geometry and axis conventions in `sim_scene`,
radar and audio in `sim_sensors`, motions in `sim_motion`):
- A lab room (walls ~3 m out with a door, a whiteboard, panels, a cabinet, ceiling lights) with a 3.0 x 3.6 m
  track of dark foam mats (seams) and two loops of white tape on a lighter concrete floor; one box car
  (0.30 x 0.15 x 0.12 m, red or green) following the lane or a random smooth path.
- Per view, three sensor nodes around the track (2-3 m from the centre, 0.6-1.4 m high, yawed off facing
  the centre, pitched down 10-35 deg, roll up to 4 deg), each with a camera, a depth camera, a radar and
  a 4-mic array at the node position, all derived from the scene geometry and the node pose. `placement`
  (PLACEMENTS) says where around the track: 'sectors' (the default) keeps each node in a home sector of the
  room, as a lab's nodes are moved between experiments; 'uniform' rotates the whole rig at random per view.
- Streams, per 66 ms tick (13-digit ms keys; every view is its own time range, a day apart, like separate
  GDTM experiments; the views of a split are merged into one split directory):
  camera (ZED, BGR JPEG, 100 deg HFoV), colour-mapped depth (L515, 70 deg HFoV, JET), audio (1056 x 6,
  raw mics in columns 1..4; the last chunk of every view is shorter), radar (256 x 16 range-Doppler at
  4 Hz, sample-and-hold onto the ticks as GDTM's alignment does), mocap (3 nodes + the car; the car is
  NaN during rare dropouts, never on a view's first frame).

Splits and the dissimilarity rule (checked by `check_dissimilarity`, enforced by resampling): every val
or test view differs from every train view, and every test view from every val view, by a pose distance
of at least DISSIMILAR_MIN_M = 0.5 m, where the pose distance of two views is the mean distance between
node positions under the one-to-one node matching (of the 3! = 6) that minimises it. As the paper's
report, `views.json` also gives each view's `max_ssim_to_train`: the maximum SSIM (Gaussian window,
sigma 1.5, grey levels) between its first camera frames and the first camera frames of the train views,
over all 3 x 3 node pairs (for a train view: the other train views). The paper's bar is < 0.6 for test.

Lighting: mostly good light, as in the paper's data. Poor light (dark, noisy camera) in the `cpu` and
`paper` presets: train03, train09 and val02; tiny: train01. Test views are all good light, like the
paper's five test experiments. Motion: views whose index within the split is 2 mod 3 drive random paths,
the others follow the track. The car is green in views with index 3 mod 4, red otherwise.

Determinism: everything is drawn from `numpy.random.SeedSequence([seed, view, node, stream])`, so the same
seed gives byte-identical arrays whatever the number of worker processes.

Speed: rendering is split into 9 jobs (split x node), run on `workers` processes (spawned, so it is safe
to call from a process that already uses JAX); each job owns one node directory of one split, so no two
processes write one HDF5 file; the node directories are then moved into place.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import multiprocessing
import os
import re
import shutil
import sys
import tempfile
import time
import uuid
from typing import Callable, Sequence

import cv2
import numpy as np

from flexloc_jax.data import SPLITS
from flexloc_jax.sim import motion as sim_motion
from flexloc_jax.sim import scene as sim_scene
from flexloc_jax.sim import sensors as sim_sensors

NODE_IDS = (1, 2, 3)
FRAME_MS = 66                       # GDTM's aligned frame grid.
AUDIO_CHUNK = 1056                  # 66 ms at 16 kHz.
EPOCH_MS = 1_683_000_000_000        # 2023-05-02: the first view's first timestamp (13 digits).
VIEW_GAP_MS = 86_400_000            # Views are a day apart, like separate experiments.
DISSIMILAR_MIN_M = 0.5              # The pose-distance threshold of the dissimilarity rule (module docstring).
DISSIMILARITY_RULE = (
    "every val/test view differs from every train view (and every test view from every val view) by a pose "
    f"distance >= {DISSIMILAR_MIN_M} m, the pose distance being the mean node-position distance (metres) under "
    "the one-to-one node matching that minimises it")
# Node placement: ring distance, height, yaw offset from looking at the centre, pitch, roll.
NODE_DISTANCE_M = (2.0, 3.0)
NODE_HEIGHT_M = (0.6, 1.4)
NODE_YAW_OFFSET_DEG = 35.0
NODE_PITCH_DEG = (10.0, 35.0)
NODE_ROLL_DEG = 4.0
NODE_MIN_SEPARATION_DEG = 60.0      # Nodes of one view are at least this far apart around the track.


@dataclasses.dataclass(frozen=True)
class Placement:
  """How the three nodes of a view are placed around the track.

  `home_deg` None: the rig is rotated uniformly at random per view (node k at base + 120 k degrees, each
  +-`azimuth_deg`), so a node's position says nothing about where it was in another view. Otherwise node k
  keeps a home sector of the room, centred at azimuth `home_deg[k]` (seen from the track centre, 0 = +z,
  90 = +x), and each view moves it within +-`azimuth_deg` of home. That is how physical nodes move between
  the experiments of one lab (GDTM: the nodes stand on the same sides of the track, shifted, raised and
  turned per experiment), and why a model that never sees the pose still transfers partly to new views.
  Within its azimuth each node draws its distance from the centre (`distance_m`), height (`height_m`), yaw
  offset from facing the centre (within +-`yaw_offset_deg`), pitch (`pitch_deg`) and roll (NODE_ROLL_DEG).
  """
  name: str
  home_deg: tuple | None
  azimuth_deg: float
  yaw_offset_deg: float = NODE_YAW_OFFSET_DEG
  distance_m: tuple = NODE_DISTANCE_M
  height_m: tuple = NODE_HEIGHT_M
  pitch_deg: tuple = NODE_PITCH_DEG


PLACEMENTS = {
    # The default family: each node in its own sector, at a narrower range of distance, height and pitch than
    # the stress test, as tripods of one lab are (calibrated in docs/FINDINGS.md).
    "sectors": Placement("sectors", (30.0, 150.0, 270.0), 20.0, 10.0, (2.3, 2.7), (0.9, 1.1), (18.0, 27.0)),
    # The stress test: the whole rig rotated uniformly per view (a pose-blind model is at chance).
    "uniform": Placement("uniform", None, 35.0),
}
DEFAULT_PLACEMENT = "sectors"


def get_placement(placement: str) -> Placement:
  """The Placement named `placement`; ValueError naming the choices otherwise."""
  if placement not in PLACEMENTS:
    raise ValueError(f"placement: unknown {placement!r}; expected one of {', '.join(PLACEMENTS)}")
  return PLACEMENTS[placement]


def check_placement(root: str, placement: str, one_train_placement: bool = False) -> None:
  """Refuses a simulated dataset at `root` whose views.json records another placement than `placement`
  (one written before placements existed was 'uniform'), or train views other than `one_train_placement`
  asks. Roots without views.json (real GDTM) pass."""
  path = os.path.join(root, "views.json")
  if not os.path.isfile(path):
    return
  try:
    with open(path) as fh:
      doc = json.load(fh)
    recorded, one = doc.get("placement", "uniform"), bool(doc.get("one_train_placement", False))
  except (OSError, ValueError, AttributeError) as e:
    raise ValueError(f"{path}: unreadable views.json ({e})") from None
  if recorded != placement:
    raise ValueError(f"{root}: simulated with placement {recorded!r} (views.json), but data.sim_placement is "
                     f"{placement!r}; remove the directory to simulate it again, or set "
                     f"--config.data.sim_placement={recorded}")
  if one != bool(one_train_placement):
    raise ValueError(f"{root}: simulated with one_train_placement={one} (views.json), but "
                     f"data.sim_one_train_placement is {bool(one_train_placement)}; remove the directory to "
                     f"simulate it again, or set --config.data.sim_one_train_placement={one}")
NODE_MAT_CLEARANCE_M = 0.2          # Nodes stand at least this far outside the mats ...
NODE_WALL_CLEARANCE_M = 0.3         # ... and this far from the walls.
DROPOUT_FRAMES_MEAN = 600.0         # Mocap dropouts: on average one event per this many frames ...
DROPOUT_MAX_LEN = 6                 # ... each 1..6 frames of NaN car position.
RADAR_MAX_GAP_S = 0.1               # GDTM alignment: take the nearest radar frame within 100 ms, else hold.


# ----------------------------------------------------------------------------------------------- presets
@dataclasses.dataclass(frozen=True)
class Preset:
  """A dataset size.

  views: views per split; frames: frames per view per split; camera_hw / depth_hw: the image sizes stored
  in the dataset; ss: colour supersampling; poor_light: per split, the view indices (within the split)
  recorded in poor light. render_camera_hw / render_depth_hw: the sizes the scene is rendered at, when
  larger than the stored ones (None: as stored); each frame is then area-averaged to the stored size before
  JPEG encoding, as the input pipeline's resize would do, so the model sees the same image without the
  dataset holding pixels it never reads. jpeg_quality / jpeg_chroma_444: the camera and depth JPEGs'
  settings (gdtm.SplitWriter).
  """
  name: str
  views: dict
  frames: dict
  camera_hw: tuple[int, int]
  depth_hw: tuple[int, int]
  ss: int
  poor_light: dict
  render_camera_hw: tuple[int, int] | None = None
  render_depth_hw: tuple[int, int] | None = None
  jpeg_quality: int = 90
  jpeg_chroma_444: bool = False

  @property
  def camera_render_hw(self) -> tuple[int, int]:
    """The size the camera is rendered at (`render_camera_hw`, else the stored `camera_hw`)."""
    return tuple(self.render_camera_hw or self.camera_hw)

  @property
  def depth_render_hw(self) -> tuple[int, int]:
    """The size the depth camera is rendered at (`render_depth_hw`, else the stored `depth_hw`)."""
    return tuple(self.render_depth_hw or self.depth_hw)


PRESETS = {
    # Tests: seconds. 8 views of 24 frames, small images.
    "tiny": Preset("tiny", {"train": 4, "val": 2, "test": 2}, {"train": 24, "val": 24, "test": 24},
                   (54, 96), (30, 40), 2, {"train": (1,), "val": (), "test": ()}),
    # The 2-core benchmark: 22 views; 380 frames (25 s) per train view, 250 per val and test view. Half
    # the frames of the first cpu preset (758 / 500 / 500), so that the dataset and its cache fit in 2 GB
    # and simulate in about a minute on 2 cores (docs/PERFORMANCE.md "Dataset footprint"); the view count,
    # which sets how well pose conditioning can generalise, is unchanged. Rendered at half GDTM's size (a larger `-div`: camera 135x240, depth 60x80) and
    # stored at the cpu models' input size (config data.camera_hw 64x112, data.depth_hw 48x64), which is
    # all they read: the dataset then holds no pixels the benchmark discards. At that size JPEG's 4:2:0
    # chroma subsampling is the largest error, so colour is kept at full resolution and the quality raised
    # to 95: the model input then differs from the unencoded image about as much as it did from 135x240
    # q90 JPEGs resized (docs/PERFORMANCE.md "Dataset footprint").
    "cpu": Preset("cpu", {"train": 13, "val": 4, "test": 5}, {"train": 380, "val": 250, "test": 250},
                  (64, 112), (48, 64), 2, {"train": (3, 9), "val": (2,), "test": ()},
                  render_camera_hw=(135, 240), render_depth_hw=(60, 80), jpeg_quality=95, jpeg_chroma_444=True),
    # The paper's durations (105 min train, 35 min val, 55 min test over 13/4/5 views) at GDTM's
    # resolution (camera 270x480, depth 120x160).
    "paper": Preset("paper", {"train": 13, "val": 4, "test": 5}, {"train": 7343, "val": 7955, "test": 10000},
                    (270, 480), (120, 160), 2, {"train": (3, 9), "val": (2,), "test": ()}),
}


def get_preset(preset: str) -> Preset:
  """The Preset named `preset`; ValueError naming the choices otherwise."""
  if preset not in PRESETS:
    raise ValueError(f"preset: unknown {preset!r}; expected one of {', '.join(PRESETS)}")
  return PRESETS[preset]


# ------------------------------------------------------------------------------------------------- views
@dataclasses.dataclass(frozen=True)
class ViewSpec:
  """One view (a placement of the 3 nodes) and what is recorded in it.

  index: position in the dataset (train views first, then val, then test), used to seed its streams.
  """
  name: str
  split: str
  index: int
  nodes: tuple  # 3 x sim_scene.NodePose
  lighting: str
  motion: str
  num_frames: int
  car_colour: str
  start_ms: int
  last_chunk_len: int  # Samples in the view's last audio chunk (< 1056, to exercise padding).

  def node_dicts(self) -> list[dict]:
    """The mocap/views.json node entries: id, position (m), rotation (9 floats, global->local)."""
    return [{"id": i, "position": [float(c) for c in p.position], "rotation": [float(c) for c in p.rotation.ravel()]}
            for i, p in enumerate(self.nodes)]


def _rng(seed: int, *keys: int) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([int(seed)] + [int(k) for k in keys]))


# Stream ids for `_rng(seed, view, node, stream)`.
_PLAN, _MOTION, _SOUND, _CAMERA, _DEPTH, _RADAR, _MICS = range(7)


def _inside_room_ok(x: float, z: float) -> bool:
  outside_mats = (abs(x) > sim_scene.TRACK_HALF[0] + NODE_MAT_CLEARANCE_M
                  or abs(z) > sim_scene.TRACK_HALF[1] + NODE_MAT_CLEARANCE_M)
  inside_walls = (abs(x) < sim_scene.ROOM_HALF_X - NODE_WALL_CLEARANCE_M
                  and abs(z) < sim_scene.ROOM_HALF_Z - NODE_WALL_CLEARANCE_M)
  return outside_mats and inside_walls


def sample_node_poses(rng: np.random.Generator, placement: str = DEFAULT_PLACEMENT) -> tuple:
  """Three node poses around the track by `placement` (PLACEMENTS), at least 60 deg apart as seen from the
  centre, outside the mats and clear of the walls."""
  pl = get_placement(placement)
  home = np.radians(pl.home_deg) if pl.home_deg is not None else None
  while True:
    centre = home if home is not None else rng.uniform(0, 2 * math.pi) + np.radians([0.0, 120.0, 240.0])
    az = centre + np.radians(rng.uniform(-pl.azimuth_deg, pl.azimuth_deg, 3))
    ring = np.sort(np.mod(az, 2 * math.pi))
    gaps = np.degrees(np.diff(ring, append=ring[0] + 2 * math.pi))
    if gaps.min() < NODE_MIN_SEPARATION_DEG:
      continue
    poses = []
    for a in az:
      for _ in range(100):
        rho = rng.uniform(*pl.distance_m)
        x, z = rho * math.sin(a), rho * math.cos(a)
        if _inside_room_ok(x, z):
          break
        a += rng.uniform(-0.1, 0.1)
      else:
        break
      y = rng.uniform(*pl.height_m)
      yaw = math.atan2(-x, -z) + math.radians(rng.uniform(-pl.yaw_offset_deg, pl.yaw_offset_deg))
      pitch = math.radians(rng.uniform(*pl.pitch_deg))
      roll = math.radians(rng.uniform(-NODE_ROLL_DEG, NODE_ROLL_DEG))
      poses.append(sim_scene.NodePose(np.array([x, y, z]), sim_scene.node_rotation(yaw, pitch, roll)))
    if len(poses) == 3:
      return tuple(poses)


def pose_distance(a: ViewSpec, b: ViewSpec) -> float:
  """Mean node-position distance (m) between two views under the best one-to-one node matching."""
  pa = np.array([p.position for p in a.nodes])
  pb = np.array([p.position for p in b.nodes])
  d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
  return float(d[np.arange(3), _PERMUTATIONS].mean(axis=1).min())


_PERMUTATIONS = np.array(list(itertools.permutations(range(3))))  # (6, 3): every one-to-one node matching


def _must_differ(split: str) -> tuple[str, ...]:
  return {"train": (), "val": ("train",), "test": ("train", "val")}[split]


def check_dissimilarity(views: Sequence[ViewSpec]) -> dict:
  """Checks the dissimilarity rule; returns {split: min pose distance to the splits it must differ from}.

  Raises ValueError naming the first pair of views that breaks it.
  """
  out = {}
  for v in views:
    for other in views:
      if other.split in _must_differ(v.split):
        d = pose_distance(v, other)
        out[v.split] = min(out.get(v.split, math.inf), d)
        if d < DISSIMILAR_MIN_M:
          raise ValueError(f"views {v.name} and {other.name}: pose distance {d:.3f} m < {DISSIMILAR_MIN_M} m "
                           "(dissimilarity rule)")
  return out


def sample_views(preset: str = "cpu", seed: int = 0, placement: str = DEFAULT_PLACEMENT,
                 one_train_placement: bool = False) -> list[ViewSpec]:
  """The dataset's view plan (no rendering): train, then val, then test views, satisfying the rule, their
  nodes placed by `placement` (PLACEMENTS). Deterministic in its arguments, so computed once per process
  (the rejection sampling takes seconds at the `cpu` preset's narrow sectors).

  `one_train_placement`: every train view records the first train view's placement (GDTM's repeated trials
  of one viewpoint: the motion, lighting and car of each are its own), so the train split is one view with
  the frames of all of them. The val and test views are the same as without it.
  """
  views = list(_sample_views(preset, seed, placement, PLACEMENTS.get(placement)))
  if one_train_placement:
    first = next(v for v in views if v.split == "train")
    views = [dataclasses.replace(v, nodes=first.nodes) if v.split == "train" else v for v in views]
  return views


@functools.lru_cache(maxsize=16)
def _sample_views(preset: str, seed: int, placement: str, _placement_value) -> tuple:
  # `_placement_value` (PLACEMENTS[placement], a frozen dataclass) is unused in the body: it is part of the
  # cache key, so that a placement whose ranges were changed in this process (a calibration study editing
  # PLACEMENTS) is sampled anew instead of returning the old ranges' views.
  p = get_preset(preset)
  get_placement(placement)
  views: list[ViewSpec] = []
  index = 0
  for split in SPLITS:
    for k in range(p.views[split]):
      rng = _rng(seed, index, 0, _PLAN)
      for _ in range(10_000):
        nodes = sample_node_poses(rng, placement)
        candidate = dataclasses.replace(_PLACEHOLDER, nodes=nodes)
        if all(pose_distance(candidate, v) >= DISSIMILAR_MIN_M for v in views if v.split in _must_differ(split)):
          break
      else:
        raise RuntimeError(f"sample_views: no {split} view {k} satisfies the dissimilarity rule")
      views.append(ViewSpec(
          name=f"{split}{k:02d}", split=split, index=index, nodes=nodes,
          lighting="poor" if k in p.poor_light[split] else "good",
          motion="random" if k % 3 == 2 else "track",
          num_frames=p.frames[split],
          car_colour="green" if k % 4 == 3 else "red",
          start_ms=EPOCH_MS + index * VIEW_GAP_MS + int(rng.integers(0, 3_600_000)),
          last_chunk_len=int(rng.integers(300, AUDIO_CHUNK - 100))))
      index += 1
  return tuple(views)


_PLACEHOLDER = ViewSpec("", "", -1, (), "good", "track", 0, "red", EPOCH_MS, 1)


def view_motion(view: ViewSpec, seed: int) -> sim_motion.Trajectory:
  """The car's trajectory in a view (the same for all of its nodes)."""
  return sim_motion.make_motion(view.motion, _rng(seed, view.index, 0, _MOTION), view.num_frames * FRAME_MS / 1000)


def mocap_dropouts(view: ViewSpec, seed: int) -> np.ndarray:
  """(num_frames,) bool: frames whose car position is NaN (rare, never frame 0)."""
  rng = _rng(seed, view.index, 1, _MOTION)
  lost = np.zeros(view.num_frames, bool)
  for _ in range(int(rng.poisson(view.num_frames / DROPOUT_FRAMES_MEAN))):
    length = int(rng.integers(1, DROPOUT_MAX_LEN + 1))
    if view.num_frames > length + 1:
      start = int(rng.integers(1, view.num_frames - length))
      lost[start:start + length] = True
  return lost


def radar_schedule(num_frames: int, phase_s: float) -> np.ndarray:
  """(num_frames,) index of the 4 Hz radar frame written at each 66 ms tick, GDTM-style sample-and-hold.

  Radar frame j is captured at phase_s + j / 4 s. Each tick takes the nearest frame if it is at most 100 ms
  away and otherwise repeats the previous tick's frame (GD align.py); the first tick takes the nearest.
  """
  t = np.arange(num_frames) * FRAME_MS / 1000
  period = 1.0 / sim_sensors.RADAR_RATE_HZ
  j = np.maximum(np.rint((t - phase_s) / period), 0).astype(np.int64)
  near = np.abs(phase_s + j * period - t) <= RADAR_MAX_GAP_S
  out = j.copy()
  for k in range(1, num_frames):
    if not near[k]:
      out[k] = out[k - 1]
  return out


# ---------------------------------------------------------------------------------------------- SSIM
def ssim(a, b, sigma: float = 1.5) -> float:
  """Mean structural similarity of two images (grey levels 0..255; colour is converted to grey).

  Wang et al. 2004: Gaussian window (sigma 1.5, 11 taps), K1 = 0.01, K2 = 0.03, L = 255, averaged over the
  'valid' region (the window fully inside the image).
  """
  return _ssim_stats(a, sigma).ssim(_ssim_stats(b, sigma))


class _ssim_stats:
  """Per-image SSIM terms (grey image, local mean, local variance), so that one image's are computed once
  when it is compared with many others."""

  def __init__(self, image, sigma: float = 1.5):
    self.sigma = sigma
    self.x = _grey(image)
    self.mu = self._blur(self.x)
    self.var = self._blur(self.x * self.x) - self.mu ** 2

  def _blur(self, x):
    return cv2.GaussianBlur(x, (11, 11), self.sigma, borderType=cv2.BORDER_REFLECT)

  def ssim(self, other: "_ssim_stats") -> float:
    if self.x.shape != other.x.shape:
      raise ValueError(f"ssim: image shapes differ: {self.x.shape} vs {other.x.shape}")
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    cov = self._blur(self.x * other.x) - self.mu * other.mu
    s = ((2 * self.mu * other.mu + c1) * (2 * cov + c2)) / (
        (self.mu ** 2 + other.mu ** 2 + c1) * (self.var + other.var + c2))
    r = 5
    return float(s[r:-r, r:-r].mean()) if min(s.shape) > 2 * r else float(s.mean())


def _grey(x) -> np.ndarray:
  x = np.asarray(x)
  if x.ndim == 3:
    x = cv2.cvtColor(x.astype(np.uint8), cv2.COLOR_BGR2GRAY)
  return x.astype(np.float64)


def max_ssim_to_train(first_frames: dict, views: Sequence[ViewSpec]) -> dict:
  """{view name: max SSIM of its first camera frames to the train views' (all node pairs; train: others)}."""
  train = [v for v in views if v.split == "train"]
  stats = {name: [_ssim_stats(f) for f in frames] for name, frames in first_frames.items()}
  out = {}
  for v in views:
    best = -1.0
    for u in train:
      if u.name == v.name:
        continue
      for fa in stats[v.name]:
        for fb in stats[u.name]:
          best = max(best, fa.ssim(fb))
    out[v.name] = best if best > -1.0 else None
  return out


# --------------------------------------------------------------------------------------- rendering jobs
@dataclasses.dataclass(frozen=True)
class _Job:
  split_dir: str        # Where this job's SplitWriter puts its (one-node) split.
  node_id: int          # GDTM node number 1..3.
  views: tuple          # ViewSpecs of the split, in time order.
  preset: str
  seed: int
  write_mocap: bool     # Only one job per split writes mocap.hdf5 (the others' stays empty and is dropped).
  cache_dir: str = ""   # Shared by the jobs: each view's car sound is computed once and reused by the others.

  @property
  def num_frames(self) -> int:
    return sum(v.num_frames for v in self.views)


_PROGRESS = None  # Shared frame counter of a worker process (multiprocessing.Value), or None.


def _init_worker(counter) -> None:
  global _PROGRESS
  _PROGRESS = counter
  cv2.setNumThreads(1)  # One process per core already.


def _count(n: int, callback: Callable[[int], None] | None) -> None:
  if callback is not None:
    callback(n)
  elif _PROGRESS is not None:
    with _PROGRESS.get_lock():
      _PROGRESS.value += n


def _run_job(job: _Job, callback: Callable[[int], None] | None = None) -> dict:
  """Renders and writes one node of every view of one split. Returns {view name: first camera frame}."""
  from flexloc_jax.data import gdtm  # Here, so that planning views needs no HDF5 stack.

  p = get_preset(job.preset)
  cam = sim_scene.CameraModel(*p.camera_render_hw, sim_scene.CAMERA_HFOV_DEG)
  dep = sim_scene.CameraModel(*p.depth_render_hw, sim_scene.DEPTH_HFOV_DEG)
  first = {}
  n = job.node_id - 1
  with gdtm.SplitWriter(job.split_dir, node_ids=(job.node_id,), jpeg_quality=p.jpeg_quality,
                        jpeg_chroma_444=p.jpeg_chroma_444) as writer:
    for view in job.views:
      first[view.name] = _render_view_node(writer, view, n, job, cam, dep, p, callback)
  return first


def area_resize(image: np.ndarray, hw) -> np.ndarray:
  """A uint8 image area-averaged (cv2.INTER_AREA, in float32, then rounded) to `hw`; unchanged at that size.

  In float32 as the input pipeline's resize (`pipeline.stretch_resize`), so a stored frame is that resize
  of the rendered one, rounded once."""
  h, w = int(hw[0]), int(hw[1])
  if image.shape[:2] == (h, w):
    return image
  small = cv2.resize(image.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
  return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def _view_sound(view: ViewSpec, traj, seed: int, cache_dir: str) -> sim_sensors.CarSound:
  """The view's CarSound; computed once per view and shared through `cache_dir` by the node jobs (the
  result is the same whichever job computes it, so this changes no byte of the output)."""
  path = os.path.join(cache_dir, f"sound_{view.index}.npy") if cache_dir else ""
  if path and os.path.isfile(path):
    return sim_sensors.CarSound.from_source(np.load(path))
  sound = sim_sensors.CarSound(traj.times, traj.speed, view.num_frames * FRAME_MS / 1000 + 0.1,
                               _rng(seed, view.index, 0, _SOUND))
  if path:
    tmp = f"{path}.{os.getpid()}.tmp.npy"
    np.save(tmp, sound.source)
    os.replace(tmp, path)  # Atomic: a concurrent reader sees the whole file or none.
  return sound


def _render_view_node(writer, view: ViewSpec, n: int, job: _Job, cam, dep, preset: Preset,
                      callback) -> np.ndarray:
  """Renders and writes one node of one view; returns its first camera frame as rendered (the SSIM of
  views.json is taken at the render size, whatever size the dataset stores)."""
  seed, node_id = job.seed, job.node_id
  pose = view.nodes[n]
  traj = view_motion(view, seed)
  lost = mocap_dropouts(view, seed)
  renderer = sim_scene.NodeRenderer(pose, cam, dep, view.lighting, preset.ss)
  radar = sim_sensors.RadarModel(pose)
  sound = _view_sound(view, traj, seed, job.cache_dir)
  mics = sim_sensors.MicArray(pose, _rng(seed, view.index, n, _MICS))
  rng_cam = _rng(seed, view.index, n, _CAMERA)
  rng_depth = _rng(seed, view.index, n, _DEPTH)
  rng_radar = _rng(seed, view.index, n, _RADAR)
  phase = rng_radar.uniform(0, 1.0 / sim_sensors.RADAR_RATE_HZ)  # Radar clock offset against the ticks.
  schedule = radar_schedule(view.num_frames, phase)
  radar_frame, radar_j = None, -1
  nodes = view.node_dicts()
  first = None
  block = 64
  for k0 in range(0, view.num_frames, block):
    k1 = min(k0 + block, view.num_frames)
    t_ticks = np.arange(k0, k1) * FRAME_MS / 1000
    xz, vel, heading = traj.at(t_ticks)
    # Audio: the continuous signal of this block of ticks, cut into 1056-sample chunks.
    s0 = k0 * AUDIO_CHUNK
    ns = (k1 - k0) * AUDIO_CHUNK
    t_samples = (s0 + np.arange(ns)) / sim_sensors.AUDIO_RATE_HZ
    audio = mics.receive(sound, s0 / sim_sensors.AUDIO_RATE_HZ, ns, traj.xyz(t_samples))
    for i, k in enumerate(range(k0, k1)):
      ts = view.start_ms + FRAME_MS * k
      car = sim_scene.CarState((float(xz[i, 0]), float(xz[i, 1])), float(heading[i]), view.car_colour)
      car_xyz = np.array([xz[i, 0], sim_scene.CAR_CENTRE_HEIGHT, xz[i, 1]])
      image = renderer.camera_image(car, rng_cam)
      if first is None:
        first = image
      writer.write_zed(ts, node_id, area_resize(image, preset.camera_hw))
      writer.write_realsense_depth(ts, node_id, area_resize(renderer.depth_image(car, rng_depth), preset.depth_hw))
      chunk = audio[i * AUDIO_CHUNK:(i + 1) * AUDIO_CHUNK]
      if k == view.num_frames - 1:
        chunk = chunk[:view.last_chunk_len]
      writer.write_respeaker(ts, node_id, sim_sensors.respeaker_chunk(chunk),
                             direction=sim_sensors.doa_degrees(pose, car_xyz))
      if schedule[k] != radar_j:  # A new radar frame: the car where it was at the radar's capture time.
        radar_j = int(schedule[k])
        t_r = phase + radar_j / sim_sensors.RADAR_RATE_HZ
        rxz, rvel, _ = traj.at(t_r)
        radar_frame = radar.frame(np.array([rxz[0], sim_scene.CAR_CENTRE_HEIGHT, rxz[1]]),
                                  np.array([rvel[0], 0.0, rvel[1]]), rng_radar)
      writer.write_mmwave(ts, node_id, radar_frame)
      if job.write_mocap:
        if lost[k]:
          writer.write_mocap(ts, nodes, [math.nan] * 3, np.full(9, math.nan))
        else:
          writer.write_mocap(ts, nodes, car_xyz, sim_scene.node_rotation(float(heading[i]), 0.0, 0.0))
    _count(k1 - k0, callback)
  return first


# ------------------------------------------------------------------------------------------- progress
class _Progress:
  """A one-line progress bar on stderr: done/total frames, frames/s, ETA (frames = 3-node frames)."""

  def __init__(self, total: int, label: str, enabled: bool):
    self.total, self.label, self.enabled = total, label, enabled
    self.start = time.monotonic()
    self._last = 0.0
    # On a terminal the bar redraws in place; in a log file it is one line every 10 s instead.
    self._tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    self._every = 0.5 if self._tty else 10.0

  def update(self, done: float, force: bool = False) -> None:
    now = time.monotonic()
    if not self.enabled or (not force and now - self._last < self._every):
      return
    self._last = now
    el = max(now - self.start, 1e-9)
    rate = done / el
    eta = (self.total - done) / rate if rate > 0 else float("inf")
    frac = min(done / max(self.total, 1), 1.0)
    bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
    eta_s = f"{int(eta // 60)}:{int(eta % 60):02d}" if math.isfinite(eta) else "?"
    line = f"{self.label} [{bar}] {done:.0f}/{self.total} frames {rate:.1f} frames/s ETA {eta_s}"
    sys.stderr.write(f"\r{line} " if self._tty else f"{line}\n")
    sys.stderr.flush()

  def close(self, done: float) -> None:
    if self.enabled:
      self.update(done, force=True)
      if self._tty:
        sys.stderr.write("\n")
      sys.stderr.flush()


# ----------------------------------------------------------------------------------------- the dataset
def _remove_stale_tmp(parent: str, name: str) -> None:
  """Removes `<parent>/.<name>.tmp-<pid>-<id>` build directories of processes that no longer run (a simulation
  killed before it could remove its own); a live process's (this host's) is left alone."""
  pattern = re.compile(rf"^\.{re.escape(name)}\.tmp-(\d+)-[0-9a-f]{{8}}$")
  try:
    names = os.listdir(parent)
  except OSError:
    return
  for entry in names:
    m = pattern.match(entry)
    if not m or int(m.group(1)) == os.getpid():
      continue
    try:
      os.kill(int(m.group(1)), 0)
    except ProcessLookupError:
      shutil.rmtree(os.path.join(parent, entry), ignore_errors=True)
    except PermissionError:
      pass  # another user's live process


def simulate_dataset(out_dir, preset: str = "cpu", seed: int = 0, progress: bool = True,
                     workers: int | None = None, placement: str = DEFAULT_PLACEMENT,
                     one_train_placement: bool = False) -> dict:
  """Simulates a whole dataset into `out_dir` (train/ val/ test/ + views.json); returns a summary dict.

  Builds into a hidden temporary sibling and renames it at the end, so an interrupted run leaves nothing
  half-written. Refuses (FileExistsError) to overwrite an existing `out_dir`. `workers`: processes (default:
  1 for `tiny`, else the CPU count, at most 9 jobs).
  """
  t_start = time.monotonic()
  p = get_preset(preset)
  out_dir = os.path.abspath(os.fspath(out_dir))
  _remove_stale_tmp(*os.path.split(out_dir))  # a killed earlier run's, also when this one is refused below
  if os.path.lexists(out_dir):
    raise FileExistsError(f"{out_dir}: already exists; refusing to overwrite it (remove it or choose another --out)")
  views = sample_views(preset, seed, placement, one_train_placement)
  min_dist = check_dissimilarity(views)
  parent, name = os.path.split(out_dir)
  os.makedirs(parent, exist_ok=True)
  tmp = os.path.join(parent, f".{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
  os.makedirs(os.path.join(tmp, ".jobs"))
  cache_dir = os.path.join(tmp, ".jobs", "cache")
  os.makedirs(cache_dir)
  jobs = [_Job(os.path.join(tmp, ".jobs", f"{split}_node{nid}"), nid,
               tuple(v for v in views if v.split == split), preset, int(seed), nid == NODE_IDS[0], cache_dir)
          for split in SPLITS for nid in NODE_IDS]
  jobs.sort(key=lambda j: -j.num_frames)  # Longest first: balances the workers.
  total_node_frames = sum(j.num_frames for j in jobs)
  total_frames = total_node_frames // len(NODE_IDS)
  if workers is None:
    workers = 1 if preset == "tiny" else (os.cpu_count() or 1)
  workers = max(1, min(int(workers), len(jobs)))
  bar = _Progress(total_frames, f"simulate {preset}", progress)
  first_frames: dict = {}
  try:
    if workers == 1:
      done = [0]

      def on_frames(k):
        done[0] += k
        bar.update(done[0] / len(NODE_IDS))

      results = [_run_job(j, on_frames) for j in jobs]
    else:
      ctx = multiprocessing.get_context("spawn")
      counter = ctx.Value("q", 0)
      with ctx.Pool(workers, initializer=_init_worker, initargs=(counter,)) as pool:
        pending = [pool.apply_async(_run_job, (j,)) for j in jobs]
        while not all(r.ready() for r in pending):
          bar.update(counter.value / len(NODE_IDS))
          time.sleep(0.2)
        results = [r.get() for r in pending]  # Re-raises a worker's exception here.
    bar.close(total_frames)
    for job, res in zip(jobs, results):
      for view_name, frame in res.items():
        first_frames.setdefault(view_name, {})[job.node_id] = frame
    # Assemble each split from its three one-node job directories.
    for split in SPLITS:
      split_dir = os.path.join(tmp, split)
      os.makedirs(split_dir)
      for nid in NODE_IDS:
        job_dir = os.path.join(tmp, ".jobs", f"{split}_node{nid}")
        if nid == NODE_IDS[0]:
          os.rename(os.path.join(job_dir, "mocap.hdf5"), os.path.join(split_dir, "mocap.hdf5"))
        os.rename(os.path.join(job_dir, f"node_{nid}"), os.path.join(split_dir, f"node_{nid}"))
    shutil.rmtree(os.path.join(tmp, ".jobs"))
    frames_by_view = {v: [f[nid] for nid in NODE_IDS] for v, f in first_frames.items()}
    ssims = max_ssim_to_train(frames_by_view, views)
    doc = {
        "seed": int(seed),
        "preset": preset,
        "placement": placement,
        "one_train_placement": bool(one_train_placement),
        "dissimilarity_rule": DISSIMILARITY_RULE,
        "camera_hw": list(p.camera_hw),              # As stored in the dataset.
        "depth_hw": list(p.depth_hw),
        "render_camera_hw": list(p.camera_render_hw),  # As rendered (area-averaged to the stored size).
        "render_depth_hw": list(p.depth_render_hw),
        "views": [{
            "name": v.name, "split": v.split, "nodes": v.node_dicts(), "lighting": v.lighting,
            "motion": v.motion, "num_frames": v.num_frames, "car_colour": v.car_colour,
            "first_timestamp_ms": v.start_ms, "last_timestamp_ms": v.start_ms + FRAME_MS * (v.num_frames - 1),
            "max_ssim_to_train": ssims[v.name]} for v in views],
    }
    with open(os.path.join(tmp, "views.json"), "w") as f:
      json.dump(doc, f, indent=1)
    if os.path.lexists(out_dir):
      raise FileExistsError(f"{out_dir}: appeared while simulating; refusing to overwrite it")
    os.rename(tmp, out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  wall = time.monotonic() - t_start

  def max_of(split):
    vals = [ssims[v.name] for v in views if v.split == split and ssims[v.name] is not None]
    return max(vals) if vals else None

  return {
      "out_dir": out_dir, "preset": preset, "placement": placement, "one_train_placement": bool(one_train_placement),
      "seed": int(seed), "workers": workers,
      "views": {s: p.views[s] for s in SPLITS},
      "frames": {s: sum(v.num_frames for v in views if v.split == s) for s in SPLITS},
      "seconds": round(wall, 2), "frames_per_s": round(total_frames / wall, 1),
      "min_pose_distance_m": {k: round(v, 3) for k, v in min_dist.items()},
      "max_ssim_val_to_train": max_of("val"), "max_ssim_test_to_train": max_of("test"),
      "poor_light_views": [v.name for v in views if v.lighting == "poor"],
  }


# ----------------------------------------------------------------------------------------- benchmark
def benchmark(preset: str = "cpu", frames: int = 150, seed: int = 0) -> dict:
  """Renders and writes `frames` frames (all 3 nodes) of the first train view in one process; prints and
  returns {"simulator.frames_per_s": ..., "simulator.frames_per_cpu_s": ...} (3-node frames per second of
  wall / CPU time, including the per-view set-up, JPEG encoding and HDF5 writing)."""
  from flexloc_jax.data import gdtm  # noqa: F401  (import once, outside the timing)

  view = dataclasses.replace(sample_views(preset, seed)[0], num_frames=int(frames))
  with tempfile.TemporaryDirectory() as d:
    t0, c0 = time.monotonic(), time.process_time()
    for nid in NODE_IDS:
      _run_job(_Job(os.path.join(d, f"node{nid}"), nid, (view,), preset, seed, nid == 1, d), lambda k: None)
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
  # Per CPU-second too: on a shared machine wall time depends on the neighbours, CPU time much less.
  out = {"simulator.frames_per_s": round(frames / wall, 2), "simulator.frames_per_cpu_s": round(frames / cpu, 2),
         "preset": preset, "frames": int(frames), "processes": 1}
  print(json.dumps(out))
  return out
