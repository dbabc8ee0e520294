"""Tests of the synthetic GDTM simulator (flexloc_jax.data.simulate and its sim_* helpers).

The perspective signal is checked against small independent formulas written here (pinhole projection,
range/Doppler bins, microphone path differences), not against the simulator's own functions.
"""
import dataclasses
import json
import math
import os

import cv2
import h5py
import numpy as np
import pytest

from flexloc_jax.data import gdtm
from flexloc_jax.sim import scene as sim_scene
from flexloc_jax.sim import sensors as sim_sensors
from flexloc_jax.sim import simulate

TINY = simulate.get_preset("tiny")


def _pose(position, yaw_deg, pitch_deg, roll_deg=0.0):
  r = sim_scene.node_rotation(math.radians(yaw_deg), math.radians(pitch_deg), math.radians(roll_deg))
  return sim_scene.NodePose(np.asarray(position, np.float64), r)


def _look_at_pose(position, target, roll_deg=0.0):
  """A node at `position` whose optical axis points at `target` (yaw/pitch from plain trigonometry)."""
  d = np.asarray(target, np.float64) - np.asarray(position, np.float64)
  yaw = math.degrees(math.atan2(d[0], d[2]))
  pitch = math.degrees(math.atan2(-d[1], math.hypot(d[0], d[2])))
  return _pose(position, yaw, pitch, roll_deg)


# ------------------------------------------------------------------------------------------ geometry
def test_rotation_is_orthonormal_and_matches_the_stated_axes():
  rng = np.random.default_rng(0)
  for _ in range(50):
    yaw, pitch, roll = rng.uniform(-math.pi, math.pi), rng.uniform(-0.8, 0.8), rng.uniform(-0.2, 0.2)
    r = sim_scene.node_rotation(yaw, pitch, roll)
    assert np.abs(r @ r.T - np.eye(3)).max() < 1e-12
    assert abs(np.linalg.det(r) - 1.0) < 1e-12
    # Local +z (forward) in world coordinates: heading `yaw` from +z towards +x, tilted down by `pitch`.
    fwd = r.T @ np.array([0.0, 0.0, 1.0])
    expect = [math.sin(yaw) * math.cos(pitch), -math.sin(pitch), math.cos(yaw) * math.cos(pitch)]
    np.testing.assert_allclose(fwd, expect, atol=1e-12)
    # Without roll, local +x (left) stays horizontal and local +y (up) has a positive world y.
    r0 = sim_scene.node_rotation(yaw, pitch, 0.0)
    assert abs((r0.T @ [1.0, 0, 0])[1]) < 1e-12 and (r0.T @ [0, 1.0, 0])[1] > 0
    # Left really is left: forward x left = up (right-handed), as the docstring states.
    np.testing.assert_allclose(np.cross(r.T @ [0, 0, 1.0], r.T @ [1.0, 0, 0]), r.T @ [0, 1.0, 0], atol=1e-12)
  for v in simulate.sample_views("cpu", 0):
    for p in v.nodes:
      assert np.abs(p.rotation @ p.rotation.T - np.eye(3)).max() < 1e-12


def test_node_placement_follows_the_design_ranges():
  for v in simulate.sample_views("cpu", 3):
    for p in v.nodes:
      x, y, z = p.position
      assert 2.0 <= math.hypot(x, z) <= 3.0 + 1e-9
      assert 0.6 <= y <= 1.4
      assert abs(x) > 1.5 or abs(z) > 1.8  # off the mats
      fwd = p.rotation.T @ [0, 0, 1.0]
      pitch_down = math.degrees(math.asin(-fwd[1]))
      assert 10 - 1e-6 <= pitch_down <= 35 + 1e-6
      to_centre = math.atan2(-x, -z)
      off = math.degrees((math.atan2(fwd[0], fwd[2]) - to_centre + math.pi) % (2 * math.pi) - math.pi)
      assert abs(off) <= 35 + 1e-6


# ------------------------------------------------------------------------------------------- camera
@pytest.mark.parametrize("car_xz,heading", [((0.3, 0.4), 0.7), ((-0.8, 1.0), -2.0), ((1.0, -0.9), 3.0)])
def test_car_appears_at_its_pinhole_projection(car_xz, heading):
  h, w, hfov = 270, 480, 100.0
  pose = _look_at_pose([0.2, 1.1, -2.4], [0.0, 0.0, 0.0], roll_deg=3.0)
  renderer = sim_scene.NodeRenderer(pose, sim_scene.CameraModel(h, w, hfov), sim_scene.CameraModel(60, 80, 70.0))
  empty = renderer.camera_image(None).astype(np.int32)
  car = sim_scene.CarState(car_xz, heading, "red")
  with_car = renderer.camera_image(car).astype(np.int32)
  changed = np.abs(with_car - empty).sum(axis=-1) > 40  # The car's pixels (its faint shadow stays below).
  vv, uu = np.nonzero(changed)
  assert len(uu) > 30
  # Independent pinhole: p_local = R (p - T); local x is left, y up, z forward; f from the HFoV.
  centre = np.array([car_xz[0], sim_scene.CAR_SIZE[2] / 2, car_xz[1]])
  x, y, z = pose.rotation @ (centre - pose.position)
  f = (w / 2) / math.tan(math.radians(hfov / 2))
  u_expect = (w - 1) / 2 - f * x / z
  v_expect = (h - 1) / 2 - f * y / z
  assert abs(uu.mean() - u_expect) < 3.0 and abs(vv.mean() - v_expect) < 3.0, (uu.mean(), u_expect, vv.mean(), v_expect)


def test_depth_ray_cast_matches_the_floor_geometry():
  # The principal ray of a node at height hgt pitched down by p (no roll) meets the floor at z-depth hgt / sin(p).
  hgt, pitch = 1.2, 30.0
  pose = _pose([0.0, hgt, -2.5], 0.0, pitch)
  depth = sim_scene.CameraModel(61, 81, 70.0)  # Odd size: a pixel sits exactly on the principal point.
  renderer = sim_scene.NodeRenderer(pose, sim_scene.CameraModel(27, 48, 100.0), depth)
  z = renderer.depth_metres(None)
  assert z[30, 40] == pytest.approx(hgt / math.sin(math.radians(pitch)), rel=1e-5)
  img = renderer.depth_image(None)
  assert img.shape == (61, 81, 3) and img.dtype == np.uint8


def test_poor_light_is_darker_and_noisier():
  pose = _look_at_pose([0.0, 1.0, -2.5], [0.0, 0.0, 0.0])
  cams = [sim_scene.NodeRenderer(pose, sim_scene.CameraModel(68, 120, 100.0), sim_scene.CameraModel(30, 40, 70.0), l)
          for l in ("good", "poor")]
  imgs = [c.camera_image(None, np.random.default_rng(0)).astype(np.float64) for c in cams]
  clean = [c.camera_image(None).astype(np.float64) for c in cams]
  assert imgs[1].mean() < 0.5 * imgs[0].mean()
  assert (imgs[1] - clean[1]).std() > 2 * (imgs[0] - clean[0]).std()


# -------------------------------------------------------------------------------------------- radar
@pytest.mark.parametrize("car,vel", [((0.5, 0.06, 0.3), (0.3, 0.0, 1.0)), ((-0.7, 0.06, -0.4), (0.3, 0.0, -0.9)),
                                     ((0.0, 0.06, 1.2), (0.0, 0.0, -0.7)), ((1.1, 0.06, -1.3), (0.8, 0.0, 0.6))])
def test_radar_peak_is_at_the_car_range_and_radial_velocity(car, vel):
  pose = _look_at_pose([0.3, 1.0, -2.6], [0.0, 0.0, 0.2])
  model = sim_sensors.RadarModel(pose)
  frame = model.frame(np.array(car), np.array(vel))  # No speckle: the expected map.
  assert frame.shape == (256, 16) and frame.dtype == np.float32
  # Independent: range bin = distance / 4 cm; Doppler bin = 8 + v_r / 0.18 m/s (fftshifted, v_r > 0 receding).
  rel = np.array(car) - pose.position
  dist = np.linalg.norm(rel)
  v_r = np.dot(vel, rel) / dist
  r_bin = int(round(dist / 0.04))
  d_bin = int(round(8 + v_r / 0.18)) % 16
  assert d_bin not in (7, 8, 9)
  moving = frame.copy()
  moving[:, 7:10] = -np.inf  # The static room (zero Doppler and its leakage) is not the car.
  r_peak, d_peak = np.unravel_index(np.argmax(moving), moving.shape)
  assert (r_peak, d_peak) == (r_bin, d_bin)


def test_radar_room_clutter_and_raw_scale():
  rng = np.random.default_rng(1)
  means, stds = [], []
  for v in simulate.sample_views("cpu", 0)[:6]:
    for p in v.nodes:
      f = sim_sensors.RadarModel(p).frame(np.array([0.5, 0.06, 0.5]), np.array([0.5, 0.0, 0.0]), rng)
      assert np.all(f == np.rint(f))  # integers, as the TI demo sends
      # Static clutter: the zero-Doppler column is the strongest one in the room's range.
      col = f[20:150].mean(axis=0)
      assert np.argmax(col) == 8
      means.append(f.mean())
      stds.append(f.std())
  assert abs(np.mean(means) - 4353) < 150 and abs(np.mean(stds) - 705) < 120


def test_radar_gain_falls_off_outside_60_degrees():
  g = sim_sensors.radar_gain(np.radians([0.0, 50.0, 60.0, 75.0, 90.0]), 0.0)
  assert g[0] == 1.0 and g[2] > 0.7 and g[3] < 0.5 * g[2] and g[4] < 0.05


def test_radar_schedule_is_gdtm_sample_and_hold():
  phase = 0.137
  got = simulate.radar_schedule(200, phase)
  t = np.arange(200) * 0.066
  captures = phase + np.arange(0, 60) * 0.25
  expect = []
  for k, tk in enumerate(t):
    j = int(np.argmin(np.abs(captures - tk)))
    if abs(captures[j] - tk) <= 0.1 or k == 0:
      expect.append(j)
    else:
      expect.append(expect[-1])
  assert got.tolist() == expect
  runs = np.diff(np.flatnonzero(np.diff(got)))
  assert 3 <= runs.mean() <= 4.5  # ~3.8 ticks of 66 ms per 4 Hz radar frame


# -------------------------------------------------------------------------------------------- audio
def _gcc_phat_lag(a, b, upsample=32):
  """Delay of b relative to a in samples (positive: b later), GCC-PHAT with FFT interpolation."""
  n = len(a) + len(b)
  spec = np.conj(np.fft.rfft(a, n)) * np.fft.rfft(b, n)
  spec /= np.maximum(np.abs(spec), 1e-12)
  cc = np.fft.irfft(spec, n * upsample)
  max_lag = 10 * upsample
  cc = np.concatenate([cc[-max_lag:], cc[:max_lag + 1]])
  return (np.argmax(cc) - max_lag) / upsample


@pytest.mark.parametrize("car", [(1.6, 0.06, 1.7), (-2.0, 0.06, 0.4), (0.3, 0.06, -2.2)])
def test_inter_mic_delays_match_the_path_differences(car):
  pose = _pose([0.0, 1.0, 0.0], 20.0, 15.0, 2.0)
  n = 16000
  times = np.arange(0, 3.0, 0.005)
  sound = sim_sensors.CarSound(times, np.full_like(times, 0.8), 2.0, np.random.default_rng(0))
  mics = sim_sensors.MicArray(pose, np.random.default_rng(1))
  x = mics.receive(sound, 0.5, n, np.tile(np.array(car), (n, 1)))
  assert x.shape == (n, 4) and x.dtype == np.float32
  # Independent geometry: mic m at local (r sin a, 0, r cos a), a = 45 + 90 m degrees, r = 32 mm.
  a = np.radians(45 + 90 * np.arange(4))
  local = np.stack([0.032 * np.sin(a), np.zeros(4), 0.032 * np.cos(a)], -1)
  world = pose.position + local @ pose.rotation
  dist = np.linalg.norm(np.array(car) - world, axis=1)
  for i, j in [(0, 2), (1, 3), (0, 1), (2, 3)]:
    expect = (dist[j] - dist[i]) / 343.0 * 16000
    got = _gcc_phat_lag(x[:, i].astype(np.float64), x[:, j].astype(np.float64))
    assert abs(got - expect) < 0.5, (i, j, got, expect)
  # And the common delay: the signal at mic 0 is the source delayed by the flight time, 1/distance gain.
  d0 = dist[0]
  t = 0.5 + np.arange(n) / 16000
  ref = sound.at(t - d0 / 343.0) / d0
  assert np.corrcoef(ref, x[:, 0])[0, 1] > 0.95


def test_motor_pitch_follows_speed():
  times = np.arange(0, 3.0, 0.005)
  peaks = []
  for speed in (0.5, 1.1):
    s = sim_sensors.CarSound(times, np.full_like(times, speed), 2.0, np.random.default_rng(0)).source[8000:24000]
    spec = np.abs(np.fft.rfft(s * np.hanning(len(s))))
    f = np.fft.rfftfreq(len(s), 1 / 16000)
    band = (f > 60) & (f < 600)
    peaks.append(f[band][np.argmax(spec[band])])
  assert peaks[0] == pytest.approx(110 + 260 * 0.5, abs=3) and peaks[1] == pytest.approx(110 + 260 * 1.1, abs=3)


# ---------------------------------------------------------------------------------------- views plan
def test_cpu_and_paper_split_counts_without_rendering():
  for preset in ("cpu", "paper"):
    views = simulate.sample_views(preset, 0)
    counts = {s: sum(v.split == s for v in views) for s in simulate.SPLITS}
    assert counts == {"train": 13, "val": 4, "test": 5}
    assert [v.name for v in views if v.split == "test"] == [f"test{k:02d}" for k in range(5)]
  p = simulate.get_preset("cpu")
  assert p.frames == {"train": 380, "val": 250, "test": 250}


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_dissimilarity_rule_holds(seed):
  views = simulate.sample_views("cpu", seed)
  simulate.check_dissimilarity(views)
  # Independent brute force over the 6 node matchings.
  import itertools
  for v in views:
    others = {"val": ("train",), "test": ("train", "val")}.get(v.split, ())
    for u in views:
      if u.split in others:
        best = min(np.mean([np.linalg.norm(v.nodes[i].position - u.nodes[pi].position) for i, pi in enumerate(perm)])
                   for perm in itertools.permutations(range(3)))
        assert best >= simulate.DISSIMILAR_MIN_M


def test_check_dissimilarity_rejects_a_copied_view():
  views = simulate.sample_views("tiny", 0)
  train0 = views[0]
  bad = [v if v.split != "test" else v.__class__(**{**v.__dict__, "nodes": train0.nodes}) for v in views]
  with pytest.raises(ValueError, match="dissimilarity"):
    simulate.check_dissimilarity(bad)


def test_mocap_dropouts_are_rare_and_never_first():
  views = simulate.sample_views("cpu", 0)
  lost = [simulate.mocap_dropouts(v, 0) for v in views]
  assert not any(l[0] for l in lost)
  frac = np.mean(np.concatenate(lost))
  assert 0 < frac < 0.02


def test_lighting_and_motion_assignment():
  views = simulate.sample_views("cpu", 0)
  poor = [v.name for v in views if v.lighting == "poor"]
  assert poor == ["train03", "train09", "val02"]
  assert {v.motion for v in views} == {"track", "random"}


# --------------------------------------------------------------------------------------------- SSIM
def test_ssim_against_a_scipy_implementation():
  from scipy import ndimage
  rng = np.random.default_rng(0)
  a = rng.integers(0, 255, (60, 90)).astype(np.float64)
  b = np.clip(a + rng.normal(0, 30, a.shape), 0, 255)
  a = ndimage.gaussian_filter(a, 2)
  b = ndimage.gaussian_filter(b, 2)

  def g(x):
    return ndimage.gaussian_filter(x, 1.5, truncate=5 / 1.5)

  c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
  ma, mb = g(a), g(b)
  s = ((2 * ma * mb + c1) * (2 * (g(a * b) - ma * mb) + c2)) / ((ma ** 2 + mb ** 2 + c1) *
                                                                (g(a * a) - ma ** 2 + g(b * b) - mb ** 2 + c2))
  expect = s[5:-5, 5:-5].mean()
  assert simulate.ssim(a, b) == pytest.approx(expect, abs=1e-6)
  assert simulate.ssim(a, a) == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------ datasets
@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
  out = tmp_path_factory.mktemp("sim") / "tiny"
  summary = simulate.simulate_dataset(out, "tiny", seed=5, progress=False)
  return out, summary


def _all_datasets(root):
  out = {}
  for dirpath, _, files in os.walk(root):
    for name in files:
      if name.endswith(".hdf5"):
        path = os.path.join(dirpath, name)
        with h5py.File(path, "r") as f:
          f.visititems(lambda k, o: out.__setitem__((os.path.relpath(path, root), k), o[()])
                       if isinstance(o, h5py.Dataset) else None)
  return out


def test_same_seed_same_arrays_whatever_the_workers(tiny_dataset, tmp_path):
  out, _ = tiny_dataset
  again = tmp_path / "again"
  simulate.simulate_dataset(again, "tiny", seed=5, progress=False, workers=2)
  a, b = _all_datasets(out), _all_datasets(again)
  assert a.keys() == b.keys() and len(a) > 100
  for k in a:
    va, vb = a[k], b[k]
    if isinstance(va, np.ndarray):
      assert va.dtype == vb.dtype and va.shape == vb.shape and va.tobytes() == vb.tobytes(), k
    else:
      assert va == vb, k
  with open(out / "views.json") as f1, open(again / "views.json") as f2:
    assert json.load(f1) == json.load(f2)


def test_views_json_schema(tiny_dataset):
  out, summary = tiny_dataset
  with open(out / "views.json") as f:
    doc = json.load(f)
  assert doc["seed"] == 5 and doc["preset"] == "tiny" and "pose distance" in doc["dissimilarity_rule"]
  assert sorted(os.listdir(out)) == ["test", "train", "val", "views.json"]
  names = [v["name"] for v in doc["views"]]
  assert names == ["train00", "train01", "train02", "train03", "val00", "val01", "test00", "test01"]
  for v in doc["views"]:
    assert v["split"] in ("train", "val", "test") and v["lighting"] in ("good", "poor")
    assert v["motion"] in ("track", "random") and v["num_frames"] == 24
    assert 0 <= v["max_ssim_to_train"] <= 1
    assert [n["id"] for n in v["nodes"]] == [0, 1, 2]
    for n in v["nodes"]:
      assert len(n["position"]) == 3
      r = np.array(n["rotation"]).reshape(3, 3)
      assert np.abs(r @ r.T - np.eye(3)).max() < 1e-9
  assert summary["max_ssim_test_to_train"] == max(v["max_ssim_to_train"] for v in doc["views"] if v["split"] == "test")


def test_reader_parses_the_tiny_dataset(tiny_dataset):
  out, _ = tiny_dataset
  with open(out / "views.json") as f:
    views = json.load(f)["views"]
  for split in simulate.SPLITS:
    split_views = [v for v in views if v["split"] == split]
    info = gdtm.scan_split(out / split)
    assert info.num_frames == sum(v["num_frames"] for v in split_views)
    ts = info.timestamps
    assert all(len(str(t)) == 13 for t in ts)
    # Each view is its own time range on the 66 ms grid; views of a split are merged in time order.
    gaps = np.diff(ts)
    assert set(gaps.tolist()) - {66} and np.sum(gaps != 66) == len(split_views) - 1
    frames = list(gdtm.iter_frames(info))
    assert len(frames) == info.num_frames
    fr = frames[3]
    hc, wc = TINY.camera_hw
    hd, wd = TINY.depth_hw
    for node in (1, 2, 3):
      assert fr.sensors[("camera", node)].shape == (hc, wc, 3)
      assert fr.sensors[("depth", node)].shape == (hd, wd)
      assert fr.sensors[("audio", node)].shape == (4, 1056)
      assert fr.sensors[("radar", node)].shape == (256, 16)
    for v in split_views:
      k = [f.timestamp for f in frames].index(v["first_timestamp_ms"])
      np.testing.assert_allclose(frames[k].node_pos_cm, np.array([n["position"] for n in v["nodes"]]) * 100)
      assert np.all(np.abs(frames[k].car_cm[[0, 2]]) < 200)
  # The last audio chunk of every view is shorter (padding is exercised); the others are full.
  with h5py.File(out / "train" / "node_2" / "respeaker.hdf5", "r") as f:
    lengths = {int(k): f[k]["node_2"]["mic_waveform"].shape[0] for k in f}
  last = {v["last_timestamp_ms"] for v in views if v["split"] == "train"}
  assert all(lengths[t] < 1056 for t in last) and all(n == 1056 for t, n in lengths.items() if t not in last)
  # Radar is held at 4 Hz: consecutive ticks repeat frames.
  with h5py.File(out / "test" / "node_1" / "mmwave.hdf5", "r") as f:
    keys = sorted(f)[:24]
    rd = [f[k]["node_1"]["range_doppler"][()] for k in keys]
  repeats = sum(np.array_equal(a, b) for a, b in zip(rd, rd[1:]))
  assert 14 <= repeats <= 19  # 23 pairs, ~6 radar frames


def test_refuses_to_overwrite_and_leaves_nothing_on_failure(tiny_dataset, tmp_path, monkeypatch):
  out, _ = tiny_dataset
  with pytest.raises(FileExistsError, match="refusing to overwrite"):
    simulate.simulate_dataset(out, "tiny", seed=5, progress=False)
  with pytest.raises(ValueError, match="preset"):
    simulate.simulate_dataset(tmp_path / "x", "huge")

  def boom(*a, **k):
    raise RuntimeError("interrupted")
  monkeypatch.setattr(simulate, "max_ssim_to_train", boom)
  with pytest.raises(RuntimeError):
    simulate.simulate_dataset(tmp_path / "y", "tiny", seed=1, progress=False)
  assert os.listdir(tmp_path) == []


def test_one_train_placement_records_every_train_view_at_the_first_ones_and_keeps_val_and_test(tiny_dataset,
                                                                                                  tmp_path):
  from flexloc_jax import config as config_lib
  from flexloc_jax.data.pipeline import open_split
  base, one = simulate.sample_views("tiny", 5), simulate.sample_views("tiny", 5, one_train_placement=True)
  assert [v.name for v in one] == [v.name for v in base]
  for a, b in zip(base, one):
    if b.split == "train":  # the first train view's nodes; its own motion, lighting, car and times
      assert all(np.array_equal(p.position, q.position) and np.array_equal(p.rotation, q.rotation)
                 for p, q in zip(b.nodes, base[0].nodes))
      assert dataclasses.replace(b, nodes=a.nodes) == a
    else:
      assert b == a
  out, _ = tiny_dataset
  again = tmp_path / "one"
  simulate.simulate_dataset(again, "tiny", seed=5, progress=False, one_train_placement=True)
  a, b = _all_datasets(out), _all_datasets(again)
  for k in a:  # the val and test splits are the default dataset's, to the byte
    if not k[0].startswith("train"):
      assert np.asarray(a[k]).tobytes() == np.asarray(b[k]).tobytes(), k
  assert json.load(open(again / "views.json"))["one_train_placement"] is True
  # The reader groups frames into views by their node poses: the train split is one view of every recording.
  data = config_lib.get_config("none", "tiny").data
  train = open_split(str(again / "train"), data, str(tmp_path / "cache"), progress=False)
  assert train.view_names == ["train00"] and len(train) == 4 * 24
  simulate.check_placement(str(again), "sectors", one_train_placement=True)
  with pytest.raises(ValueError, match="one_train_placement=True.*sim_one_train_placement=True"):
    simulate.check_placement(str(again), "sectors")


def test_show_frames_writes_a_png(tiny_dataset, tmp_path):
  from flexloc_jax.sim import show as sim_show
  out, _ = tiny_dataset
  png = sim_show.show_frames(out, view="val01", frame=5, out_png=tmp_path / "f.png")
  with open(png, "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  with pytest.raises(ValueError, match="frame"):
    sim_show.show_frames(out, view="val01", frame=99, out_png=tmp_path / "g.png")


def _azimuths_deg(view):
  return np.array([math.degrees(math.atan2(p.position[0], p.position[2])) % 360 for p in view.nodes])


def test_sector_placement_keeps_each_node_in_its_home_sector_and_uniform_does_not():
  pl = simulate.PLACEMENTS["sectors"]
  sectors = np.array([_azimuths_deg(v) for v in simulate.sample_views("cpu", 0, "sectors")])   # (V, 3)
  off = (sectors - np.array(pl.home_deg) + 180) % 360 - 180
  # Within the azimuth range, plus the small nudges that keep a node off the mats and walls.
  assert np.all(np.abs(off) <= pl.azimuth_deg + 10), off
  uniform = np.array([_azimuths_deg(v) for v in simulate.sample_views("cpu", 0, "uniform")])
  # The rotated rig puts node 0 all around the track: its spread is far beyond one sector.
  circ = lambda a: np.abs(np.mean(np.exp(1j * np.radians(a))))   # 1 = all at one azimuth, 0 = spread out
  assert circ(sectors[:, 0]) > 0.9 and circ(uniform[:, 0]) < 0.6
  # Distance from the centre and height within the placement's ranges (a node nudged off a wall moves along
  # its ring, not off it); the stress test keeps the wider ones.
  nodes = [p for v in simulate.sample_views("cpu", 0, "sectors") for p in v.nodes]
  rho = np.array([math.hypot(p.position[0], p.position[2]) for p in nodes])
  height = np.array([p.position[1] for p in nodes])
  assert rho.min() >= pl.distance_m[0] and rho.max() <= pl.distance_m[1]
  assert height.min() >= pl.height_m[0] and height.max() <= pl.height_m[1]
  wide = simulate.PLACEMENTS["uniform"]
  assert wide.height_m[1] - wide.height_m[0] > pl.height_m[1] - pl.height_m[0]
  with pytest.raises(ValueError, match="placement: unknown 'ring'"):
    simulate.sample_views("cpu", 0, "ring")


def test_a_dataset_of_another_placement_is_refused_with_one_line(tmp_path):
  root = tmp_path / "data"
  root.mkdir()
  simulate.check_placement(str(root), "sectors")  # no views.json (real GDTM): nothing to check
  (root / "views.json").write_text(json.dumps({"preset": "cpu", "views": []}))   # before placements: uniform
  simulate.check_placement(str(root), "uniform")
  with pytest.raises(ValueError, match="simulated with placement 'uniform'.*sim_placement=uniform"):
    simulate.check_placement(str(root), "sectors")


# ------------------------------------------------------------------------------------------ footprint
def test_cpu_preset_stores_the_cpu_model_input_size_and_paper_is_unchanged():
  from flexloc_jax import config as config_lib
  cpu, paper = simulate.get_preset("cpu"), simulate.get_preset("paper")
  data = config_lib.get_config("none", "cpu").data
  assert cpu.camera_hw == tuple(data.camera_hw) and cpu.depth_hw == tuple(data.depth_hw)
  assert cpu.camera_render_hw == (135, 240) and cpu.depth_render_hw == (60, 80)
  assert (cpu.jpeg_quality, cpu.jpeg_chroma_444) == (95, True)
  # The benchmark's views and frames, and the paper preset, as they were.
  assert cpu.views == {"train": 13, "val": 4, "test": 5} and cpu.frames == {"train": 380, "val": 250, "test": 250}
  assert (paper.camera_hw, paper.depth_hw, paper.camera_render_hw, paper.jpeg_quality, paper.jpeg_chroma_444) == (
      (270, 480), (120, 160), (270, 480), 90, False)


def test_frames_rendered_larger_are_stored_area_averaged_at_the_preset_size(tmp_path, monkeypatch):
  """A preset rendering above its stored size (as `cpu` does) writes each frame resized as the input
  pipeline would: the stored JPEG decodes to cv2.INTER_AREA of the rendered frame, within JPEG error."""
  small = dataclasses.replace(TINY, name="tiny-small", camera_hw=(27, 48), depth_hw=(15, 20),
                              render_camera_hw=TINY.camera_hw, render_depth_hw=TINY.depth_hw,
                              jpeg_quality=95, jpeg_chroma_444=True)
  monkeypatch.setitem(simulate.PRESETS, "tiny-small", small)
  view = dataclasses.replace(simulate.sample_views("tiny", 5)[0], num_frames=3)
  job = simulate._Job(str(tmp_path / "split"), 1, (view,), "tiny-small", 5, True, str(tmp_path))
  first = simulate._run_job(job, lambda k: None)[view.name]
  assert first.shape == (*TINY.camera_hw, 3)  # views.json's SSIM: the frame as rendered
  frames = list(gdtm.iter_frames(tmp_path / "split", node_ids=(1,)))
  cam = frames[0].sensors[("camera", 1)]
  assert cam.shape == (27, 48, 3) and frames[0].sensors[("depth", 1)].shape == (15, 20)
  want = simulate.area_resize(first, (27, 48))[..., ::-1].astype(int)  # BGR -> the reader's RGB
  assert np.abs(cam.astype(int) - want).mean() < 3
  ref = cv2.resize(first.astype(np.float32), (48, 27), interpolation=cv2.INTER_AREA)
  np.testing.assert_array_equal(simulate.area_resize(first, (27, 48)), np.clip(np.rint(ref), 0, 255))
  assert simulate.area_resize(first, first.shape[:2]) is first
