#!/usr/bin/env python3
"""bin/train, SIGKILLed inside the checkpoint save of one step (the library has no such hook: this wraps the save
from outside). Same arguments as bin/train; what to kill is in the environment:

  FLEXLOC_TEST_KILL_IN_SAVE=STEP:PHASE python tests/reliability/train_kill_in_save.py --config=... --workdir=DIR

PHASE 'write': right after `orbax.checkpoint.CheckpointManager.save` returns for STEP (orbax's files still in
flight, its temporary directory not yet renamed); 'manifest': when `flexloc_jax.runtime.checkpointing.write_manifest`
is called for STEP's directory (orbax's files complete, the manifest not yet written). The first save of STEP
is the latest/ one (the trainer writes best/ after it).

The kill fires once per workdir: a marker file `<workdir>/.fault-kill-in-save-STEP-PHASE` records it, so the
very same command run again resumes instead of dying again.
"""
import os
import runpy
import signal
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BIN_TRAIN = os.path.join(ROOT, "bin", "train")
ENV = "FLEXLOC_TEST_KILL_IN_SAVE"
PHASES = ("write", "manifest")


def _workdir(argv) -> str:
  for i, arg in enumerate(argv):
    if arg.startswith("--workdir="):
      return arg.split("=", 1)[1]
    if arg == "--workdir" and i + 1 < len(argv):
      return argv[i + 1]
  raise SystemExit(f"{sys.argv[0]}: give --workdir (the kill marker is kept there)")


def main() -> None:
  spec = os.environ.get(ENV, "")
  try:
    step_text, phase = spec.split(":")
    kill_step = int(step_text)
  except ValueError:
    raise SystemExit(f"{ENV}={spec!r}: expected STEP:PHASE, PHASE one of {PHASES}") from None
  if phase not in PHASES:
    raise SystemExit(f"{ENV}={spec!r}: PHASE must be one of {PHASES}")
  marker = os.path.join(os.path.abspath(_workdir(sys.argv[1:])), f".fault-kill-in-save-{kill_step}-{phase}")

  def kill_once() -> None:
    if os.path.exists(marker):
      return
    with open(marker, "w") as fh:
      fh.write("fired\n")
      fh.flush()
      os.fsync(fh.fileno())
    os.kill(os.getpid(), signal.SIGKILL)

  # As bin/train does first (runtime/cli.py run): malloc tuning before the XLA runtime starts any thread. The
  # imports below start none (jax's backend is created later, after bin/train has set the host device count).
  from flexloc_jax.runtime import malloc
  malloc.tune()
  if phase == "write":
    import orbax.checkpoint as ocp
    real_save = ocp.CheckpointManager.save

    def save(self, step, *args, **kwargs):
      out = real_save(self, step, *args, **kwargs)
      if int(step) == kill_step:
        kill_once()
      return out

    ocp.CheckpointManager.save = save
  else:
    from flexloc_jax.runtime import checkpointing
    real_write_manifest = checkpointing.write_manifest

    def write_manifest(step_dir):
      if os.path.basename(os.path.normpath(step_dir)) == str(kill_step):
        kill_once()
      return real_write_manifest(step_dir)

    checkpointing.write_manifest = write_manifest

  sys.argv = [BIN_TRAIN] + sys.argv[1:]
  runpy.run_path(BIN_TRAIN, run_name="__main__")


if __name__ == "__main__":
  main()
