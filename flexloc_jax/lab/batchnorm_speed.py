"""Step time of the condconv train step with BatchNorm statistics per node against pooled over all rows:
`python -m flexloc_jax.lab.batchnorm_speed [--size=cpu] [--steps=24]` prints one JSON line.

The two models are stepped in turn on the same dropout draws (lab.bench's `_Variant` and `_step_in_turn`),
one XLA host device per core as bin/train; the first two steps of each are left out."""
import json

from absl import app, flags

FLAGS = flags.FLAGS  # defined only when run as a program: other lab modules define `size` and `steps` too


def main(argv):
  del argv
  import numpy as np
  from flexloc_jax.runtime import sharding
  sharding.set_host_devices(-1, batch_sizes=(4, 32))
  from flexloc_jax.lab import bench
  b = bench.BATCH[FLAGS.size]
  v = {"pooled": bench._Variant("condconv", FLAGS.size, b, {"batchnorm_per_node": False}),
       "per_node": bench._Variant("condconv", FLAGS.size, b, {"batchnorm_per_node": True})}
  t = {k: np.asarray(x[2:]) for k, x in bench._step_in_turn(v, FLAGS.steps).items()}
  print(json.dumps({"size": FLAGS.size, "batch": b, "steps": FLAGS.steps,
                    "mean_step_s": {k: float(x.mean()) for k, x in t.items()},
                    "per_node_over_pooled": float(t["per_node"].mean() / t["pooled"].mean()),
                    "per_step_ratio_median": float(np.median(t["per_node"] / t["pooled"]))}))


if __name__ == "__main__":
  flags.DEFINE_enum("size", "cpu", ["tiny", "cpu", "paper"], "Config size.")
  flags.DEFINE_integer("steps", 24, "Steps of each model, in turn.")
  app.run(main)
