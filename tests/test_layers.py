"""nn/layers.py: Dropout's mask against a numpy Threefry-2x32 and its inverted-dropout semantics; BatchNorm's
batch statistics (one-pass and two-pass variance) against numpy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexloc_jax.nn.layers import BatchNorm, Dropout, dropout_keep

M32 = 0xFFFFFFFF


def _rotl(x, r):
  return ((x << np.uint64(r)) | (x >> np.uint64(32 - r))) & np.uint64(M32)


def threefry2x32_np(key, x0, x1):
  """Threefry-2x32 with 20 rounds (Salmon et al. 2011, Random123), on uint64 arrays holding 32-bit words."""
  k0, k1 = np.uint64(key[0]), np.uint64(key[1])
  ks = [k0, k1, k0 ^ k1 ^ np.uint64(0x1BD11BDA)]
  rot = [(13, 15, 26, 6), (17, 29, 16, 24)]
  x0 = (np.asarray(x0, np.uint64) + ks[0]) & np.uint64(M32)
  x1 = (np.asarray(x1, np.uint64) + ks[1]) & np.uint64(M32)
  for block in range(5):
    for r in rot[block % 2]:
      x0 = (x0 + x1) & np.uint64(M32)
      x1 = _rotl(x1, r) ^ x0
    x0 = (x0 + ks[(block + 1) % 3]) & np.uint64(M32)
    x1 = (x1 + ks[(block + 2) % 3] + np.uint64(block + 1)) & np.uint64(M32)
  return x0, x1


def test_numpy_threefry_reproduces_the_random123_answer():
  # Random123's known-answer vector for threefry2x32_20 (pi digits key and counter).
  y0, y1 = threefry2x32_np((0x13198A2E, 0x03707344), [0x243F6A88], [0x85A308D3])
  assert (int(y0[0]), int(y1[0])) == (0xC4923A9C, 0x483DF7A0)


@pytest.mark.parametrize("shape,rate", [((3, 5, 7), 0.3), ((2, 8), 0.1), ((9,), 0.5), ((4, 1, 6), 0.2)])
def test_dropout_mask_is_16_bit_lanes_of_threefry_over_the_row_major_counter(shape, rate):
  key = jax.random.key(42)
  kd = np.asarray(jax.random.key_data(key))
  lead, last = shape[:-1], shape[-1]
  words = (last + 3) // 4
  counter = np.arange(int(np.prod(lead, dtype=int)) * words, dtype=np.uint64)
  w1, w2 = threefry2x32_np(kd, counter, np.zeros_like(counter))
  lanes = np.stack([w1 & 0xFFFF, w1 >> np.uint64(16), w2 & 0xFFFF, w2 >> np.uint64(16)], -1)
  u16 = lanes.reshape(lead + (4 * words,))[..., :last]
  expected = u16 >= round(rate * 65536)
  np.testing.assert_array_equal(np.asarray(dropout_keep(key, rate, shape)), expected)


def test_dropout_is_inverted_dropout_on_the_dropout_stream():
  x = jnp.asarray(np.random.default_rng(0).normal(size=(64, 50, 64)), jnp.float32)
  layer = Dropout(0.1)
  y = layer.apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(1)})
  kept = np.asarray(y) != 0
  n = kept.size
  p_keep = 1 - round(0.1 * 65536) / 65536
  assert abs(kept.mean() - p_keep) < 4 * np.sqrt(p_keep * (1 - p_keep) / n)  # binomial, 4 sigma
  np.testing.assert_allclose(np.asarray(y)[kept], np.asarray(x)[kept] / p_keep, rtol=1e-6)
  ones = layer.apply({}, jnp.ones((200_000,)), deterministic=False, rngs={"dropout": jax.random.key(2)})
  assert abs(float(ones.mean()) - 1.0) < 4 * np.sqrt((1 - p_keep) / p_keep / 200_000)  # unbiased
  # Same key, same mask; another key, another mask; eval mode and rate 0 pass x through; rate 1 gives 0.
  again = layer.apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(1)})
  np.testing.assert_array_equal(np.asarray(again), np.asarray(y))
  other = layer.apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(3)})
  assert np.mean((np.asarray(other) != 0) != kept) > 0.1
  np.testing.assert_array_equal(np.asarray(layer.apply({}, x, deterministic=True)), np.asarray(x))
  np.testing.assert_array_equal(np.asarray(Dropout(0.0).apply({}, x, deterministic=False)), np.asarray(x))
  zeros = Dropout(1.0).apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(1)})
  assert not np.any(np.asarray(zeros))
  # The gradient passes through the kept elements, scaled, and not through the dropped ones.
  g = jax.grad(lambda x: jnp.sum(layer.apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(1)})))(x)
  np.testing.assert_allclose(np.asarray(g), np.where(kept, 1 / p_keep, 0.0), rtol=1e-6)


def test_lanes_of_one_hash_are_not_correlated():
  """The four elements that share a hash (consecutive on the last axis) are dropped independently."""
  keep = np.asarray(dropout_keep(jax.random.key(7), 0.5, (4000, 8))).astype(float)
  c = np.corrcoef(keep.T)
  off = c[~np.eye(8, dtype=bool)]
  assert np.max(np.abs(off)) < 4 / np.sqrt(4000)


def test_dropout_rejects_a_bad_rate_and_a_non_threefry_key():
  with pytest.raises(ValueError, match="rate"):
    Dropout(1.5).apply({}, jnp.ones(3), deterministic=False, rngs={"dropout": jax.random.key(0)})
  with pytest.raises(ValueError, match="threefry"):
    dropout_keep(jax.random.key(0, impl="rbg"), 0.1, (3,))
  with pytest.raises(ValueError, match="2\\^32"):
    dropout_keep(jax.random.key(0), 0.1, (1 << 16, 1 << 18))  # 2^32 hashes: the counter would wrap


def test_batchnorm_train_statistics_match_numpy():
  """Training-mode output and running-statistic update against numpy (float64, two-pass), with masked rows
  left out of the statistics (the layer's one-pass variance); activations with |mean| ~ 3 std."""
  rng = np.random.default_rng(0)
  x = (3.0 + rng.normal(size=(6, 5, 7, 4))).astype(np.float32)
  w = np.array([1, 1, 0, 1, 0, 1], np.float32)
  layer = BatchNorm()
  variables = layer.init(jax.random.key(0), jnp.asarray(x), train=False)
  y, upd = layer.apply(variables, jnp.asarray(x), train=True, sample_weight=jnp.asarray(w), mutable=["batch_stats"])
  rows = x[w > 0].astype(np.float64)
  mean = rows.mean(axis=(0, 1, 2))
  var = rows.var(axis=(0, 1, 2))
  np.testing.assert_allclose(np.asarray(y), (x - mean) / np.sqrt(var + 1e-5), rtol=1e-4, atol=1e-4)
  n = rows.size // 4
  np.testing.assert_allclose(np.asarray(upd["batch_stats"]["mean"]), 0.1 * mean, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(upd["batch_stats"]["var"]), 0.9 + 0.1 * var * n / (n - 1), rtol=1e-5)
