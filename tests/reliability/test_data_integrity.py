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


# ---------------------------------------------------------------------------------------------- 7. views


def _jitter_mocap(split_dir: str, pos_std_m: float, rot_std_deg: float, seed: int, moves=None) -> None:
  """Adds per-frame mocap noise to every node pose (position, and a small rotation composed on the left);
  `moves` {frame range: (node index, offset m, extra rotation deg about y)} displaces a node on top."""
  rng = np.random.default_rng(seed)
  with h5py.File(os.path.join(split_dir, "mocap.hdf5"), "a") as f:
    for k, key in enumerate(sorted(f.keys())):
      objs = json.loads(f[f"{key}/mocap"][()])
      for o in objs:
        if o["type"] != "node":
          continue
        pos = np.asarray(o["position"]) + rng.normal(0, pos_std_m, 3)
        noise = Rotation.from_rotvec(np.deg2rad(rng.normal(0, rot_std_deg, 3)))
        rot = noise.as_matrix() @ np.asarray(o["rotation"]).reshape(3, 3)
        for frames, (node, offset_m, deg) in (moves or {}).items():
          if k in frames and o["id"] == node:
            pos = pos + np.asarray(offset_m)
            rot = Rotation.from_euler("y", deg, degrees=True).as_matrix() @ rot
        o["position"], o["rotation"] = pos.tolist(), rot.reshape(-1).tolist()
      del f[f"{key}/mocap"]
      f.create_dataset(f"{key}/mocap", data=json.dumps(objs))


def test_mocap_jitter_keeps_views_together(tmp_path, data_config):
  split_dir, expected = _split(tmp_path, view_frames=[6, 5, ("same", 0, 4)], nan_frames={})
  _jitter_mocap(split_dir, pos_std_m=0.0002, rot_std_deg=0.02, seed=1)  # 0.2 mm, 0.02 deg: OptiTrack noise
  nodes = lambda poses: [{"id": i, "position": p.tolist(), "rotation": r.reshape(-1).tolist()}
                         for i, (r, p) in enumerate(poses)]
  views = [{"name": name, "split": "train", "nodes": nodes(poses)}
           for name, poses in zip(("train_a", "train_b"), expected["poses"][:2])]
  with open(tmp_path / "data" / "views.json", "w") as fh:
    json.dump({"views": views}, fh)
  split = pipeline.open_split(split_dir, data_config, progress=False)
  np.testing.assert_array_equal(split.get(np.arange(15))["view"], [0] * 6 + [1] * 5 + [0] * 4)
  assert split.num_views == 2 and split.view_names == ["train_a", "train_b"]
  assert int((split.arrays["view"][:] == 0).sum()) == 10  # what pretraining's `pretrain.view = 0` gets


@pytest.mark.parametrize("offset_m, deg, new_view", [
    ((0.006, 0.0, 0.0), 0.0, False), ((0.015, 0.0, 0.0), 0.0, True), ((0.0, 0.0, 0.0), 0.6, False),
    ((0.0, 0.0, 0.0), 1.5, True)], ids=["6mm", "15mm", "0.6deg", "1.5deg"])
def test_a_moved_node_starts_a_new_view(tmp_path, data_config, offset_m, deg, new_view):
  split_dir, _ = _split(tmp_path, num_frames=10, nan_frames={})
  _jitter_mocap(split_dir, 0.0002, 0.02, seed=2, moves={range(6, 10): (1, offset_m, deg)})
  view = pipeline.open_split(split_dir, data_config, progress=False).get(np.arange(10))["view"]
  np.testing.assert_array_equal(view, [0] * 6 + [1 if new_view else 0] * 4)


def test_same_view_tolerances_against_scipy():
  rng = np.random.default_rng(0)
  rot = Rotation.random(3, random_state=1).as_matrix()
  pos = rng.uniform(-250, 250, (3, 3))
  for deg in (0.3, 0.9, 1.1, 5.0):
    axis = rng.normal(size=3)
    turn = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis))
    other = rot.copy()
    other[2] = turn.as_matrix() @ rot[2]
    angle = np.rad2deg(Rotation.from_matrix(rot[2].T @ other[2]).magnitude())
    assert pipeline.same_view(rot, pos, other, pos) == (angle <= pipeline.VIEW_ROT_TOL_DEG), deg
  for cm in (0.5, 0.99, 1.01, 3.0):
    direction = rng.normal(size=3)
    moved = pos.copy()
    moved[0] += cm * direction / np.linalg.norm(direction)
    assert pipeline.same_view(rot, pos, rot, moved) == (cm <= pipeline.VIEW_POS_TOL_CM), cm
