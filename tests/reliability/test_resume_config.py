"""Resuming with a changed config: a change of the model, the data or the seed is refused with one line listing
the changed keys, before anything is written (config.json stays the run's, and bin/evaluate still works); the
training length, learning rate and the other RESUME_SAFE_KEYS may change, and the change is logged."""
from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from relhelp import env, make_config, train_cmd
from flexloc_jax.eval import runs
from flexloc_jax.runtime import checkpointing
from flexloc_jax.train import preflight, trainer


def _fake_run(workdir: str, cfg) -> bytes:
  """A workdir as bin/train leaves it, with a sealed checkpoint of placeholder arrays (never restored here: the
  refusal comes first). Returns config.json's bytes."""
  os.makedirs(workdir)
  with open(os.path.join(workdir, "config.json"), "w") as fh:
    fh.write(cfg.to_json(indent=2))
  ckpts = checkpointing.Checkpoints(workdir)
  ckpts.save(2, {"params": {"w": np.zeros(3, np.float32)}, "batch_stats": {}}, {"step": np.int32(2)}, {},
             {"step": 2})
  ckpts.close()
  return open(os.path.join(workdir, "config.json"), "rb").read()


def test_changed_model_or_seed_is_refused_through_bin_train_and_config_json_is_kept(tiny_root, tmp_path):
  workdir = str(tmp_path / "run")
  stored = _fake_run(workdir, make_config(tiny_root))
  before = sorted(os.listdir(workdir))
  out = subprocess.run(train_cmd(workdir, tiny_root) + ["--config.model.token_dim=64", "--config.seed=1"],
                       capture_output=True, text=True, env=env(), timeout=120)
  lines = out.stderr.strip().splitlines()
  assert out.returncode == 1 and len(lines) == 1, lines
  assert lines[0].startswith(f"error: {workdir}/config.json: refusing to resume with a changed ")
  assert "model.token_dim 32 -> 64" in lines[0] and "seed 0 -> 1" in lines[0], lines[0]
  assert open(os.path.join(workdir, "config.json"), "rb").read() == stored
  # Nothing else written either: no metrics, no checkpoint; only the (unlocked) lock file, which needs no cleanup.
  assert set(os.listdir(workdir)) - set(before) <= {checkpointing.LOCK}


def test_which_keys_may_change_on_resume(tiny_root, tmp_path):
  workdir = str(tmp_path / "run")
  _fake_run(workdir, make_config(tiny_root))
  allowed = make_config(tiny_root, num_steps=12, learning_rate=1e-4, eval_every=3, keep_checkpoints=1)
  allowed.sharding.host_devices = 1
  allowed.pretrain.steps = 7
  changes = {k: (a, b) for k, a, b in preflight.check_resume_config(allowed, workdir)}
  assert changes == {"train.num_steps": (8, 12), "train.learning_rate": (5e-4, 1e-4), "train.eval_every": (2, 3),
                     "train.keep_checkpoints": (2, 1), "sharding.host_devices": (-1, 1), "pretrain.steps": (4, 7)}
  for key, value in (("data.camera_hw", (16, 24)), ("data.root", "/elsewhere"), ("train.batch_size", 8),
                     ("train.grad_clip_norm", 1.0), ("model.conditioning", "cln"), ("size", "cpu")):
    cfg = make_config(tiny_root)
    section, _, name = key.rpartition(".")
    setattr(cfg[section] if section else cfg, name, value)
    with pytest.raises(ValueError, match=f"refusing to resume with a changed {key} ") as e:
      preflight.check_resume_config(cfg, workdir)
    assert "\n" not in str(e.value)
  # Nothing sealed yet (a run killed before its first checkpoint): nothing to resume, any config starts afresh.
  bare = str(tmp_path / "bare")
  os.makedirs(bare)
  with open(os.path.join(bare, "config.json"), "w") as fh:
    fh.write(make_config(tiny_root).to_json())
  cfg = make_config(tiny_root)
  cfg.model.token_dim = 64
  assert preflight.check_resume_config(cfg, bare) == []


# slow: a bin/train refusal and an in-process resume of a trained workdir. By default the tests above check the
# refusal through bin/train and which keys may change.
@pytest.mark.slow
def test_refused_resume_leaves_the_run_evaluable_and_an_allowed_one_trains_on(tiny_root, reference, copy_of, capfd):
  workdir = copy_of(reference)
  path = os.path.join(workdir, "config.json")
  stored = open(path, "rb").read()
  out = subprocess.run(train_cmd(workdir, tiny_root) + ["--config.model.token_dim=64"], capture_output=True,
                       text=True, env=env(), timeout=120)
  assert out.returncode == 1 and "model.token_dim 32 -> 64" in out.stderr.strip().splitlines()[-1], out.stderr
  assert open(path, "rb").read() == stored
  run = runs.load_run(workdir)  # bin/evaluate's restore on the intact workdir
  assert run.step == checkpointing.intact_steps(os.path.join(workdir, "best"))[0]
  capfd.readouterr()
  trainer.train_and_evaluate(make_config(tiny_root, num_steps=10, learning_rate=2e-4), workdir)
  err = capfd.readouterr().err
  assert "resume: config changed since the run's config.json (allowed on resume): " in err
  assert "train.learning_rate 0.0005 -> 0.0002" in err and "train.num_steps 8 -> 10" in err
  assert "from step 8" in err
  assert checkpointing.intact_steps(os.path.join(workdir, "checkpoints")) == [10, 8]
  saved = json.load(open(path))
  assert saved["train"]["num_steps"] == 10 and saved["train"]["learning_rate"] == 2e-4
