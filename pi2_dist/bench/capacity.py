"""The learner's capacity: the real learner (:class:`~pi2_dist.learner.distributed.DistributedLearner`)
against many fake workers (:mod:`.fake`) that answer every rollout after a fixed duration.

For W fake workers the run has K = W rollouts per update (no reuse), so every worker holds one ticket
and sends one result per update (the eval rollout makes one ticket of two). Measured per update:

- ``update_ms``: job broadcast → last result → new θ, against the ideal ``rollout_s`` (the fake
  duration) — the difference is what messaging and the learner add;
- the learner's CPU per result message: the Zenoh callback (``decode_us``: the codec's decoding and
  validation plus the callback's own checks and queueing; ``codec_us``, the codec's part, is the
  wall time of ``codec.decode`` in the callback — a cheap clock: reading the thread's CPU time costs
  1.5 µs a call on a VM, which a region of tens of µs would feel), scheduler
  bookkeeping on the learner thread, the ticket (its share of encoding the job that carries the
  first wave, or an ``assign`` put for later tickets); and the ``tell`` (noise + PI² update);
- ``absorb_per_s``: result messages per second of the learner's CPU spent on them (its capacity if
  it had a core of its own) and the wall-clock rate at which the burst of W results was absorbed
  (first arrival → last one handled), which on this 2-core machine shares the cores with the router
  and the fake workers;
- ``absorb_per_s_thread``: the same from the learner thread's whole CPU over an update (from one job
  broadcast to the next: its event loop, queue handling and bookkeeping besides the parts above) plus
  the callback's — the parts' sum leaves the loop out. It comes from a run of its own
  (``parts=False``), since the parts' clock reads (a microsecond each on a VM) would count in it.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

from pi2_dist.learner import distributed as dist
from pi2_dist.supervisor import local as local_mode

from . import fake
from .common import BenchConfig, TimedTell

log = logging.getLogger("pi2.bench")


class _Probe:
    """Times the learner's result path from outside (instance attributes shadow its methods)."""

    def __init__(self, learner, parts: bool = True) -> None:
        self.decode_cpu: list[float] = []
        self.codec_wall: list[float] = []
        self.accept_cpu: list[float] = []
        self.assign_cpu: list[float] = []
        self.update_cpu: list[tuple[int, float]] = []
        self._in_broadcast = False
        self.arrive: dict[int, list[float]] = {}
        self.handled: dict[int, list[float]] = {}
        on_result, handle = learner._on_result, learner._handle

        def timed_on_result(sample):
            t = time.perf_counter()
            c = time.thread_time()
            on_result(sample)
            self.decode_cpu.append(time.thread_time() - c)
            self.arrive.setdefault(-1, []).append(t)

        def timed_handle(kind, obj, now):
            if kind != "result":
                return handle(kind, obj, now)
            c = time.thread_time()
            out = handle(kind, obj, now)
            self.accept_cpu.append(time.thread_time() - c)
            self.handled.setdefault(obj.update, []).append(time.perf_counter())
            self.arrive.setdefault(obj.update, [])
            return out

        learner._on_result = timed_on_result
        broadcast, put = learner._broadcast, learner._put
        if not parts:  # the learner thread's whole CPU only: one clock read as each update starts
            def marked_broadcast(b):
                self.update_cpu.append((b.update, time.thread_time()))
                broadcast(b)

            learner._broadcast = marked_broadcast
            self._decode = dist.codec.decode
            return
        learner._handle = timed_handle

        def timed_broadcast(b):  # job + first wave (inside it, or as assign messages): its cost per ticket
            self._in_broadcast = True
            c = time.thread_time()
            self.update_cpu.append((b.update, c))  # the learner thread's CPU clock as each update starts
            try:
                broadcast(b)
            finally:
                self._in_broadcast = False
            self.assign_cpu.append((time.thread_time() - c) / max(1, len(learner.sched.tickets)))

        def timed_put(key, payload):  # later tickets (reassignments): one assign message each
            c = time.thread_time()
            put(key, payload)
            if "/assign/" in key and not self._in_broadcast:
                self.assign_cpu.append(time.thread_time() - c)

        learner._broadcast, learner._put = timed_broadcast, timed_put
        self._decode = decode = dist.codec.decode

        def timed_decode(data, expect=None):  # the codec's share of the callback (the learner calls codec.decode)
            t = time.perf_counter()
            try:
                return decode(data, expect)
            finally:
                self.codec_wall.append(time.perf_counter() - t)

        dist.codec.decode = timed_decode

    def restore(self) -> None:
        dist.codec.decode = self._decode  # (the other wrappers live on the learner instance)


def _med(xs) -> float:
    return statistics.median(xs) if xs else float("nan")


def run_capacity(cfg: BenchConfig, n_workers: int, *, updates: int | None = None, per_worker: int = 1,
                 parts: bool = True) -> dict:
    """One point of the capacity curve: ``n_workers`` fake workers in ``cfg.fake_processes`` processes
    (at most ``cfg.fake_sessions`` Zenoh sessions in all), ``per_worker`` rollouts per worker and update.
    ``parts=False`` times only the callback and the learner thread's whole CPU per update (no clock
    reads around the parts on the learner thread): ``absorb_per_s_thread`` without the probe's cost."""
    from pi2_dist.core import registry

    U = updates or cfg.fake_updates
    task = registry.make(cfg.tiny_task)
    ctx = mp.get_context("spawn")
    run_id = f"bench-cap-{n_workers}-{time.time_ns() % 10**8}"
    procs = []
    with tempfile.TemporaryDirectory(prefix="pi2-bench-cap-") as tmp:
        log_dir = Path(tmp) / "logs"
        log_dir.mkdir()
        try:
            rproc, ep = local_mode.start_router(ctx, log_dir)
            procs.append(rproc)
            P = max(1, min(cfg.fake_processes, n_workers))
            ids = [f"fake-{i}" for i in range(n_workers)]
            for p in range(P):
                share = ids[p::P]
                pr = ctx.Process(target=fake.process_main, name=f"pi2-fake-{p}", daemon=True,
                                 args=(ep, run_id, cfg.tiny_task, share, cfg.fake_rollout_s, task.layout.n_steps,
                                       str(log_dir / f"fake-{p}.log"), max(1, cfg.fake_sessions // P)))
                pr.start()
                procs.append(pr)
            lcfg = dist.LearnerConfig(task=cfg.tiny_task, updates=U + 1, rollouts=n_workers * per_worker, seed=cfg.seed,
                                      out=Path(tmp) / "run", reuse=0, connect=[ep], progress=False, run_id=run_id,
                                      deadline=60.0, verify=0.0, probation=0, max_share=1.0)
            # (the fake workers answer with made-up costs: checks would quarantine every one of them)
            learner = dist.prepare(lcfg)
            timed = TimedTell(learner.opt) if parts else None
            probe = _Probe(learner, parts)
            pi2_log = logging.getLogger("pi2")
            level = pi2_log.level
            pi2_log.setLevel(logging.WARNING)
            t0 = time.perf_counter()
            try:
                learner.run(wait_workers=n_workers, wait_timeout=240.0)
            finally:
                probe.restore()
                pi2_log.setLevel(level)
            joined = len(learner.sched.workers)
            wall = time.perf_counter() - t0
        finally:
            local_mode.stop_processes(procs[1:])
            local_mode.stop_processes(procs[:1])
    measured = [u for u in sorted(learner.timing) if u >= 1]  # update 0 warms up
    upd = [learner.timing[u]["update_s"] for u in measured]
    spans = []
    for u in measured:
        h = probe.handled.get(u, [])
        if len(h) > 1:
            spans.append((len(h), max(h) - min(h)))
    n_msgs = sum(n for n, _ in spans)
    wall_rate = per_worker * n_msgs / sum(s for _, s in spans) if spans and sum(s for _, s in spans) > 0 else float("nan")
    K = n_workers * per_worker
    whole = [c1 - c0 for (u0, c0), (u1, c1) in zip(probe.update_cpu, probe.update_cpu[1:]) if u0 >= 1 and u1 == u0 + 1]
    thread_s = _med(probe.decode_cpu) / per_worker + _med(whole) / (K + 1)
    if not parts:
        return {"workers": n_workers, "rollouts_per_result": per_worker, "joined": joined,
                "thread_cpu_per_result_us": round(1e6 * thread_s, 2), "absorb_per_s_thread": round(1.0 / thread_s, 1)}
    per_msg = _med(probe.decode_cpu) + _med(probe.accept_cpu) + _med(probe.assign_cpu)
    tell = _med(timed.times[1:])
    sessions = min(n_workers, P * max(1, cfg.fake_sessions // P))
    return {
        "workers": n_workers, "sessions": sessions, "joined": joined, "rollouts_per_update": K + 1,
        "rollouts_per_result": per_worker, "fake_rollout_ms": 1e3 * cfg.fake_rollout_s,
        "update_ms": round(1e3 * _med(upd), 3), "update_ms_p90": round(1e3 * sorted(upd)[int(0.9 * len(upd))], 3) if upd else None,
        "overhead_ms": round(1e3 * (_med(upd) - cfg.fake_rollout_s * (-(-(K + 1) // n_workers))), 3),
        "decode_us": round(1e6 * _med(probe.decode_cpu), 2), "codec_us": round(1e6 * _med(probe.codec_wall), 2),
        "accept_us": round(1e6 * _med(probe.accept_cpu), 2),
        "assign_put_us": round(1e6 * _med(probe.assign_cpu), 2), "tell_ms": round(1e3 * tell, 3),
        "cpu_per_result_us": round(1e6 * (per_msg / per_worker + tell / (K + 1)), 2),
        "absorb_per_s_cpu": round(1.0 / (per_msg / per_worker + tell / (K + 1)), 1),
        "absorb_per_s_wall": round(wall_rate, 1),
        "probed_thread_cpu_per_result_us": round(1e6 * thread_s, 2),  # (the learner thread's whole CPU, the
        # parts' clock reads included; a run with parts=False gives it without them)
        "results_per_s_end_to_end": round((K + 1) / _med(upd), 1),
        "run_s": round(wall, 2),
        "dropped": learner.rejects.snapshot(),
    }
