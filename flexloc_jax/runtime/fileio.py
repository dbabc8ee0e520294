"""Small file-system helpers shared by the data writers, the cache builder and checkpointing."""
from __future__ import annotations

import os


def fsync_dir(path: str) -> None:
  """fsyncs a directory so a rename inside it survives a crash (no-op where unsupported)."""
  try:
    fd = os.open(path, os.O_RDONLY)
  except OSError:
    return
  try:
    os.fsync(fd)
  except OSError:
    pass
  finally:
    os.close(fd)
