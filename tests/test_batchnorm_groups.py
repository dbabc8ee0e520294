"""Per-node BatchNorm statistics (`BatchNorm(groups=N)`) against a loop that runs each node's rows through the
layer in turn, as the reference runs each node's images through its ResNet separately."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexloc_jax.nn.layers import BatchNorm


def _per_node_loop(x, w, variables, nodes):
  """Node k's rows are rows k, k + N, ...: each through an ungrouped layer in turn, the running statistics of
  one pass feeding the next."""
  layer = BatchNorm()
  stats = variables["batch_stats"]
  out = np.zeros(x.shape, np.float32)
  for k in range(nodes):
    y, upd = layer.apply({"params": variables["params"], "batch_stats": stats}, x[k::nodes], train=True,
                         sample_weight=w[k::nodes], mutable=["batch_stats"])
    out[k::nodes] = np.asarray(y)
    stats = upd["batch_stats"]
  return out, stats


@pytest.mark.parametrize("shape", [(12, 5, 7, 4), (9, 6)])
def test_grouped_batchnorm_equals_a_per_node_loop(shape):
  nodes = 3
  rng = np.random.default_rng(0)
  # Nodes see different data (another mean and scale each), so pooled statistics would differ from per-node.
  x = (rng.normal(size=shape) * (1 + np.arange(shape[0]) % nodes).reshape((-1,) + (1,) * (len(shape) - 1))
       + 3.0 * (np.arange(shape[0]) % nodes).reshape((-1,) + (1,) * (len(shape) - 1))).astype(np.float32)
  w = np.ones(shape[0], np.float32)
  w[[1, 5]] = 0                                        # masked rows of nodes 1 and 2 stay out of the statistics
  grouped = BatchNorm(groups=nodes)
  variables = grouped.init(jax.random.key(0), jnp.asarray(x), train=False)
  variables = {"params": {"scale": jnp.linspace(0.5, 1.5, shape[-1]), "bias": jnp.linspace(-1, 1, shape[-1])},
               "batch_stats": {"mean": jnp.full(shape[-1], 0.3), "var": jnp.full(shape[-1], 2.0)}}
  y, upd = grouped.apply(variables, jnp.asarray(x), train=True, sample_weight=jnp.asarray(w),
                         mutable=["batch_stats"])
  ref_y, ref_stats = _per_node_loop(x, w, variables, nodes)
  np.testing.assert_allclose(np.asarray(y), ref_y, rtol=1e-5, atol=1e-5)
  for k in ("mean", "var"):
    np.testing.assert_allclose(np.asarray(upd["batch_stats"][k]), np.asarray(ref_stats[k]), rtol=1e-5, atol=1e-6)
  pooled, _ = BatchNorm().apply(variables, jnp.asarray(x), train=True, sample_weight=jnp.asarray(w),
                                mutable=["batch_stats"])
  assert not np.allclose(np.asarray(pooled), ref_y, atol=1e-2)   # the grouping matters on this data


def test_a_node_without_rows_leaves_the_running_statistics_and_stays_finite():
  x = np.random.default_rng(1).normal(size=(6, 4)).astype(np.float32)
  w = np.array([1, 0, 1, 1, 0, 1], np.float32)           # node 1 (rows 1, 4) has no rows at all
  layer = BatchNorm(groups=3)
  variables = layer.init(jax.random.key(0), jnp.asarray(x), train=False)
  y, upd = layer.apply(variables, jnp.asarray(x), train=True, sample_weight=jnp.asarray(w), mutable=["batch_stats"])
  ref_y, ref_stats = _per_node_loop(x, w, variables, 3)
  assert np.all(np.isfinite(np.asarray(y)))
  np.testing.assert_allclose(np.asarray(y)[w > 0], ref_y[w > 0], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(upd["batch_stats"]["var"]), np.asarray(ref_stats["var"]), rtol=1e-5)
  with pytest.raises(ValueError, match="groups=3"):
    layer.apply(variables, jnp.asarray(x[:5]), train=True, mutable=["batch_stats"])
