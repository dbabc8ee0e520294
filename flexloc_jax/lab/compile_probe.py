"""What one train step costs to trace, compile and run under this process's XLA_FLAGS and config.

  XLA_FLAGS="..." python -m flexloc_jax.lab.compile_probe [--variant=condconv] [--size=tiny|cpu|paper]
      [--image_backbone=cnn] [--sharded] [--set=model.fusion_depth=1 ...] [--steps=10] [--cache_dir=DIR]

Prints one JSON line: seconds to trace (lower) and to compile the jitted train step on a random batch (wall
clock, and this process's CPU time, which another job on a shared machine disturbs far less), the
instruction count of the optimised HLO module (what XLA's CPU backend turns into code, and what scanning a
stack of blocks would shrink), and milliseconds per step after it. By default no persistent compilation cache
is read or written (a cold compile); --cache_dir=DIR uses that cache (runtime/compile_cache.py), so two runs
with the same DIR show the cached compile. --sharded builds the step as bin/train does (train/setup.py over
one XLA host device per core, the batch split over them); without it, one device and a plain `jax.jit`.
--set overrides config keys (a Python literal, or a bare string) to find where the compile time goes by
removing one part at a time. Run it once per flag set to compare them; the test suite's XLA flags
(tests/conftest.py) were chosen this way.
"""
from __future__ import annotations

import ast
import json
import os
import re
import sys
import time

from absl import app, flags

FLAGS = flags.FLAGS  # defined only when run as a program: other lab modules define `size` and `steps` too


def _define_flags() -> None:
  flags.DEFINE_string("variant", "condconv", "Config variant (configs/<variant>.py).")
  flags.DEFINE_enum("size", "tiny", ["tiny", "cpu", "paper"], "Config size.")
  flags.DEFINE_enum("image_backbone", None, ["cnn", "resnet18", "vit"], "model.image_backbone (default: cnn at tiny "
                    "size, the test suite's model; else the size's).")
  flags.DEFINE_integer("batch_size", None, "Batch size (default: the size's train.batch_size).")
  flags.DEFINE_bool("sharded", False, "The step as bin/train builds it: over one host device per core.")
  flags.DEFINE_multi_string("set", [], "Config override KEY=VALUE (e.g. model.fusion_depth=1); repeatable.")
  flags.DEFINE_integer("steps", 10, "Steps timed after the compile.")
  flags.DEFINE_string("cache_dir", None, "Persistent compilation cache directory (default: none, a cold compile).")
  flags.DEFINE_enum("part", "step", ["step", "optimizer"], "What is compiled: the whole train step, or only its "
                    "optimizer update (Adam over every parameter and apply_updates, as the step calls them).")
  flags.DEFINE_string("dump_hlo", None, "Write the optimised HLO module's text to this file.")


def _override(cfg, item: str) -> None:
  key, sep, text = item.partition("=")
  if not sep:
    raise ValueError(f"--set: expected KEY=VALUE, got {item!r}")
  *path, leaf = key.split(".")
  node = cfg
  for part in path:
    node = node[part]
  try:
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError):
    value = text
  node[leaf] = value


def _optimizer_update(cfg, state):
  """The train step's optimizer part alone: `tx.update` with every modality kept, then `apply_updates`, on
  the state's arrays (placed as the state is)."""
  import jax
  import jax.numpy as jnp
  from flexloc_jax import models
  from flexloc_jax.train.state import apply_updates, make_optimizer
  model = models.build_model(cfg)
  tx = make_optimizer(cfg, state.params, model.spec)
  kept = jnp.ones((len(model.spec.modalities),), bool)

  def update(grads, opt_state, params, kept):
    updates, opt_state = tx.update(grads, opt_state, params, kept=kept, ok=jnp.asarray(True))
    return apply_updates(params, updates, model.spec, kept=kept, ok=True), opt_state
  return jax.jit(update), (state.params, state.opt_state, state.params, kept)  # placed as the state is


def main(argv):
  del argv
  from flexloc_jax.runtime import compile_cache, sharding
  os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
  compile_cache.enable(FLAGS.cache_dir or "")
  from flexloc_jax import config as config_lib
  cfg = config_lib.get_config(FLAGS.variant, FLAGS.size)
  if FLAGS.image_backbone or FLAGS.size == "tiny":
    cfg.model.image_backbone = FLAGS.image_backbone or "cnn"
  if FLAGS.batch_size:
    cfg.train.batch_size = FLAGS.batch_size
  for item in FLAGS.set:
    _override(cfg, item)
  if FLAGS.sharded:
    sharding.set_host_devices(cfg.sharding.host_devices, (cfg.train.batch_size,))
  import jax
  import jax.numpy as jnp
  from flexloc_jax.data.batch import host_inputs
  from flexloc_jax.lab.scaling import _random_batch
  batch = host_inputs(_random_batch(cfg, cfg.train.batch_size))
  if FLAGS.sharded:
    from flexloc_jax.train import setup
    run = setup.create(cfg, sharding.make_mesh(cfg), seed=0)
    state, step = run.state, run.train_step
    batch = sharding.shard_batch(batch, run.batch_sharding, cfg.train.batch_size)
  else:
    from flexloc_jax import models
    from flexloc_jax.train import steps as steps_lib
    from flexloc_jax.train.state import TrainState, make_optimizer
    model = models.build_model(cfg)
    variables = models.init_variables(model, jax.random.key(0), cfg)
    tx = make_optimizer(cfg, variables["params"], model.spec)
    state = TrainState.create(variables, tx)
    batch = {k: jnp.asarray(v) for k, v in batch.items()}
    step = jax.jit(steps_lib.make_train_step(model, cfg, tx))
  args = (state, batch, jax.random.key(0))
  if FLAGS.part == "optimizer":
    step, args = _optimizer_update(cfg, state)
  c0, t0 = time.process_time(), time.perf_counter()
  lowered = step.lower(*args)
  c1, t1 = time.process_time(), time.perf_counter()
  compiled = lowered.compile()
  c2, t2 = time.process_time(), time.perf_counter()
  hlo = compiled.as_text() or ""
  if FLAGS.dump_hlo:
    with open(FLAGS.dump_hlo, "w") as fh:
      fh.write(hlo)
  instructions = len(re.findall(r"^\s+(?:ROOT )?%?[\w.\-]+ = ", hlo, flags=re.M))
  if FLAGS.part == "optimizer":
    t3 = t4 = time.perf_counter()
  else:
    state, metrics = compiled(state, batch, jax.random.key(0))
    jax.block_until_ready(metrics)
    t3 = time.perf_counter()
    for i in range(FLAGS.steps):
      state, metrics = compiled(state, batch, jax.random.key(i + 1))
    jax.block_until_ready(metrics)
    t4 = time.perf_counter()
  print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS", ""), "variant": FLAGS.variant, "size": FLAGS.size,
                    "image_backbone": cfg.model.image_backbone, "sharded": FLAGS.sharded,
                    "devices": jax.device_count(), "set": FLAGS.set, "part": FLAGS.part, "cache_dir": FLAGS.cache_dir,
                    "trace_s": round(t1 - t0, 2), "compile_s": round(t2 - t1, 2),
                    "trace_cpu_s": round(c1 - c0, 2), "compile_cpu_s": round(c2 - c1, 2),
                    "hlo_instructions": instructions, "step_ms": round(1e3 * (t4 - t3) / max(FLAGS.steps, 1), 1)}))
  sys.stdout.flush()


if __name__ == "__main__":
  _define_flags()
  app.run(main)
