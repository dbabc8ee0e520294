"""Silent wrong data, caught in the data layer (library level; the CLI cases are in test_data_cli.py, slow tier):
a damaged preprocessing cache or a source changed in place is rebuilt with one line naming the file; a stream
held longer than data.max_fill_ms is masked and counted; a split whose frames have no sensor is refused; a node
file without its dataset is a GdtmFormatError; mocap jitter does not split a view."""
from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import STEP_MS, T0_MS, write_raw_split
from flexloc_jax import config as config_lib
from flexloc_jax.data import gdtm, pipeline

STEMS = ("zed", "realsense", "respeaker", "mmwave")
MODALITY = {"zed": "camera", "realsense": "depth", "respeaker": "audio", "mmwave": "radar"}


@pytest.fixture
def data_config():
  d = config_lib.get_config("cln", "tiny").data  # camera 32x56, depth 24x32: half of the raw split's images.
  return d


def _split(tmp_path, **kw) -> tuple:
  split_dir = str(tmp_path / "data" / "train")
  os.makedirs(os.path.dirname(split_dir))
  return split_dir, write_raw_split(split_dir, **kw)


def _cache_file(split, name: str) -> str:
  return os.path.join(split.cache_dir, name + ".npy")


def _cache_line(err: str) -> list:
  return [line for line in err.splitlines() if "rebuilding" in line]


# ---------------------------------------------------------------------------------------------- 3. datasets


def test_renamed_dataset_is_a_format_error(tmp_path, data_config):
  split_dir, _ = _split(tmp_path, num_frames=6)
  path = os.path.join(split_dir, "node_2", "mmwave.hdf5")
  with h5py.File(path, "a") as f:
    for key in f.keys():
      if "node_2/range_doppler" in f[key]:
        f.move(f"{key}/node_2/range_doppler", f"{key}/node_2/range_doppler_old")
  with pytest.raises(gdtm.GdtmFormatError) as e:
    pipeline.open_split(split_dir, data_config, progress=False)
  msg = str(e.value)
  assert "\n" not in msg and path in msg and "'node_2/range_doppler'" in msg and "range_doppler_old" in msg, msg
  assert not os.path.exists(os.path.join(os.path.dirname(split_dir), ".cache")) or not os.listdir(
      os.path.join(os.path.dirname(split_dir), ".cache"))


def test_dataset_missing_at_the_first_timestamps_only_is_held(tmp_path, data_config):
  """Some timestamps without the dataset (skipped frames) are not an error: found further on."""
  split_dir, _ = _split(tmp_path, num_frames=6)
  with h5py.File(os.path.join(split_dir, "node_1", "respeaker.hdf5"), "a") as f:
    for k in (0, 1):
      del f[f"{T0_MS + STEP_MS * k}/node_1/mic_waveform"]
  mask = pipeline.open_split(split_dir, data_config, progress=False).get(np.arange(6))["modality_mask"]
  np.testing.assert_array_equal(mask[:, 0, 2], [False, False, True, True, True, True])
