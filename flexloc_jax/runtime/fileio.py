"""Small file-system helpers shared by the data writers, the cache builder, checkpointing and the trainer:
fsync of a directory, atomic writes through a temporary sibling, and flock(2) locks."""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from typing import Optional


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


@contextlib.contextmanager
def replacing(path: str):
  """Yields a temporary sibling of `path` to write; when the block succeeds it is renamed onto `path` (and the
  directory fsynced), so a reader or a crash sees the old file or the new one, never a part. When the block
  fails the temporary file is removed and the old file kept; an OSError (a full disk) comes out as one line
  naming `path` (`path_error`)."""
  tmp = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)}.tmp-{os.getpid()}")
  try:
    yield tmp
    os.replace(tmp, path)
  except BaseException as e:
    try:
      os.remove(tmp)
    except OSError:
      pass
    if isinstance(e, OSError):
      raise path_error(e, path, "cannot be written") from None
    raise
  fsync_dir(os.path.dirname(path) or ".")


def write_text_atomic(path: str, text: str) -> None:
  """Writes `path` through a temporary sibling, fsync and rename (`replacing`)."""
  with replacing(path) as tmp, open(tmp, "w") as fh:
    fh.write(text)
    fh.flush()
    os.fsync(fh.fileno())


def path_error(e: OSError, path: str, what: str) -> OSError:
  """`e` as one line naming `path` ('PATH: WHAT (No space left on device)'), errno kept. A write's OSError
  names no file by itself."""
  out = OSError(f"{path}: {what} ({e.strerror or e})")
  out.errno = e.errno
  return out


class FileLock:
  """An flock(2) lock on `path`, exclusive or shared.

  The kernel drops the lock when its process ends, also on kill -9, so a lock file left on disk never blocks
  anyone and nothing has to clean it up. The descriptor is not inherited by child processes (Python's
  default), so a worker started by the holder does not keep the lock alive after the holder died. Two
  FileLocks of one process on one path are independent (each open() is its own open file description): they
  conflict like two processes' locks.
  """

  def __init__(self, path: str, *, shared: bool = False):
    self.path = path
    self.shared = shared
    self.fd: Optional[int] = None

  def _open(self) -> int:
    try:
      return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
      # A reader of a directory it may not write (read-only mount, another user's run): an existing lock file
      # can still be locked through a read-only descriptor.
      if self.shared and e.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
        return os.open(self.path, os.O_RDONLY)
      raise

  def acquire(self, blocking: bool = True) -> bool:
    """Takes the lock; False (not held) when `blocking` is False and another holder conflicts. OSError when
    the lock file cannot be opened."""
    if self.fd is not None:
      return True
    fd = self._open()
    mode = fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX
    try:
      fcntl.flock(fd, mode if blocking else mode | fcntl.LOCK_NB)
    except BlockingIOError:
      os.close(fd)
      return False
    except BaseException:
      os.close(fd)
      raise
    self.fd = fd
    return True

  def release(self) -> None:
    if self.fd is not None:
      fd, self.fd = self.fd, None
      os.close(fd)  # closing the only descriptor of the open file description drops the flock

  def __enter__(self) -> "FileLock":
    self.acquire()
    return self

  def __exit__(self, *exc) -> None:
    self.release()
