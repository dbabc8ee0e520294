"""FlexLoc config: conditioning 'cross_attention'.

Run: bin/train --config=configs/cross_attention.py[:tiny|cpu|paper] --workdir=runs/cross_attention
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("cross_attention", arg)
