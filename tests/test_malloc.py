"""flexloc_jax.malloc: a large block freed and allocated again (XLA's per-step scratch) is not faulted in anew."""
import os
import subprocess
import sys

import pytest

from flexloc_jax.runtime import malloc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Allocates, fills and frees a 256 MB block 8 times from a worker thread (as XLA's runtime threads do) and
# prints the minor page faults of the last 7 rounds.
_PROBE = r"""
import ctypes, resource, sys, threading
from flexloc_jax.runtime import malloc
tuned = malloc.tune()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
n = 256 << 20
out = {}
def work():
  for i in range(8):
    if i == 1:
      out["start"] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    libc.free(p)
  out["faults"] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - out["start"]
t = threading.Thread(target=work)
t.start(); t.join()
print(int(tuned), out["faults"])
"""


def _probe(**env):
  res = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=ROOT, **env))
  assert res.returncode == 0, res.stderr
  tuned, faults = map(int, res.stdout.split())
  return bool(tuned), faults


@pytest.mark.skipif(malloc.glibc() is None, reason="glibc malloc only")
def test_tuned_malloc_reuses_a_freed_large_block():
  tuned, faults = _probe(FLEXLOC_MALLOC="")
  plain_tuned, plain_faults = _probe(FLEXLOC_MALLOC="default")
  assert tuned and not plain_tuned
  pages = 7 * (256 << 20) // os.sysconf("SC_PAGE_SIZE")
  # Untuned glibc mmaps the block afresh every round: every page of it faults (minus huge pages, if any).
  assert plain_faults > 0.02 * pages, plain_faults
  assert faults < 0.1 * plain_faults and faults < 0.002 * pages, (faults, plain_faults)


def test_user_tunables_win(monkeypatch):
  monkeypatch.setattr(malloc, "_applied", None)
  monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
  assert malloc.tune() is False
