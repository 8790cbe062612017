"""Optimizers by name, for the learners (in-process and distributed).

An optimizer is any object with ``ask() -> Batch``, ``tell(update, q, phi, status, metrics)``,
``done``, ``curve``, ``state()`` and ``load_state(state)``; the learners know nothing else about it.
"""

from __future__ import annotations

from collections.abc import Callable

from pi2_dist.core.task import Task


def _pi2(task: Task, **kw):
    from pi2_dist.optim.optimizer import PI2

    return PI2.for_task(task, **kw)


ALGOS: dict[str, Callable[..., object]] = {"pi2": _pi2}


def _updater(name: str) -> Callable[..., object]:
    """Factory of an updater from :mod:`pi2_dist.optim`. The on-policy / population methods
    (cma-es, reinforce, enac) run without rollout reuse: ``n_reuse`` is forced to 0 for them. The
    swept learning rates of :mod:`pi2_dist.optim.tuned` are the defaults (``kw`` overrides them)."""

    def make(task: Task, **kw):
        from pi2_dist import optim as algos
        from pi2_dist.optim.tuned import tuned_params

        if name in algos.NO_REUSE:
            kw["n_reuse"] = 0
        for k, v in tuned_params(task.name, name).items():
            kw.setdefault(k, v)
        return algos.ALGOS[name].for_task(task, **kw)

    return make


for _name in ("pi2-cma", "pibb", "cma-es", "reinforce", "enac"):
    ALGOS[_name] = _updater(_name)


def algo_names() -> list[str]:
    return sorted(ALGOS)


def make_optimizer(algo: str, task: Task, **kw):
    """Build optimizer ``algo`` for ``task``; ``kw`` are its settings (n_updates, n_rollouts, n_reuse,
    seed, noise_mode, annealing, ...)."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; known: {', '.join(algo_names())}")
    return ALGOS[algo](task, **kw)
