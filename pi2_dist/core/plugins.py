"""Extra task modules named by the ``PI2_PLUGINS`` environment variable (comma-separated module
names, importable from ``sys.path``/``PYTHONPATH``); importing one registers its tasks.

Installed packages register their tasks through ``pi2_dist.tasks`` entry points
(:mod:`pi2_dist.core.registry`); ``PI2_PLUGINS`` is for modules that are not installed, such as the
tests' own tasks (a task whose simulation diverges). Loaded by the CLI and by every spawned worker
process (the variable is inherited), so a learner and its workers see the same tasks.
"""

from __future__ import annotations

import importlib
import os

ENV = "PI2_PLUGINS"
_loaded: set[str] = set()


def load_plugins(value: str | None = None) -> list[str]:
    """Import the modules listed in ``value`` (default: ``$PI2_PLUGINS``); returns their names."""
    names = [m.strip() for m in (os.environ.get(ENV, "") if value is None else value).split(",") if m.strip()]
    for name in names:
        if name not in _loaded:
            importlib.import_module(name)
            _loaded.add(name)
    return names
