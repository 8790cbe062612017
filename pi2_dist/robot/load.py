"""``--robot sim`` or ``--robot MODULE:CLASS``: find and build a driver."""

from __future__ import annotations

import importlib

from .driver import RobotDriver


class DriverError(ValueError):
    """A ``--robot`` value that does not name a usable driver (one line for the user)."""


def load_driver(spec: str) -> RobotDriver:
    """Build the driver named by ``spec``: ``sim`` (:class:`~pi2_dist.robot.sim.SimRobot`) or
    ``MODULE:CLASS`` (imported from ``sys.path``, constructed without arguments)."""
    if spec == "sim":
        from .sim import SimRobot

        return SimRobot()
    mod_name, sep, cls_name = spec.partition(":")
    if not sep or not mod_name or not cls_name:
        raise DriverError(f"--robot must be 'sim' or MODULE:CLASS, got {spec!r}")
    try:
        mod = importlib.import_module(mod_name)
    except Exception as e:
        raise DriverError(f"--robot {spec}: cannot import {mod_name}: {type(e).__name__}: {e}") from None
    cls = getattr(mod, cls_name, None)
    if not isinstance(cls, type) or not issubclass(cls, RobotDriver):
        raise DriverError(f"--robot {spec}: {cls_name} is not a RobotDriver subclass in {mod_name}")
    try:
        return cls()
    except Exception as e:
        raise DriverError(f"--robot {spec}: {cls_name}() raised {type(e).__name__}: {e}") from None
