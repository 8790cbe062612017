"""The worker's queue of assignments, fair between the runs it serves.

A worker on a shared fleet serves every learner on the network. Its assignments wait in one queue
per run, and the main thread takes them **in turn**: each run with waiting work gets its next
assignment before any run gets a second one (round robin over runs, in the order they first had
work waiting). A run that queues many assignments at once — a large K, reassigned tickets, a
learner catching up — therefore delays another run by at most one of its assignments, and no run
waits while another has more than its turn. Within a run the order is first come, first served.

The bound is on the total, and admission is fair too: when ``maxsize`` assignments are waiting, a
new one of a run that has fewer waiting than the run with most pushes out that run's newest
(:meth:`FairQueue.put_nowait` returns it, for the caller to count as dropped); otherwise the new one
is refused (:class:`queue.Full`). A run that floods a worker therefore only ever drops its own.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from queue import Empty, Full


class FairQueue:
    """Bounded, thread-safe; items are ``(run, item)`` internally, handed out round robin by run."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self._runs: OrderedDict[str, deque] = OrderedDict()  # runs with waiting work, next turn first
        self._n = 0
        self._cond = threading.Condition()

    def qsize(self) -> int:
        with self._cond:
            return self._n

    def put_nowait(self, run: str, item):
        """Queue ``item``; returns the item pushed out to make room (or ``None``), raises
        :class:`queue.Full` if ``item`` itself is refused."""
        evicted = None
        with self._cond:
            if self._n >= self.maxsize:
                longest = max(self._runs, key=lambda r: len(self._runs[r]))
                mine = len(self._runs.get(run, ()))
                if mine + 1 >= len(self._runs[longest]):
                    raise Full
                lq = self._runs[longest]
                evicted = lq.pop()
                self._n -= 1
                if not lq:
                    del self._runs[longest]
            q = self._runs.get(run)
            if q is None:  # a run that had nothing waiting joins the end of the rotation
                q = self._runs[run] = deque()
            q.append(item)
            self._n += 1
            self._cond.notify()
        return evicted

    def get(self, timeout: float | None = None):
        """The next run's oldest assignment; that run then goes to the end of the rotation."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._n:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise Empty
                self._cond.wait(left)
            return self._take()

    def get_nowait(self):
        with self._cond:
            if not self._n:
                raise Empty
            return self._take()

    def _take(self):
        run, q = next(iter(self._runs.items()))
        item = q.popleft()
        self._n -= 1
        if q:
            self._runs.move_to_end(run)
        else:
            del self._runs[run]
        return item
