"""Orbax checkpoints for training runs: the latest few, plus the best by validation distance.

Layout of a workdir:
  checkpoints/<step>/{model,opt,data,meta}   latest `keep` checkpoints (resume from the newest)
  best/<step>/{model,opt,data,meta}        the single best checkpoint by validation mean distance
Items are separate, so evaluation restores the model alone, never the optimizer:
  model  {'params', 'batch_stats'}
  opt    {'step', 'opt_state'}
  data   JSON: the training iterator's position (flexloc_jax.data.pipeline.BatchIterator.get_state)
  meta   JSON: step, config (as a dict), validation metrics

Integrity (a process killed at any moment, a disk that flips bytes, loses a file or fills up):
  - orbax writes each checkpoint into `<step>.orbax-checkpoint-tmp-*` and renames it when complete;
  - after the write, process 0 adds `<step>/MANIFEST.json`: size and sha256 of every file of the step, written
    atomically last. A step without a manifest is incomplete and never counts as the latest or the best;
  - older steps are deleted by this module, not by orbax, and only after the new step is sealed: whatever
    `keep` is (1 included), a kill at any moment leaves the last sealed step on disk. A deleted step is first
    renamed to a hidden `.deleted-*` name (atomic: readers see the whole step or none), then removed;
  - opening a workdir for training (`Checkpoints`) removes leftover temporary and `.deleted-*` directories and
    moves manifest-less steps to `<workdir>/quarantine/`; restoring verifies the manifest first, and a step that
    fails (missing file, wrong size, flipped bytes) is moved to `quarantine/` with a message naming the file,
    and the previous intact step is restored instead (also said on stderr). Nothing is deleted that might
    hold work: quarantined steps stay on disk;
  - a save that fails (a full disk) removes its partial files and raises one CheckpointWriteError line; the
    last sealed step stays the latest.
  `restore_model` (evaluation) verifies the same way but never moves anything.

Concurrent use of one workdir:
  - one trainer at a time: `lock_workdir` takes an exclusive flock on `<workdir>/.lock` (the trainer holds it
    for the whole run; the kernel drops it when the process dies) and a second trainer gets one line naming
    the holder's pid;
  - readers (bin/evaluate during training) hold a shared flock on `<workdir>/.read.lock` while they pick,
    verify and restore a step, and the trainer moves or deletes steps only under the exclusive lock of that
    file: a reader never sees its step vanish. Deleting old steps does not wait for readers (it is retried
    at the next save), so training never blocks on an evaluation. A reader whose step vanishes anyway (a
    writer that ignores the lock, a user's rm) retries with the then newest step and never reports it as a
    config mismatch.

Devices: arrays are saved as global arrays, whatever mesh or process count holds them (with several
processes every process calls `save`, orbax writes each shard once and the JSON items from process 0), and
are restored straight into the shardings of the restore targets: a leaf of a target that is a jax.Array or
a ShapeDtypeStruct with `.sharding` is read into that sharding; any other leaf (eval_shape output, numpy)
onto this process's first device. So a run trained on 4 devices can be evaluated on 1 and resumed on 2.
"""
from __future__ import annotations

import collections
import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import time
import uuid
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from flexloc_jax.runtime.fileio import FileLock, fsync_dir

ITEMS = ("model", "opt", "data", "meta")
MANIFEST = "MANIFEST.json"
QUARANTINE = "quarantine"
LOCK = ".lock"            # the trainer's exclusive lock (lock_workdir)
READ_LOCK = ".read.lock"  # shared by readers, exclusive around moving or deleting a step
_STEP_RE = re.compile(r"^\d+$")
_TMP_RE = re.compile(r"^\d+\.orbax-checkpoint-tmp")
_DELETED_RE = re.compile(r"^\.deleted-\d+-")
_READ_ATTEMPTS = 5        # a reader's retries when the step it reads vanishes


class CheckpointError(ValueError):
  """A checkpoint that cannot be used (corrupt, incomplete, or not matching the config); one line."""


class CheckpointWriteError(OSError):
  """A checkpoint save that failed (a full disk, an I/O error); one line, the partial files removed."""


class WorkdirBusy(OSError):
  """Another process holds the workdir's training lock; one line naming it."""


def lock_workdir(workdir: str) -> FileLock:
  """Takes the exclusive training lock of `workdir` (flock on `<workdir>/.lock`) and writes this process's pid
  and host into the lock file; the caller holds the returned lock until it is done (the kernel drops it when
  the process dies, so a killed trainer never leaves the workdir locked). Raises WorkdirBusy naming the
  holder when another process holds it."""
  path = os.path.join(os.path.abspath(workdir), LOCK)
  lock = FileLock(path)
  try:
    held = lock.acquire(blocking=False)
  except OSError as e:
    raise OSError(f"workdir {workdir}: cannot open its lock file {path} ({e.strerror or e})") from None
  if not held:
    raise WorkdirBusy(f"workdir {workdir}: in use by another training process ({_lock_holder(path)}, lock "
                      f"{path}); wait for it to finish, stop it, or use another --workdir")
  os.ftruncate(lock.fd, 0)
  os.pwrite(lock.fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
  return lock


def _lock_holder(path: str) -> str:
  """'pid N on HOST' as the holder wrote it (re-read briefly: it writes right after taking the lock)."""
  for _ in range(20):
    try:
      with open(path) as fh:
        text = fh.read().strip()
    except OSError:
      text = ""
    if text.startswith("pid "):
      return text
    time.sleep(0.05)
  return "pid unknown"


def _say(msg: str) -> None:
  """A line on stderr from process 0 (what happened to a checkpoint)."""
  if jax.process_index() == 0:
    print(msg, file=sys.stderr, flush=True)


def _sha256(path: str) -> str:
  with open(path, "rb") as fh:
    return hashlib.file_digest(fh, "sha256").hexdigest()


def _step_files(step_dir: str) -> list:
  """Relative paths of every regular file under `step_dir` except the manifest, sorted."""
  out = []
  for dirpath, _, names in os.walk(step_dir):
    for name in names:
      rel = os.path.relpath(os.path.join(dirpath, name), step_dir)
      if rel != MANIFEST:
        out.append(rel)
  return sorted(out)


def write_manifest(step_dir: str) -> None:
  """Writes `<step_dir>/MANIFEST.json` (size + sha256 of every file) atomically: temp file, fsync, rename."""
  files = {rel: {"size": os.path.getsize(os.path.join(step_dir, rel)), "sha256": _sha256(os.path.join(step_dir, rel))}
           for rel in _step_files(step_dir)}
  tmp = os.path.join(step_dir, f".{MANIFEST}.tmp-{os.getpid()}")
  with open(tmp, "w") as fh:
    json.dump({"files": files}, fh, indent=1)
    fh.flush()
    os.fsync(fh.fileno())
  os.replace(tmp, os.path.join(step_dir, MANIFEST))
  fsync_dir(step_dir)


def has_manifest(step_dir: str) -> bool:
  return os.path.isfile(os.path.join(step_dir, MANIFEST))


def verify(step_dir: str) -> Optional[str]:
  """None when every file of the manifest is present with its size and sha256, else the first problem."""
  path = os.path.join(step_dir, MANIFEST)
  try:
    with open(path) as fh:
      files = json.load(fh)["files"]
    items = sorted(files.items())
  except FileNotFoundError:
    return f"no {MANIFEST} (the process died while writing this checkpoint)"
  except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
    return f"unreadable {MANIFEST} ({type(e).__name__}: {e})"
  for rel, want in items:
    full = os.path.join(step_dir, rel)
    try:
      size = os.path.getsize(full)
    except OSError:
      return f"missing file {rel}"
    if size != want.get("size"):
      return f"file {rel} has {size} bytes, expected {want.get('size')} (truncated or replaced)"
    if _sha256(full) != want.get("sha256"):
      return f"file {rel} does not match its sha256 (corrupt bytes)"
  return None


def _steps_on_disk(directory: str) -> list:
  """Step numbers of the step directories in `directory` (complete or not), newest first."""
  try:
    names = os.listdir(directory)
  except FileNotFoundError:
    return []
  return sorted((int(n) for n in names if _STEP_RE.match(n) and os.path.isdir(os.path.join(directory, n))),
                reverse=True)


def intact_steps(directory: str) -> list:
  """Steps of `directory` that have a manifest (complete writes), newest first; not hashed here."""
  return [s for s in _steps_on_disk(directory) if has_manifest(os.path.join(directory, str(s)))]


def quarantine(workdir: str, directory: str, step: int, why: str) -> str:
  """Moves `<directory>/<step>` to `<workdir>/quarantine/<kind>-<step>-<why>-<time>`; returns the new path."""
  dest_root = os.path.join(workdir, QUARANTINE)
  os.makedirs(dest_root, exist_ok=True)
  kind = os.path.basename(os.path.normpath(directory))
  dest = os.path.join(dest_root, f"{kind}-{step}-{why}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
  os.rename(os.path.join(directory, str(step)), dest)
  fsync_dir(directory)
  return dest


def restore_targets(tree: Any) -> Any:
  """ShapeDtypeStructs with the shardings to restore `tree`'s leaves into (see the module docstring)."""
  default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

  def target(x):
    s = getattr(x, "sharding", None)
    if not isinstance(s, jax.sharding.Sharding):
      s = default
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype, sharding=s)

  return jax.tree.map(target, tree)


def _manager(directory: str, create: bool = True) -> ocp.CheckpointManager:
  # max_to_keep None: orbax never deletes a step (it would delete the previous one before the new one is sealed
  # by its manifest); Checkpoints._collect does, after the seal.
  return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(max_to_keep=None, create=create),
                               item_names=ITEMS)


def _delete_step(directory: str, step: int) -> None:
  """Removes `<directory>/<step>`: renamed to a hidden name first (atomic, so a reader listing the directory
  sees the whole step or none of it; a kill during the removal leaves only the hidden name, which the next
  Checkpoints open removes)."""
  hidden = os.path.join(directory, f".deleted-{step}-{os.getpid()}-{uuid.uuid4().hex[:8]}")
  os.rename(os.path.join(directory, str(step)), hidden)
  fsync_dir(directory)
  shutil.rmtree(hidden, ignore_errors=True)


def _remove_partial(path: str, tries: int = 25) -> None:
  """Removes a failed save's directory. Writes of the failed save still in flight in tensorstore may complete
  once the removal frees space and recreate files in it, so the removal is repeated until it stays gone."""
  for _ in range(tries):
    shutil.rmtree(path, ignore_errors=True)
    time.sleep(0.2)
    if not os.path.lexists(path):
      return


def _is_disk_full(e: BaseException) -> bool:
  """Whether `e` (or what caused it) is ENOSPC; orbax reports tensorstore's as a ValueError's text."""
  seen = set()
  while e is not None and id(e) not in seen:
    seen.add(id(e))
    if getattr(e, "errno", None) in (errno.ENOSPC, errno.EDQUOT):
      return True
    if "No space left on device" in str(e) or "os_error_code='28'" in str(e):
      return True
    e = e.__cause__ or e.__context__
  return False


def _short(e: BaseException) -> str:
  """The first line of `e`, without tensorstore's JSON spec (hundreds of characters)."""
  return _first_line(e).split(" [tensorstore_spec=")[0][:300]


class Checkpoints:
  """The latest-k and best-1 checkpoint managers of one workdir (the trainer's view: it repairs the workdir,
  and deletes steps beyond the `keep` newest sealed ones after each save).

  Opening removes partial writes and quarantines incomplete steps (module docstring). The trainer holds the
  workdir's lock (lock_workdir) around it; this class moves and deletes steps under the readers' lock.
  """

  def __init__(self, workdir: str, keep: int = 2):
    self.workdir = os.path.abspath(workdir)
    self.keep = int(keep)
    self.dirs = {"latest": os.path.join(self.workdir, "checkpoints"), "best": os.path.join(self.workdir, "best")}
    self._failed = False
    self._read_lock = os.path.join(self.workdir, READ_LOCK)
    if jax.process_index() == 0:
      os.makedirs(self.workdir, exist_ok=True)
      with self._exclusive():
        for directory in self.dirs.values():
          self._repair(directory)
    _barrier("checkpoints repaired")
    self.latest = _manager(self.dirs["latest"])
    self.best = _manager(self.dirs["best"])

  @contextlib.contextmanager
  def _exclusive(self):
    """The readers' lock, exclusive (waits for readers to finish their restore): held to move or delete steps."""
    with FileLock(self._read_lock):
      yield

  def _repair(self, directory: str) -> None:
    """Removes orbax temporary and `.deleted-*` directories and quarantines manifest-less steps (process 0)."""
    try:
      names = sorted(os.listdir(directory))
    except FileNotFoundError:
      return
    for name in names:
      if _TMP_RE.match(name):
        shutil.rmtree(os.path.join(directory, name), ignore_errors=True)
        _say(f"checkpoint: removed {directory}/{name}, a partial write of a killed process")
      elif _DELETED_RE.match(name):
        shutil.rmtree(os.path.join(directory, name), ignore_errors=True)  # a deletion the process did not finish
    for step in _steps_on_disk(directory):
      if not has_manifest(os.path.join(directory, str(step))):
        dest = quarantine(self.workdir, directory, step, "incomplete")
        _say(f"checkpoint: {directory}/{step} has no {MANIFEST} (the process died while writing it); "
             f"never used, moved to {dest}")

  def _mngr(self, which: str) -> ocp.CheckpointManager:
    if which not in self.dirs:
      raise ValueError(f"which: expected 'latest' or 'best', got {which!r}")
    return self.latest if which == "latest" else self.best

  @staticmethod
  def _args(model, opt, data, meta):
    return ocp.args.Composite(model=ocp.args.StandardSave(model), opt=ocp.args.StandardSave(opt),
                              data=ocp.args.JsonSave(data), meta=ocp.args.JsonSave(meta))

  def _save_one(self, which: str, step: int, model, opt, data, meta) -> None:
    mngr, directory = self._mngr(which), self.dirs[which]
    # A step of the same number or newer is from a part of the run being replayed after a fallback to an
    # older checkpoint; set it aside so orbax neither refuses the step nor keeps the stale one as newest.
    stale = [s for s in _steps_on_disk(directory) if s >= step]
    if stale and jax.process_index() == 0:
      with self._exclusive():
        for s in stale:
          dest = quarantine(self.workdir, directory, s, "superseded")
          _say(f"checkpoint: {directory}/{s} is being rewritten by the resumed run; the old one moved to {dest}")
    if stale:
      _barrier(f"superseded {which} {step}")
      mngr.reload()
    try:
      mngr.save(step, args=self._args(model, opt, data, meta), force=True)  # orbax writes in the background
      mngr.wait_until_finished()
      if jax.process_index() == 0:
        write_manifest(os.path.join(directory, str(step)))
    except Exception as e:  # noqa: BLE001  (orbax raises ValueError/RuntimeError for tensorstore's I/O errors)
      raise self._save_failed(which, step, e) from None
    _barrier(f"manifest {which} {step}")

  def _save_failed(self, which: str, step: int, e: BaseException) -> CheckpointWriteError:
    """Removes what the failed save of `step` wrote (its temporary directory, or the step without a manifest:
    this process knows it is partial) and returns the one-line error."""
    self._failed = True
    directory = self.dirs[which]
    if jax.process_index() == 0:
      try:
        names = os.listdir(directory)
      except OSError:
        names = []
      for name in names:  # (a step sealed before the failure, in the manifest's own fsync, is kept)
        if name.startswith(f"{step}.orbax-checkpoint-tmp") or (
            name == str(step) and not has_manifest(os.path.join(directory, name))):
          _remove_partial(os.path.join(directory, name))
    kept = intact_steps(self.dirs["latest"])
    kept = f"the last sealed checkpoint (step {kept[0]}) is kept" if kept else "no checkpoint was sealed yet"
    where = f"{os.path.basename(directory)}/{step}"
    if _is_disk_full(e):
      err = CheckpointWriteError(f"workdir {self.workdir}: no space left on device while writing checkpoint "
                                 f"{where}; its partial files were removed and {kept}; free space, then rerun "
                                 "the same command to resume")
      err.errno = errno.ENOSPC
    else:
      err = CheckpointWriteError(f"workdir {self.workdir}: writing checkpoint {where} failed ({_short(e)}); its "
                                 f"partial files were removed and {kept}; rerun the same command to resume")
    return err

  def _collect(self) -> None:
    """Deletes the sealed steps beyond the newest `keep` of latest/ and the newest one of best/. Called after a
    save has sealed its steps, so the last sealed step survives a kill at any moment whatever `keep` is. Only
    when no reader holds the readers' lock (not waiting: what is left is deleted after a later save)."""
    deleted = []
    if jax.process_index() == 0:
      victims = [(which, s) for which, keep in (("latest", self.keep), ("best", 1))
                 for s in intact_steps(self.dirs[which])[max(keep, 1):]]
      lock = FileLock(self._read_lock)
      if victims and lock.acquire(blocking=False):
        try:
          for which, s in victims:
            _delete_step(self.dirs[which], s)
            deleted.append(which)
        finally:
          lock.release()
    _barrier("collected")
    for which in ("latest", "best"):
      if which in deleted or jax.process_count() > 1:
        self._mngr(which).reload()

  def save(self, step: int, model, opt, data: dict, meta: dict, *, best: bool = False) -> None:
    """Saves the latest checkpoint at `step` (and the best one when `best`); blocks until written and sealed
    by its manifest, then deletes the steps beyond the kept ones. CheckpointWriteError (one line) when a
    write fails."""
    if jax.process_count() == 1:
      # One process holds every array whole: one bulk device-to-host copy. Orbax's own per-array, per-replica
      # transfer traces and dispatches a slice per leaf (~3 s per save of the tiny model, most of a short run).
      model, opt = jax.device_get((model, opt))
    self._save_one("latest", step, model, opt, data, meta)
    if best:
      self._save_one("best", step, model, opt, data, meta)
    self._collect()

  def wait(self) -> None:
    """Waits for background writes (none after `save` returns); after a failed save, a no-op (the failure was
    raised already)."""
    if self._failed:
      return
    self.latest.wait_until_finished()
    self.best.wait_until_finished()

  def latest_step(self) -> Optional[int]:
    """The newest step with a manifest (a complete write), or None."""
    steps = intact_steps(self.dirs["latest"])
    return steps[0] if steps else None

  def best_step(self) -> Optional[int]:
    steps = intact_steps(self.dirs["best"])
    return steps[0] if steps else None

  def restore(self, abstract_model, abstract_opt, *, which: str = "latest", step: Optional[int] = None):
    """Restores (model, opt, data, meta) of `which` ('latest' or 'best') at `step` (default: the newest
    intact step), the arrays into the shardings of the targets (restore_targets).

    Each candidate is verified against its manifest first; a corrupt one is quarantined, said on stderr,
    and the next older intact step is tried. A checkpoint that verifies but does not fit the config raises
    CheckpointError (no fallback: older steps would not fit either). When the restored latest step was the
    best (meta 'is_best') but the best copy is missing (killed between the two writes), it is rewritten.
    """
    mngr, directory = self._mngr(which), self.dirs[which]
    candidates = intact_steps(directory) if step is None else [step]
    if not candidates:
      raise FileNotFoundError(f"{directory}: no checkpoint")
    problems = []
    for s in candidates:
      step_dir = os.path.join(directory, str(s))
      problem = verify(step_dir)
      if problem is not None:
        problems.append(f"step {s}: {problem}")
        if jax.process_index() == 0:
          with self._exclusive():
            dest = quarantine(self.workdir, directory, s, "corrupt")
          older = [c for c in candidates if c < s]
          _say(f"checkpoint: {step_dir} is corrupt ({problem}); moved to {dest}; "
               + (f"falling back to step {older[0]}" if older else "no older checkpoint to fall back to"))
        continue
      _barrier(f"verified {which} {s}")
      mngr.reload()
      model, opt, data, meta = _restore_step(mngr, step_dir, s, abstract_model, abstract_opt)
      if (which == "latest" and isinstance(meta, dict) and meta.get("is_best")
          and self.best_step() != s):
        _say(f"checkpoint: step {s} was the best but its best/ copy was not written (interrupted); writing it")
        self._save_one("best", s, model, opt, data, meta)
        self._collect()
      return model, opt, data, meta
    _barrier(f"no intact {which}")
    mngr.reload()
    raise CheckpointError(f"{directory}: no intact checkpoint ({'; '.join(problems)}); the corrupt ones are in "
                          f"{os.path.join(self.workdir, QUARANTINE)}; move the workdir aside to start afresh")

  def close(self) -> None:
    self.latest.close()
    self.best.close()


def _barrier(name: str) -> None:
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices(name)


def _first_line(e: BaseException) -> str:
  text = str(e).strip().splitlines()
  return f"{type(e).__name__}: {text[0] if text else ''}"


def _restore_step(mngr, step_dir: str, step: int, abstract_model, abstract_opt=None):
  """(model, opt, data, meta) of one verified step (opt/data None when `abstract_opt` is None)."""
  check_shapes(os.path.join(step_dir, "model"), abstract_model)
  items = {"model": ocp.args.StandardRestore(restore_targets(abstract_model)), "meta": ocp.args.JsonRestore()}
  if abstract_opt is not None:
    items.update(opt=ocp.args.StandardRestore(restore_targets(abstract_opt)), data=ocp.args.JsonRestore())
  try:
    out = mngr.restore(step, args=ocp.args.Composite(**items))
  except Exception as e:  # Verified bytes that do not restore: the state layout differs from the config's.
    if not has_manifest(step_dir):
      raise _Vanished(step_dir) from None
    raise CheckpointError(f"{step_dir}: intact but does not restore into this config's state ({_first_line(e)}); "
                          "was the config (optimizer, clipping, model) changed since it was written?") from None
  return out["model"], out.get("opt"), out.get("data"), out["meta"]


def check_shapes(item_dir: str, abstract) -> None:
  """Raises ValueError naming the first leaf the checkpoint has and `abstract` lacks, or the first leaf of
  `abstract` whose saved shape (or presence) differs."""
  try:
    saved = ocp.StandardCheckpointer().metadata(item_dir)
  except Exception:  # noqa: BLE001  (orbax: FileNotFoundError, ValueError)
    if not has_manifest(os.path.dirname(item_dir)):
      raise _Vanished(os.path.dirname(item_dir)) from None
    raise
  saved = getattr(saved, "item_metadata", saved)
  saved = getattr(saved, "tree", saved)
  have = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(saved)[0]}
  want = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(abstract)[0]}
  extra = [name for name in have if name not in want]
  missing = [name for name in want if name not in have]
  shapes = [(name, tuple(have[name].shape), tuple(leaf.shape)) for name, leaf in want.items()
            if name in have and tuple(have[name].shape) != tuple(leaf.shape)]
  if (extra or missing or shapes) and not has_manifest(os.path.dirname(item_dir)):
    raise _Vanished(os.path.dirname(item_dir))  # orbax reads a deleted step's metadata as empty: not a mismatch
  if extra:
    raise ValueError(f"{item_dir}: the checkpoint has {extra[0]}, which the config's model lacks; it does not "
                     "match the config")
  if missing:
    raise ValueError(f"{item_dir}: checkpoint lacks {missing[0]}; it does not match the config")
  if shapes:
    name, got, expected = shapes[0]
    raise ValueError(f"{item_dir}: {name} has shape {got} in the checkpoint but {expected} in the config")


class _Vanished(CheckpointError):
  """The step being read lost its manifest (deleted or moved by another process): read_model reads the newest
  one again. Raised anywhere else, it is one line like any CheckpointError."""

  def __str__(self) -> str:
    return f"{self.args[0]}: vanished while being read (deleted or moved by another process)"


Restored = collections.namedtuple("Restored", "variables meta step kind")  # kind: 'best' or 'latest'


def read_model(workdir: str, abstract_model: Any, *, which: str = "best") -> Restored:
  """Restores only the model variables ({'params', 'batch_stats'}) and the metadata of a workdir: Restored
  (variables, meta, step, kind), kind the directory read ('best' or 'latest').

  Never reads the optimizer state and never moves or deletes anything (a training may still be writing the
  workdir); it creates the empty `<workdir>/.read.lock` where it may. It holds that lock shared while it picks,
  verifies and restores a step, so the trainer does not delete the step under it; a step that vanishes anyway
  is retried with the then newest step. `abstract_model` (e.g. `jax.eval_shape` of the init) fixes the
  structure (and, where its leaves carry one, the sharding to restore into: restore_targets); a checkpoint
  that does not match the config raises ValueError naming the leaf. `which='best'` falls back to the latest
  checkpoint when no best one exists. Steps without a manifest are skipped; a step that fails its manifest is
  skipped with a message on stderr and the next older one is used.
  """
  if which not in ("best", "latest"):
    raise ValueError(f"which: expected 'best' or 'latest', got {which!r}")
  root = os.path.abspath(workdir)
  lock = FileLock(os.path.join(root, READ_LOCK), shared=True)
  try:
    lock.acquire()
  except OSError:
    pass  # No lock file and no right to create one (a read-only workdir): no trainer deletes there either.
  try:
    vanished = []
    for _ in range(_READ_ATTEMPTS):
      try:
        return _read_newest(root, abstract_model, which)
      except _Vanished as e:
        vanished.append(e.args[0])
    raise CheckpointError(f"{root}: checkpoints vanished while being read ({', '.join(vanished)}); is another "
                          "process deleting them without the workdir's read lock?")
  finally:
    lock.release()


def _read_newest(root: str, abstract_model: Any, which: str) -> Restored:
  """One pass of read_model over the intact steps, newest first; _Vanished when the step read disappears."""
  kinds = ("best", "latest") if which == "best" else (which,)
  problems = []
  for kind in kinds:
    directory = os.path.join(root, "checkpoints" if kind == "latest" else "best")
    if not os.path.isdir(directory):
      continue
    for step in intact_steps(directory):
      step_dir = os.path.join(directory, str(step))
      problem = verify(step_dir)
      if problem is not None:
        if not has_manifest(step_dir):
          raise _Vanished(step_dir)
        problems.append(f"{step_dir}: {problem}")
        _say(f"checkpoint: {step_dir} is corrupt ({problem}); skipping it, trying the next older checkpoint")
        continue
      mngr = _manager(directory, create=False)
      try:
        model, _, _, meta = _restore_step(mngr, step_dir, step, abstract_model)
        return Restored(model, meta, step, kind)
      finally:
        mngr.close()
  if problems:
    raise CheckpointError(f"{root}: no intact checkpoint ({'; '.join(problems)})")
  raise FileNotFoundError(f"{root}: no checkpoint (expected {root}/best/<step> or {root}/checkpoints/<step> "
                          f"with a {MANIFEST})")


def restore_model(workdir: str, abstract_model: Any, *, which: str = "best") -> tuple[Any, dict, int]:
  """(variables, meta, step) of `read_model` (which see)."""
  variables, meta, step, _ = read_model(workdir, abstract_model, which=which)
  return variables, meta, step
