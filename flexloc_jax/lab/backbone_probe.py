"""Does an image backbone learn the car's position? A single-modality, single-view probe (issue 6).

  python -m flexloc_jax.backbone_probe [--backbone=cnn|vit|resnet18] [--modality=camera] [--view=0]
                                       [--steps=200] [--size=cpu] [--data_root=data/synthetic-cpu]

Trains the unconditioned model on one modality of one training view (the pretraining stage's recipe:
train._fit, no modality dropout) and prints one JSON line with the training distance every `log_every` steps,
against two references computed on the same frames: the constant prediction (the frames' mean position) and,
for the camera, a quadratic least-squares fit of the red pixels' centroid in node 1's image (how much the
image itself says about the car's position). A backbone that stays at the constant prediction has not found the
car. This is how the cpu size's SmallCNN was chosen over the patch ViT.
"""
from __future__ import annotations

import json
import sys

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_enum("backbone", "cnn", ["cnn", "vit", "resnet18"], "model.image_backbone to probe.")
flags.DEFINE_enum("modality", "camera", ["camera", "depth"], "Image modality.")
flags.DEFINE_integer("view", 0, "Training view (index within the train split).")
flags.DEFINE_integer("steps", 200, "Training steps.")
flags.DEFINE_enum("size", "cpu", ["tiny", "cpu"], "Config size.")
flags.DEFINE_string("data_root", None, "Dataset root (default: the config's).")
flags.DEFINE_float("learning_rate", 5e-4, "Adam learning rate.")


def red_centroid_fit(camera: np.ndarray, target: np.ndarray) -> float:
  """Mean distance (cm) of a quadratic least-squares map from the red pixels' centroid in (F, H, W, 3) uint8
  frames to the (F, 2) positions, over the frames where the car is visible."""
  c = camera.astype(np.float32)
  red = (c[..., 0] > 120) & (c[..., 1] < 80) & (c[..., 2] < 80)
  ys, xs = np.mgrid[: c.shape[1], : c.shape[2]]
  n = red.sum((1, 2))
  ok = n > 0
  cx = (red * xs).sum((1, 2))[ok] / n[ok]
  cy = (red * ys).sum((1, 2))[ok] / n[ok]
  x = np.stack([cx, cy, cx * cy, cx ** 2, cy ** 2, np.ones_like(cx)], 1)
  coef, *_ = np.linalg.lstsq(x, target[ok], rcond=None)
  return float(np.linalg.norm(x @ coef - target[ok], axis=1).mean())


def main(argv):
  del argv
  from flexloc_jax import config as config_lib
  from flexloc_jax.train import trainer as train
  cfg = config_lib.get_config("none", FLAGS.size)
  if FLAGS.data_root:
    cfg.data.root = FLAGS.data_root
  cfg.data.modalities = (FLAGS.modality,)
  cfg.model.image_backbone = FLAGS.backbone
  cfg.train.learning_rate = FLAGS.learning_rate
  cfg.train.modality_keep_prob = 1.0
  cfg.train.log_every = 25
  root = train.resolve_data_root(cfg)
  split = train.open_splits(cfg, root, ("train",))["train"]
  idx = np.nonzero(split.arrays["view"][:] == FLAGS.view)[0]
  if not len(idx):
    raise SystemExit(f"error: --view={FLAGS.view}: the train split has no such view")
  target = np.asarray(split.arrays["target"][idx])
  out = {"backbone": FLAGS.backbone, "modality": FLAGS.modality, "view": FLAGS.view, "frames": int(len(idx)),
         "constant_prediction_cm": float(np.linalg.norm(target - target.mean(0), axis=1).mean())}
  if FLAGS.modality == "camera":
    out["red_centroid_fit_cm"] = red_centroid_fit(np.asarray(split.arrays["camera"][idx])[:, 0], target)
  curve = []
  log = train.log
  train.log = lambda msg: (curve.append(msg), log(msg))
  try:
    train._fit(cfg, train.SubsetSplit(split, idx), FLAGS.steps, seed=0, label="probe")
  finally:
    train.log = log
  out["train_dist_cm"] = {int(m.split()[1].split("/")[0]): float(m.split(" dist ")[1].split()[0])
                          for m in curve if m.startswith("probe step")}
  print(json.dumps(out))


if __name__ == "__main__":
  app.run(main, argv=sys.argv[:1] + [a for a in sys.argv[1:]])
