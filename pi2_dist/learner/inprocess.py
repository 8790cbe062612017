"""The single-process runner: an optimizer on a task with rollouts executed in this process.

Used by tests, by ``pi2 run`` and as the benchmark's raw baseline (no messaging).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pi2_dist.optim.optimizer import CurveRow
from pi2_dist.core.task import Task
from pi2_dist.sim.execute import run_batch


def step(task: Task, opt, *, threads: int = 1) -> CurveRow:
    """One ask → rollouts → tell cycle. A θ that is not finite afterwards stops the run
    (:class:`~pi2_dist.learner.distributed.PoisonedUpdate`) before anything uses it."""
    b = opt.ask()
    res = run_batch(task, b, threads=threads)
    row = opt.tell(b.update, res.q, res.phi, res.status, res.metrics)
    if not np.all(np.isfinite(opt.theta)):
        from pi2_dist.learner.distributed import PoisonedUpdate

        raise PoisonedUpdate(f"update {b.update} made θ non-finite: the run stops")
    return row


def run_inprocess(task: Task, opt, *, threads: int = 1,
                  on_row: Callable[[CurveRow], None] | None = None) -> list[CurveRow]:
    """Run ``opt`` to completion on ``task``; returns the learning curve (θ_0 … θ_U)."""
    while not opt.done:
        row = step(task, opt, threads=threads)
        if on_row is not None:
            on_row(row)
    return opt.curve


def final_metrics(opt) -> dict[str, float]:
    return dict(opt.curve[-1].metrics) if opt.curve else {}


def curve_costs(curve: list[CurveRow]) -> np.ndarray:
    return np.array([r.cost for r in curve])
