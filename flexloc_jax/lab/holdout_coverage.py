"""How far the held-out frames of a same-view split are from the positions the model trained on.

  python -m flexloc_jax.lab.holdout_coverage [--data_root=data/synthetic-cpu] [--size=cpu]

For each split of the train views (`subsets.train_view_parts`) that the reproduction's same-view rows use or
used, prints one JSON line: per held-out frame, the distance (cm) from its car position to the nearest car
position of a trained frame of the same view, as median, 90th percentile and maximum. A same-view error is a
test of the placement over the positions it trained on only when these are small: a split whose held-out
frames show the car where no trained frame had it measures the track's coverage instead.
"""
from __future__ import annotations

import json

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS

# (name, data.train_views, data.train_fraction, data.select_fraction, data.holdout_block_s)
SPLITS = (("all views, the last 20% of each", (), 0.8, 0.0, 0.0),
          ("all views, 20% of the 2 s blocks", (), 0.8, 0.0, 2.0),
          ("view 0, the last 20%", (0,), 0.7, 0.1, 0.0),
          ("view 0, 20% of the 2 s blocks", (0,), 0.7, 0.1, 2.0))


def nearest_trained_cm(target: np.ndarray, view: np.ndarray, trained, held) -> np.ndarray:
  """(len(held),) distance from each held-out frame's target to the nearest trained target of its view."""
  out = []
  for v in np.unique(view[held]):
    a, b = target[trained][view[trained] == v], target[held][view[held] == v]
    out.append(np.min(np.linalg.norm(b[:, None] - a[None], axis=-1), axis=1))
  return np.concatenate(out) if out else np.zeros(0)


def main(argv):
  del argv
  from flexloc_jax import config as config_lib
  from flexloc_jax.data import subsets
  from flexloc_jax.data.pipeline import open_split
  base = config_lib.get_config("none", FLAGS.size)
  root = FLAGS.data_root or base.data.root
  split = open_split(f"{root}/train", base.data, progress=False)
  target = np.asarray(split.arrays["target"][:], np.float64)
  view = np.asarray(split.arrays["view"][:])
  for name, views, train, select, block in SPLITS:
    cfg = config_lib.get_config("none", FLAGS.size)
    d = cfg.data
    d.train_views, d.train_fraction, d.select_fraction, d.holdout_block_s = views, train, select, block
    trained, _, held = subsets.train_view_parts(cfg, split)
    dist = nearest_trained_cm(target, view, trained, held)
    print(json.dumps({"split": name, "held_out_frames": int(len(held)), "median_cm": round(float(np.median(dist)), 1),
                      "p90_cm": round(float(np.percentile(dist, 90)), 1), "max_cm": round(float(dist.max()), 1)}))


if __name__ == "__main__":
  # Defined here, not at import: other lab modules define flags of the same names, and a test imports this one.
  flags.DEFINE_string("data_root", None, "Dataset root (default: the size's config data.root).")
  flags.DEFINE_enum("size", "cpu", ["tiny", "cpu", "paper"], "Config size.")
  app.run(main)
