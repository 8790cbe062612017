"""The same job written as a user would with ``multiprocessing.Pool`` or Ray actors.

Per update: ``b = opt.ask()``; θ goes out once (Ray: ``ray.put(b)``, one object shared by all actors;
Pool: pickled with each of the W chunks); the batch's rollouts are split into W contiguous chunks, run
with the very same :func:`~pi2_dist.sim.execute.run_batch` the workers use, gathered in batch
order, and told to the same PI² optimizer. The learning curves of all modes are therefore equal bit
for bit, which the report checks.

Ray is an optional extra (``pip install -e '.[bench]'``); without it :func:`ray_available` says why.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np

from pi2_dist.core import registry

from .common import BenchConfig, Measurement, TimedTell, record

_TASKS: dict = {}


def _task(name: str):
    if name not in _TASKS:
        _TASKS[name] = registry.make(name)
    return _TASKS[name]


def run_chunk(task_name: str, batch, indices: tuple[int, ...]):
    """Rollouts ``indices`` of ``batch`` in this process → ``(q (n,N), phi (n,), status, metrics)``."""
    from pi2_dist.sim.execute import run_batch

    res = run_batch(_task(task_name), batch, list(indices), threads=1)
    return res.q, res.phi, list(res.status), res.metrics


def _chunks(indices: tuple[int, ...], w: int) -> list[tuple[int, ...]]:
    return [tuple(int(i) for i in c) for c in np.array_split(np.asarray(indices), min(w, len(indices))) if len(c)]


def _merge(parts) -> tuple[np.ndarray, np.ndarray, list[str], dict]:
    q = np.concatenate([p[0] for p in parts])
    phi = np.concatenate([p[1] for p in parts])
    status = [s for p in parts for s in p[2]]
    names = sorted({k for p in parts for k in p[3]})
    metrics = {k: np.concatenate([p[3].get(k, np.full(len(p[1]), np.nan)) for p in parts]) for k in names}
    return q, phi, status, metrics


def _loop(mode: str, note: str, cfg: BenchConfig, task_name, rollouts, reuse, updates, map_chunks) -> Measurement:
    from .raw import optimizer

    name = task_name or cfg.task
    opt = optimizer(_task(name), cfg, rollouts=rollouts, reuse=reuse, updates=updates)
    timed = TimedTell(opt)
    m = Measurement(mode, note=note)
    k = 0
    while not opt.done:
        t0 = time.perf_counter()
        b = opt.ask()
        q, phi, status, metrics = _merge(map_chunks(name, b, _chunks(b.indices, cfg.workers)))
        row = opt.tell(b.update, q, phi, status, metrics)
        record(m, k, cfg.warmup, len(b.indices), time.perf_counter() - t0, timed.times[-1])
        m.costs.append(row.cost)
        k += 1
    return m


class PoolRunner:
    """A ``multiprocessing.Pool`` of W spawned processes (the user's first try)."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.pool = mp.get_context("spawn").Pool(workers)

    def run(self, cfg: BenchConfig, *, task_name=None, rollouts=None, reuse=None, updates=None) -> Measurement:
        def map_chunks(name, b, chunks):
            return self.pool.starmap(run_chunk, [(name, b, c) for c in chunks])

        return _loop("pool", f"multiprocessing.Pool({self.workers}), spawn, starmap per update", cfg, task_name,
                     rollouts, reuse, updates, map_chunks)

    def close(self) -> None:
        self.pool.terminate()
        self.pool.join()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def ray_available() -> str:
    """Empty if Ray can be imported, else the reason (for a clear skip message)."""
    try:
        import ray  # noqa: F401
    except Exception as e:  # ImportError, or a broken install
        return f"Ray column skipped: ray is not installed ({type(e).__name__}); pip install -e '.[bench]'"
    return ""


class RayRunner:
    """W Ray actors, each holding its own task (the user's second try)."""

    def __init__(self, workers: int) -> None:
        import ray

        self.ray = ray
        os.environ.setdefault("RAY_DEDUP_LOGS", "0")
        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        Actor = ray.remote(num_cpus=1)(_RayActor)
        self.workers = workers
        self.actors = [Actor.remote() for _ in range(workers)]
        ray.get([a.ping.remote() for a in self.actors])

    def run(self, cfg: BenchConfig, *, task_name=None, rollouts=None, reuse=None, updates=None) -> Measurement:
        ray = self.ray

        def map_chunks(name, b, chunks):
            ref = ray.put(b)  # θ broadcast: one object in the shared store for all actors
            return ray.get([a.run.remote(name, ref, c) for a, c in zip(self.actors, chunks)])

        return _loop("ray", f"Ray {ray.__version__}: {self.workers} actors, ray.put(θ) + actor calls per update",
                     cfg, task_name, rollouts, reuse, updates, map_chunks)

    def close(self) -> None:
        self.ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _RayActor:
    def ping(self) -> bool:
        return True

    def run(self, task_name: str, batch, indices):
        return run_chunk(task_name, batch, indices)
