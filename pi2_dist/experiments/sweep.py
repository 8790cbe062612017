"""``pi2 sweep``: a grid over the learning rate (and step rule) of one updater on one task.

Every grid point runs the same seeds; a point's score is, in order: more seeds that reach the
threshold *and stay* below it to the end, fewer rollouts until they stay (median, never = ∞), lower
mean log final cost (a setting whose big steps pass the via-point by luck and then oscillate does
not win). The
winner is the method's best setting (written to ``sweep.json``; copy it into
``pi2_dist/optim/tuned.toml``, read by :mod:`pi2_dist.optim.tuned`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pi2_dist.core import registry
from pi2_dist.experiments.compare import (THRESHOLD_METRIC, Executor, RunSpec, inprocess_executor, reach_stats,
                                          run_concurrent, service_executor)


@dataclass(frozen=True)
class SweepConfig:
    task: str
    algo: str
    alphas: tuple[float, ...]
    steps: tuple[str, ...]
    seeds: tuple[int, ...]
    updates: int
    out: Path
    rollouts: int = 10
    noise: str = "rollout"
    annealing: str = "linear"
    local_workers: int = 0  # 0: in-process; W > 0: through the service with W local workers
    connect: tuple[str, ...] = ()  # through the service on a fleet that is already up
    concurrent: int = 1  # runs at once (the service only)
    threads: int = 1


def score(point: dict) -> tuple:
    """Sort key: lower is better."""
    med = point["median_rollouts"]
    return (-point["reached"], math.inf if med is None else med, point["mean_log10_final_cost"])


def _point(step: str, alpha: float, runs: list[dict]) -> dict:
    stay = reach_stats([r["rollouts_to_stay"] for r in runs])
    first = reach_stats([r["rollouts_to_threshold"] for r in runs])
    cost = np.array([r["final_cost"] for r in runs])
    return {"step": step, "alpha": float(alpha), "reached": stay["reached"], "of": len(runs),
            "median_rollouts": stay["median"], "first_hit_median": first["median"],
            "first_hit_reached": first["reached"],
            "mean_log10_final_cost": float(np.mean(np.log10(np.where(np.isfinite(cost) & (cost > 0), cost, 1e300)))),
            "mean_final_via_error": float(np.nanmean([r["final_via_error"] for r in runs]))}


def run_sweep(cfg: SweepConfig, *, executor: Executor | None = None,
              log: Callable[[str], None] | None = None) -> dict:
    if executor is None:
        ex = service_executor(cfg)
        if ex is not None:
            with ex:
                return run_sweep(cfg, executor=ex, log=log)
        executor = inprocess_executor
    registry.make(cfg.task)
    if len(set(cfg.alphas)) != len(cfg.alphas) or len(set(cfg.steps)) != len(cfg.steps):
        raise ValueError("the grid's learning rates and step rules must each be given once")
    service = cfg.local_workers > 0 or bool(cfg.connect)
    grid = [(step, alpha) for step in cfg.steps for alpha in cfg.alphas]
    specs = [RunSpec(cfg.task, cfg.algo, s,
                     # a learner writes a run directory; in-process runs keep nothing
                     cfg.out / "runs" / f"{g:02d}-{step}-alpha{alpha:g}" / f"seed{s}" if service else None,
                     dict(n_updates=cfg.updates, n_rollouts=cfg.rollouts, n_reuse=0, noise_mode=cfg.noise,
                          annealing=cfg.annealing, alpha=float(alpha), step=step))
             for g, (step, alpha) in enumerate(grid) for s in cfg.seeds]
    n = len(cfg.seeds)
    position = {id(sp): i for i, sp in enumerate(specs)}
    finished: dict[int, dict] = {}
    by_point: dict[int, dict] = {}

    def on_done(sp: RunSpec, r: dict) -> None:  # a grid point is summarized when its last seed ends
        i = position[id(sp)]
        finished[i] = r
        g = i // n
        if all(k in finished for k in range(g * n, (g + 1) * n)):
            by_point[g] = _point(*grid[g], [finished[k] for k in range(g * n, (g + 1) * n)])
            if log:
                p = by_point[g]
                log(f"{cfg.task} {cfg.algo} step={p['step']:<10} alpha={p['alpha']:<8g} stays {p['reached']}/{p['of']}, "
                    f"median {p['median_rollouts']} (first hit {p['first_hit_median']}), log10 cost "
                    f"{p['mean_log10_final_cost']:.2f}, via {100 * p['mean_final_via_error']:.2f} cm")

    run_concurrent(executor, specs, concurrent=cfg.concurrent, on_done=on_done)
    points = [by_point[g] for g in range(len(grid))]
    best = min(points, key=score)
    doc = {"task": cfg.task, "algo": cfg.algo, "seeds": list(cfg.seeds), "updates": cfg.updates,
           "metric": THRESHOLD_METRIC, "points": points, "best": best}
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / f"sweep-{cfg.task}-{cfg.algo}-{'+'.join(cfg.steps)}.json").write_text(json.dumps(doc, indent=1))
    return doc
