"""What a worker says of itself to ``pi2 status`` (:class:`~pi2_dist.protocol.status.WorkerStatus`).

The main thread records every assignment it ran (:meth:`Meter.record`); a status query, answered on a
Zenoh thread, reads the last :data:`WINDOW` seconds of them (:meth:`Meter.window`). Both sides take
the meter's lock; the record is bounded in time and in length.
"""

from __future__ import annotations

import threading
import time
from collections import deque

WINDOW = 10.0  # seconds of history behind rollouts/s and busy
MAX_RECORDS = 4096  # assignments kept (a worker running more than this in WINDOW s reports a shorter window)


class Meter:
    def __init__(self, window: float = WINDOW) -> None:
        self.window_s = float(window)
        self.started = time.monotonic()
        self._done: deque[tuple[float, float, int, str]] = deque(maxlen=MAX_RECORDS)  # start, end, rollouts, run
        self._lock = threading.Lock()
        self._running: float | None = None  # start of the assignment running now

    def begin(self, start: float) -> None:
        """An assignment started (it counts as busy time before it ends: a robot's may take minutes)."""
        with self._lock:
            self._running = start

    def record(self, start: float, end: float, rollouts: int, run: str) -> None:
        with self._lock:
            self._done.append((start, end, rollouts, run))
            self._running = None

    def window(self, now: float | None = None) -> tuple[float, float, tuple[str, ...]]:
        """``(rollouts/s, busy share, runs served)`` over the last window (or since the start, if shorter)."""
        now = time.monotonic() if now is None else now
        lo = max(now - self.window_s, self.started)
        with self._lock:
            while self._done and self._done[0][1] < lo:
                self._done.popleft()
            recs = list(self._done)
            running = self._running
        if len(recs) == MAX_RECORDS:  # full: the window is what the records cover
            lo = max(lo, recs[0][0])
        span = max(now - lo, 1e-3)
        busy = sum(max(0.0, min(e, now) - max(s, lo)) for s, e, _, _ in recs)
        if running is not None:
            busy += max(0.0, now - max(running, lo))
        n = sum(k for s, e, k, _ in recs if e >= lo)
        runs = tuple(dict.fromkeys(r for _, _, _, r in reversed(recs)))[:64]  # most recently served first
        return n / span, min(1.0, busy / span), runs
