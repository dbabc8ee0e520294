"""The suite's one tiny training setup, shared so that its programs compile once per session.

Every test that trains or evaluates a model and is not about a particular backbone uses `make_config`:
condconv at tiny size with the SmallCNN camera/depth backbone (the tiny ResNet-18's compile was most of each
run's time), no pretraining, STEPS steps with a checkpoint every EVAL_EVERY. Runs of this config, in process
or through bin/train, execute the same train and eval programs, so after the first compile each is a
persistent-cache hit (tests/conftest.py). The session fixtures `tiny_root` and `tiny_run` in
tests/conftest.py hold the dataset and one uninterrupted run of it.
"""
from __future__ import annotations

from flexloc_jax import config as config_lib

STEPS, EVAL_EVERY = 8, 2
SIM_SEED = 3


def overrides(root: str, **train_overrides) -> dict:
  """The suite config as `section.field: value` (bin/train's `--config.` flags; make_config applies the same)."""
  o = {"data.root": root, "data.simulate_if_missing": False, "pretrain.enabled": False,
       "model.image_backbone": "cnn", "train.num_steps": STEPS, "train.eval_every": EVAL_EVERY, "train.log_every": 1}
  o.update({f"train.{k}": v for k, v in train_overrides.items()})
  return o


def make_config(root: str, variant: str = "condconv", **train_overrides):
  """The suite config of `variant` on the dataset at `root`; keyword arguments override config.train fields."""
  cfg = config_lib.get_config(variant, "tiny")
  for key, value in overrides(root, **train_overrides).items():
    section, name = key.split(".")
    setattr(cfg[section], name, value)
  return cfg
