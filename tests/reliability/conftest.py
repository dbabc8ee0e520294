"""Fixtures of the fault-injection suite (defined in relhelp.py, which the tests import for helpers).

pytest imports every conftest.py as the module `conftest`, so after this one is loaded `from conftest import
...` in tests/test_*.py may find this module: it re-exports the helpers of tests/conftest.py for them.
"""
import importlib.util as _util
import os as _os

from relhelp import copy_of, reference  # noqa: F401  (pytest fixtures)

_spec = _util.spec_from_file_location(
    "flexloc_tests_conftest", _os.path.join(_os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))), "conftest.py"))
_top = _util.module_from_spec(_spec)
_spec.loader.exec_module(_top)
T0_MS, STEP_MS = _top.T0_MS, _top.STEP_MS
write_raw_split, make_view_poses = _top.write_raw_split, _top.make_view_poses
