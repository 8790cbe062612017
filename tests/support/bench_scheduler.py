"""Micro-benchmark of the scheduler: the indexed ``Scheduler`` against the plain ``ReferenceScheduler``.

W sim workers of concurrency 1, one update of W rollouts (one ticket per worker, one rollout each),
as the learner drives it (``learner/distributed.py`` ``_gather``: expire + assign on every loop, a
result per event). Per W and class, the minimum over a few repetitions of:

- ``assign wave``: the one ``assign`` that hands out the update (W tickets), µs per call;
- ``assign idle``: ``assign`` with nothing pending and every worker busy (each loop of the learner), µs;
- ``expire``: ``expire`` with nothing due (each loop of the learner), µs;
- ``accept``: one genuine result of one rollout, µs per result;
- ``update``: begin + wave + W × (accept + expire + assign), the scheduler's share of one update, ms
  (measured up to the W where the reference takes over ~2 s per update, else estimated from the
  rows above and marked ``~``).

Usage: ``cd tests && nice -n 10 ../.venv/bin/python -m support.bench_scheduler [--workers 10,100,500,1000]``
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from pi2_dist.protocol import codec
from pi2_dist.protocol.keys import Capabilities
from pi2_dist.learner.scheduler import Scheduler
from support.scheduler_reference import ReferenceScheduler

TASK = "viapoint-10"
N = 50


def fleet(cls, w: int):
    s = cls(TASK, N, deadline_min=5.0)
    for k in range(w):
        s.worker_up(Capabilities(f"w{k:04d}", "sim", 1, (TASK,)))
    return s


def result(t, update: int) -> codec.Result:
    n = len(t.indices)
    return codec.Result("r", "e", update, t.worker, t.ticket, t.indices, np.zeros((n, N)), np.zeros(n), ("ok",) * n,
                        ("",) * n, {}, np.zeros(n), np.ones(n))


def per_op(cls, w: int, reps: int, calls: int) -> dict[str, float]:
    """Minimum µs per call of each operation over ``reps`` fresh updates."""
    s = fleet(cls, w)
    best = {"assign wave": np.inf, "assign idle": np.inf, "expire": np.inf, "accept": np.inf}
    for u in range(reps):
        s.begin(u, range(w))
        gc.collect()
        t0 = time.perf_counter()
        tickets = s.assign(0.0)
        best["assign wave"] = min(best["assign wave"], (time.perf_counter() - t0) * 1e6)
        assert len(tickets) == w and not s.pending
        t0 = time.perf_counter()
        for _ in range(calls):
            s.assign(0.1)
        best["assign idle"] = min(best["assign idle"], (time.perf_counter() - t0) * 1e6 / calls)
        t0 = time.perf_counter()
        for _ in range(calls):
            s.expire(0.1)
        best["expire"] = min(best["expire"], (time.perf_counter() - t0) * 1e6 / calls)
        results = [result(t, u) for t in tickets]
        t0 = time.perf_counter()
        for r in results:
            s.accept(r, 0.2)
        best["accept"] = min(best["accept"], (time.perf_counter() - t0) * 1e6 / w)
        assert s.complete
    return best


def one_update(cls, w: int, reps: int) -> float:
    """Minimum ms of a whole update driven like the learner: one result per loop (the results are
    built outside the timed part)."""
    s = fleet(cls, w)
    best = np.inf
    for u in range(reps):
        gc.collect()
        t0 = time.perf_counter()
        s.begin(u, range(w))
        tickets = s.assign(0.0)
        t1 = time.perf_counter()
        results = [result(t, u) for t in tickets]
        t2 = time.perf_counter()
        for r in results:
            s.accept(r, 0.2)
            s.expire(0.2)
            s.assign(0.2)
        best = min(best, (t1 - t0 + time.perf_counter() - t2) * 1e3)
        assert s.complete
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="10,100,500,1000", help="comma-separated fleet sizes")
    ap.add_argument("--reps", type=int, default=5, help="repetitions (the minimum is reported)")
    args = ap.parse_args()
    sizes = [int(x) for x in args.workers.split(",")]
    print("| W | class | assign wave µs | assign idle µs | expire µs | accept µs | update ms |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for w in sizes:
        for name, cls in (("fast", Scheduler), ("reference", ReferenceScheduler)):
            slow = cls is ReferenceScheduler and w > 100
            r = per_op(cls, w, reps=2 if slow else args.reps, calls=3 if slow else 200)
            if slow:  # the reference's update would take seconds to minutes: estimate it from its parts
                upd = f"~{(r['assign wave'] + w * (r['accept'] + r['expire'] + r['assign idle'])) / 1e3:.1f}"
            else:
                upd = f"{one_update(cls, w, reps=args.reps):.2f}"
            print(f"| {w} | {name} | {r['assign wave']:.1f} | {r['assign idle']:.2f} | {r['expire']:.2f} | "
                  f"{r['accept']:.2f} | {upd} |", flush=True)


if __name__ == "__main__":
    main()
