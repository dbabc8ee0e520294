"""Does an image backbone learn the car's position? A single-modality, single-view probe (issue 6).

  python -m flexloc_jax.lab.backbone_probe [--backbone=cnn|vit|resnet18] [--modality=camera] [--view=0]
                                           [--steps=200] [--size=cpu] [--data_root=data/synthetic-cpu]

Trains the unconditioned model on one modality of one training view (the pretraining stage's recipe,
train/pretrain.py's `_fit`, with no modality dropout) and prints one JSON line with the training distance
every `log_every` steps, against two references computed on the same frames: the constant prediction (the
frames' mean position) and, for the camera, a quadratic least-squares fit of the red pixels' centroid in node
1's image (how much the image itself says about the car's position). A backbone that stays at the constant
prediction has not found the car. This is how the cpu size's SmallCNN was chosen over the patch ViT.
"""
from __future__ import annotations

import json
import sys

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS  # defined only when run as a program: other lab modules define a `size` flag too


def _define_flags() -> None:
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


def fit_curve(cfg, split, steps: int, seed: int = 0) -> dict:
  """The pretraining stage's loop (`pretrain._fit`: the setup chain, shuffled batches, no checkpoints) on the
  default mesh; {step: training distance (cm)} every `train.log_every` steps and at the last."""
  import jax
  from flexloc_jax.data import pipeline
  from flexloc_jax.data.batch import host_inputs
  from flexloc_jax.runtime import sharding
  from flexloc_jax.runtime.log import log
  from flexloc_jax.train import setup
  run = setup.create(cfg, sharding.make_mesh(cfg), seed)
  b = cfg.train.batch_size
  it = pipeline.BatchIterator(split, b, shuffle=True, seed=seed)
  base = jax.random.key(seed)
  state, curve = run.state, {}
  for i in range(steps):
    batch = sharding.shard_batch(host_inputs(next(it)), run.batch_sharding, b)
    state, metrics = run.train_step(state, batch, jax.random.fold_in(base, i))
    if (i + 1) % max(1, cfg.train.log_every) == 0 or i + 1 == steps:
      curve[i + 1] = float(jax.device_get(metrics["dist_cm"]))
      log(f"probe step {i + 1}/{steps} dist {curve[i + 1]:.1f} cm")
  return curve


def main(argv):
  del argv
  from flexloc_jax import config as config_lib
  from flexloc_jax.data.subsets import SubsetSplit
  from flexloc_jax.train import trainer
  cfg = config_lib.get_config("none", FLAGS.size)
  if FLAGS.data_root:
    cfg.data.root = FLAGS.data_root
  cfg.data.modalities = (FLAGS.modality,)
  cfg.model.image_backbone = FLAGS.backbone
  cfg.train.learning_rate = FLAGS.learning_rate
  cfg.train.modality_keep_prob = 1.0
  cfg.train.log_every = 25
  root = trainer.resolve_data_root(cfg)
  split = trainer.open_splits(cfg, root, ("train",))["train"]
  idx = np.nonzero(split.arrays["view"][:] == FLAGS.view)[0]
  if not len(idx):
    raise SystemExit(f"error: --view={FLAGS.view}: the train split has no such view")
  target = np.asarray(split.arrays["target"][idx])
  out = {"backbone": FLAGS.backbone, "modality": FLAGS.modality, "view": FLAGS.view, "frames": int(len(idx)),
         "constant_prediction_cm": float(np.linalg.norm(target - target.mean(0), axis=1).mean())}
  if FLAGS.modality == "camera":
    out["red_centroid_fit_cm"] = red_centroid_fit(np.asarray(split.arrays["camera"][idx])[:, 0], target)
  out["train_dist_cm"] = fit_curve(cfg, SubsetSplit(split, idx), FLAGS.steps, seed=0)
  print(json.dumps(out))


if __name__ == "__main__":
  _define_flags()
  app.run(main, argv=sys.argv[:1] + [a for a in sys.argv[1:]])
