"""Step time of the condconv train step with BatchNorm statistics per node against pooled over all rows:
`python -m flexloc_jax.lab.batchnorm_speed [--size=cpu] [--steps=24]` prints one JSON line.

The two models are stepped in turn on the same dropout draws (lab.bench's `_Variant` and `_step_in_turn`),
one XLA host device per core as bin/train; the first two steps of each are left out."""
import json

from absl import app, flags

_SIZE = flags.DEFINE_enum("size", "cpu", ["tiny", "cpu", "paper"], "Config size.")
_STEPS = flags.DEFINE_integer("steps", 24, "Steps of each model, in turn.")


def main(argv):
  del argv
  import numpy as np
  from flexloc_jax.runtime import sharding
  sharding.set_host_devices(-1, batch_sizes=(4, 32))
  from flexloc_jax.lab import bench
  b = bench.BATCH[_SIZE.value]
  v = {"pooled": bench._Variant("condconv", _SIZE.value, b, {"batchnorm_per_node": False}),
       "per_node": bench._Variant("condconv", _SIZE.value, b, {"batchnorm_per_node": True})}
  t = {k: np.asarray(x[2:]) for k, x in bench._step_in_turn(v, _STEPS.value).items()}
  print(json.dumps({"size": _SIZE.value, "batch": b, "steps": _STEPS.value,
                    "mean_step_s": {k: float(x.mean()) for k, x in t.items()},
                    "per_node_over_pooled": float(t["per_node"].mean() / t["pooled"].mean()),
                    "per_step_ratio_median": float(np.median(t["per_node"] / t["pooled"]))}))


if __name__ == "__main__":
  app.run(main)
