"""Lightweight fake workers: many Zenoh sessions in one process, speaking the real protocol.

Each fake worker has its own liveliness token (the real capabilities key) and its own subscriber to
its assignments (decoded and validated with the real codec), on a Zenoh session of its own — or, past
``max_sessions`` per process, shared by ``ceil(n / max_sessions)`` fake workers (opening many hundred
client sessions against one router is slow: every new session's declarations reach all the others).
Every session also subscribes to the run's job broadcast and decodes it for the first wave of
assignments it carries (the fakes simulate nothing). An assignment of ``n`` rollouts is answered
``n × rollout_s`` seconds later with a real, encoded :class:`~pi2_dist.protocol.codec.Result` (zero
costs, status ``ok``) put with BLOCK congestion control, exactly as a worker would. A single sender
thread per process keeps the replies on time without a thread per session.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import signal
import threading
import time

import numpy as np

log = logging.getLogger("pi2.bench.fake")


class FakeFleet:
    """``ids`` fake workers of run ``run_id`` on ``endpoint``, answering after ``rollout_s`` per rollout."""

    def __init__(self, endpoint: str, run_id: str, task: str, ids: list[str], *, rollout_s: float, n_steps: int,
                 max_sessions: int = 1 << 30) -> None:
        self.endpoint, self.run_id, self.task = endpoint, run_id, task
        self.max_sessions = max(1, int(max_sessions))
        self.ids, self.rollout_s, self.n_steps = list(ids), float(rollout_s), int(n_steps)
        self.stop = threading.Event()
        self._heap: list = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._decl: list = []
        self.sessions: list = []
        self.jobs = 0
        self.sent = 0
        self.rejected = 0

    def open(self) -> None:
        from pi2_dist.protocol import keys
        from pi2_dist.transport.session import make_config, open_session

        per = -(-len(self.ids) // self.max_sessions)  # fake workers per session
        for g in range(0, len(self.ids), per):
            s = open_session(make_config("client", connect=[self.endpoint]), what="fake workers",
                             endpoints=[self.endpoint], give_up=30.0, should_stop=self.stop.is_set)
            if s is None:
                return
            self.sessions.append(s)
            self._decl.append(s.declare_subscriber(keys.job(self.run_id), self._job_cb(s, set(self.ids[g:g + per]))))
            for wid in self.ids[g:g + per]:
                self._decl.append(s.declare_subscriber(keys.assign(self.run_id, wid), self._assign_cb(s, wid)))
                caps = keys.Capabilities(wid, "sim", 1024, (self.task,), waves=True)
                self._decl.append(s.liveliness().declare_token(keys.worker_token(caps)))

    def _job_cb(self, session, mine: set[str]):
        from pi2_dist.protocol import codec

        def on_job(sample) -> None:
            data = sample.payload.to_bytes()
            try:
                job = codec.decode(data, codec.Job)
            except codec.CodecError:
                self.rejected += 1
                return
            self.jobs += 1
            for a in codec.wave_assignments(job, codec.digest(data), mine):
                self._schedule(session, a.worker, a)

        return on_job

    def _schedule(self, session, wid: str, a) -> None:
        due = time.monotonic() + self.rollout_s * len(a.indices)
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._seq), session, wid, a, time.time()))
            self._cv.notify()

    def _assign_cb(self, session, wid: str):
        from pi2_dist.protocol import codec

        def on_assign(sample) -> None:
            try:
                a = codec.decode(sample.payload.to_bytes(), codec.Assign)
            except codec.CodecError:
                self.rejected += 1
                return
            if a.worker != wid:
                self.rejected += 1
                return
            self._schedule(session, wid, a)

        return on_assign

    def _send(self, session, wid: str, a, t0: float) -> None:
        from pi2_dist.protocol import codec, keys
        from pi2_dist.transport.session import put

        n = len(a.indices)
        t1 = time.time()
        msg = codec.Result(a.run, a.epoch, a.update, wid, a.ticket, a.indices, np.zeros((n, self.n_steps)), np.zeros(n),
                           ("ok",) * n, ("",) * n, {}, np.full(n, t0), np.full(n, max(t1, t0)), a.job)
        put(session, keys.result(a.run, wid), codec.encode(msg))
        self.sent += 1

    def serve(self) -> None:
        """Send due replies until :attr:`stop` is set."""
        while not self.stop.is_set():
            with self._cv:
                if not self._heap:
                    self._cv.wait(0.1)
                    continue
                wait = self._heap[0][0] - time.monotonic()
                if wait > 0:
                    self._cv.wait(min(wait, 0.1))
                    continue
                _, _, s, wid, a, t0 = heapq.heappop(self._heap)
            try:
                self._send(s, wid, a, t0)
            except Exception:  # a closed session at shutdown
                log.exception("fake reply failed")

    def close(self) -> None:
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except Exception:
                pass
        for s in self.sessions:
            try:
                s.close()
            except Exception:
                pass


def process_main(endpoint: str, run_id: str, task: str, ids: list[str], rollout_s: float, n_steps: int,
                 log_path: str | None = None, max_sessions: int = 1 << 30) -> None:
    """Entry point of a spawned process holding ``len(ids)`` fake workers (stopped by SIGTERM)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    handlers = [logging.FileHandler(log_path)] if log_path else None
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        handlers=handlers)
    fleet = FakeFleet(endpoint, run_id, task, ids, rollout_s=rollout_s, n_steps=n_steps, max_sessions=max_sessions)
    signal.signal(signal.SIGTERM, lambda *_: fleet.stop.set())
    try:
        fleet.open()
        fleet.serve()
    finally:
        fleet.close()
