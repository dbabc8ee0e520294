"""FlexLoc config: conditioning 'cln'.

Run: bin/train --config=configs/cln.py[:tiny|cpu|paper] --workdir=runs/cln
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("cln", arg)
