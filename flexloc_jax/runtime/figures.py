"""Saving a matplotlib figure the way every report and tool of the project does: laid out, written whole or
not at all, and closed."""
from __future__ import annotations

import os

from flexloc_jax.runtime.fileio import replacing

DPI = 110  # every PNG of the reports and tools


def save_figure(fig, path: str, tight: bool = True) -> str:
  """Writes `fig` to `path` (PNG, `DPI`) through a temporary sibling and a rename (`fileio.replacing`), so that
  a crash or a full disk leaves the old file or none, never part of one; closes the figure either way. Returns
  `path`."""
  from matplotlib import pyplot as plt
  path = os.fspath(path)
  try:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if tight:
      fig.tight_layout()
    with replacing(path) as tmp:
      fig.savefig(tmp, dpi=DPI, format="png")
  finally:
    plt.close(fig)
  return path
