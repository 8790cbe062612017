"""In-process learning of the via-point arms over several seeds (docs/results.md §1).

    .venv/bin/python scripts/viapoint_inprocess.py viapoint-kin-2 viapoint-kin-10 viapoint-kin-50 --seeds 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pi2_dist.core import registry
from pi2_dist.optim.optimizer import PI2
from pi2_dist.learner.inprocess import run_inprocess


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("tasks", nargs="+")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    print("| task | seeds | final via error (cm) mean / max | first update < 1 cm (median / max) | rollouts to 1 cm (median) | final cost (median) | wall s / run |")
    print("|---|---|---|---|---|---|---|")
    for name in a.tasks:
        finals, firsts, costs, walls = [], [], [], []
        for seed in range(a.seeds):
            task = registry.make(name)
            opt = PI2.for_task(task, n_updates=a.updates, n_rollouts=10, n_reuse=5, seed=seed)
            t0 = time.perf_counter()
            curve = run_inprocess(task, opt, threads=a.threads)
            walls.append(time.perf_counter() - t0)
            via = np.array([r.metrics["via_error"] for r in curve])
            hit = np.flatnonzero(via < 0.01)
            firsts.append(int(hit[0]) if len(hit) else np.inf)
            finals.append(via[-1])
            costs.append(curve[-1].cost)
        f = np.array(firsts, float)
        reached = np.isfinite(f)
        first_med = np.median(f) if reached.all() else float("inf")
        rollouts = 10 + 5 * (first_med - 1) if np.isfinite(first_med) and first_med > 0 else first_med * 10
        print(f"| {name} | {a.seeds} | {100 * np.mean(finals):.2f} / {100 * np.max(finals):.2f} | "
              f"{first_med:g} / {np.max(f):g} | {rollouts:g} | {np.median(costs):.4g} | {np.mean(walls):.2f} |")


if __name__ == "__main__":
    main()
