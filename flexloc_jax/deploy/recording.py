"""A recording to run a trained model on: a directory in GDTM's split layout (docs/DATA.md), with or without
motion capture, holding some or all of the modalities the model was trained on.

  rec = open_recording("data/new-room", config, have_poses=True)
  for frame in rec.frames():            # gdtm.Frame, one at a time, decoded in a background thread
    ...

What differs from a training split, and why:
  - a modality whose node files are absent is not an error: it is masked at every frame (the model was
    trained with modality dropout), and the recording must hold at least one modality the model takes;
  - mocap.hdf5 may be absent (a room without motion capture): the frames are then the timestamps of the node
    files, and the node poses must come from elsewhere (`--poses`); a mocap.hdf5 without a car entry is a
    recording without ground truth;
  - frames are streamed from the HDF5 files (gdtm.iter_frames), never cached, so memory does not grow with
    the recording's length. The forward fill and its `data.max_fill_ms` limit are the training data's.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Iterator

from flexloc_jax.data import MODALITIES, gdtm, pipeline


@dataclasses.dataclass(frozen=True)
class Recording:
  """An opened recording: `modalities` are the model's modalities it holds (in the model's order), `missing`
  those it lacks; `read` what is decoded per frame (`modalities`, plus the camera for the video when the
  model does not take it); `info` the reader's scan."""
  path: str
  info: gdtm.SplitInfo
  modalities: tuple
  missing: tuple
  read: tuple
  data_config: object

  @property
  def num_frames(self) -> int:
    return self.info.num_frames

  @property
  def has_mocap(self) -> bool:
    return self.info.has_mocap

  def frames(self) -> Iterator[gdtm.Frame]:
    """The recording's frames in time order, decoded in a background thread (a bounded queue: memory stays
    flat), with the training data's forward-fill limit."""
    d = self.data_config
    max_fill = None if math.isinf(float(d.max_fill_ms)) else float(d.max_fill_ms)
    return pipeline._in_background(lambda: gdtm.iter_frames(
        self.info, audio_len=int(d.audio_len), radar_hw=tuple(d.radar_hw), max_fill_ms=max_fill, require_car=False))


def _modality_files(path: str, node_ids: tuple, modality: str) -> list:
  return [os.path.join(path, f"node_{n}", gdtm.MODALITY_SOURCES[modality][0] + ".hdf5") for n in node_ids]


def open_recording(path: str, config, *, have_poses: bool, video: bool = False) -> Recording:
  """Scans the recording at `path` for a model of `config` (its data.modalities and data.num_nodes).
  `have_poses`: the node poses are given (`--poses`), so mocap.hdf5 may be absent. One-line errors for a
  missing directory, a recording holding none of the model's modalities, a modality present on some nodes
  only, and no mocap.hdf5 without given poses."""
  path = os.path.abspath(path)
  if not os.path.isdir(path):
    raise FileNotFoundError(f"--data={path}: no such directory (expected a recording in GDTM layout: "
                            "mocap.hdf5 and node_N/{zed,realsense,respeaker,mmwave}.hdf5)")
  d = config.data
  node_ids = tuple(range(1, int(d.num_nodes) + 1))
  for n in node_ids:
    if not os.path.isdir(os.path.join(path, f"node_{n}")):
      raise gdtm.GdtmFormatError(f"{path}: missing node_{n}/ (the model takes nodes {list(node_ids)}, "
                                 f"node_N/{{{','.join(gdtm.FILE_STEMS)}}}.hdf5 each)")
  want = tuple(d.modalities)
  present = []
  for m in want:
    files = _modality_files(path, node_ids, m)
    have = [os.path.isfile(f) for f in files]
    if all(have):
      present.append(m)
    elif any(have):
      missing = files[have.index(False)]
      raise gdtm.GdtmFormatError(f"{missing}: missing, while other nodes have {os.path.basename(missing)} "
                                 f"({m}); a modality is taken from every node or none")
  if not present:
    expected = ", ".join(f"{m} (node_N/{gdtm.MODALITY_SOURCES[m][0]}.hdf5)" for m in want)
    raise ValueError(f"{path}: the recording holds none of the modalities the model takes: {expected}")
  if not have_poses and not os.path.isfile(os.path.join(path, gdtm.MOCAP_FILE)):
    raise FileNotFoundError(f"{path}: no {gdtm.MOCAP_FILE}, so no node poses; give them with --poses=FILE "
                            "(docs/DEPLOY.md)")
  read = tuple(present)
  if video and "camera" not in read and all(os.path.isfile(f) for f in _modality_files(path, node_ids, "camera")):
    read += ("camera",)  # For the video's camera panel only; the model does not see it.
  order = [m for m in MODALITIES if m in read]
  info = gdtm.scan_split(path, node_ids, order, require_mocap=not have_poses)
  return Recording(path, info, tuple(present), tuple(m for m in want if m not in present), read, d)
