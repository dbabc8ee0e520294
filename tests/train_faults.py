"""Numerical faults injected from the test side: the library has no test hooks, so these wrap the train step.

`poison_target(monkeypatch, step, fn)` replaces `flexloc_jax.train.steps.make_train_step` (through which
`jit_train_step`, and so every `train.setup.create`, builds its step) by one whose batch target is `fn(target)` at
train step `step` (`state.step == step`, a jnp.where inside the jitted step) and the real target at every other
step. The real step then sees the fault and its own guards act on it: a NaN target gives a NaN loss
(`finite` False), a target scaled far out of range gives a huge but finite gradient (`exploded` True).
"""
from __future__ import annotations

import jax.numpy as jnp

from flexloc_jax.train import steps


def nan(target):
  return jnp.full_like(target, jnp.nan)


def scaled(factor: float):
  def fn(target):
    return target * jnp.asarray(factor, target.dtype)
  return fn


def poison_target(monkeypatch, step: int, fn) -> None:
  real = steps.make_train_step

  def make_train_step(model, config, tx):
    inner = real(model, config, tx)

    def train_step(state, batch, rng):
      target = batch["target"]
      return inner(state, {**batch, "target": jnp.where(state.step == step, fn(target), target)}, rng)

    return train_step

  monkeypatch.setattr(steps, "make_train_step", make_train_step)
