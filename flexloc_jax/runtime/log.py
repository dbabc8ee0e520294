"""Progress lines and metrics: one logger for every stage (process 0 only) and the JSONL metric writer."""
from __future__ import annotations

import json
import os
import sys
import time

import jax
import numpy as np

from flexloc_jax.runtime.fileio import path_error


def log(msg: str) -> None:
  """A progress line on stderr, from process 0 only."""
  if jax.process_count() == 1 or jax.process_index() == 0:
    print(msg, file=sys.stderr, flush=True)


def fmt_eta(seconds: float) -> str:
  """`1h05m` or `4m09s`."""
  seconds = max(0, int(seconds))
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class Eta:
  """The remaining time of a loop of `total` steps, from its mean step time since the end of the first step
  this process ran: that step includes XLA's compile (minutes at cpu size), and a window of the last few steps
  alone jumps with the machine's load. Time spent between steps on other work (validation, checkpoints) is
  passed to `pause` and left out of the step mean; the mean of the pauses given as `sample` (not the first
  validation, which compiles the eval step) is added once per such pause still to come (`pauses_left`)."""

  def __init__(self, total: int):
    self.total = total
    self.t0 = None
    self.step0 = 0
    self.paused = 0.0
    self.sampled, self.samples = 0.0, 0

  def first_step_done(self, step: int) -> None:
    """The clock (re)starts: `step` steps are done, the first of them with the compile."""
    self.t0, self.step0, self.paused = time.time(), step, 0.0

  def pause(self, seconds: float, sample: bool = True) -> None:
    self.paused += seconds
    if sample:
      self.sampled += seconds
      self.samples += 1

  def remaining(self, step: int, pauses_left: int = 0) -> float | None:
    """Seconds left after `step` steps; None until a step after the first one has finished."""
    if self.t0 is None or step <= self.step0:
      return None
    mean = (time.time() - self.t0 - self.paused) / (step - self.step0)
    other = self.sampled / self.samples * pauses_left if self.samples else 0.0
    return mean * (self.total - step) + other

  def text(self, step: int, pauses_left: int = 0) -> str:
    """`ETA 4m09s`, or `ETA --` while there is no step time to go by."""
    left = self.remaining(step, pauses_left)
    return "ETA --" if left is None else f"ETA {fmt_eta(left)}"


class MetricWriter:
  """JSONL metrics in the workdir (appended across resumes), plus TensorBoard when tensorboardX exists."""

  def __init__(self, workdir: str, active: bool = True):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.active = active  # False on processes other than 0: they write nothing.
    self.tb = None
    if not active:
      return
    try:
      from tensorboardX import SummaryWriter  # optional extra: pip install -e '.[tensorboard]'
      self.tb = SummaryWriter(os.path.join(workdir, "tb"))
    except ImportError:
      pass

  def write(self, step: int, kind: str, metrics: dict) -> None:
    if not self.active:
      return
    row = {"step": int(step), "kind": kind, "time": time.time(),
           **{k: (float(v) if np.ndim(v) == 0 else v) for k, v in metrics.items()}}
    try:
      with open(self.path, "a") as fh:
        fh.write(json.dumps(row) + "\n")
    except OSError as e:  # a full disk: one line naming the file
      raise path_error(e, self.path, "cannot append a metrics row") from None
    if self.tb is not None:
      for k, v in metrics.items():
        if np.ndim(v) == 0:
          self.tb.add_scalar(f"{kind}/{k}", float(v), step)

  def close(self) -> None:
    if self.tb is not None:
      self.tb.close()
