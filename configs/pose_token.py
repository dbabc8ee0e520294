"""FlexLoc config: conditioning 'pose_token'.

Run: bin/train --config=configs/pose_token.py[:tiny|cpu|paper] --workdir=runs/pose_token
"""
from flexloc_jax import config as config_lib


def get_config(arg=None):
  return config_lib.get_config("pose_token", arg)
