"""A worker batch's fixed costs: the DMP fast path and the worker batch, fast vs reference.

    cd tests && nice -n 10 ../.venv/bin/python -m support.bench_worker_batch    # markdown tables on stdout

Same process, interleaved rounds (the machine is shared): each number is the median over rounds of
the best of a few ``timeit`` repeats. "reference" swaps in :meth:`DMP.integrate_reference`,
:func:`tasks.viapoint.forward_kinematics_reference` and :meth:`ViaPointCost.cost_reference` (what the
worker ran before); the noise, ``Task.evaluate`` and MuJoCo are the same code in both columns.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import timeit

import numpy as np

import tasks.viapoint as vp
from pi2_dist.core import registry
from pi2_dist.core.dmp import DMP
from pi2_dist.sim.execute import rollout_params, run_rollouts


def best_us(fn, number: int, repeat: int = 3) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


@contextlib.contextmanager
def reference_paths():
    saved = DMP.integrate, vp.forward_kinematics, vp.ViaPointCost.__call__
    DMP.integrate, vp.forward_kinematics = DMP.integrate_reference, vp.forward_kinematics_reference
    vp.ViaPointCost.__call__ = vp.ViaPointCost.cost_reference
    try:
        yield
    finally:
        DMP.integrate, vp.forward_kinematics, vp.ViaPointCost.__call__ = saved


def bench_integrate(rounds: int) -> None:
    print("| D | K | reference µs | fast µs | speed-up |")
    print("|---:|---:|---:|---:|---:|")
    for D in (2, 10, 50):
        dmp = DMP(np.zeros(D), np.linspace(0.1, 1.0, D), n_basis=10, duration=0.5, dt=0.01)  # N = 50
        for K in (1, 3, 6, 64):
            f = dmp.forcing(np.random.default_rng(K).standard_normal((K, dmp.n_steps, D, 10)) * 100)
            dmp.integrate(f)  # builds the map (once per DMP and n_steps)
            n_fast = max(20, 4000 // (K * D))
            n_ref = max(5, n_fast // 50)
            ref, fast = [], []
            for _ in range(rounds):
                ref.append(best_us(lambda: dmp.integrate_reference(f), n_ref))
                fast.append(best_us(lambda: dmp.integrate(f), n_fast))
            r, q = statistics.median(ref), statistics.median(fast)
            print(f"| {D} | {K} | {r:,.0f} | {q:,.1f} | {r / q:.1f}× |")


def bench_batches(rounds: int, noise_mode: str) -> None:
    cases = (("viapoint-kin-2", 2), ("viapoint-kin-2", 3), ("viapoint-kin-10", 3), ("viapoint-kin-50", 3),
             ("viapoint-10", 3), ("viapoint-50", 3))
    print(f"\n| task | rollouts | reference µs | fast µs | saved µs | noise µs | forcing µs | DMP µs | "
          f"execute µs | cost + metrics µs | (noise mode {noise_mode}) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for name, k in cases:
        task = registry.make(name)
        dmp = task.dmp()
        kw = dict(run_seed=0, update=1, theta=task.initial_theta() + 30.0, sigma=task.sigma0(),
                  noise_mode=noise_mode, indices=list(range(k)))
        run_rollouts(task, **kw)  # warm: models, maps
        with reference_paths():
            run_rollouts(task, **kw)
        heavy = not name.startswith("viapoint-kin")
        n = 20 if heavy else 200
        ref, fast = [], []
        for _ in range(rounds):
            with reference_paths():
                ref.append(best_us(lambda: run_rollouts(task, **kw), n))
            fast.append(best_us(lambda: run_rollouts(task, **kw), n))
        p = rollout_params(task, **kw)
        f = dmp.forcing(p)
        traj = dmp.integrate(f)
        sig, _ = task.execute(traj)
        parts = [best_us(lambda: rollout_params(task, **kw), n), best_us(lambda: dmp.forcing(p), n),
                 best_us(lambda: dmp.integrate(f), n), best_us(lambda: task.execute(traj), n),
                 best_us(lambda: (task.cost(sig), task.metrics(sig)), n)]
        r, q = statistics.median(ref), statistics.median(fast)
        print(f"| {name} | {k} | {r:,.0f} | {q:,.0f} | {r - q:,.0f} | " + " | ".join(f"{x:,.0f}" for x in parts) + " | |")


def bench_tiny_update(rounds: int) -> None:
    """The bench's raw tiny-task update (``pi2 bench`` latency section: viapoint-kin-2, K=4, 1 thread)."""
    from pi2_dist.bench.common import BenchConfig
    from pi2_dist.bench.raw import run_raw

    cfg = BenchConfig(task="viapoint-kin-2")
    kw = dict(task_name=cfg.tiny_task, rollouts=cfg.tiny_rollouts, reuse=0, updates=cfg.tiny_updates, threads=1)
    ref, fast, tell = [], [], []
    for _ in range(rounds):
        with reference_paths():
            m = run_raw(cfg, **kw)
        ref.append(m.summary()["update_ms_median"])
        m = run_raw(cfg, **kw)
        fast.append(m.summary()["update_ms_median"])
        tell.append(statistics.median(m.tell_s) * 1e3)
    print(f"\nraw tiny-task update ({cfg.tiny_task}, K={cfg.tiny_rollouts}, median of {rounds} rounds of "
          f"{cfg.tiny_updates} updates): reference {statistics.median(ref):.3f} ms, fast "
          f"{statistics.median(fast):.3f} ms (of which tell {statistics.median(tell):.3f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--noise-mode", default="rollout", help="the optimizer's default is rollout")
    a = ap.parse_args()
    bench_integrate(a.rounds)
    bench_batches(a.rounds, a.noise_mode)
    bench_tiny_update(a.rounds)


if __name__ == "__main__":
    main()
