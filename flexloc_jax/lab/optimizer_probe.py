"""The optimizer's share of a train step, before and after it stepped only the modalities the step kept:
`python -m flexloc_jax.lab.optimizer_probe [--size=paper] [--reps=3]` prints one JSON line.

Both run the optimizer part of the train step on the model's parameters (condconv, the size's config, state
replicated over one XLA host device per core as bin/train), donated as the step donates them:
  former  every parameter updated every step (the optimizer before the per-modality partitions, rebuilt here
          for this comparison only), then the bad-step guard's select over params and optimizer state;
  ours    `train.state.make_optimizer`'s `apply` with `kept` and `ok`, as the train step calls it.
They are timed in turn (one call each, alternating) on every one of the 15 non-empty modality subsets, whose
mean is the expected step under per-batch modality dropout at p = 0.5. No model is run: the gradients are
ones, the parameters the init's shapes (`models.abstract_variables`)."""
import itertools
import json
import time

from absl import app, flags

FLAGS = flags.FLAGS  # defined only when run as a program: other lab modules define a `size` flag too


def former_optimizer(config, params, spec):
  """The optimizer as it was before the per-modality partitions (a11bf7e): Adam over every trainable
  parameter every step, frozen stages set to zero, CLN's pose networks at their own rate."""
  import jax
  import optax
  from flexloc_jax import models
  from flexloc_jax.train.state import learning_rate
  t = config.train
  tx = optax.adam(learning_rate(t), b1=0.9, b2=0.999, eps=1e-8)
  if t.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(t.grad_clip_norm), tx)
  labels = jax.tree.map(lambda trainable: "train" if trainable else "frozen", models.frozen_mask(params, spec))
  transforms = {"train": tx, "frozen": optax.set_to_zero()}
  if t.cln_lr_scale != 1.0:
    expand = models.pose_expand_mask(params)
    labels = jax.tree.map(lambda label, is_expand: "expand" if is_expand and label == "train" else label,
                          labels, expand)
    transforms["expand"] = optax.chain(tx, optax.scale(t.cln_lr_scale))
  return optax.multi_transform(transforms, labels)


def main(argv):
  del argv
  from flexloc_jax.runtime import sharding
  sharding.set_host_devices(-1, batch_sizes=(4,))
  import jax
  import jax.numpy as jnp
  import numpy as np
  import optax
  from flexloc_jax import config as config_lib
  from flexloc_jax import models
  from flexloc_jax.train import state as state_lib

  cfg = config_lib.get_config("condconv", FLAGS.size)
  cfg.train.batch_size = cfg.train.eval_batch_size = 4
  model = models.build_model(cfg)
  spec = model.spec
  abstract = models.abstract_variables(model, cfg)["params"]
  mesh = sharding.make_mesh(cfg)
  repl = sharding.replicated(mesh)
  params = jax.device_put(jax.tree.map(lambda s: np.full(s.shape, 0.01, s.dtype), abstract), repl)
  grads = jax.device_put(jax.tree.map(lambda s: np.ones(s.shape, s.dtype), abstract), repl)
  txs = {"former": former_optimizer(cfg, params, spec), "ours": state_lib.make_optimizer(cfg, params, spec)}

  def former(params, opt_state, grads, kept, ok):
    del kept  # every parameter steps
    updates, new_opt = txs["former"].update(grads, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    keep_old = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
    return keep_old(new_params, params), keep_old(new_opt, opt_state)

  def ours(params, opt_state, grads, kept, ok):
    return txs["ours"].apply(grads, opt_state, params, kept=kept, ok=ok)

  fns = {"former": former, "ours": ours}
  states, steps = {}, {}
  for name, f in fns.items():
    opt_state = jax.jit(txs[name].init, out_shardings=repl)(params)
    states[name] = (jax.tree.map(jnp.copy, params), opt_state)
    steps[name] = jax.jit(f, donate_argnums=(0, 1), out_shardings=repl)
  ok = jax.device_put(jnp.bool_(True), repl)
  m = len(spec.modalities)
  subsets = [s for r in range(1, m + 1) for s in itertools.combinations(range(m), r)]
  times = {name: {} for name in fns}
  for subset in subsets:
    kept = jax.device_put(jnp.asarray([i in subset for i in range(m)]), repl)
    ts = {name: [] for name in fns}
    for rep in range(FLAGS.reps + 1):
      for name in fns:  # in turn, so that a load change hits both
        t0 = time.perf_counter()
        states[name] = steps[name](*states[name], grads, kept, ok)
        jax.block_until_ready(states[name])
        if rep:
          ts[name].append(time.perf_counter() - t0)
    label = "+".join(spec.modalities[i] for i in subset)
    for name in fns:
      times[name][label] = float(np.median(ts[name]))
  expected = {name: float(np.mean(list(t.values()))) for name, t in times.items()}
  every = "+".join(spec.modalities)
  print(json.dumps({
      "size": FLAGS.size, "params": int(sum(x.size for x in jax.tree.leaves(params))),
      "devices": jax.device_count(), "reps": FLAGS.reps,
      "expected_ms": {k: 1e3 * v for k, v in expected.items()},
      "former_over_ours_expected": expected["former"] / expected["ours"],
      "all_modalities_ms": {k: 1e3 * times[k][every] for k in fns},
      "per_subset_ms": {k: {s: round(1e3 * v, 1) for s, v in t.items()} for k, t in times.items()},
  }))


if __name__ == "__main__":
  flags.DEFINE_enum("size", "paper", ["tiny", "cpu", "paper"], "Config size.")
  flags.DEFINE_integer("reps", 3, "Timed calls of each optimizer per subset (median), after one warm-up.")
  app.run(main)
