"""GDTM on-disk format: a streaming reader and an exact writer of one split (see shared/GDTM_FORMAT.md).

A split is a directory `mocap.hdf5` + `node_N/{zed,realsense,respeaker,mmwave}.hdf5` (N = 1, 2, 3) whose
top-level groups are 13-digit millisecond timestamps.

Reading (streams; never holds more than one frame):

  info = gdtm.scan_split("data/train")          # sorted mocap timestamps, frame count, file paths
  for frame in gdtm.iter_frames("data/train"):  # one decoded `Frame` per mocap timestamp
    frame.car_cm, frame.node_rot, frame.node_pos_cm, frame.sensors[("camera", 1)], frame.available("radar", 2)

Writing (the simulator's back end; files stay open, the split appears atomically on close):

  with gdtm.SplitWriter("data/train") as w:
    w.write_mocap(ts, nodes, car_position_m)
    w.write_zed(ts, 1, bgr); w.write_realsense_depth(ts, 1, bgr_colormap)
    w.write_respeaker(ts, 1, wave_n_by_6); w.write_mmwave(ts, 1, range_doppler)

Every malformed input raises `GdtmFormatError` (a `ValueError`) with a one-line message that names the file,
key or timestamp and what was expected.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import shutil
import uuid
from typing import Iterator, Sequence

import cv2
import h5py
import numpy as np

from flexloc_jax import pose as pose_lib
from flexloc_jax.data import MODALITIES

# Modality -> (file stem, dataset name) actually consumed by FlexLoc (FL cacher `valid_mods`).
MODALITY_SOURCES = {
    "camera": ("zed", "zed_camera_left"),
    "depth": ("realsense", "realsense_camera_depth"),
    "audio": ("respeaker", "mic_waveform"),
    "radar": ("mmwave", "range_doppler"),
}
# The order FL opens a split's files in: mocap, mmwave x3, realsense x3, respeaker x3, zed x3.
FILE_STEMS = ("mmwave", "realsense", "respeaker", "zed")
MOCAP_FILE = "mocap.hdf5"
DEFAULT_NODE_IDS = (1, 2, 3)
TIMESTAMP_DIGITS = 13
AUDIO_LEN = 1056           # One 66 ms pydub chunk at 16 kHz.
AUDIO_COLUMNS = 6          # ReSpeaker 6-channel firmware; columns 1..4 are the raw microphones.
RADAR_HW = (256, 16)       # (range bins, Doppler bins), as FL assumes.
# Bounds of GDTM's `normalize()` for `normalized_position` (metres; y is vertical).
NORMALIZE_MIN = np.array([-1.5, 0.0, -1.5])
NORMALIZE_MAX = np.array([2.5, 1.0, 2.5])
CAR_ID = 3                 # 'red_car' in GDTM's name list [node1, node2, node3, red_car, green_car].


class GdtmFormatError(ValueError):
  """A GDTM split that does not follow the on-disk format; the message names the file/key/timestamp."""


# ---------------------------------------------------------------------------------------------- helpers


def _check_timestamp(ts_ms, where: str) -> int:
  """Returns `ts_ms` as int if it is a 13-digit millisecond timestamp, else raises GdtmFormatError."""
  if isinstance(ts_ms, (bool, np.bool_)) or not isinstance(ts_ms, (int, np.integer)):
    raise GdtmFormatError(f"{where}: timestamp {ts_ms!r} is not an integer number of milliseconds")
  ts = int(ts_ms)
  if not 10 ** (TIMESTAMP_DIGITS - 1) <= ts < 10 ** TIMESTAMP_DIGITS:
    raise GdtmFormatError(f"{where}: timestamp {ts} is not a {TIMESTAMP_DIGITS}-digit millisecond time")
  return ts


def _rotvec(rotation: np.ndarray) -> np.ndarray:
  """Rotation vector (axis * angle, radians) of a 3x3 rotation, as scipy's `as_rotvec` (w >= 0 branch).

  GDTM stores these components as `roll`, `pitch`, `yaw` (they are not Euler angles). Numpy, no scipy at
  run time: Markley's quaternion, then angle = 2 atan2(|v|, w).
  """
  r = np.asarray(rotation, np.float64).reshape(3, 3)
  tr = np.trace(r)
  k = int(np.argmax([r[0, 0], r[1, 1], r[2, 2], tr]))
  if k == 3:
    q = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], 1 + tr])
  else:
    i, j, l = k, (k + 1) % 3, (k + 2) % 3
    q = np.empty(4)
    q[i] = 1 - tr + 2 * r[i, i]
    q[j] = r[j, i] + r[i, j]
    q[l] = r[l, i] + r[i, l]
    q[3] = r[l, j] - r[j, l]
  q /= np.linalg.norm(q)
  if q[3] < 0:
    q = -q
  v = q[:3]
  s = np.linalg.norm(v)
  if s < 1e-12:
    return 2.0 * v  # Small-angle limit.
  return v * (2.0 * math.atan2(s, q[3]) / s)


def _mocap_object(obj_id: int, obj_type: str, position, rotation, timestamp_str: str) -> dict:
  """One entry of the mocap JSON list with every field of GDTM_FORMAT.md section 2."""
  p = np.asarray(position, np.float64).reshape(3)
  r = np.asarray(rotation, np.float64).reshape(9)
  normalized = (p - NORMALIZE_MIN) / (NORMALIZE_MAX - NORMALIZE_MIN)
  if np.all(np.isfinite(r)):
    roll, pitch, yaw = (float(c) for c in _rotvec(r))
  else:
    roll = pitch = yaw = float("nan")
  return {
      "id": int(obj_id),
      "type": obj_type,
      "position": [float(c) for c in p],
      "normalized_position": [float(c) for c in normalized],
      "roll": roll,
      "pitch": pitch,
      "yaw": yaw,
      "rotation": [float(c) for c in r],
      "timestamp": timestamp_str,
  }


def _timestamp_string(ts_ms: int) -> str:
  """`YYYY-MM-DD HH:MM:SS.ffffff` of a millisecond time (UTC, as GDTM's docker processing most likely used)."""
  t = datetime.datetime.fromtimestamp(ts_ms / 1000.0, tz=datetime.timezone.utc)
  return t.strftime("%Y-%m-%d %H:%M:%S.%f")


def _check_image(image, where: str) -> np.ndarray:
  a = np.asarray(image)
  if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
    raise GdtmFormatError(f"{where}: expected a uint8 (H, W, 3) BGR image, got {a.dtype} {a.shape}")
  return a


# ---------------------------------------------------------------------------------------------- writer


class SplitWriter:
  """Writes one GDTM split exactly as GDTM's `convert`/`merge` scripts leave it (GDTM_FORMAT.md sections 1-2).

  All 13 files are opened once and kept open. Everything goes into a temporary sibling directory that is
  renamed to `split_dir` on a successful `close()`; if the `with` block raises, the temporary directory is
  removed, so a split directory is either complete or absent.
  """

  def __init__(self, split_dir, node_ids: Sequence[int] = DEFAULT_NODE_IDS, jpeg_quality: int = 90):
    self.split_dir = os.path.abspath(os.fspath(split_dir))
    if os.path.lexists(self.split_dir):
      raise FileExistsError(f"{self.split_dir}: split directory already exists; refusing to overwrite it")
    self.node_ids = tuple(int(n) for n in node_ids)
    if not self.node_ids or len(set(self.node_ids)) != len(self.node_ids) or min(self.node_ids) < 1:
      raise ValueError(f"node_ids: expected distinct positive integers, got {node_ids!r}")
    self.jpeg_quality = int(jpeg_quality)
    parent, name = os.path.split(self.split_dir)
    os.makedirs(parent, exist_ok=True)
    # Hidden sibling on the same filesystem, so the final os.rename is atomic.
    self._tmp_dir = os.path.join(parent, f".{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    os.makedirs(self._tmp_dir)
    self._files: dict[tuple[str, int], h5py.File] = {}
    self._closed = False
    try:
      self._files[("mocap", 0)] = h5py.File(os.path.join(self._tmp_dir, MOCAP_FILE), "w")
      for n in self.node_ids:
        os.makedirs(os.path.join(self._tmp_dir, f"node_{n}"))
        for stem in FILE_STEMS:
          self._files[(stem, n)] = h5py.File(os.path.join(self._tmp_dir, f"node_{n}", f"{stem}.hdf5"), "w")
    except BaseException:
      self.abort()
      raise
    self._jpeg_params = [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality]
    self._str_dtype = h5py.string_dtype("utf-8")
    self._lcpl = h5py.h5p.create(h5py.h5p.LINK_CREATE)
    self._lcpl.set_create_intermediate_group(True)
    self._dset_props: dict = {}
    self._str_tid = h5py.h5t.py_create(self._str_dtype, logical=True)
    self._scalar_space = h5py.h5s.create(h5py.h5s.SCALAR)
    self._node_objects: dict = {}

  # -- context manager
  def __enter__(self) -> "SplitWriter":
    return self

  def __exit__(self, exc_type, exc, tb) -> None:
    if exc_type is None:
      self.close()
    else:
      self.abort()

  # -- internals
  def _file(self, stem: str, node: int) -> h5py.File:
    if self._closed:
      raise ValueError(f"{self.split_dir}: SplitWriter is closed")
    try:
      return self._files[(stem, int(node))]
    except KeyError:
      raise ValueError(f"node {node!r}: not one of this writer's node_ids {self.node_ids}") from None

  def _put(self, f: h5py.File, path: str, data: np.ndarray, gzip: bool = False) -> h5py.h5d.DatasetID:
    """Creates and writes one array dataset at `path` through h5py's low-level API.

    The high-level `create_dataset` costs ~3x more per call in Python overhead, and the simulator writes
    ~220k datasets per split. Intermediate /<ts>/node_N groups are created by the link-creation property.
    """
    data = np.ascontiguousarray(data)
    key = (data.dtype.str, data.shape, gzip)
    props = self._dset_props.get(key)
    if props is None:
      dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
      if gzip:
        dcpl.set_chunk(data.shape)  # One chunk per frame, as h5py's auto-chunking picks for these sizes.
        dcpl.set_deflate(1)  # Level 1: ~1.6x faster than h5py's default 4 and same size on noisy heatmaps.
      props = (h5py.h5t.py_create(data.dtype), h5py.h5s.create_simple(data.shape), dcpl)
      self._dset_props[key] = props
    tid, space, dcpl = props
    try:
      dsid = h5py.h5d.create(f.id, path.encode(), tid, space, dcpl=dcpl, lcpl=self._lcpl)
    except (ValueError, KeyError) as e:  # h5py: "name already exists"
      raise GdtmFormatError(f"{os.path.basename(f.filename)}: cannot write /{path} ({e})") from None
    dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, data)
    return dsid

  # -- public API
  def write_mocap(self, ts_ms: int, nodes: list[dict], car_position_m, car_rotation=None) -> None:
    """Writes `/<ts>/mocap`: the JSON list of node objects (in the given order) and one 'truck' (id 3).

    nodes: [{'id': 0, 'position': [x, y, z] metres, 'rotation': 9 floats row-major global->local}, ...].
    car_position_m: (3,) metres, y vertical; NaN allowed (an OptiTrack dropout, as in the real data).
    car_rotation: the car's 3x3 (or 9) rotation; identity when None.
    """
    ts = _check_timestamp(ts_ms, f"{MOCAP_FILE} write_mocap")
    tstr = _timestamp_string(ts)
    objs = []
    for k, node in enumerate(nodes):
      try:
        cache_key = (int(node["id"]), tuple(np.asarray(node["position"], np.float64).reshape(-1).tolist()),
                     tuple(np.asarray(node["rotation"], np.float64).reshape(-1).tolist()))
        obj = self._node_objects.get(cache_key)
        if obj is None:  # Node poses are constant per view: compute the rotation vector once.
          obj = self._node_objects[cache_key] = _mocap_object(cache_key[0], "node", cache_key[1], cache_key[2], "")
      except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"write_mocap ts {ts}: node entry {k} needs 'id', 'position' (3) and 'rotation' (9): {e}"
                         ) from None
      objs.append({**obj, "timestamp": tstr})
    car_rot = np.eye(3) if car_rotation is None else car_rotation
    objs.append(_mocap_object(CAR_ID, "truck", car_position_m, car_rot, tstr))
    f = self._file("mocap", 0)
    path = f"{ts}/mocap"
    # json writes NaN as the bare token NaN, which json.loads (and so FL's cacher) reads back.
    text = np.array(json.dumps(objs), dtype=self._str_dtype)
    try:  # A scalar variable-length UTF-8 string dataset, written low-level for speed (see _put).
      dsid = h5py.h5d.create(f.id, path.encode(), self._str_tid, self._scalar_space, lcpl=self._lcpl)
    except (ValueError, KeyError) as e:
      raise GdtmFormatError(f"{MOCAP_FILE}: cannot write /{path} ({e})") from None
    dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, text)

  def write_zed(self, ts_ms: int, node: int, bgr_uint8_hwc) -> None:
    """Writes `/<ts>/node_N/zed_camera_left`: the JPEG bytes (1-D uint8) of a BGR image (real: 270x480)."""
    f = self._file("zed", node)
    self._write_jpeg(f, ts_ms, node, "zed_camera_left", bgr_uint8_hwc)

  def write_realsense_depth(self, ts_ms: int, node: int, bgr_uint8_hwc) -> None:
    """Writes `/<ts>/node_N/realsense_camera_depth`: JPEG of the colour-mapped depth frame (real: 120x160x3)."""
    f = self._file("realsense", node)
    self._write_jpeg(f, ts_ms, node, "realsense_camera_depth", bgr_uint8_hwc)

  def _write_jpeg(self, f, ts_ms, node, key, image) -> None:
    where = f"node_{node}/{os.path.basename(f.filename)} {key}"
    ts = _check_timestamp(ts_ms, where)
    image = _check_image(image, f"{where} ts {ts}")
    ok, buf = cv2.imencode(".jpg", image, self._jpeg_params)
    if not ok:
      raise GdtmFormatError(f"{where} ts {ts}: cv2.imencode failed")
    self._put(f, f"{ts}/node_{node}/{key}", buf.reshape(-1))

  def write_respeaker(self, ts_ms: int, node: int, wave_float32_n_by_6, direction: int = 0) -> None:
    """Writes `/<ts>/node_N/mic_waveform`: float32 (n <= 1056, 6) in [-1, 1], with the int attr `direction`."""
    f = self._file("respeaker", node)
    ts = _check_timestamp(ts_ms, f"node_{node}/respeaker.hdf5 mic_waveform")
    w = np.asarray(wave_float32_n_by_6)
    if w.dtype != np.float32 or w.ndim != 2 or w.shape[1] != AUDIO_COLUMNS or not 1 <= w.shape[0] <= AUDIO_LEN:
      raise GdtmFormatError(f"node_{node}/respeaker.hdf5 /{ts}/node_{node}/mic_waveform: expected float32 "
                            f"(n<={AUDIO_LEN}, {AUDIO_COLUMNS}), got {w.dtype} {w.shape}")
    dsid = self._put(f, f"{ts}/node_{node}/mic_waveform", w)
    h5py.Dataset(dsid).attrs["direction"] = int(direction)

  def write_mmwave(self, ts_ms: int, node: int, range_doppler_float32) -> None:
    """Writes `/<ts>/node_N/range_doppler`: float32 (256, 16), gzip, raw TI heatmap units (about 4000)."""
    f = self._file("mmwave", node)
    ts = _check_timestamp(ts_ms, f"node_{node}/mmwave.hdf5 range_doppler")
    x = np.asarray(range_doppler_float32)
    if x.dtype != np.float32 or x.shape != RADAR_HW:
      raise GdtmFormatError(f"node_{node}/mmwave.hdf5 /{ts}/node_{node}/range_doppler: expected float32 "
                            f"{RADAR_HW}, got {x.dtype} {x.shape}")
    self._put(f, f"{ts}/node_{node}/range_doppler", x, gzip=True)

  def close(self) -> None:
    """Closes all files, fsyncs them and renames the temporary directory to `split_dir`."""
    if self._closed:
      return
    try:
      for f in self._files.values():
        name = f.filename
        f.close()
        with open(name, "rb+") as fh:
          os.fsync(fh.fileno())
      self._files = {}
      if os.path.lexists(self.split_dir):
        raise FileExistsError(f"{self.split_dir}: appeared while writing; refusing to overwrite it")
      os.rename(self._tmp_dir, self.split_dir)
      _fsync_dir(os.path.dirname(self.split_dir))
      self._closed = True
    except BaseException:
      self.abort()
      raise

  def abort(self) -> None:
    """Closes all files and removes the temporary directory; `split_dir` is not created."""
    for f in self._files.values():
      try:
        f.close()
      except Exception:  # Already broken; we are deleting it anyway.
        pass
    self._files = {}
    self._closed = True
    shutil.rmtree(self._tmp_dir, ignore_errors=True)


def _fsync_dir(path: str) -> None:
  """fsyncs a directory so a rename inside it survives a crash (no-op where unsupported)."""
  try:
    fd = os.open(path, os.O_RDONLY)
  except OSError:
    return
  try:
    os.fsync(fd)
  except OSError:
    pass
  finally:
    os.close(fd)
