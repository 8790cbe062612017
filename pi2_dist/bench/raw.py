"""The limit: the in-process runner — ``opt.ask()``, batched ``mujoco.rollout`` on all cores, ``opt.tell()`` —
with no messaging at all; and the simulator alone on one large batch."""

from __future__ import annotations

import time

import numpy as np

from pi2_dist.core import registry
from pi2_dist.optim.factory import make_optimizer
from pi2_dist.sim.execute import run_batch, run_rollouts

from .common import BenchConfig, Measurement, TimedTell, record


def optimizer(task, cfg: BenchConfig, *, rollouts: int | None = None, reuse: int | None = None, updates: int | None = None):
    """The PI² optimizer every mode of the benchmark runs (same settings as ``pi2 local``'s defaults)."""
    return make_optimizer("pi2", task, n_updates=(cfg.updates + cfg.warmup) if updates is None else updates,
                          n_rollouts=cfg.rollouts if rollouts is None else rollouts,
                          n_reuse=cfg.reuse if reuse is None else reuse, seed=cfg.seed,
                          noise_mode="rollout", annealing="linear")


def run_raw(cfg: BenchConfig, *, task_name: str | None = None, rollouts: int | None = None,
            reuse: int | None = None, updates: int | None = None, threads: int | None = None) -> Measurement:
    """In-process learning loop on ``threads`` (default all cores) ``mujoco.rollout`` threads."""
    task = registry.make(task_name or cfg.task)
    opt = optimizer(task, cfg, rollouts=rollouts, reuse=reuse, updates=updates)
    timed = TimedTell(opt)
    th = threads or cfg.raw_threads
    m = Measurement("raw", note=f"in-process, {th} mujoco.rollout threads")
    k = 0
    while not opt.done:
        t0 = time.perf_counter()
        b = opt.ask()
        res = run_batch(task, b, threads=th)
        row = opt.tell(b.update, res.q, res.phi, res.status, res.metrics)
        dt = time.perf_counter() - t0
        record(m, k, cfg.warmup, len(b.indices), dt, timed.times[-1])
        m.costs.append(row.cost)
        k += 1
    return m


def run_sim_only(cfg: BenchConfig, *, batch: int = 64, repeats: int = 3) -> Measurement:
    """The simulator alone: θ+ε → DMP → ``mujoco.rollout`` → costs for one large batch, best of ``repeats``."""
    task = registry.make(cfg.task)
    opt = optimizer(task, cfg)
    b = opt.ask()
    lay = task.layout
    idx = list(range(batch))
    kw = dict(run_seed=cfg.seed, update=0, theta=b.theta, sigma=b.sigma, noise_mode=b.noise_mode, indices=idx,
              threads=cfg.raw_threads)
    run_rollouts(task, **kw)  # warm-up: model compile, pools
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_rollouts(task, **kw)
        best = min(best, time.perf_counter() - t0)
    m = Measurement("sim_only", rollouts=batch, seconds=float(best), update_s=[float(best)],
                    note=f"one batch of {batch} on {cfg.raw_threads} threads, no learner; "
                         f"{lay.n_dof} DOF, N={lay.n_steps}")
    return m
