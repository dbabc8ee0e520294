"""FlexLoc config: conditioning 'condconv'.

Run: bin/train --config=configs/condconv.py[:tiny|cpu|paper] --workdir=runs/condconv
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("condconv", arg)
