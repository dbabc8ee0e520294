"""Shared entry-point wrapper for bin/*: absl app, required flags, one-line errors for user mistakes.

A user's mistake (bad config value, missing or corrupt file, bad shape) raises ValueError / OSError
somewhere below; the binaries print `error: <message>` on one line and exit 1 instead of a traceback.
Set FLEXLOC_DEBUG=1 to see the traceback. A requested stop (SIGTERM/SIGINT, runtime/interrupt.py) prints
`interrupted: <what was saved>` and exits 0.
"""
from __future__ import annotations

import logging
import os
import sys

from absl import app, flags

from flexloc_jax.runtime import interrupt, malloc

USER_ERRORS = (ValueError, OSError, FloatingPointError)  # OSError covers missing files, permissions, full disk
HELP_FLAGS = ("--help", "-help", "-h", "-?", "--helpshort", "-helpshort", "--helpfull", "-helpfull", "--helpxml")


def quiet_xla_log() -> None:
  """XLA's C++ log (tsl logging, read from TF_CPP_MIN_LOG_LEVEL when it first logs) at FATAL only, in our
  binaries' processes, unless FLEXLOC_DEBUG or the user's own TF_CPP_MIN_LOG_LEVEL is set. Its ERROR-level
  'Very slow compile?' alarm (xla/service/slow_operation_alarm.cc) fires whenever one compile runs long, as a
  cpu-size model's does on a loaded machine; bin/train prints its own 'compiling the train step ...' line and
  the compile's time instead. XLA's real failures reach Python as exceptions, reported as usual. Library
  users' processes are left as they are."""
  if not os.environ.get("FLEXLOC_DEBUG"):
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def _guard(main):
  def wrapped(argv):
    # Orbax logs every checkpoint operation (INFO/WARNING), and a failed write as a traceback per background
    # thread (ERROR); our own progress goes to stderr directly, and runtime/checkpointing.py turns every orbax
    # failure into the one line below, so absl's log is silenced unless FLEXLOC_DEBUG is set.
    from absl import logging as absl_logging
    if not os.environ.get("FLEXLOC_DEBUG"):
      absl_logging.set_verbosity(absl_logging.FATAL)
      sys.unraisablehook = _without_closed_loop(sys.unraisablehook)
    try:
      return main(argv)
    except interrupt.Interrupted as e:  # SIGTERM/SIGINT: a clean, requested stop (what was saved is said).
      print(f"interrupted: {' '.join(str(e).split())}", file=sys.stderr, flush=True)
      sys.exit(0)
    except USER_ERRORS as e:
      if os.environ.get("FLEXLOC_DEBUG"):
        raise
      msg = " ".join(str(e).split()) or type(e).__name__
      print(f"error: {msg}", file=sys.stderr)
      sys.exit(1)
  return wrapped


def _without_closed_loop(previous):
  """`previous` (sys.unraisablehook), but silent on RuntimeError('Event loop is closed'): after a failed orbax
  write (a full disk) tensorstore completes the writes still in flight into the event loop orbax already
  closed, and reports each callback's error as unraisable; the failure itself is the one `error:` line."""
  def hook(unraisable):
    if isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed":
      return
    previous(unraisable)
  return hook


def _parse_flags(argv):
  """absl's parser, but a bad flag or config override (unknown key, wrong type) is one line, exit 2, and a
  help flag exits 0 after its text (absl exits 1, as if asking for help were an error)."""
  try:
    return flags.FLAGS(argv)
  except SystemExit as e:
    if e.code == 1 and any(a.split("=")[0] in HELP_FLAGS for a in argv[1:]):
      sys.exit(0)
    raise
  except Exception as e:  # config_flags raises KeyError/AttributeError/TypeError for bad overrides.
    if os.environ.get("FLEXLOC_DEBUG"):
      raise
    inner = e
    while isinstance(inner, (KeyError, AttributeError)) and inner.args:  # unwrap KeyError's repr quoting
      inner = inner.args[0]
    text = str(inner)
    if "Traceback" in text:  # config_flags embeds the config file's traceback: keep its last line.
      text = text.split("Traceback")[0] + text.strip().splitlines()[-1]
    msg = " ".join(text.split())
    if len(msg) > 1 and msg[0] == msg[-1] and msg[0] in "\"'":  # a quoted message (a KeyError's repr): unquote
      msg = msg[1:-1]
    msg = msg or type(e).__name__
    if isinstance(e, (KeyError, AttributeError)):
      msg = (f"unknown config key {msg.replace(chr(39), '')} (config files lock their keys; "
             f"bin/train --config=FILE --print_config lists every key)")
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


def run(main, required=()):
  """absl `app.run(main)` with `required` flags marked and user errors reported on one line."""
  malloc.tune()  # before the XLA runtime starts its threads: step buffers stay mapped (runtime/malloc.py)
  quiet_xla_log()  # before jax is imported (bin/* import it inside main)
  for name in required:
    flags.mark_flag_as_required(name)
  # jax logs an INFO line for every accelerator plugin it does not find; not news for a CPU user.
  logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
  app.run(_guard(main), flags_parser=_parse_flags)
