"""The tuned settings of the updaters, read from ``tuned.toml`` beside this module (package data).

A task without an entry for an updater falls back to its kinematic twin (``viapoint-d`` →
``viapoint-kin-d``), then to the file's ``[defaults]``. :func:`pi2_dist.optim.factory.make_optimizer`
applies them; the file says where the values come from.
"""

from __future__ import annotations

import functools
from importlib import resources

import tomllib

FILE = "tuned.toml"


@functools.cache
def table() -> dict[str, dict]:
    """``{"tasks": task → algo → settings, "defaults": algo → settings}`` as the file holds them."""
    text = resources.files(__package__).joinpath(FILE).read_text(encoding="utf-8")
    data = tomllib.loads(text)
    unknown = set(data) - {"tasks", "defaults"}
    if unknown:
        raise ValueError(f"{FILE}: unknown top-level tables {', '.join(sorted(unknown))} (known: tasks, defaults)")
    return {"tasks": data.get("tasks", {}), "defaults": data.get("defaults", {})}


def tuned_params(task: str, algo: str) -> dict:
    """Tuned settings of ``algo`` on ``task`` (falls back to the kinematic twin, then the defaults)."""
    tasks = table()["tasks"]
    for name in (task, task.replace("viapoint-", "viapoint-kin-", 1)):
        if algo in tasks.get(name, {}):
            return dict(tasks[name][algo])
    return dict(table()["defaults"].get(algo, {}))
