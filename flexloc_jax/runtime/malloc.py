"""Keeps XLA's CPU scratch memory mapped between steps (glibc malloc tuning).

XLA's CPU runtime allocates each execution's temporary buffer (316 MB for the `cpu`-size condconv train step
at batch 32) with `posix_memalign` and frees it when the step ends. glibc serves a block that large with a
fresh `mmap` and returns it with `munmap`, so every step touches hundreds of MB of new pages: ~88k page faults
a step, each zeroing a page in the kernel. Measured 2026-12-17 on the 2-core development machine,
`bin/train --config=configs/condconv.py:cpu --config.pretrain.enabled=False --config.train.num_steps=200` with
bin/reproduce's single-threaded child flags, under `/usr/bin/time -v`: 17.7 M minor faults and 68 s of system
time in a 127 s run; with the settings below, 0.3 M faults and 4 s.

`tune()` sets, through `mallopt`, before the XLA runtime starts its threads:
- one malloc arena (`M_ARENA_MAX` 1): glibc's per-thread arenas `mmap` any block larger than their 64 MB
  heaps whatever the settings, so XLA's worker threads must allocate from the main (`brk`) heap;
- no `mmap` for large blocks (`M_MMAP_MAX` 0), so they come from that heap too;
- no trimming of the heap's free top (`M_TRIM_THRESHOLD` -1), so a freed step buffer is reused by the next
  step instead of being given back to the kernel and faulted in again.
The cost: the process keeps its peak heap until it exits (a training process does anyway), and tiny programs
on several threads contend for the one arena (docs/PERFORMANCE.md: batch-1 inference). Two arenas are not a
fix: XLA allocates the buffer on whichever pool thread runs the step, so reuse then depends on the arena that
thread happened to get (measured: half, all or none of the faults back, process to process; bin/bench_malloc).

bin/* call it at start (runtime/cli.py run). A program that imports the library can call `tune()` itself
before its first jax computation. It does nothing off glibc, when `FLEXLOC_MALLOC=default`, or when
`GLIBC_TUNABLES` already sets a `glibc.malloc` tunable (the user's own choice wins).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import importlib.metadata
import os
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_MAX = -4
M_ARENA_MAX = -8

_applied: bool | None = None


def glibc():
  """This process's C library when it is glibc (other C libraries' mallopt, if any, means something else)."""
  if not sys.platform.startswith("linux"):
    return None
  try:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.gnu_get_libc_version, libc.mallopt  # noqa: B018 (AttributeError off glibc)
    return libc
  except (OSError, AttributeError):
    return None


def accelerator_expected() -> bool:
  """Whether jax will run on an accelerator, judged before it starts (tune() must run first): JAX_PLATFORMS
  names a platform other than cpu, or it is unset and a jax GPU or TPU plugin is installed."""
  platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
  if platforms:
    return platforms.split(",")[0].strip() != "cpu"
  try:
    names = {(d.metadata["Name"] or "").lower().replace("_", "-") for d in importlib.metadata.distributions()}
  except Exception:  # a broken installation's metadata: assume the CPU, where the tuning is safe
    return False
  return any(n.startswith(("jax-cuda", "jax-rocm", "libtpu")) for n in names)


def tune() -> bool:
  """Applies the settings above once per process when jax will run on the CPU (the step buffers they keep
  mapped are host memory; an accelerator's are not); returns whether they are in force."""
  global _applied
  if _applied is not None:
    return _applied
  _applied = False
  libc = None
  if (os.environ.get("FLEXLOC_MALLOC", "") != "default" and "glibc.malloc" not in os.environ.get("GLIBC_TUNABLES", "")
      and not accelerator_expected()):
    libc = glibc()
  if libc is None:
    return False
  _applied = apply(libc)
  return _applied


def apply(libc, arenas: int = 1) -> bool:
  """Sets the settings above through glibc's `libc.mallopt`, with `arenas` arenas (tune() uses 1;
  bin/bench_malloc compares others); returns whether glibc took them all."""
  mallopt = libc.mallopt
  mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
  # mallopt returns 1 on success. A trim threshold of -1 (SIZE_MAX once glibc converts it) disables trimming.
  return all(mallopt(param, value) == 1 for param, value in
             ((M_ARENA_MAX, arenas), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, -1)))
