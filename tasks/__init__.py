"""Registered tasks. Importing this package registers every task with :mod:`pi2_dist.core.registry`."""

import importlib.util

from . import viapoint  # noqa: F401  (registers viapoint-kin-*)

for _mod in ("viapoint_mujoco", "quadruped_gap", "phantom_gains"):  # MuJoCo tasks (modules import mujoco lazily)
    if importlib.util.find_spec(f"{__name__}.{_mod}") is not None:
        importlib.import_module(f"{__name__}.{_mod}")
