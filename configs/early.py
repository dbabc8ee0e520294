"""FlexLoc config: conditioning 'none'.

Run: bin/train --config=configs/early.py[:tiny|cpu|paper] --workdir=runs/early
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("none", arg)
