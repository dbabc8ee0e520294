"""Saving a matplotlib figure the way every report and tool of the project does: laid out, written whole or
not at all, and closed."""
from __future__ import annotations

import os

DPI = 110  # every PNG of the reports and tools


def save_figure(fig, path: str, tight: bool = True) -> str:
  """Writes `fig` to `path` (PNG, `DPI`) through a temporary sibling and a rename, so that a crash or a full
  disk leaves the old file or none, never part of one; closes the figure either way. Returns `path`."""
  from matplotlib import pyplot as plt
  path = os.fspath(path)
  parent = os.path.dirname(os.path.abspath(path))
  tmp = os.path.join(parent, f".{os.path.basename(path)}.tmp-{os.getpid()}")
  try:
    os.makedirs(parent, exist_ok=True)
    if tight:
      fig.tight_layout()
    fig.savefig(tmp, dpi=DPI, format="png")
    os.replace(tmp, path)
  finally:
    plt.close(fig)
    if os.path.exists(tmp):
      os.remove(tmp)
  return path
