"""Rollouts/s of the MuJoCo via-point arms: ``task.rollout`` (DMP → batched ``mujoco.rollout`` → cost)
against the same pipeline through the Python ``mj_step`` loop, for K rollouts and 1/2 threads.

    nice -n 10 .venv/bin/python scripts/bench_viapoint_mujoco.py --arms 2 10 50 --K 10 100

Each number is the best of ``--repeats`` timings (the machine is shared; best-of is the least noisy).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pi2_dist.core import registry
from pi2_dist.worker.execute import rollout_params
from pi2_dist.worker.mjsim import quiet_mujoco_log


def best_rate(fn, K: int, repeats: int, min_time: float) -> float:
    best = 0.0
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += K
            el = time.perf_counter() - t0
            if el >= min_time:
                break
        best = max(best, n / el)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--arms", type=int, nargs="+", default=[2, 10, 50])
    ap.add_argument("--K", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--min-time", type=float, default=0.5)
    a = ap.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores)")
    print("| arm | K | batched 1 thread | batched 2 threads | step loop | 2 threads / step loop |")
    print("|---|---|---|---|---|---|")
    for d in a.arms:
        task = registry.make(f"viapoint-{d}")
        for K in a.K:
            p = rollout_params(task, run_seed=0, update=0, theta=task.initial_theta(), sigma=task.sigma0(),
                               noise_mode="rollout", indices=list(range(-1, K - 1)))

            def loop():
                sig, ok = task.execute(task.dmp().run(p), reference=True)
                task.cost(sig)

            r1 = best_rate(lambda: task.rollout(p, threads=1), K, a.repeats, a.min_time)
            r2 = best_rate(lambda: task.rollout(p, threads=2), K, a.repeats, a.min_time)
            rl = best_rate(loop, K, a.repeats, a.min_time)
            print(f"| viapoint-{d} | {K} | {r1:,.0f}/s | {r2:,.0f}/s | {rl:,.0f}/s | {r2 / rl:.1f}x |", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    with quiet_mujoco_log():
        main()
