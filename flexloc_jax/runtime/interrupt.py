"""SIGTERM / SIGINT for training: the first signal stops at the next safe point, the second one at once.

  with interrupt.StopOnSignal() as stop:
    ... setup ...                 # a signal here raises Interrupted right away (nothing to save yet)
    with stop.deferred():         # the training loop: a signal only sets `stop.requested`
      for step in ...:
        ...
        if stop.requested:        # checked after every step: save a checkpoint, then raise stop.interrupted()
          ...

The second signal restores the default action (SIG_DFL) before re-raising the signal at the process, so the
process ends immediately even while blocked in native code, without any Python cleanup: orbax's temporary
directory and the missing manifest keep a half-written checkpoint from being used (checkpointing.py).
`Interrupted` is a KeyboardInterrupt: cleanup handlers (`except BaseException`, `finally`) run, `except
Exception` does not swallow it; runtime/cli.py turns it into one line and exit status 0.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Interrupted(KeyboardInterrupt):
  """Training stopped on request (SIGTERM/SIGINT); the message says what was saved. Exit status 0."""


class StopOnSignal:
  """Installs handlers for SIGTERM and SIGINT while active (main thread only; elsewhere a no-op)."""

  def __init__(self):
    self.requested = None          # Name of the first signal received, or None.
    # What a signal outside `deferred` means (the caller updates it as it goes on).
    self.message = "before the training loop started; nothing new to save (rerun the same command to continue)"
    self._deferred = 0
    self._previous = {}

  def __enter__(self) -> "StopOnSignal":
    if threading.current_thread() is threading.main_thread():
      for sig in SIGNALS:
        self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def __exit__(self, *exc) -> None:
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)
    self._previous = {}

  def _handle(self, signum, frame) -> None:
    name = signal.Signals(signum).name
    if self.requested is not None:  # Second signal: exit at once with the default action of this signal.
      print(f"interrupted: second signal ({name}); exiting at once without saving", file=sys.stderr, flush=True)
      for sig in SIGNALS:
        signal.signal(sig, signal.SIG_DFL)
      os.kill(os.getpid(), signum)
      return
    self.requested = name
    # Any later signal, even one arriving while a native call blocks this thread, must end the process: the
    # default action (terminate) is restored for it right now instead of when Python next runs a handler.
    for sig in SIGNALS:
      signal.signal(sig, signal.SIG_DFL)
    if self._deferred:
      print(f"interrupted: {name} received; saving a checkpoint after this step (a second signal exits at once)",
            file=sys.stderr, flush=True)
      return
    raise Interrupted(f"{name} received {self.message}")

  @contextlib.contextmanager
  def deferred(self):
    """Within this block a first signal only sets `requested`; a signal already pending raises at exit."""
    self._deferred += 1
    try:
      yield self
    finally:
      self._deferred -= 1

  def interrupted(self, message: str) -> Interrupted:
    return Interrupted(f"{self.requested} received: {message}")
