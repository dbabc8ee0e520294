"""Shared fixtures: a tiny GDTM split written with raw h5py + cv2 straight from GDTM_FORMAT.md.

The writer here deliberately does not use `flexloc_jax.data.gdtm.SplitWriter`, so reader tests check the
reader against the format itself rather than against our own writer.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile

# A persistent XLA compilation cache for the test session (and the bin/* subprocesses the tests start, which
# inherit the environment): the same tiny programs are compiled by many tests, and a cache hit skips XLA's
# compile. A fresh temp dir per session, removed at its end, so every run of the suite is a cold run (what
# CI sees); set JAX_COMPILATION_CACHE_DIR to keep one across runs. Set before jax is imported anywhere.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  _SESSION_CACHE = tempfile.mkdtemp(prefix="flexloc-jax-test-xla-cache-")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE
else:
  _SESSION_CACHE = None
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
# The suite's programs run a few steps at tiny shapes, so XLA's CPU compile is most of their cost and code
# quality buys nothing: compile without LLVM's optimisation and with XLA's classic loop emitters instead of
# its fusion emitters (together about a fifth of the compile time of the tiny train step; each step then runs
# in tens of milliseconds instead of a few more; docs/PERFORMANCE.md), and run each program on one thread (the
# suite runs in two worker processes, pyproject.toml). None of this changes the semantics of a program, and
# the numerical tests compare against independent references with float tolerances.
# Set an optimisation level in XLA_FLAGS yourself to test the optimised build.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = " ".join(filter(None, [
      os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
      "--xla_cpu_use_fusion_emitters=false", "--xla_cpu_multi_thread_eigen=false"]))

# As bin/* do: keep XLA's per-step scratch memory mapped (before jax starts its threads; flexloc_jax/malloc.py).
from flexloc_jax.runtime import malloc  # noqa: E402

malloc.tune()

import cv2
import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def pytest_sessionfinish(session, exitstatus):
  if _SESSION_CACHE is not None:  # the process that made it (xdist workers inherit the variable)
    shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


T0_MS = 1_700_000_000_000  # 13 digits.
STEP_MS = 66


def _smooth_image(rng, h, w, channels=3):
  """A non-constant image with low-frequency structure (so JPEG error stays small)."""
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
  planes = []
  for _ in range(channels):
    a, b, c = rng.uniform(-1, 1, 3)
    p = 128 + 60 * np.sin(a * xx / 9 + b * yy / 7 + c * 6) + 40 * np.cos((xx + yy) / rng.uniform(8, 20))
    planes.append(p)
  return np.clip(np.stack(planes, -1), 0, 255).astype(np.uint8)


def make_view_poses(rng, num_nodes=3):
  """[(rotation (3,3) global->local, position (3,) m)] for one view."""
  out = []
  for _ in range(num_nodes):
    r = Rotation.from_rotvec(rng.uniform(-1.2, 1.2, 3)).as_matrix()
    p = np.array([rng.uniform(-2.5, 2.5), rng.uniform(0.6, 1.4), rng.uniform(-2.5, 2.5)])
    out.append((r, p))
  return out


def write_raw_split(split_dir, *, num_frames=12, seed=0, view_frames=None, img_hw=(64, 112), depth_hw=(48, 64),
                    radar_every=3, late_radar_node=3, late_radar_frame=2, short_audio_frame=4,
                    nan_frames=None, jpeg_quality=95):
  """Writes a GDTM split with raw h5py and returns what a correct reader must produce per frame.

  - mocap at every frame (T0 + 66 k); camera/depth/audio at every frame;
  - radar only every `radar_every`-th frame (a slow stream; the reader must hold it), plus one radar
    sample at a timestamp between frames (no mocap there), and `late_radar_node` gets no radar before
    frame `late_radar_frame` (unavailable, not dropped);
  - audio of frame `short_audio_frame` is a short chunk (500 rows) that must be zero-padded;
  - car position NaN cells at `nan_frames` {frame: [cells]} that must be filled from the last finite one;
  - node data after the last mocap timestamp (must not produce frames).
  `view_frames`: list of frame counts, one per segment; each segment gets new node poses unless a
  segment entry is given as ('same', k, count) to reuse segment k's poses.
  """
  rng = np.random.default_rng(seed)
  os.makedirs(split_dir)
  nodes = (1, 2, 3)
  if view_frames is None:
    view_frames = [num_frames]
  segments, poses_of = [], []
  for entry in view_frames:
    if isinstance(entry, tuple):
      poses_of.append(poses_of[entry[1]])
      segments.append(entry[2])
    else:
      poses_of.append(make_view_poses(rng))
      segments.append(entry)
  num_frames = sum(segments)
  seg_of_frame = np.repeat(np.arange(len(segments)), segments)
  nan_frames = {5: [2], 6: [0, 1, 2]} if nan_frames is None else nan_frames

  files = {"mocap": h5py.File(os.path.join(split_dir, "mocap.hdf5"), "w")}
  for n in nodes:
    os.makedirs(os.path.join(split_dir, f"node_{n}"))
    for stem in ("zed", "realsense", "respeaker", "mmwave"):
      files[(stem, n)] = h5py.File(os.path.join(split_dir, f"node_{n}", f"{stem}.hdf5"), "w")

  frames = []
  last_car = None
  radar_latest = {}
  for k in range(num_frames):
    ts = T0_MS + STEP_MS * k
    poses = poses_of[seg_of_frame[k]]
    car = np.array([rng.uniform(-1.5, 1.5), 0.06, rng.uniform(-1.5, 1.5)])
    written_car = car.copy()
    if k in nan_frames:
      written_car[nan_frames[k]] = np.nan
    objs = []
    for i, (r, p) in enumerate(poses):
      objs.append({"id": i, "type": "node", "position": p.tolist(),
                   "normalized_position": ((p - [-1.5, 0, -1.5]) / [4, 1, 4]).tolist(),
                   "roll": 0.0, "pitch": 0.0, "yaw": 0.0, "rotation": r.reshape(-1).tolist(),
                   "timestamp": "2023-11-14 22:13:20.000000"})
    objs.append({"id": 3, "type": "truck", "position": written_car.tolist(),
                 "normalized_position": [0.5, 0.5, 0.5], "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                 "rotation": np.eye(3).reshape(-1).tolist(), "timestamp": "2023-11-14 22:13:20.000000"})
    files["mocap"].create_dataset(f"{ts}/mocap", data=json.dumps(objs))  # json writes NaN as NaN.
    if np.all(np.isfinite(written_car)):
      last_car = written_car * 100
      car_cm = last_car
    else:
      car_cm = np.where(np.isfinite(written_car * 100), written_car * 100, last_car)

    expect = {"ts": ts, "car_cm": car_cm, "car_filled": k in nan_frames,
              "node_rot": np.stack([r for r, _ in poses]), "node_pos_cm": np.stack([p for _, p in poses]) * 100,
              "view_segment": int(seg_of_frame[k]), "camera": {}, "depth": {}, "audio": {}, "radar": {}}
    for n in nodes:
      bgr = _smooth_image(rng, *img_hw)
      ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
      assert ok
      files[("zed", n)].create_dataset(f"{ts}/node_{n}/zed_camera_left", data=buf.reshape(-1))
      expect["camera"][n] = bgr[..., ::-1]  # The reader returns RGB.
      cmap = cv2.applyColorMap(_smooth_image(rng, *depth_hw, channels=1)[..., 0], cv2.COLORMAP_JET)
      ok, buf = cv2.imencode(".jpg", cmap, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
      files[("realsense", n)].create_dataset(f"{ts}/node_{n}/realsense_camera_depth", data=buf.reshape(-1))
      expect["depth"][n] = cv2.cvtColor(cmap, cv2.COLOR_BGR2GRAY)
      rows = 500 if k == short_audio_frame else 1056
      wave = rng.uniform(-1, 1, (rows, 6)).astype(np.float32)
      d = files[("respeaker", n)].create_dataset(f"{ts}/node_{n}/mic_waveform", data=wave)
      d.attrs["direction"] = int(rng.integers(0, 360))
      audio = np.zeros((4, 1056), np.float32)
      for c in range(4):  # Independent loop: column 1 + c -> row c.
        for s in range(rows):
          audio[c, s] = wave[s, 1 + c]
      expect["audio"][n] = audio
      if k % radar_every == 0 and not (n == late_radar_node and k < late_radar_frame):
        rd = (4000 + 300 * rng.standard_normal((256, 16))).astype(np.float32)
        files[("mmwave", n)].create_dataset(f"{ts}/node_{n}/range_doppler", data=rd, compression="gzip")
        radar_latest[n] = rd
      expect["radar"][n] = radar_latest.get(n)
      if k == 7:  # A radar sample between frames (no mocap at ts + 33): frames 8.. must hold it.
        rd = (4000 + 300 * rng.standard_normal((256, 16))).astype(np.float32)
        files[("mmwave", n)].create_dataset(f"{ts + 33}/node_{n}/range_doppler", data=rd, compression="gzip")
        radar_latest[n] = rd
    frames.append(expect)
  # Node data after the last mocap frame: visited but emits nothing.
  ts_after = T0_MS + STEP_MS * num_frames
  for n in nodes:
    files[("mmwave", n)].create_dataset(f"{ts_after}/node_{n}/range_doppler",
                                        data=np.zeros((256, 16), np.float32), compression="gzip")
  for f in files.values():
    f.close()
  return {"frames": frames, "poses": poses_of, "segments": segments}


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
  """One simulated tiny dataset with its preprocessing caches built, for the whole session; tests only read it."""
  from flexloc_jax.sim import simulate
  from flexloc_jax.train import trainer
  import tiny
  root = str(tmp_path_factory.mktemp("sim") / "tiny")
  simulate.simulate_dataset(root, preset="tiny", seed=tiny.SIM_SEED, progress=False)
  trainer.open_splits(tiny.make_config(root), root)
  return root


@pytest.fixture(scope="session")
def tiny_run(tiny_root, tmp_path_factory):
  """The workdir of one uninterrupted in-process run of the suite config (tests/tiny.py) on `tiny_root`: the
  reference of the resume, interruption and storage tests, and a trained model for the evaluation tests.
  Read-only: a test that changes it works on a copy."""
  from flexloc_jax.train import trainer
  import tiny
  workdir = str(tmp_path_factory.mktemp("tiny-run") / "run")
  trainer.train_and_evaluate(tiny.make_config(tiny_root), workdir)
  return workdir


@pytest.fixture
def raw_split(tmp_path):
  """(split_dir, expected) for a default 12-frame raw split under tmp_path/data/train."""
  split_dir = str(tmp_path / "data" / "train")
  os.makedirs(os.path.dirname(split_dir))
  return split_dir, write_raw_split(split_dir)
