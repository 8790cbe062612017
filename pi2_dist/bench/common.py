"""Shared pieces of the benchmark: the settings, per-update timing and the summary of a measurement."""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import asdict, dataclass, field


@dataclass
class BenchConfig:
    """One ``pi2 bench`` run.

    ``rollouts``/``reuse`` are the optimizer's K and n_reuse (each update simulates ``K − reuse`` new
    rollouts after the first, plus the noiseless one); ``updates`` are measured after ``warmup``.
    """

    task: str
    workers: int = 2
    updates: int = 30
    warmup: int = 3
    rounds: int = 3  # raw, local, pool, ray, verify (and the tiny task) are run this many times, interleaved
    rollouts: int = 10
    reuse: int = 5
    seed: int = 0
    threads: int = 0  # threads of the raw runner; 0: all cores
    tiny_task: str = "viapoint-kin-2"
    tiny_rollouts: int = 4
    tiny_updates: int = 60
    fake_workers: tuple[int, ...] = (1, 10, 50, 100, 250, 500)
    fake_processes: int = 4
    fake_sessions: int = 100  # Zenoh sessions in all; more fake workers share them
    fake_per_worker: tuple[int, ...] = (1, 10)  # rollouts per result message (extra points at W=100)
    fake_rollout_s: float = 0.005  # fixed duration of a fake rollout
    fake_updates: int = 8
    verify_updates: int = 300  # measured updates per run of the verification section (after probation)
    verify_lead: int = 0  # updates more per run before the window may start (room for a late worker to join in)
    fleet_algo: str = "pi2"  # the fleet section: one updater's comparison over seeds
    fleet_seeds: int = 10  # seeds run concurrently
    fleet_seeds_sequential: int = 3  # seeds run one at a time (the contrast, and the curves compared)
    fleet_concurrent: int = 10
    fleet_updates: int = 100
    sections: tuple[str, ...] = ("raw", "local", "pool", "ray", "latency", "wire", "capacity", "work", "verify")

    @property
    def raw_threads(self) -> int:
        return self.threads or os.cpu_count() or 1

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fake_workers"] = list(self.fake_workers)
        d["fake_per_worker"] = list(self.fake_per_worker)
        d["sections"] = list(self.sections)
        return d


@dataclass
class Measurement:
    """What one mode did over the measured updates (after warm-up)."""

    mode: str
    rollouts: int = 0  # simulated rollouts in the measured updates
    seconds: float = 0.0  # their wall time
    update_s: list[float] = field(default_factory=list)  # wall time of each measured update
    tell_s: list[float] = field(default_factory=list)  # learner's own work (opt.tell) per measured update
    costs: list[float] = field(default_factory=list)  # learning curve (all updates, for a sanity check)
    note: str = ""
    breakdown: dict = field(default_factory=dict)  # where an update's time goes (modes that know)

    @property
    def rollouts_per_s(self) -> float:
        return self.rollouts / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> dict:
        med = statistics.median(self.update_s) if self.update_s else float("nan")
        tell = statistics.median(self.tell_s) if self.tell_s else float("nan")
        return {
            "mode": self.mode,
            "rollouts": self.rollouts,
            "seconds": round(self.seconds, 6),
            "rollouts_per_s": round(self.rollouts_per_s, 2),
            "update_ms_median": round(1e3 * med, 4),
            "update_ms_mean": round(1e3 * statistics.fmean(self.update_s), 4) if self.update_s else float("nan"),
            "update_ms_p90": round(1e3 * _quantile(self.update_s, 0.9), 4) if self.update_s else float("nan"),
            "tell_ms_median": round(1e3 * tell, 4),
            "tell_fraction": round(tell / med, 5) if self.tell_s and med > 0 else float("nan"),
            "final_cost": self.costs[-1] if self.costs else float("nan"),
            "note": self.note,
            **self.breakdown,
        }


def merge(ms: list[Measurement]) -> Measurement:
    """One measurement of several rounds of the same mode (sums and concatenated lists)."""
    out = Measurement(ms[0].mode, note=ms[0].note, costs=list(ms[0].costs))
    for key in ms[0].breakdown:  # medians of the rounds' medians
        vals = [m.breakdown[key] for m in ms if m.breakdown.get(key) is not None]
        out.breakdown[key] = round(statistics.median(vals), 3) if vals else None
    for m in ms:
        out.rollouts += m.rollouts
        out.seconds += m.seconds
        out.update_s += m.update_s
        out.tell_s += m.tell_s
    return out


def _quantile(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(p * len(s)))]


def record(m: Measurement, index: int, warmup: int, n_rollouts: int, dt: float, tell_dt: float | None = None) -> None:
    """Account update ``index`` (0-based) that simulated ``n_rollouts`` in ``dt`` seconds."""
    if index < warmup:
        return
    m.rollouts += n_rollouts
    m.seconds += dt
    m.update_s.append(dt)
    if tell_dt is not None:
        m.tell_s.append(tell_dt)


class TimedTell:
    """Wraps an optimizer's ``tell`` (and ``prefetch``, the noise regeneration the distributed
    learner runs while the workers simulate) to time the learner's own work per update.

    ``times``: CPU seconds of that work (prefetch + tell, ``time.thread_time`` of the learner's
    thread: a prefetch that overlaps arriving results shares the GIL with their decoding, so its wall
    time would count their work too); ``critical``: wall seconds inside ``tell`` (what the update
    waits for once the last result is in)."""

    def __init__(self, opt) -> None:
        self.opt = opt
        self.inner = opt.tell
        self.times: list[float] = []  # CPU seconds of the learner's own work per update (prefetch + tell)
        self.critical: list[float] = []  # wall seconds inside tell
        self.ends: list[float] = []  # perf_counter() when each tell returned (the new θ exists)
        self.rows: list[int] = []  # rollouts told (rows of q: the batch, noiseless one included)
        self._pre = 0.0
        opt.tell = self  # instance attribute shadows the method
        if hasattr(opt, "prefetch"):
            inner_pre = opt.prefetch

            def prefetch() -> None:
                c = time.thread_time()
                try:
                    inner_pre()
                finally:
                    self._pre += time.thread_time() - c

            opt.prefetch = prefetch

    def __call__(self, update, q, *a, **kw):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return self.inner(update, q, *a, **kw)
        finally:
            t1, c1 = time.perf_counter(), time.thread_time()
            self.times.append(c1 - c0 + self._pre)
            self.critical.append(t1 - t0)
            self._pre = 0.0
            self.ends.append(t1)
            self.rows.append(len(q))
