"""Task registry: tasks register by name (with tags); duplicates are rejected.

The task modules live in the top-level ``tasks`` package and register on import.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass

from .task import Task


class UnknownTaskError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; we want a plain line
        return str(self.args[0])


@dataclass(frozen=True)
class Entry:
    name: str
    factory: Callable[[], Task]
    description: str
    tags: tuple[str, ...]


_REGISTRY: dict[str, Entry] = {}
_loaded = False


def register(name: str, factory: Callable[[], Task], *, description: str = "", tags: tuple[str, ...] = ()) -> None:
    if name in _REGISTRY:
        raise ValueError(f"task {name!r} is already registered")
    _REGISTRY[name] = Entry(name, factory, description, tuple(tags))


def _load() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        importlib.import_module("tasks")


def _natural(name: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def entries() -> list[Entry]:
    """Registered tasks in natural order (viapoint-2 before viapoint-10)."""
    _load()
    return [_REGISTRY[k] for k in sorted(_REGISTRY, key=_natural)]


def names() -> list[str]:
    return [e.name for e in entries()]


def make(name: str) -> Task:
    """Build the task registered under ``name``; unknown names fail with the list of known ones."""
    _load()
    if name not in _REGISTRY:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    task = _REGISTRY[name].factory()
    return task
