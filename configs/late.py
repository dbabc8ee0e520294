"""Late-fusion baseline config (model.name "late").

Run: bin/train --config=configs/late.py[:tiny|cpu|paper] --workdir=runs/late
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("late", arg)
