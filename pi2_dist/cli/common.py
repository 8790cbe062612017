"""Helpers shared by CLI commands: one-line errors, task lookup."""

from __future__ import annotations

import sys
from typing import NoReturn

from pi2_dist.core import registry
from pi2_dist.core.task import Task


def fail(msg: str, code: int = 2) -> NoReturn:
    """Print one clear line and exit non-zero (no traceback)."""
    print(f"pi2: error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def task_or_fail(name: str) -> Task:
    try:
        return registry.make(name)
    except registry.UnknownTaskError as e:
        fail(str(e))
