"""Rollouts/s of the MuJoCo via-point arms: ``task.rollout`` (DMP → batched ``mujoco.rollout`` → cost)
against the same pipeline through the Python ``mj_step`` loop, for K rollouts and 1/2 threads.

    nice -n 10 .venv/bin/python scripts/bench_viapoint_mujoco.py --arms 2 10 50 --K 10 100

Each number is the best of ``--repeats`` timings (the machine is shared; best-of is the least noisy).
The "per CPU-second" columns divide by the process CPU time instead of the wall time: on an
oversubscribed machine they estimate what one idle core does.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pi2_dist.core import registry
from pi2_dist.sim.execute import rollout_params
from pi2_dist.sim.mjsim import quiet_mujoco_log


def best_rate(fn, K: int, repeats: int, min_time: float) -> tuple[float, float]:
    """Best rollouts per wall-second and per CPU-second of this process."""
    best, best_cpu = 0.0, 0.0
    for _ in range(repeats):
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while True:
            fn()
            n += K
            el = time.perf_counter() - t0
            if el >= min_time:
                break
        best = max(best, n / el)
        best_cpu = max(best_cpu, n / max(time.process_time() - c0, 1e-9))
    return best, best_cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--arms", type=int, nargs="+", default=[2, 10, 50])
    ap.add_argument("--K", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--min-time", type=float, default=0.5)
    a = ap.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores)")
    print("| arm | K | batched 1 thread | batched 2 threads | step loop | 2 threads / step loop "
          "| batched, per CPU-second | step loop, per CPU-second |")
    print("|---|---|---|---|---|---|---|---|")
    for d in a.arms:
        task = registry.make(f"viapoint-{d}")
        for K in a.K:
            p = rollout_params(task, run_seed=0, update=0, theta=task.initial_theta(), sigma=task.sigma0(),
                               noise_mode="rollout", indices=list(range(-1, K - 1)))

            def loop():
                sig, ok = task.execute(task.dmp().run(p), reference=True)
                task.cost(sig)

            r1, c1 = best_rate(lambda: task.rollout(p, threads=1), K, a.repeats, a.min_time)
            r2, _ = best_rate(lambda: task.rollout(p, threads=2), K, a.repeats, a.min_time)
            rl, cl = best_rate(loop, K, a.repeats, a.min_time)
            print(f"| viapoint-{d} | {K} | {r1:,.0f}/s | {r2:,.0f}/s | {rl:,.0f}/s | {r2 / rl:.1f}x "
                  f"| {c1:,.0f} | {cl:,.0f} |", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    with quiet_mujoco_log():
        main()
