"""Task registry: tasks register by name (with tags); duplicates are rejected.

Tasks come from the ``pi2_dist.tasks`` entry points of the installed distributions (this package's
own are in ``pyproject.toml``; a user's package adds its own). An entry point names either

- a module, whose import registers its tasks with :func:`register` (``my_tasks = "my_package.tasks"``),
- or a :class:`~pi2_dist.core.task.Task` subclass, registered under the entry point's name and built
  without arguments (``my-task = "my_package.tasks:MyTask"``).

The entry points are loaded once, on the first look-up (:func:`load` does it early, for a
command line that wants a broken one reported before anything starts). A broken entry point, or one
that registers a name already taken, raises :class:`TaskLoadError`, one line naming the entry
point, its distribution and the cause; every later look-up raises the same error.
"""

from __future__ import annotations

import re
import types
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata

from .task import Task

#: the entry-point group tasks register through
GROUP = "pi2_dist.tasks"


class UnknownTaskError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; we want a plain line
        return str(self.args[0])


class TaskLoadError(RuntimeError):
    """A ``pi2_dist.tasks`` entry point that cannot be loaded (its message is one line)."""


@dataclass(frozen=True)
class Entry:
    name: str
    factory: Callable[[], Task]
    description: str
    tags: tuple[str, ...]
    #: where the task was registered: the module of its factory
    source: str = ""


_REGISTRY: dict[str, Entry] = {}
_loaded = False
_error: TaskLoadError | None = None


def register(name: str, factory: Callable[[], Task], *, description: str = "", tags: tuple[str, ...] = ()) -> None:
    if name in _REGISTRY:
        prev = _REGISTRY[name].source
        raise ValueError(f"task {name!r} is already registered" + (f" (by {prev})" if prev else ""))
    _REGISTRY[name] = Entry(name, factory, description, tuple(tags), getattr(factory, "__module__", None) or "")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _origin(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    where = f" of {dist.name} {dist.version}" if dist is not None else ""
    return f"{GROUP} entry point '{ep.name} = {ep.value}'{where}"


def load_entry_point(ep: metadata.EntryPoint) -> None:
    """Load one entry point of :data:`GROUP` (see the module docstring); raises :class:`TaskLoadError`."""
    try:
        obj = ep.load()
    except Exception as e:  # noqa: BLE001 - any failure of a user's module is reported as one line
        raise TaskLoadError(f"{_origin(ep)}: cannot be loaded: {type(e).__name__}: {_one_line(e)}") from e
    if isinstance(obj, types.ModuleType):
        return  # importing the module registered its tasks
    if not (isinstance(obj, type) and issubclass(obj, Task)):
        raise TaskLoadError(f"{_origin(ep)}: names an object of type {type(obj).__name__}, not a module or a "
                            "Task subclass")
    if obj.name and obj.name != ep.name:
        raise TaskLoadError(f"{_origin(ep)}: the entry point's name is the task's; {obj.__name__}.name is {obj.name!r}")
    try:
        register(ep.name, obj, description=obj.description, tags=obj.tags)
    except ValueError as e:
        raise TaskLoadError(f"{_origin(ep)}: {e}") from None


def entry_points() -> list[metadata.EntryPoint]:
    """The :data:`GROUP` entry points of the distributions on ``sys.path`` (each distribution once)."""
    return list(metadata.entry_points(group=GROUP))


def load() -> None:
    """Load every task entry point, once; raises :class:`TaskLoadError` (now and on every later call)
    if one of them is broken."""
    global _loaded, _error
    if not _loaded:
        _loaded = True
        try:
            for ep in entry_points():
                load_entry_point(ep)
        except TaskLoadError as e:
            _error = e
    if _error is not None:
        raise TaskLoadError(str(_error))


def _natural(name: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def entries() -> list[Entry]:
    """Registered tasks in natural order (viapoint-2 before viapoint-10)."""
    load()
    return [_REGISTRY[k] for k in sorted(_REGISTRY, key=_natural)]


def names() -> list[str]:
    return [e.name for e in entries()]


def make(name: str) -> Task:
    """Build the task registered under ``name``; unknown names fail with the list of known ones."""
    load()
    if name not in _REGISTRY:
        known = ", ".join(names())
        if not known:
            known = f"none (no {GROUP} entry points: is pi2-dist installed, e.g. with `make install`?)"
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {known}")
    task = _REGISTRY[name].factory()
    return task
