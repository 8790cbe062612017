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
from pi2_dist.experiments.compare import THRESHOLD_METRIC, Executor, inprocess_executor, reach_stats, run_one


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


def score(point: dict) -> tuple:
    """Sort key: lower is better."""
    med = point["median_rollouts"]
    return (-point["reached"], math.inf if med is None else med, point["mean_log10_final_cost"])


def run_sweep(cfg: SweepConfig, *, executor: Executor | None = None,
              log: Callable[[str], None] | None = None) -> dict:
    executor = executor or inprocess_executor
    task = registry.make(cfg.task)
    points = []
    for step in cfg.steps:
        for alpha in cfg.alphas:
            kw = dict(n_updates=cfg.updates, n_rollouts=cfg.rollouts, n_reuse=0, noise_mode=cfg.noise,
                      annealing=cfg.annealing, alpha=float(alpha), step=step)
            runs = [run_one(task, cfg.algo, s, kw, None, executor) for s in cfg.seeds]
            stay = reach_stats([r["rollouts_to_stay"] for r in runs])
            first = reach_stats([r["rollouts_to_threshold"] for r in runs])
            cost = np.array([r["final_cost"] for r in runs])
            p = {"step": step, "alpha": float(alpha), "reached": stay["reached"], "of": len(runs),
                 "median_rollouts": stay["median"], "first_hit_median": first["median"],
                 "first_hit_reached": first["reached"],
                 "mean_log10_final_cost": float(np.mean(np.log10(np.where(np.isfinite(cost) & (cost > 0), cost, 1e300)))),
                 "mean_final_via_error": float(np.nanmean([r["final_via_error"] for r in runs]))}
            points.append(p)
            if log:
                log(f"{cfg.task} {cfg.algo} step={step:<10} alpha={alpha:<8g} stays {p['reached']}/{p['of']}, "
                    f"median {p['median_rollouts']} (first hit {p['first_hit_median']}), log10 cost {p['mean_log10_final_cost']:.2f}, "
                    f"via {100 * p['mean_final_via_error']:.2f} cm")
    best = min(points, key=score)
    doc = {"task": cfg.task, "algo": cfg.algo, "seeds": list(cfg.seeds), "updates": cfg.updates,
           "metric": THRESHOLD_METRIC, "points": points, "best": best}
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / f"sweep-{cfg.task}-{cfg.algo}-{'+'.join(cfg.steps)}.json").write_text(json.dumps(doc, indent=1))
    return doc
