"""``pi2 local`` measured through its Python API (:func:`pi2_dist.supervisor.local.run_local`): a router,
W worker processes and the learner over Zenoh on loopback, learner bookkeeping, files and update included.
Verification runs at ``pi2 local``'s defaults (as a user runs it); :mod:`.verify` measures its cost."""

from __future__ import annotations

import csv
import logging
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from pi2_dist.learner.distributed import LearnerConfig
from pi2_dist.supervisor.local import run_local as pi2_local

from .common import BenchConfig, Measurement, TimedTell, record
from .timeline import Timeline
from .wire import WireMonitor


def run_local(cfg: BenchConfig, *, task_name: str | None = None, workers: int | None = None,
              rollouts: int | None = None, reuse: int | None = None, updates: int | None = None,
              monitor: bool = False) -> tuple[Measurement, dict]:
    """Run ``pi2 local`` and time every update.

    Throughput: rollouts over the intervals between consecutive ``tell`` returns (a whole cycle:
    files of the previous update, ask, broadcast, gather, tell). Update latency: the learner's own
    ``update_s`` from ``curve.csv`` (job broadcast → last result → new θ). With ``monitor`` the
    bytes on the run's keys are counted (:class:`~pi2_dist.bench.wire.WireMonitor`).
    """
    W = workers or cfg.workers
    K = cfg.rollouts if rollouts is None else rollouts
    U = (cfg.updates + cfg.warmup) if updates is None else updates
    name = task_name or cfg.task
    holder: dict = {}
    tl = Timeline()
    with tempfile.TemporaryDirectory(prefix="pi2-bench-") as tmp:
        lcfg = LearnerConfig(task=name, updates=U, rollouts=K, seed=cfg.seed, out=Path(tmp) / "run",
                             reuse=cfg.reuse if reuse is None else reuse, noise="rollout", annealing="linear",
                             progress=False, run_id=f"bench-{name}-w{W}-{time.time_ns() % 10**8}")

        def on_learner(learner) -> None:
            holder["learner"] = learner
            holder["timed"] = TimedTell(learner.opt)
            tl.install(learner)
            if monitor:
                holder["mon"] = WireMonitor(learner.cfg.connect, learner.run_id)

        pi2_log = logging.getLogger("pi2")
        level = pi2_log.level
        pi2_log.setLevel(logging.WARNING)
        t0 = time.perf_counter()
        try:
            curve = pi2_local(lcfg, workers=W, threads=1, on_learner=on_learner)
        finally:
            tl.restore()
            pi2_log.setLevel(level)
            wire = holder["mon"].close() if "mon" in holder else {}
        wall = time.perf_counter() - t0
        learner, timed = holder["learner"], holder["timed"]
        busy = worker_busy(lcfg.out / "rollouts.csv")
        segments = tl.segments(lcfg.out / "rollouts.csv", max(cfg.warmup, 1))
    m = Measurement("local", note=f"pi2 local, {W} workers x 1 thread, verify={lcfg.verify:g} probation={lcfg.probation}; "
                                  f"whole run incl. start-up {wall:.2f} s")
    for k in range(1, len(timed.ends)):
        record(m, k, max(cfg.warmup, 1), timed.rows[k], timed.ends[k] - timed.ends[k - 1], timed.times[k])
    # latency: the learner's ask → tell, without the files written after it
    m.update_s = [float(learner.timing[u]["update_s"]) for u in sorted(learner.timing) if u >= max(cfg.warmup, 1)]
    m.costs = [r.cost for r in curve]
    first = max(cfg.warmup, 1)
    spans = [busy[u] for u in sorted(busy) if u >= first]
    gaps = [float(learner.timing[u]["update_s"]) - busy[u] for u in sorted(busy) if u >= first and u in learner.timing]
    m.breakdown = {"worker_busy_ms_median": round(1e3 * statistics.median(spans), 3) if spans else None,
                   "messaging_and_learner_ms_median": round(1e3 * statistics.median(gaps), 3) if gaps else None,
                   **{f"seg_{k}": v for k, v in segments.items()}}
    if wire:
        wire["workers"] = W
        wire["rollouts"] = int(sum(timed.rows))
    return m, wire


def worker_busy(path: Path) -> dict[int, float]:
    """Per update, the longest time one worker spent executing its share (``rollouts.csv`` start/end)."""
    per: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(lambda: [float("inf"), 0.0]))
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            span = per[int(row["update"])][row["worker"]]
            span[0] = min(span[0], float(row["start"]))
            span[1] = max(span[1], float(row["end"]))
    return {u: max(e - s for s, e in ws.values()) for u, ws in per.items()}
