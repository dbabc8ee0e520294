"""Missing sensors at run time: absent (node, modality) inputs are masked, never read as data, and evaluation
reports how many frames each view had per modality."""
from __future__ import annotations

import os
import shutil

import h5py
import jax
import numpy as np

from relhelp import make_config
from flexloc_jax import models
from flexloc_jax.eval import evaluate
from flexloc_jax.train import trainer


def test_masked_inputs_do_not_reach_the_output(tiny_root):
  """The model's output ignores whatever is stored in a masked slot (garbage, huge values, NaN)."""
  cfg = make_config(tiny_root)
  model = models.build_model(cfg)
  variables = models.init_variables(model, jax.random.key(0), cfg)
  split = trainer.open_splits(cfg, tiny_root, ("val",))["val"]
  batch = split.get(np.arange(8))
  mask = batch["modality_mask"].copy()
  mask[:, 1, 3] = False             # radar of node 2 missing
  mask[::2, 2, 0] = False           # camera of node 3 missing in half the frames
  mask[3] = False
  mask[3, 0, 2] = True              # frame 3: audio of node 1 only
  apply = jax.jit(lambda v, b, m: model.apply(v, {k: b[k] for k in model.spec.modalities}, b["pose7"], m,
                                                 train=False))
  clean = {**batch}
  for i, name in enumerate(cfg.data.modalities):
    clean[name] = np.where(np.expand_dims(mask[:, :, i], tuple(range(2, batch[name].ndim))), batch[name], 0)
  dirty = {**clean}
  rng = np.random.default_rng(0)
  for i, name in enumerate(cfg.data.modalities):
    off = np.expand_dims(~mask[:, :, i], tuple(range(2, batch[name].ndim)))
    junk = (rng.integers(0, 255, batch[name].shape).astype(batch[name].dtype) if batch[name].dtype == np.uint8
            else np.full(batch[name].shape, np.nan if name == "radar" else 1e30, batch[name].dtype))
    dirty[name] = np.where(off, junk, clean[name])
  a = jax.tree.leaves(apply(variables, clean, mask))
  b = jax.tree.leaves(apply(variables, dirty, mask))
  for x, y in zip(a, b):
    assert np.all(np.isfinite(np.asarray(y)))
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)


def test_evaluation_reports_frames_per_view_and_modality_with_missing_sensors(tiny_root, reference, tmp_path):
  root = str(tmp_path / "data")
  shutil.copytree(tiny_root, root, ignore=shutil.ignore_patterns(".cache"))
  test_dir = os.path.join(root, "test")
  with h5py.File(os.path.join(test_dir, "node_3", "zed.hdf5"), "a") as f:  # camera of node 3: never there
    for key in list(f.keys()):
      del f[key]
  with h5py.File(os.path.join(test_dir, "node_2", "mmwave.hdf5"), "a") as f:  # radar of node 2: late start
    for key in sorted(f.keys())[:20]:
      del f[key]
  report = evaluate.evaluate([reference], out_dir=str(tmp_path / "eval"), split="test", data_root=root,
                             with_summary=False)
  avail = report["availability"]
  total = sum(v["frames"] for v in avail.values())
  assert total == report["aggregate"]["frame"]["overall"]["frames"]["mean"]
  modalities = list(report["modalities"])
  for view in avail.values():
    per_node = view["frames_with_modality_per_node"]
    assert per_node["camera"][2] == 0 and per_node["camera"][0] == view["frames"]
    assert set(per_node) == set(modalities)
  assert sum(v["frames_with_modality_per_node"]["radar"][1] for v in avail.values()) < total
  assert np.isfinite(report["aggregate"]["frame"]["overall"]["mean_cm"]["mean"])
  # bin/train's own final test reports the same counts (results.json).
  results = __import__("json").load(open(os.path.join(reference, "results.json")))
  assert set(results["test_availability"]) == set(avail)
  assert all(v["frames_with_modality"]["camera"] == v["frames"] for v in results["test_availability"].values())
