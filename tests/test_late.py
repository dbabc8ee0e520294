"""The late-fusion baseline: pose transforms and fusion vs numpy, its loss vs scipy, the model's wiring."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from flexloc_jax import config as config_lib
from flexloc_jax import models
from flexloc_jax.models import late


def _poses(rng, shape):
  rot = Rotation.random(int(np.prod(shape)), random_state=rng.integers(1 << 30)).as_matrix().reshape(shape + (3, 3))
  pos = rng.uniform(-250, 250, shape + (3,))
  return rot, pos


def _spd(rng, shape, dim, scale=30.0):
  a = rng.normal(size=shape + (dim, dim)) * scale
  return a @ np.swapaxes(a, -1, -2) + np.eye(dim)


def test_to_global_and_local_target_match_numpy():
  rng = np.random.default_rng(0)
  rot, pos = _poses(rng, (5, 3))
  mu = rng.normal(0, 100, (5, 3, 3))
  cov = _spd(rng, (5, 3), 3)
  got_m, got_c = late.to_global(jnp.asarray(mu, jnp.float32), jnp.asarray(cov, jnp.float32),
                                jnp.asarray(rot, jnp.float32), jnp.asarray(pos, jnp.float32))
  for b in range(5):
    for n in range(3):
      r, t = rot[b, n], pos[b, n]
      g = r.T @ mu[b, n] + t
      s = r.T @ cov[b, n] @ r
      np.testing.assert_allclose(np.asarray(got_m[b, n]), [g[0], g[2]], rtol=1e-5, atol=1e-3)
      np.testing.assert_allclose(np.asarray(got_c[b, n]), [[s[0, 0], s[0, 2]], [s[2, 0], s[2, 2]]], rtol=1e-4,
                                 atol=1e-2)
  target = rng.uniform(-200, 200, (5, 2))
  local = np.asarray(late.local_target(jnp.asarray(target, jnp.float32), jnp.asarray(rot, jnp.float32),
                                       jnp.asarray(pos, jnp.float32)))
  for b in range(5):
    p = np.array([target[b, 0], late.CAR_HEIGHT_CM, target[b, 1]])
    for n in range(3):
      np.testing.assert_allclose(local[b, n], rot[b, n] @ (p - pos[b, n]), rtol=1e-5, atol=1e-3)
  # Round trip: the local target mapped back is the ground-plane target.
  back, _ = late.to_global(jnp.asarray(local), jnp.asarray(cov, jnp.float32), jnp.asarray(rot, jnp.float32),
                           jnp.asarray(pos, jnp.float32))
  np.testing.assert_allclose(np.asarray(back), np.broadcast_to(target[:, None], (5, 3, 2)), atol=2e-3)


def test_fuse_static_is_the_product_of_the_available_gaussians():
  rng = np.random.default_rng(1)
  mean = rng.normal(0, 50, (4, 6, 2))
  cov = _spd(rng, (4, 6), 2)
  mask = rng.uniform(size=(4, 6)) > 0.4
  mask[0] = False            # No observer at all.
  mask[1] = [True] + [False] * 5  # Exactly one.
  got_m, got_c = late.fuse_static(jnp.asarray(mean, jnp.float32), jnp.asarray(cov, jnp.float32), jnp.asarray(mask))
  for b in range(4):
    ks = np.nonzero(mask[b])[0]
    if not len(ks):
      np.testing.assert_allclose(np.asarray(got_m[b]), 0.0)
      np.testing.assert_allclose(np.asarray(got_c[b]), late.NO_OBSERVATION_VAR_CM2 * np.eye(2))
      continue
    info = sum(np.linalg.inv(cov[b, k]) for k in ks)
    want_c = np.linalg.inv(info)
    want_m = want_c @ sum(np.linalg.inv(cov[b, k]) @ mean[b, k] for k in ks)
    np.testing.assert_allclose(np.asarray(got_c[b]), want_c, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(got_m[b]), want_m, rtol=1e-4, atol=1e-3)


def test_local_gaussian_head_and_nll():
  rng = np.random.default_rng(2)
  logits = jnp.asarray(rng.normal(size=(7, 6)), jnp.float32)
  mean, cov = late.local_gaussian_from_logits(jnp.asarray(rng.normal(size=(7, 3)) * 5, jnp.float32), logits,
                                              (400.0, 150.0, 400.0))
  assert np.all(np.abs(np.asarray(mean)) < np.array([400.0, 150.0, 400.0]))
  c = np.asarray(cov)
  np.testing.assert_allclose(c, np.swapaxes(c, -1, -2), atol=1e-5)
  assert np.all(np.linalg.eigvalsh(c) >= 1.0 - 1e-4)  # L L^T + I
  target = rng.normal(0, 3, (7, 3))
  got = np.asarray(late.gaussian_nll_3d(mean, cov, jnp.asarray(target, jnp.float32)))
  want = [-multivariate_normal(np.asarray(mean[i], np.float64), c[i].astype(np.float64)).logpdf(target[i])
          for i in range(7)]
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


@pytest.fixture(scope="module")
def tiny_late():
  """The late-fusion model with the SmallCNN camera/depth backbone (these tests are about the fusion, the
  local heads and the loss; the SmallCNN compiles in a fraction of the tiny ResNet-18's time)."""
  cfg = config_lib.get_config("late", "tiny")
  cfg.model.image_backbone = "cnn"
  model = models.build_model(cfg)
  return cfg, model, models.init_variables(model, jax.random.key(0), cfg)


def _batch(cfg, rng, b=2):
  inputs, pose, mask = models.dummy_inputs(cfg, b)
  inputs = {k: jnp.asarray(rng.uniform(0, 255, v.shape).astype(np.uint8)) if k in ("camera", "depth")
            else jnp.asarray(rng.normal(size=v.shape), jnp.float32) for k, v in inputs.items()}
  rot, pos = _poses(rng, (b, cfg.data.num_nodes))
  batch = {"target": jnp.asarray(rng.uniform(-150, 150, (b, 2)), jnp.float32),
           "node_rot": jnp.asarray(rot, jnp.float32), "node_pos": jnp.asarray(pos, jnp.float32)}
  return inputs, pose, mask, batch


def test_late_model_shares_backbone_layout_and_ignores_pose(tiny_late):
  cfg, model, variables = tiny_late
  spec = models.ModelSpec.from_config(cfg)
  assert isinstance(model, late.LateFusion) and spec.name == "late" and spec.conditioning == "none"
  early_cfg = config_lib.get_config("none", "tiny")
  early_cfg.model.image_backbone = cfg.model.image_backbone
  early_model = models.build_model(early_cfg)
  early = jax.eval_shape(lambda: models.init_variables(early_model, jax.random.key(0), early_cfg))
  for m in cfg.data.modalities:  # Same backbone + adapter trees: pretrained / ImageNet weights load as is.
    for part in ("backbone", "adapter"):
      assert jax.tree.map(lambda a: a.shape, variables["params"][f"{m}_{part}"]) == \
          jax.tree.map(lambda a: a.shape, early["params"][f"{m}_{part}"])
  assert models.count_params(variables["params"], models.is_conditioning) == 0
  rng = np.random.default_rng(3)
  inputs, pose, mask, _ = _batch(cfg, rng)
  apply = jax.jit(lambda v, x, p, k: model.apply(v, x, p, k, train=False))
  out = apply(variables, inputs, pose, mask)
  out2 = apply(variables, inputs, pose + 1.0, mask)
  assert out["local_mean"].shape == (2, 3, 4, 3) and out["local_cov"].shape == (2, 3, 4, 3, 3)
  np.testing.assert_array_equal(np.asarray(out["local_mean"]), np.asarray(out2["local_mean"]))


def test_late_loss_matches_numpy_and_masked_inputs_do_not_leak(tiny_late):
  cfg, model, variables = tiny_late
  rng = np.random.default_rng(4)
  inputs, pose, mask, batch = _batch(cfg, rng)
  mask = mask.at[0, 1, 2].set(False).at[1, :, 0].set(False)
  weight = jnp.array([True, True])
  poisoned = dict(inputs, audio=inputs["audio"].at[0, 1].set(jnp.nan))  # Only in a masked slot.
  apply = jax.jit(lambda v, x, p, k: model.apply(v, x, p, k, train=False))
  out = apply(variables, poisoned, pose, mask)
  loss, terms = model.loss(out, batch, mask, weight, 0.05)
  mu, cov = np.asarray(out["local_mean"], np.float64), np.asarray(out["local_cov"], np.float64)
  rot, pos, target = (np.asarray(batch[k], np.float64) for k in ("node_rot", "node_pos", "target"))
  nll, mse = [], []
  for b in range(2):
    p = np.array([target[b, 0], late.CAR_HEIGHT_CM, target[b, 1]])
    for n in range(3):
      t = rot[b, n] @ (p - pos[b, n])
      for m in range(4):
        if mask[b, n, m]:
          nll.append(-multivariate_normal(mu[b, n, m], cov[b, n, m]).logpdf(t))
          mse.append(np.mean((mu[b, n, m] - t) ** 2))
  want = np.mean(np.array(nll) + 0.05 * np.array(mse))
  assert np.isfinite(float(loss))
  np.testing.assert_allclose(float(loss), want, rtol=1e-4)
  np.testing.assert_allclose(float(terms["nll"]), np.mean(nll), rtol=1e-4)
  mean, cov2 = model.global_gaussian(out, batch, mask)
  assert mean.shape == (2, 2) and cov2.shape == (2, 2, 2) and np.all(np.isfinite(np.asarray(cov2)))

  def loss_fn(params):
    o = model.apply({**variables, "params": params}, poisoned, pose, mask, train=False)
    return model.loss(o, batch, mask, weight, 0.05)[0]

  grads = jax.jit(jax.grad(loss_fn))(variables["params"])
  assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
