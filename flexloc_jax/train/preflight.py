"""Checks before any compute, each failing with one line: the workdir can be written, its filesystem can hold
the checkpoints the run will keep, and the data root exists (or will be simulated)."""
from __future__ import annotations

import os

import jax
import numpy as np

from flexloc_jax import models
from flexloc_jax.data import SPLITS


def check_workdir(workdir: str) -> None:
  """Fails before any compute when the workdir cannot be written (read-only, full disk)."""
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise NotADirectoryError(f"workdir {workdir}: exists and is not a directory")
  try:
    os.makedirs(workdir, exist_ok=True)
  except OSError as e:
    raise OSError(f"workdir {workdir}: cannot be created ({e.strerror or e})") from None
  probe = os.path.join(workdir, f".write-probe-{jax.process_index()}-{os.getpid()}")
  try:
    with open(probe, "wb") as fh:
      fh.write(b"\0" * (1 << 20))  # 1 MiB: a full disk fails here, not at the first checkpoint.
      fh.flush()
      os.fsync(fh.fileno())
  except OSError as e:
    raise OSError(f"workdir {workdir}: not writable ({e.strerror or e})") from None
  finally:
    try:
      os.remove(probe)
    except OSError:
      pass


def checkpoint_bytes(config) -> int:
  """Bytes of one checkpoint's arrays, uncompressed: model variables plus Adam's two moments of the params
  (shapes only: jax.eval_shape, no compile, no data)."""
  nbytes = lambda tree: int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))
  abstract = models.abstract_variables(models.build_model(config), config)
  return nbytes(abstract) + 2 * nbytes(abstract["params"])


def check_free_space(workdir: str, config, keep: int) -> None:
  """Fails before training when the workdir's filesystem cannot hold the checkpoints this run will keep:
  `keep` latest + 1 best + 1 being written, each about `checkpoint_bytes(config)` (a full disk)."""
  one = checkpoint_bytes(config)
  need = (keep + 2) * one + (1 << 20)
  st = os.statvfs(workdir)
  free = st.f_bavail * st.f_frsize
  if free < need:
    mib = lambda n: f"{n / (1 << 20):.1f} MiB"
    raise OSError(f"workdir {workdir}: only {mib(free)} free, but checkpoints need about {mib(need)} "
                  f"({keep} latest + 1 best + 1 being written, {mib(one)} each); free space or use another --workdir")


def check_data_root(config) -> None:
  """A missing data root with simulation off: said before the workdir is created (resolve_data_root would
  say the same later)."""
  d = config.data
  if not d.simulate_if_missing:
    root = os.path.abspath(d.root)
    missing = [s for s in SPLITS if not os.path.isdir(os.path.join(root, s))]
    if missing:
      raise FileNotFoundError(f"config.data.root: {root} " + (
          f"lacks split directories {missing} (expected train/ val/ test/)" if os.path.isdir(root) else
          "does not exist and data.simulate_if_missing is False"))
