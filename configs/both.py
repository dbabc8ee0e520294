"""FlexLoc config: conditioning 'condconv+cln'.

Run: bin/train --config=configs/both.py[:tiny|cpu|paper] --workdir=runs/both
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("condconv+cln", arg)
