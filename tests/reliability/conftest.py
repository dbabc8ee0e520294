"""Fixtures of the fault-injection suite (defined in relhelp.py, which the tests import for helpers)."""
from relhelp import copy_of, reference, tiny_root  # noqa: F401  (pytest fixtures)
