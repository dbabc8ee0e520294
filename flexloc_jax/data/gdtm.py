"""GDTM on-disk format: a streaming reader and an exact writer of one split (docs/DATA.md).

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
key or timestamp and what was expected; HDF5 library errors (a truncated or damaged file) are turned into the
same. Non-finite radar or audio samples (NaN/inf) are a sensor dropout, not an error: that (modality, node) is
unavailable until its next finite sample (`Frame.nonfinite` names it), so it is masked, never fed as data. So
is a stream held longer than `iter_frames(max_fill_ms=...)` since its latest sample (`Frame.stale`).
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import shutil
import uuid
from typing import Iterator, Optional, Sequence

import cv2
import h5py
import numpy as np

from flexloc_jax import pose as pose_lib
from flexloc_jax.runtime.fileio import fsync_dir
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
MAX_POSITION_M = 1e4       # A mocap position beyond 10 km is corrupt data (it would overflow float32 cm).
# HDF5 file-format bounds of the files SplitWriter writes: the 1.8 format's compact groups (links stored in
# the group's object header) instead of the earliest format's B-tree + heap per group. A split holds two
# groups per frame in every file, so this is most of a file's size beyond the data; HDF5 1.8 (2008) and
# every h5py read it. The upper bound keeps newer libraries from writing what 1.8 cannot read.
WRITE_LIBVER = ("v108", "v108")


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
  """One entry of the mocap JSON list with every field of docs/DATA.md, "Mocap fields"."""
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
  """Writes one GDTM split exactly as GDTM's `convert`/`merge` scripts leave it (docs/DATA.md, "Files and layout").

  All 13 files are opened once and kept open. Everything goes into a temporary sibling directory that is
  renamed to `split_dir` on a successful `close()`; if the `with` block raises, the temporary directory is
  removed, so a split directory is either complete or absent.
  """

  def __init__(self, split_dir, node_ids: Sequence[int] = DEFAULT_NODE_IDS, jpeg_quality: int = 90,
               jpeg_chroma_444: bool = False):
    """`jpeg_quality` (1..100) and `jpeg_chroma_444` (full-resolution colour instead of 4:2:0 subsampling,
    which at small image sizes costs more than the quality setting) apply to the camera and depth JPEGs."""
    self.split_dir = os.path.abspath(os.fspath(split_dir))
    if os.path.lexists(self.split_dir):
      raise FileExistsError(f"{self.split_dir}: split directory already exists; refusing to overwrite it")
    self.node_ids = tuple(int(n) for n in node_ids)
    if not self.node_ids or len(set(self.node_ids)) != len(self.node_ids) or min(self.node_ids) < 1:
      raise ValueError(f"node_ids: expected distinct positive integers, got {node_ids!r}")
    self.jpeg_quality = int(jpeg_quality)
    if not 1 <= self.jpeg_quality <= 100:
      raise ValueError(f"jpeg_quality: expected 1..100, got {jpeg_quality!r}")
    parent, name = os.path.split(self.split_dir)
    os.makedirs(parent, exist_ok=True)
    # Hidden sibling on the same filesystem, so the final os.rename is atomic.
    self._tmp_dir = os.path.join(parent, f".{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    os.makedirs(self._tmp_dir)
    self._files: dict[tuple[str, int], h5py.File] = {}
    self._closed = False
    try:
      self._files[("mocap", 0)] = _limit_metadata_cache(
          h5py.File(os.path.join(self._tmp_dir, MOCAP_FILE), "w", libver=WRITE_LIBVER))
      for n in self.node_ids:
        os.makedirs(os.path.join(self._tmp_dir, f"node_{n}"))
        for stem in FILE_STEMS:
          path = os.path.join(self._tmp_dir, f"node_{n}", f"{stem}.hdf5")
          self._files[(stem, n)] = _limit_metadata_cache(h5py.File(path, "w", libver=WRITE_LIBVER))
    except BaseException:
      self.abort()
      raise
    self._jpeg_params = [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality]
    if jpeg_chroma_444:
      self._jpeg_params += [int(cv2.IMWRITE_JPEG_SAMPLING_FACTOR), int(cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)]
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
    f = self._files.get((stem, node)) if isinstance(node, (int, np.integer)) else None
    if f is None:
      raise ValueError(f"node {node!r}: not one of this writer's node_ids {self.node_ids}")
    return f

  def _put(self, f: h5py.File, path: str, data: np.ndarray, gzip: bool = False) -> h5py.h5d.DatasetID:
    """Creates and writes one array dataset at `path` through h5py's low-level API.

    The high-level `create_dataset` costs ~3x more per call in Python overhead, and the simulator writes
    ~220k datasets per split. Intermediate /<ts>/node_N groups are created by the link-creation property.
    `gzip`: one chunk, byte-shuffled then deflated (both standard HDF5 filters, so any h5py reader sees
    the plain array): shuffling groups the bytes of equal significance, and the high (sign, exponent) bytes
    of float samples repeat, where interleaved they look random to deflate.
    """
    data = np.ascontiguousarray(data)
    key = (data.dtype.str, data.shape, gzip)
    props = self._dset_props.get(key)
    if props is None:
      dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
      if gzip:
        dcpl.set_chunk(data.shape)  # One chunk per frame, as h5py's auto-chunking picks for these sizes.
        dcpl.set_shuffle()
        dcpl.set_deflate(1)  # Level 1: faster than h5py's default 4 and about the same size on noisy samples.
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
    node = int(node)
    self._write_jpeg(f, ts_ms, node, "zed_camera_left", bgr_uint8_hwc)

  def write_realsense_depth(self, ts_ms: int, node: int, bgr_uint8_hwc) -> None:
    """Writes `/<ts>/node_N/realsense_camera_depth`: JPEG of the colour-mapped depth frame (real: 120x160x3)."""
    f = self._file("realsense", node)
    node = int(node)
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
    """Writes `/<ts>/node_N/mic_waveform`: float32 (n <= 1056, 6) in [-1, 1], with the int attr `direction`
    (shuffled and deflated: readers see the float32 array)."""
    f = self._file("respeaker", node)
    node = int(node)
    ts = _check_timestamp(ts_ms, f"node_{node}/respeaker.hdf5 mic_waveform")
    w = np.asarray(wave_float32_n_by_6)
    if w.dtype != np.float32 or w.ndim != 2 or w.shape[1] != AUDIO_COLUMNS or not 1 <= w.shape[0] <= AUDIO_LEN:
      raise GdtmFormatError(f"node_{node}/respeaker.hdf5 /{ts}/node_{node}/mic_waveform: expected float32 "
                            f"(n<={AUDIO_LEN}, {AUDIO_COLUMNS}), got {w.dtype} {w.shape}")
    dsid = self._put(f, f"{ts}/node_{node}/mic_waveform", w, gzip=True)
    h5py.Dataset(dsid).attrs["direction"] = int(direction)

  def write_mmwave(self, ts_ms: int, node: int, range_doppler_float32) -> None:
    """Writes `/<ts>/node_N/range_doppler`: float32 (256, 16), shuffled and deflated, raw TI heatmap units
    (about 4000)."""
    f = self._file("mmwave", node)
    node = int(node)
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
      fsync_dir(os.path.dirname(self.split_dir))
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


def _limit_metadata_cache(f: h5py.File) -> h5py.File:
  """Caps HDF5's per-file metadata cache at 1 MB (default: grows to 32 MB per file).

  A split has 13 files and one group per frame in each; with the default cache a read or write pass
  grows by ~0.25 MB per frame until 13 x 32 MB. Groups are visited once, in order, so a small cache
  loses nothing (measured: reading is faster, writing as fast, and memory stays flat over 16k frames).
  """
  mdc = f.id.get_mdc_config()
  mdc.set_initial_size, mdc.initial_size, mdc.min_size, mdc.max_size = True, 512 << 10, 128 << 10, 1 << 20
  f.id.set_mdc_config(mdc)
  return f


# ---------------------------------------------------------------------------------------------- reader


@dataclasses.dataclass(frozen=True)
class SplitInfo:
  """What `scan_split` learns from the key listings alone (no frame is decoded).

  timestamps: (F,) int64, the sorted mocap timestamps; one frame is emitted per entry. A split scanned
    with `require_mocap=False` that has no mocap.hdf5 takes every timestamp any node file holds instead.
  files: {('mocap', 0) or (modality, node_id): path of the HDF5 file}; ('mocap', 0) absent without mocap.
  stream_timestamps: same keys -> (K,) int64 sorted top-level keys of that file.
  """
  split_dir: str
  node_ids: tuple
  modalities: tuple
  timestamps: np.ndarray
  files: dict
  stream_timestamps: dict = dataclasses.field(repr=False)

  @property
  def num_frames(self) -> int:
    return int(self.timestamps.shape[0])

  @property
  def has_mocap(self) -> bool:
    """False for a recording without mocap.hdf5 (`scan_split(require_mocap=False)`): no poses, no car."""
    return ("mocap", 0) in self.files

  def source_files(self) -> list:
    """The split's HDF5 paths in FL's reading order: mocap, then mmwave, realsense, respeaker, zed per node."""
    stem_of = {m: MODALITY_SOURCES[m][0] for m in self.modalities}
    keys = sorted((k for k in self.files if k[0] != "mocap"),
                  key=lambda k: (FILE_STEMS.index(stem_of[k[0]]), k[1]))
    return [self.files[("mocap", 0)]] * self.has_mocap + [self.files[k] for k in keys]


@dataclasses.dataclass
class Frame:
  """One decoded frame (a mocap timestamp plus the forward-filled node data at that moment).

  `sensors` maps (modality, node_id) to the decoded array; a key is absent while that stream has not
  produced any data yet (the frame reports it unavailable instead of zero-filling it). Arrays are shared
  between consecutive frames when a stream is held (forward fill), so they are read-only.
    camera (H, W, 3) uint8 RGB | depth (H, W) uint8 grayscale of the colour map
    audio (4, 1056) float32 raw mics, right zero-padded | radar (256, 16) float32 raw heatmap units
  """
  index: int                 # Position of this frame in the split (0..F-1).
  timestamp: int             # 13-digit milliseconds.
  car_cm: np.ndarray         # (3,) float64 [x, y (vertical), z] cm; NaN cells filled from the last finite frame
                             # (NaN without ground truth: iter_frames(require_car=False) before any, no mocap).
  car_filled: bool           # True when car_cm was (partly) filled over a mocap dropout.
  node_rot: np.ndarray       # (N, 3, 3) float64 global->local rotation per node (node_ids order); NaN without mocap.
  node_pos_cm: np.ndarray    # (N, 3) float64 node position, cm; NaN without mocap.
  sensors: dict
  # (modality, node) whose latest sample holds NaN/inf: unavailable (absent from `sensors`) until the next
  # finite sample of that stream.
  nonfinite: tuple = ()
  # (modality, node) whose latest sample is older than iter_frames' `max_fill_ms`: unavailable (absent from
  # `sensors`) until that stream's next sample.
  stale: tuple = ()

  @property
  def car_xz_cm(self) -> np.ndarray:
    """(2,) the ground-plane target (x, z) in cm (FL: gt_pos[..., [0, 2]])."""
    return self.car_cm[[0, 2]]

  def available(self, modality: str, node: int) -> bool:
    """Whether (modality, node) has data at this frame (seen at or before this timestamp)."""
    return (modality, int(node)) in self.sensors


def _open_h5(path: str) -> h5py.File:
  if not os.path.isfile(path):
    raise GdtmFormatError(f"{path}: missing file (a GDTM split needs {MOCAP_FILE} and node_N/"
                          f"{{{','.join(FILE_STEMS)}}}.hdf5)")
  try:
    f = h5py.File(path, "r")
  except OSError as e:
    reason = str(e).splitlines()[0] if str(e) else type(e).__name__
    raise GdtmFormatError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {reason}") from None
  return _limit_metadata_cache(f)


H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, SystemError)  # What a damaged file raises.


def _h5_error(path: str, what: str, e: BaseException) -> GdtmFormatError:
  """A one-line GdtmFormatError for an HDF5 library error while reading `what` of `path`."""
  if isinstance(e, GdtmFormatError):
    return e
  text = str(e).strip().splitlines()
  return GdtmFormatError(f"{path} {what}: unreadable (truncated or damaged HDF5?): "
                         f"{type(e).__name__}: {text[0] if text else ''}")


def _parse_keys(keys, path: str) -> np.ndarray:
  """Sorted int64 timestamps of a file's top-level keys; every key must be a 13-digit decimal string."""
  keys = list(keys)
  for k in keys:
    if len(k) != TIMESTAMP_DIGITS or not k.isdigit() or not k.isascii() or k[0] == "0":
      raise GdtmFormatError(f"{path}: top-level key {k!r} is not a {TIMESTAMP_DIGITS}-digit millisecond timestamp")
  ts = np.array([int(k) for k in keys], dtype=np.int64)
  ts.sort()  # 13-digit keys: numeric order == h5py's alphabetical order (FL sorts the strings).
  return ts


def _validate_node_ids(node_ids) -> tuple:
  ids = tuple(int(n) for n in node_ids)
  if not ids or len(set(ids)) != len(ids) or min(ids) < 1:
    raise ValueError(f"node_ids: expected distinct positive integers, got {node_ids!r}")
  return ids


def _validate_modalities(modalities) -> tuple:
  mods = tuple(modalities)
  bad = [m for m in mods if m not in MODALITY_SOURCES]
  if bad or len(set(mods)) != len(mods):
    raise ValueError(f"modalities: expected distinct names from {MODALITIES}, got {mods!r}")
  return mods


def _require_dataset(f: h5py.File, path: str, names: list, node: int, dataset: str) -> None:
  """Raises GdtmFormatError unless some timestamp group of a node file holds `node_N/<dataset>`.

  A single timestamp may lack the dataset (a skipped radar frame: the stream holds its last value), but a
  file whose groups never hold it has the wrong or a renamed dataset, which would otherwise mask the stream
  in every frame without a word. Stops at the first group that holds it, so a valid file costs one lookup.
  """
  for name in names:
    try:
      if f"{name}/node_{node}/{dataset}" in f:
        return
    except H5_ERRORS as e:
      raise _h5_error(path, f"/{name}/node_{node}", e) from None
  try:
    group = f.get(f"{names[0]}/node_{node}")
    found = sorted(group.keys()) if isinstance(group, h5py.Group) else []
  except H5_ERRORS:
    found = "unreadable"
  raise GdtmFormatError(f"{path}: none of its {len(names)} timestamp groups holds the dataset "
                        f"'node_{node}/{dataset}' (/{names[0]}/node_{node} holds {found})")


def scan_split(split_dir, node_ids: Sequence[int] = DEFAULT_NODE_IDS,
               modalities: Sequence[str] = MODALITIES, *, require_mocap: bool = True) -> SplitInfo:
  """Opens every file of a split, validates the layout and key names, and returns the frame timestamps.

  Cheap: only key listings, the first group of each file and, in a node file, the groups up to the first
  that holds the modality's dataset are read. Raises GdtmFormatError on a missing directory/file, an
  unreadable HDF5 file, a non-13-digit key, a wrong group layout, a node file none of whose groups holds its
  dataset (an empty file is a stream that recorded nothing: masked), or no frames at all.
  `require_mocap=False` accepts a recording without mocap.hdf5 (a room without motion capture, deployed
  with known node poses): its frames are then every timestamp of any node file (GDTM aligns all streams on
  one grid), with neither node poses nor a car position.
  """
  split_dir = os.path.abspath(os.fspath(split_dir))
  node_ids = _validate_node_ids(node_ids)
  modalities = _validate_modalities(modalities)
  if not os.path.isdir(split_dir):
    raise GdtmFormatError(f"{split_dir}: split directory does not exist")
  files = {("mocap", 0): os.path.join(split_dir, MOCAP_FILE)}
  if not require_mocap and not os.path.lexists(files[("mocap", 0)]):
    del files[("mocap", 0)]
  for n in node_ids:
    node_dir = os.path.join(split_dir, f"node_{n}")
    if not os.path.isdir(node_dir):
      raise GdtmFormatError(f"{node_dir}: missing node directory (expected node_{n}/ with "
                            f"{{{','.join(FILE_STEMS)}}}.hdf5)")
    for m in modalities:
      files[(m, n)] = os.path.join(node_dir, MODALITY_SOURCES[m][0] + ".hdf5")
  stream_ts = {}
  for key, path in files.items():
    with _open_h5(path) as f:
      try:
        names = list(f.keys())
      except H5_ERRORS as e:
        raise _h5_error(path, "top-level keys", e) from None
      stream_ts[key] = _parse_keys(names, path)
      if names:  # Layout check on one group: /<ts>/mocap, or /<ts>/node_N/... in node files.
        first = names[0]
        want = "mocap" if key[0] == "mocap" else f"node_{key[1]}"
        try:
          obj = f[first]
          ok = isinstance(obj, h5py.Group) and want in obj
          found = sorted(obj.keys()) if isinstance(obj, h5py.Group) else type(obj).__name__
        except H5_ERRORS as e:
          raise _h5_error(path, f"/{first}", e) from None
        if not ok:
          raise GdtmFormatError(f"{path} /{first}: expected a group holding '{want}', found {found}")
        if key[0] != "mocap":
          _require_dataset(f, path, names, key[1], MODALITY_SOURCES[key[0]][1])
  if ("mocap", 0) not in files:
    timestamps = np.unique(np.concatenate([np.zeros(0, np.int64)] + list(stream_ts.values())))
    if timestamps.size == 0:
      raise GdtmFormatError(f"{split_dir}: no frames (no mocap.hdf5, and no node file holds a timestamp group)")
    return SplitInfo(split_dir, node_ids, modalities, timestamps, files, stream_ts)
  timestamps = stream_ts[("mocap", 0)]
  if timestamps.size == 0:
    raise GdtmFormatError(f"{files[('mocap', 0)]}: no frames (no /<timestamp>/mocap groups)")
  return SplitInfo(split_dir, node_ids, modalities, timestamps, files, stream_ts)


class _MocapParser:
  """Parses `/<ts>/mocap` JSON into (car (3,) m, node R (N,3,3), node T (N,3) m), caching rotation checks."""

  def __init__(self, path: str, node_ids: tuple, require_car: bool = True):
    self.path = path
    self.node_ids = node_ids
    self.require_car = require_car  # False: a frame without a 'truck' entry has a NaN car (no ground truth).
    self._checked_rotations: set = set()

  def __call__(self, raw, ts: int):
    where = f"{self.path} /{ts}/mocap"
    try:
      objs = json.loads(raw)
    except (TypeError, ValueError, UnicodeDecodeError) as e:
      raise GdtmFormatError(f"{where}: expected a JSON list string, {type(e).__name__}: {e}") from None
    if not isinstance(objs, list) or not all(isinstance(o, dict) for o in objs):
      raise GdtmFormatError(f"{where}: expected a JSON list of objects, got {type(objs).__name__}")
    for k, o in enumerate(objs):
      if "type" not in o:
        raise GdtmFormatError(f"{where}: entry {k} has no field 'type' (expected 'node' or 'truck')")
    nodes = {}
    for o in objs:
      if o["type"] == "node":
        if "id" not in o:
          raise GdtmFormatError(f"{where}: a node entry has no field 'id'")
        if not isinstance(o["id"], int) or isinstance(o["id"], bool):
          raise GdtmFormatError(f"{where}: node field 'id' {o['id']!r} is not an integer")
        nodes[o["id"]] = o
    cars = [o for o in objs if o["type"] == "truck"]
    if len(cars) != 1 and (self.require_car or cars):
      raise GdtmFormatError(f"{where}: expected exactly one 'truck' entry (FlexLoc assumes one car), found {len(cars)}")
    car = self._vector(cars[0], "position", 3, f"{where} truck") if cars else np.full(3, np.nan)
    if np.any(np.abs(car[np.isfinite(car)]) > MAX_POSITION_M):
      raise GdtmFormatError(f"{where} truck: position {car.tolist()} is outside +-{MAX_POSITION_M:g} m")
    rots, poss = [], []
    for n in self.node_ids:
      o = nodes.get(n - 1)  # GDTM ids are indices into [node1, node2, node3, ...]: node_N has id N-1.
      if o is None:
        raise GdtmFormatError(f"{where}: no node entry with id {n - 1} (for node_{n}); ids found {sorted(nodes)}")
      pos = self._vector(o, "position", 3, f"{where} node id {n - 1}")
      if not np.all(np.isfinite(pos)) or np.any(np.abs(pos) > MAX_POSITION_M):
        raise GdtmFormatError(f"{where} node id {n - 1}: position {pos.tolist()} is not finite or outside "
                              f"+-{MAX_POSITION_M:g} m")
      rot = self._vector(o, "rotation", 9, f"{where} node id {n - 1}")
      key = rot.tobytes()
      if key not in self._checked_rotations:
        try:
          pose_lib.check_rotation(rot.reshape(3, 3), name=f"{where} node id {n - 1} rotation")
        except pose_lib.PoseError as e:
          raise GdtmFormatError(str(e)) from None
        self._checked_rotations.add(key)
      rots.append(rot.reshape(3, 3))
      poss.append(pos)
    return car, np.stack(rots), np.stack(poss)

  @staticmethod
  def _vector(obj: dict, field: str, size: int, where: str) -> np.ndarray:
    if field not in obj:
      raise GdtmFormatError(f"{where}: missing field '{field}'")
    try:
      v = np.asarray(obj[field], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
      raise GdtmFormatError(f"{where}: field '{field}' is not a list of numbers: {obj[field]!r}") from None
    if v.shape != (size,):
      raise GdtmFormatError(f"{where}: field '{field}' expected {size} numbers, got shape {v.shape}")
    return v


def _read_raw(f: h5py.File, path: str, ts: int, node: int, key: str):
  """The raw array of /<ts>/node_N/<key>, or None where this timestamp has no such dataset.

  Low-level h5py (one h5o.open + one read into a fresh array): the high-level Group/Dataset path costs
  ~3x more per call, and a pass reads 12 datasets per frame.
  """
  name = f"{ts}/node_{node}/{key}"
  try:
    oid = h5py.h5o.open(f.id, name.encode())
  except KeyError:  # Missing group or dataset at this timestamp: the stream holds its last value.
    return None
  except H5_ERRORS as e:
    raise _h5_error(path, f"/{name}", e) from None
  try:
    if not isinstance(oid, h5py.h5d.DatasetID):
      raise GdtmFormatError(f"{path} /{name}: expected a dataset, found a {type(oid).__name__[:-2].lower()}")
    dtype = oid.dtype
    if dtype.kind not in "uifb" or dtype.fields is not None:
      return h5py.Dataset(oid)[()]  # Unusual types: let h5py convert; _decode then rejects them.
    out = np.empty(oid.shape, dtype)
    oid.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out
  except GdtmFormatError:
    raise
  except H5_ERRORS as e:  # A chunk that fails to inflate, a truncated file, ...
    raise _h5_error(path, f"/{name}", e) from None
  finally:
    oid.close()


def _decode(modality: str, raw, where: str, audio_len: int, radar_hw: tuple) -> np.ndarray:
  """Decodes one raw dataset value as FL's cacher does (docs/DATA.md, "Preprocessing"); returns a read-only array."""
  a = np.asarray(raw)
  if modality in ("camera", "depth"):
    # JPEG bytes: 1-D uint8 (very old OpenCV gave (N, 1), so flatten a single column too).
    if a.dtype != np.uint8 or not (a.ndim == 1 or (a.ndim == 2 and a.shape[1] == 1)) or a.size == 0:
      raise GdtmFormatError(f"{where}: expected JPEG bytes as a 1-D uint8 array, got {a.dtype} {a.shape}")
    flag = cv2.IMREAD_COLOR if modality == "camera" else cv2.IMREAD_GRAYSCALE  # Depth: luma of the colour map.
    img = cv2.imdecode(a.reshape(-1), flag)
    if img is None:
      raise GdtmFormatError(f"{where}: undecodable JPEG ({a.size} bytes)")
    if modality == "camera":
      img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # GDTM stores BGR; the networks see RGB.
    out = img
  elif modality == "audio":
    if a.dtype.kind != "f" or a.ndim != 2 or a.shape[1] != AUDIO_COLUMNS or not 1 <= a.shape[0] <= audio_len:
      raise GdtmFormatError(f"{where}: expected float (n<={audio_len}, {AUDIO_COLUMNS}) samples, got {a.dtype} {a.shape}")
    out = np.zeros((4, audio_len), np.float32)  # FL pads short chunks (its padding also turned them float64).
    with np.errstate(over="ignore"):  # beyond float32's range -> inf: a sensor dropout (iter_frames), silently
      out[:, :a.shape[0]] = a[:, 1:5].T  # Raw microphones are columns 1..4.
  elif modality == "radar":
    if a.dtype.kind != "f" or a.shape != tuple(radar_hw):
      raise GdtmFormatError(f"{where}: expected float {tuple(radar_hw)} range-Doppler, got {a.dtype} {a.shape}")
    with np.errstate(over="ignore"):  # as for audio: an overflow to inf is a sensor dropout downstream
      out = a.astype(np.float32, copy=False)
  else:  # pragma: no cover - _validate_modalities guards this.
    raise ValueError(modality)
  out.flags.writeable = False
  return out


def iter_frames(split, node_ids: Sequence[int] = DEFAULT_NODE_IDS, modalities: Sequence[str] = MODALITIES, *,
                audio_len: int = AUDIO_LEN, radar_hw: tuple = RADAR_HW,
                max_fill_ms: Optional[float] = None, require_car: bool = True) -> Iterator[Frame]:
  """Yields one decoded `Frame` per mocap timestamp, in time order, streaming (one frame in memory).

  `split` is a split directory or the `SplitInfo` of `scan_split` (then its node_ids/modalities are used).
  Semantics of FL's cacher (docs/DATA.md, "Preprocessing"): all timestamps of all files are visited in sorted
  order with one running buffer that node data overwrites (forward fill); a frame is emitted at each mocap
  timestamp after that timestamp's node data is applied. Deviations: leading frames whose streams have not
  produced data yet are not dropped, those (modality, node) are unavailable; and with `max_fill_ms` a sample
  is held for at most that long: a (modality, node) whose latest sample is older than the frame by more is
  unavailable (`Frame.stale` names it), so a stream that stopped, or whose clock is off from mocap's, is
  masked rather than repeated (None: held without limit, as FL's cacher does).
  NaN car cells take the last fully finite car position; a non-finite first frame is an error.
  `require_car=False` (a recording deployed without ground truth): a mocap frame may have no 'truck' entry
  and the car may be NaN until its first finite position (`car_cm` NaN: no ground truth at that frame). A
  `SplitInfo` without mocap (`scan_split(require_mocap=False)`) gives NaN node poses and car at every frame.
  """
  info = split if isinstance(split, SplitInfo) else scan_split(split, node_ids, modalities)
  streams = [k for k in info.files if k[0] != "mocap"]
  mocap_path = info.files.get(("mocap", 0))
  no_pose = (np.full((len(info.node_ids), 3, 3), np.nan), np.full((len(info.node_ids), 3), np.nan))
  files = {}
  try:
    for key, path in info.files.items():
      files[key] = _open_h5(path)
    parse = _MocapParser(mocap_path, info.node_ids, require_car)
    # Every timestamp of every file, in order; a per-stream cursor says whether it has this timestamp.
    all_ts = np.unique(np.concatenate([info.stream_timestamps[k] for k in info.files]))
    cursor = {k: 0 for k in streams}
    raw = {}        # (modality, node) -> latest raw value and the timestamp it came from.
    decoded = {}    # (modality, node) -> decoded array of `raw`, made lazily at emission.
    dirty = set()
    bad = set()     # (modality, node) whose latest sample is non-finite.
    mocap_ts = info.timestamps
    frame_index = 0
    last_finite = None
    for ts in all_ts.tolist():
      for k in streams:
        kts = info.stream_timestamps[k]
        c = cursor[k]
        if c < kts.shape[0] and kts[c] == ts:
          cursor[k] = c + 1
          value = _read_raw(files[k], info.files[k], ts, k[1], MODALITY_SOURCES[k[0]][1])
          if value is not None:  # A timestamp can lack a dataset (e.g. a skipped radar frame): keep holding.
            raw[k] = (value, ts)
            dirty.add(k)
      if frame_index >= mocap_ts.shape[0] or mocap_ts[frame_index] != ts:
        continue
      if mocap_path is None:  # No motion capture: poses come from elsewhere, no ground truth.
        car_m, (node_rot, node_pos_m) = np.full(3, np.nan), no_pose
      else:
        try:
          ds = files[("mocap", 0)].get(f"{ts}/mocap")
          is_dataset = isinstance(ds, h5py.Dataset)
          raw_mocap = ds[()] if is_dataset else None
        except H5_ERRORS as e:
          raise _h5_error(mocap_path, f"/{ts}/mocap", e) from None
        if not is_dataset:
          raise GdtmFormatError(f"{mocap_path} /{ts}: expected a dataset 'mocap' (JSON string)")
        car_m, node_rot, node_pos_m = parse(raw_mocap, ts)
      car_cm = car_m * 100.0
      filled = not np.all(np.isfinite(car_cm))
      if filled and last_finite is None and not (require_car and mocap_path is not None):
        filled = False  # No finite position yet, and none required: this frame has no ground truth.
      elif filled:
        if last_finite is None:
          raise GdtmFormatError(f"{mocap_path} /{ts}/mocap: first frame has no finite car position "
                                f"{car_m.tolist()}; cannot forward-fill a mocap dropout at the start")
        car_cm = np.where(np.isfinite(car_cm), car_cm, last_finite)
      else:
        last_finite = car_cm
      for k in dirty:
        value, vts = raw[k]
        where = f"{info.files[k]} /{vts}/node_{k[1]}/{MODALITY_SOURCES[k[0]][1]}"
        x = _decode(k[0], value, where, audio_len, radar_hw)
        if k[0] in ("audio", "radar") and not np.isfinite(x).all():
          decoded.pop(k, None)  # A sensor dropout: unavailable until the next finite sample.
          bad.add(k)
        else:
          decoded[k] = x
          bad.discard(k)
      dirty.clear()
      sensors, stale = dict(decoded), ()
      if max_fill_ms is not None:
        stale = tuple(sorted(k for k in sensors if ts - raw[k][1] > max_fill_ms))
        for k in stale:
          del sensors[k]
      yield Frame(index=frame_index, timestamp=int(ts), car_cm=car_cm, car_filled=filled,
                  node_rot=node_rot, node_pos_cm=node_pos_m * 100.0, sensors=sensors,
                  nonfinite=tuple(sorted(bad)), stale=stale)
      frame_index += 1
  finally:
    for f in files.values():
      f.close()
