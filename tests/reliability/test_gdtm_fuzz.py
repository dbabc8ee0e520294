"""Hypothesis fuzzing of the GDTM reader and the cache build (flexloc_jax.data.gdtm, flexloc_jax.data.pipeline).

Each case copies a small valid split (written with raw h5py by tests/conftest.py), damages it with one or two
mutations, and opens it with `pipeline.open_split` (scan, streaming read, JPEG decode, cache build). Every case
must end in either
  - a clean read: a complete cache whose float arrays are finite, whose timestamps strictly increase, and
    where a NaN/inf sample or a missing sample is masked (never zero-filled data behind a True mask); or
  - a `GdtmFormatError` on one line naming the damaged file (and the key, where the damage is at a key);
never in another exception, a hang (faulthandler kills the run after HANG_S) or a partial cache directory.

Mutations: truncated files, deleted files / node directories / datasets / groups, wrong dtypes and shapes,
garbage and bit-flipped JPEG bytes, NaN/inf in radar and audio, bad mocap JSON (missing or mistyped fields,
non-orthonormal and reflected rotations, no or two cars, NaN positions), malformed and extra top-level
timestamp keys, unsorted creation order and near-duplicate timestamps.

200 cases in the default suite, 2000 with -m slow. FLEXLOC_FUZZ_STATS=path writes the outcome counts.
"""
from __future__ import annotations

import collections
import faulthandler
import json
import os
import shutil
import time

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexloc_jax.data import gdtm, pipeline


def _tests_conftest():
  """tests/conftest.py (its raw-h5py split writer); `import conftest` here would be this directory's."""
  import importlib.util
  path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conftest.py")
  spec = importlib.util.spec_from_file_location("flexloc_tests_conftest", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


_top = _tests_conftest()
STEP_MS, T0_MS, write_raw_split = _top.STEP_MS, _top.T0_MS, _top.write_raw_split

NUM_FRAMES = 4
NODES = (1, 2, 3)
STEMS = {"zed": "zed_camera_left", "realsense": "realsense_camera_depth", "respeaker": "mic_waveform",
         "mmwave": "range_doppler"}
MODALITY_OF = {"zed": "camera", "realsense": "depth", "respeaker": "audio", "mmwave": "radar"}
MODALITIES = ("camera", "depth", "audio", "radar")
NODE_FILES = [f"node_{n}/{stem}.hdf5" for n in NODES for stem in STEMS]
FILES = ["mocap.hdf5"] + NODE_FILES
DATA_CONFIG = {"camera_hw": (8, 12), "depth_hw": (8, 8), "radar_hw": (256, 16), "radar_mean": 4353.0,
               "radar_std": 705.0, "audio_len": 1056, "audio_channels": 4, "modalities": MODALITIES,
               "num_nodes": 3, "cache_dir": "", "max_fill_ms": 330.0,
               "min_sensor_fraction": 0.0}  # The reader is fuzzed here, not the sensor-fraction policy.
CASE_LIMIT_S = 20.0  # One case (copy + damage + read + cache build) takes ~0.1 s.
HANG_S = 600.0


def ts_of(k: int) -> int:
  return T0_MS + STEP_MS * k


# ---------------------------------------------------------------------------------------------- strategies

frames = st.integers(0, NUM_FRAMES - 1)
node_files = st.sampled_from(NODE_FILES)
float_payload = st.sampled_from(["nan", "inf", "-inf", "huge"])
weird_values = st.one_of(st.none(), st.text(max_size=5), st.just([]), st.lists(st.integers(-3, 3), max_size=12),
                         st.just([[1.0, 2.0], [3.0]]), st.just({"a": 1}), st.just(float("nan")), st.booleans(),
                         st.integers(-(10 ** 30), 10 ** 30), st.floats(allow_nan=True, allow_infinity=True))
shapes = st.lists(st.integers(0, 300), min_size=0, max_size=3).map(tuple)
dtypes = st.sampled_from(["int16", "uint8", "float64", "float16", "bool", "complex64", "int64", "S4"])

dataset_payloads = st.one_of(
    st.tuples(st.just("dtype"), dtypes),
    st.tuples(st.just("shape"), shapes),
    st.tuples(st.just("nonfinite"), float_payload, st.integers(1, 6), st.integers(0, 2 ** 31)),
    st.tuples(st.just("garbage"), st.binary(min_size=0, max_size=300)),
    st.tuples(st.just("flip"), st.integers(0, 2 ** 31), st.integers(1, 40)),
    st.tuples(st.just("jpeg_truncate"), st.floats(0.0, 0.99)),
    st.tuples(st.just("group")),
    st.tuples(st.just("delete")),
    st.tuples(st.just("delete_ts_group")),
)
mocap_edits = st.one_of(
    st.tuples(st.just("del_field"), st.integers(0, 3),
              st.sampled_from(["id", "type", "position", "rotation", "normalized_position"])),
    st.tuples(st.just("set_field"), st.integers(0, 3), st.sampled_from(["id", "type", "position", "rotation"]),
              weird_values),
    st.tuples(st.just("rot_perturb"), st.integers(0, 2), st.floats(-7, 0), st.integers(0, 2 ** 31)),
    st.tuples(st.just("rot_reflect"), st.integers(0, 2)),
    st.tuples(st.just("trucks"), st.sampled_from([0, 2])),
    st.tuples(st.just("not_json"), st.text(max_size=20)),
    st.tuples(st.just("not_list"), weird_values),
    st.tuples(st.just("car_nonfinite"), st.lists(st.integers(0, 2), min_size=1, max_size=3, unique=True),
              float_payload),
    st.tuples(st.just("node_pos_nonfinite"), st.integers(0, 2)),
    st.tuples(st.just("stored_as"), st.sampled_from(["int", "array", "group", "bytes_array"])),
    st.tuples(st.just("delete")),
    st.tuples(st.just("delete_ts_group")),
)
key_texts = st.one_of(st.text(alphabet="0123456789 a-.+", min_size=1, max_size=16),
                      st.integers(0, 10 ** 15).map(str), st.sampled_from(["0" + str(T0_MS)[1:], str(T0_MS)[:-1]]))

mutations = st.one_of(
    st.tuples(st.just("truncate"), st.sampled_from(FILES), st.floats(0.0, 0.999)),
    st.tuples(st.just("delete_file"), st.sampled_from(FILES)),
    st.tuples(st.just("delete_node_dir"), st.sampled_from(NODES)),
    st.tuples(st.just("dataset"), node_files, frames, dataset_payloads),
    st.tuples(st.just("mocap"), frames, mocap_edits),
    st.tuples(st.just("bad_key"), st.sampled_from(FILES), key_texts),
    st.tuples(st.just("shuffle_order"), st.sampled_from(FILES), st.integers(0, 2 ** 31)),
    st.tuples(st.just("near_duplicate"), st.sampled_from(FILES), frames, st.sampled_from([1, -1, 33, 65])),
)
cases = st.lists(mutations, min_size=1, max_size=2)


# ---------------------------------------------------------------------------------------------- applying


def _replace(f: h5py.File, name: str, data=None, *, group: bool = False) -> None:
  if name in f:
    del f[name]
  if group:
    f.create_group(name)
  else:
    f.create_dataset(name, data=data)


def _payload_array(stem: str, original: np.ndarray, payload) -> np.ndarray:
  kind = payload[0]
  if kind == "dtype":
    if payload[1] == "S4":
      return np.array([b"abcd"] * 4)
    return np.zeros(original.shape, payload[1]) + (1 if payload[1] != "bool" else 0)
  if kind == "shape":
    return np.zeros(payload[1], original.dtype)
  if kind == "nonfinite":
    if stem in ("zed", "realsense"):
      return np.frombuffer(b"\xff\xd8NaN" * 4, np.uint8)  # JPEG bytes cannot hold NaN: garbage instead.
    value, count, seed = payload[1:]
    a = original.astype(np.float64 if value == "huge" else original.dtype).copy()
    rng = np.random.default_rng(seed)
    bad = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf, "huge": 1e300}[value]
    if stem == "respeaker":  # in the raw microphone columns 1..4 (columns 0 and 5 are never read)
      a[rng.integers(0, a.shape[0], count), rng.integers(1, 5, count)] = bad
    else:
      a.reshape(-1)[rng.integers(0, a.size, count)] = bad
    return a
  if kind == "garbage":
    return np.frombuffer(payload[1], np.uint8).copy()
  if kind == "flip":
    seed, n = payload[1:]
    a = original.copy().reshape(-1).view(np.uint8)
    rng = np.random.default_rng(seed)
    a[rng.integers(0, a.size, n)] ^= rng.integers(1, 256, n).astype(np.uint8)
    return a.reshape(-1) if stem in ("zed", "realsense") else a.view(original.dtype).reshape(original.shape)
  if kind == "jpeg_truncate":
    flat = original.reshape(-1).view(np.uint8)
    return flat[:int(payload[1] * flat.size)].copy()
  raise AssertionError(kind)


def _edit_mocap(objs: list, edit):
  kind = edit[0]
  if kind == "del_field":
    objs[edit[1]].pop(edit[2], None)
  elif kind == "set_field":
    objs[edit[1]][edit[2]] = edit[3]
  elif kind == "rot_perturb":
    rng = np.random.default_rng(edit[3])
    r = np.asarray(objs[edit[1]]["rotation"]) + (10.0 ** edit[2]) * rng.standard_normal(9)
    objs[edit[1]]["rotation"] = r.tolist()
  elif kind == "rot_reflect":
    objs[edit[1]]["rotation"] = (np.asarray(objs[edit[1]]["rotation"]).reshape(3, 3) @ np.diag([1, 1, -1])
                                 ).reshape(-1).tolist()
  elif kind == "trucks":
    cars = [o for o in objs if o["type"] == "truck"]
    objs = [o for o in objs if o["type"] != "truck"] + cars * edit[1]
  elif kind == "not_list":
    objs = edit[1]
  elif kind == "car_nonfinite":
    car = next(o for o in objs if o["type"] == "truck")
    for c in edit[1]:
      car["position"][c] = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf"), "huge": 1e300}[edit[2]]
  elif kind == "node_pos_nonfinite":
    objs[edit[1]]["position"][1] = float("nan")
  return objs


def apply(split_dir: str, mutation) -> tuple:
  """Damages the split; returns (relative path the error must name, key text it should name or None)."""
  kind = mutation[0]
  if kind == "truncate":
    path = os.path.join(split_dir, mutation[1])
    if os.path.exists(path):
      with open(path, "r+b") as fh:
        fh.truncate(int(os.path.getsize(path) * mutation[2]))
    return mutation[1], None
  if kind == "delete_file":
    path = os.path.join(split_dir, mutation[1])
    if os.path.exists(path):
      os.remove(path)
    return mutation[1], None
  if kind == "delete_node_dir":
    shutil.rmtree(os.path.join(split_dir, f"node_{mutation[1]}"), ignore_errors=True)
    return f"node_{mutation[1]}", None
  if kind == "dataset":
    rel, k, payload = mutation[1:]
    n, stem = int(rel[5]), os.path.basename(rel)[:-5]
    name = f"{ts_of(k)}/node_{n}/{STEMS[stem]}"
    with h5py.File(os.path.join(split_dir, rel), "a") as f:
      if name not in f:
        return rel, None
      if payload[0] == "delete":
        del f[name]
      elif payload[0] == "delete_ts_group":
        del f[str(ts_of(k))]
      elif payload[0] == "group":
        _replace(f, name, group=True)
      else:
        _replace(f, name, _payload_array(stem, f[name][()], payload))
    return rel, str(ts_of(k))
  if kind == "mocap":
    k, edit = mutation[1:]
    name = f"{ts_of(k)}/mocap"
    with h5py.File(os.path.join(split_dir, "mocap.hdf5"), "a") as f:
      if name not in f:
        return "mocap.hdf5", None
      if edit[0] == "delete":
        del f[name]
      elif edit[0] == "delete_ts_group":
        del f[str(ts_of(k))]
      elif edit[0] == "not_json":
        _replace(f, name, edit[1])
      elif edit[0] == "stored_as":
        text = f[name][()]
        _replace(f, name, {"int": np.int64(7), "array": np.array([text, text]), "group": None,
                           "bytes_array": np.frombuffer(text, np.uint8)}[edit[1]], group=edit[1] == "group")
      else:
        objs = _edit_mocap(json.loads(f[name][()]), edit)
        _replace(f, name, json.dumps(objs))
    return "mocap.hdf5", str(ts_of(k))
  if kind == "bad_key":
    rel, key = mutation[1:]
    path = os.path.join(split_dir, rel)
    if not os.path.exists(path):
      return rel, None
    with h5py.File(path, "a") as f:
      if key in f or "/" in key or key in (".",):
        return rel, None
      src = f"{ts_of(0)}/mocap" if rel == "mocap.hdf5" else f"{ts_of(0)}/node_{rel[5]}/{STEMS[os.path.basename(rel)[:-5]]}"
      if src not in f:
        return rel, None
      dst = src.replace(str(ts_of(0)), key, 1)
      try:
        f.create_dataset(dst, data=f[src][()])
      except ValueError:  # h5py refuses some names (e.g. ' '): nothing written
        return rel, None
    return rel, repr(key)
  if kind == "shuffle_order":
    rel, seed = mutation[1:]
    path = os.path.join(split_dir, rel)
    if not os.path.exists(path):
      return rel, None
    tmp = path + ".shuffled"
    with h5py.File(path, "r") as src, h5py.File(tmp, "w", track_order=True) as dst:
      keys = list(src.keys())
      np.random.default_rng(seed).shuffle(keys)
      for key in keys:
        src.copy(src[key], dst, name=key)
    os.replace(tmp, path)
    return rel, None
  if kind == "near_duplicate":
    rel, k, delta = mutation[1:]
    path = os.path.join(split_dir, rel)
    if not os.path.exists(path):
      return rel, None
    with h5py.File(path, "a") as f:
      src = str(ts_of(k))
      dst = str(ts_of(k) + delta)
      if src in f and dst not in f:
        f.copy(f[src], f, name=dst)
    return rel, None
  raise AssertionError(kind)


def apply_or_skip(split_dir: str, mutation) -> tuple:
  """`apply`, where a mutation that no longer fits an earlier one's damage (e.g. a JSON edit after the text
  was replaced, an edit of a truncated file) does what it could; the file still counts as damaged."""
  try:
    return apply(split_dir, mutation)
  except (TypeError, ValueError, OSError, KeyError, AttributeError, IndexError, StopIteration):
    rel = mutation[1] if mutation[0] not in ("mocap", "delete_node_dir") else (
        "mocap.hdf5" if mutation[0] == "mocap" else f"node_{mutation[1]}")
    return rel, None


# ---------------------------------------------------------------------------------------------- oracle


STATS = collections.Counter()


def _single_stream_damage(case):
  """For a single dataset mutation: (kind, modality index, node index, frame), else None."""
  if len(case) != 1 or case[0][0] != "dataset":
    return None
  rel, k, payload = case[0][1:]
  stem = os.path.basename(rel)[:-5]
  return payload[0], MODALITIES.index(MODALITY_OF[stem]), int(rel[5]) - 1, k, payload


def check_case(base_split: str, work: str, case) -> str:
  split_dir = os.path.join(work, "data", "train")
  cache_root = os.path.join(work, "cache")
  shutil.copytree(base_split, split_dir)
  named = [apply_or_skip(split_dir, m) for m in case]
  t0 = time.monotonic()
  try:
    split = pipeline.open_split(split_dir, DATA_CONFIG, cache_root, progress=False)
  except gdtm.GdtmFormatError as e:
    outcome = "error"
    msg = str(e)
    assert "\n" not in msg and msg.strip(), msg
    assert split_dir in msg or "node_" in msg, msg
    assert any(rel in msg for rel, _ in named), (named, msg)
    leftovers = os.listdir(cache_root) if os.path.isdir(cache_root) else []
    assert leftovers == [], f"partial cache after an error: {leftovers}"
    # The damaged key is named when the damage was at a key and the reader got as far as that key.
    if len(named) == 1 and named[0][1] is not None and "HDF5" not in msg and "missing" not in msg:
      assert named[0][1] in msg or "/" in msg, (named, msg)
  else:
    outcome = "clean"
    names = os.listdir(cache_root)
    assert len(names) == 1 and not names[0].startswith("."), names
    assert os.path.isfile(os.path.join(cache_root, names[0], pipeline.META_FILE))
    arrays = split.arrays
    for key in ("audio", "radar", "pose7", "node_rot", "node_pos", "target"):
      assert np.isfinite(arrays[key]).all(), key
    assert np.all(np.diff(arrays["timestamp"]) > 0)
    damage = _single_stream_damage(case)
    if damage is not None:
      kind, m, n, k, payload = damage
      mask = arrays["modality_mask"]
      if kind == "nonfinite" and m >= 2:  # audio / radar NaN, inf: masked at that frame, counted
        assert not mask[k, n, m], (case, mask[:, n, m])
        assert sum(split.meta["nonfinite_masked_frames"].values()) >= 1
        outcome = "clean (NaN/inf masked)"
      elif kind == "delete":  # a missing sample: held from the previous one, or unavailable at frame 0
        if k == 0:
          assert not mask[0, n, m]
        else:
          assert mask[k, n, m] and mask[k - 1, n, m]
          name = MODALITIES[m]
          np.testing.assert_array_equal(arrays[name][k, n], arrays[name][k - 1, n])
        outcome = "clean (missing sample masked or held)"
      # A masked (node, modality) is zero-filled storage, never data behind a True mask.
      for i, name in enumerate(MODALITIES):
        off = ~mask[:, :, i]
        assert not np.any(arrays[name][off]), name
    split.close()
  assert time.monotonic() - t0 < CASE_LIMIT_S, "a case took too long (hang?)"
  STATS[outcome] += 1
  STATS["mutation:" + "+".join(sorted({m[0] if m[0] not in ("dataset", "mocap") else f"{m[0]}.{m[-1][0]}"
                                       for m in case}))] += 1
  return outcome


@pytest.fixture(scope="module")
def base_split(tmp_path_factory):
  split_dir = str(tmp_path_factory.mktemp("fuzz-base") / "train")
  write_raw_split(split_dir, num_frames=NUM_FRAMES, img_hw=(16, 24), depth_hw=(12, 16), radar_every=1,
                  late_radar_frame=0, short_audio_frame=2, nan_frames={})
  # The undamaged split reads cleanly with every stream available at every frame.
  split = pipeline.open_split(split_dir, DATA_CONFIG, str(tmp_path_factory.mktemp("fuzz-base-cache")),
                              progress=False)
  assert len(split) == NUM_FRAMES and split.arrays["modality_mask"].all()
  return split_dir


def _run(base_split, tmp_path_factory, examples: int):
  STATS.clear()
  counter = iter(range(10 ** 9))

  @settings(max_examples=examples, deadline=None, derandomize=True, database=None, print_blob=True,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
  @given(case=cases)
  def fuzz(case):
    work = str(tmp_path_factory.getbasetemp() / f"fuzz-{next(counter)}")
    try:
      check_case(base_split, work, case)
    finally:
      shutil.rmtree(work, ignore_errors=True)

  faulthandler.dump_traceback_later(HANG_S, exit=True)  # A hang fails the run loudly instead of waiting.
  try:
    fuzz()
  finally:
    faulthandler.cancel_dump_traceback_later()
  total = STATS["clean"] + STATS["error"] + sum(v for k, v in STATS.items() if k.startswith("clean ("))
  assert total >= examples, STATS
  assert STATS["error"] > examples // 10 and total - STATS["error"] > examples // 10, STATS  # both outcomes seen
  if os.environ.get("FLEXLOC_FUZZ_STATS"):
    with open(os.environ["FLEXLOC_FUZZ_STATS"], "w") as fh:
      json.dump({"cases": total, **STATS}, fh, indent=1, sort_keys=True)
  print(f"\nGDTM fuzz: {total} cases: " + ", ".join(f"{k} {v}" for k, v in sorted(STATS.items())))


def test_fuzz_gdtm_reader(base_split, tmp_path_factory):
  _run(base_split, tmp_path_factory, 200)


@pytest.mark.slow
def test_fuzz_gdtm_reader_slow(base_split, tmp_path_factory):
  _run(base_split, tmp_path_factory, 2000)
