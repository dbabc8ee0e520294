"""Restoring trained workdirs for evaluation: each one's config (its `config.json` over the current defaults of
its variant and size, so lists become tuples again and keys added since keep their defaults) and its model
variables only (best checkpoint, else the latest; never the optimizer), and the split to evaluate."""
from __future__ import annotations

import dataclasses
import os
from typing import Optional, Sequence

import ml_collections

from flexloc_jax.config import flat_dict, load_config
from flexloc_jax import models
from flexloc_jax.data import SPLITS
from flexloc_jax.data.subsets import SubsetSplit, train_view_frames
from flexloc_jax.eval import calibration
from flexloc_jax.runtime import checkpointing
from flexloc_jax.runtime.log import log
from flexloc_jax.train import preflight
from flexloc_jax.validation import validate_config

# Also evaluable: "heldout", the train-split frames a run held out (config.data.train_views / train_fraction).
EVAL_SPLITS = SPLITS + ("heldout",)
CHECKPOINTS = ("best", "latest")  # which checkpoint of a workdir is evaluated (best falls back to latest)


@dataclasses.dataclass(eq=False)  # identity comparison: fields hold arrays
class Run:
  """One restored workdir."""
  workdir: str
  config: ml_collections.ConfigDict
  model: object
  variables: dict
  step: int
  meta: dict
  checkpoint: str = "best"  # the directory the variables came from: 'best' or 'latest'
  # Late fusion's observer weights for this checkpoint (eval/calibration.py `read`); None: unweighted product.
  calibration: Optional[dict] = None

  @property
  def seed(self) -> int:
    return int(self.config.seed)


def load_run(workdir: str, checkpoint: str = "best") -> Run:
  """Config, model and restored model variables of one workdir: its best checkpoint (else the latest), or with
  `checkpoint='latest'` the newest. Safe while bin/train writes the workdir (checkpointing.read_model)."""
  workdir = os.path.abspath(workdir)
  config = load_config(workdir)
  try:
    validate_config(config)
  except ValueError as e:
    raise ValueError(f"{workdir}/config.json: {e}") from None
  model = models.build_model(config)
  abstract = models.abstract_variables(model, config)
  if not any(os.path.isdir(os.path.join(workdir, d)) and any(s.isdigit() for s in os.listdir(os.path.join(workdir, d)))
             for d in ("best", "checkpoints")):
    raise FileNotFoundError(f"{workdir}: no checkpoint (expected {workdir}/best/<step> or "
                            f"{workdir}/checkpoints/<step>; has bin/train run a validation yet?)")
  if checkpoint not in CHECKPOINTS:
    raise ValueError(f"--checkpoint={checkpoint}: expected one of {', '.join(CHECKPOINTS)}")
  variables, meta, step, kind = checkpointing.read_model(workdir, abstract, which=checkpoint)
  cal = None
  if calibration.needs_calibration(model):
    cal = calibration.read(workdir, int(step), tuple(config.data.modalities))
    if cal is None:
      log(f"{workdir}: no {calibration.FILENAME} for checkpoint step {step}: its observers are fused unweighted "
          f"(bin/train fits the weights on val; bin/evaluate --calibrate fits them for this checkpoint)")
  return Run(workdir, config, model, variables, int(step), dict(meta or {}), kind, cal)


_SAME_VARIANT_IGNORED = ("seed", "data.root", "data.cache_dir", "data.simulate_if_missing", "data.sim_seed",
                         "data.sim_preset", "model.imagenet_weights")


def check_same_variant(runs: Sequence[Run]) -> None:
  """All runs share the model, data and size config (seeds and data locations may differ)."""
  first = flat_dict(runs[0].config.to_dict())
  for run in runs[1:]:
    other = flat_dict(run.config.to_dict())
    for key in sorted(set(first) | set(other)):
      if key in _SAME_VARIANT_IGNORED or not (key.startswith(("model.", "data.")) or key == "size"):
        continue
      if first.get(key) != other.get(key):
        raise ValueError(f"--workdir={run.workdir}: config.{key} = {other.get(key)!r} differs from "
                         f"{first.get(key)!r} in {runs[0].workdir}; aggregate only seeds of one variant")



def open_eval_split(config, split: str, data_root: Optional[str] = None, cache_dir: Optional[str] = None):
  """The cached split `split` of the run's dataset (never simulated here); its preprocessing cache in
  `cache_dir`, default the run's data.cache_dir (else `<data root>/.cache`)."""
  if split not in EVAL_SPLITS:
    raise ValueError(f"--split={split}: unknown split; expected one of {', '.join(EVAL_SPLITS)}")
  root = os.path.abspath(data_root or config.data.root)
  if split == "heldout":  # The frames of the trained views after config.data.train_fraction (never trained on).
    full = open_eval_split(config, "train", data_root, cache_dir)
    rows = train_view_frames(config, full)[1]
    if not len(rows):
      raise ValueError("--split=heldout: the run holds out no frames (config.data.train_fraction and "
                       "select_fraction take every frame of the trained views)")
    return SubsetSplit(full, rows)
  split_dir = os.path.join(root, split)
  if not os.path.isdir(split_dir):
    raise FileNotFoundError(f"{split_dir}: split directory missing (data root from "
                            f"{'--data_root' if data_root else 'config.data.root'})")
  return preflight.open_split(split_dir, config.data, "--cache_dir", cache_dir or config.data.cache_dir or None)

