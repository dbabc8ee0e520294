"""What one train step of a tiny model costs to trace, compile and run under this process's XLA_FLAGS.

  XLA_FLAGS="..." python -m flexloc_jax.lab.compile_probe [--variant=condconv] [--image_backbone=cnn] [--steps=10]

Prints one JSON line: seconds to trace (lower) and to compile the jitted train step of the tiny config on
a random batch (no persistent compilation cache), and milliseconds per step after it. Run it once per flag set
to compare them; the test suite's XLA flags (tests/conftest.py) were chosen this way.
"""
from __future__ import annotations

import json
import os
import sys
import time

from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_string("variant", "condconv", "Config variant (configs/<variant>.py).")
flags.DEFINE_enum("image_backbone", "cnn", ["cnn", "resnet18", "vit"], "model.image_backbone.")
flags.DEFINE_integer("steps", 10, "Steps timed after the compile.")


def main(argv):
  del argv
  os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)  # a compile, not a cache read
  import jax
  import jax.numpy as jnp
  from flexloc_jax import config as config_lib
  from flexloc_jax import models
  from flexloc_jax.data.batch import host_inputs
  from flexloc_jax.lab.scaling import _random_batch
  from flexloc_jax.train import steps as steps_lib
  from flexloc_jax.train.state import TrainState, make_optimizer
  jax.config.update("jax_enable_compilation_cache", False)
  cfg = config_lib.get_config(FLAGS.variant, "tiny")
  cfg.model.image_backbone = FLAGS.image_backbone
  model = models.build_model(cfg)
  variables = models.init_variables(model, jax.random.key(0), cfg)
  tx = make_optimizer(cfg, variables["params"], model.spec)
  state = TrainState.create(variables, tx)
  batch = {k: jnp.asarray(v) for k, v in host_inputs(_random_batch(cfg, cfg.train.batch_size)).items()}
  step = jax.jit(steps_lib.make_train_step(model, cfg, tx))
  t0 = time.perf_counter()
  lowered = step.lower(state, batch, jax.random.key(0))
  t1 = time.perf_counter()
  compiled = lowered.compile()
  t2 = time.perf_counter()
  state, metrics = compiled(state, batch, jax.random.key(0))
  jax.block_until_ready(metrics)
  t3 = time.perf_counter()
  for i in range(FLAGS.steps):
    state, metrics = compiled(state, batch, jax.random.key(i + 1))
  jax.block_until_ready(metrics)
  t4 = time.perf_counter()
  print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS", ""), "variant": FLAGS.variant,
                    "image_backbone": FLAGS.image_backbone, "trace_s": round(t1 - t0, 2),
                    "compile_s": round(t2 - t1, 2), "step_ms": round(1e3 * (t4 - t3) / FLAGS.steps, 1)}))
  sys.stdout.flush()


if __name__ == "__main__":
  app.run(main)
