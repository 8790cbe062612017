"""The reference scheduler: the rules of :mod:`pi2_dist.learner.scheduler` written plainly.

Kept verbatim from before the indexed rewrite so that tests can check the fast
:class:`~pi2_dist.learner.scheduler.Scheduler` against it event by event. Not used by the service.
"""

from __future__ import annotations

import math

import numpy as np

from pi2_dist.protocol.codec import Result
from pi2_dist.protocol.keys import Capabilities
from pi2_dist.learner.scheduler import AcceptedRollout, Stats, Ticket, WorkerState


class ReferenceScheduler:
    """The plain reference of :class:`~pi2_dist.learner.scheduler.Scheduler`: the same rules and results,
    written as scans over every ticket and worker (O(W) per result, O(W²) per update). Used by tests only
    (``tests/test_scheduler_fast.py`` drives both with the same random events) and by
    ``tests/support/bench_scheduler.py``; keep it unchanged unless the rules change, then change both.

    Bookkeeping of one run's updates.

    Args:
        task: the task name (workers must advertise it).
        n_steps: N, the length of q rows a result must carry.
        deadline_min: the smallest deadline of a ticket, seconds.
        slack: a ticket's deadline is at least ``slack × n × (measured seconds per rollout)``.
        rollout_time: expected seconds per rollout before any is measured (robots: the movement).
    """

    def __init__(self, task: str, n_steps: int, *, deadline_min: float = 5.0, slack: float = 4.0,
                 rollout_time: float = 0.01, robot_time: float = 0.0) -> None:
        self.task = task
        self.n_steps = n_steps
        self.deadline_min = float(deadline_min)
        self.slack = float(slack)
        self.rollout_time = float(rollout_time)
        self.robot_time = float(robot_time)
        self.workers: dict[str, WorkerState] = {}
        self.tickets: dict[int, Ticket] = {}
        self.next_ticket = 1
        self.update = -1
        self.order: dict[int, int] = {}  # rollout index -> position in the batch
        self.pending: set[int] = set()
        self.done: dict[int, AcceptedRollout] = {}
        self.stats = Stats()

    # --- membership ----------------------------------------------------------------------------
    def worker_up(self, caps: Capabilities) -> None:
        w = self.workers.get(caps.worker)
        if w is None:
            self.workers[caps.worker] = WorkerState(caps)
        else:
            w.caps = caps

    def worker_down(self, worker: str) -> int:
        """Forget a worker; returns how many of its rollouts went back to the pool."""
        if worker not in self.workers:
            return 0
        del self.workers[worker]
        n = self._void(lambda t: t.worker == worker)
        if n:
            self.stats.lost += 1
        return n

    def alive(self) -> list[Capabilities]:
        return [w.caps for w in self.workers.values()]

    def eligible_count(self) -> int:
        return sum(1 for w in self.workers.values() if w.caps.supports(self.task) and not w.declined)

    # --- an update ---------------------------------------------------------------------------------
    def begin(self, update: int, indices) -> None:
        """Open update ``update`` with rollouts ``indices`` (older tickets become stale)."""
        for t in self.tickets.values():
            if t.state == "active":
                t.state = "voided"
        self.tickets.clear()
        self.update = int(update)
        self.order = {int(i): k for k, i in enumerate(indices)}
        self.pending = set(self.order)
        self.done = {}

    @property
    def complete(self) -> bool:
        return len(self.done) == len(self.order)

    def inflight(self, worker: str) -> int:
        return sum(len(t.indices) for t in self.tickets.values() if t.state == "active" and t.worker == worker)

    def _deadline(self, w: WorkerState, n: int) -> float:
        est = w.est if w.est is not None else (self.robot_time if w.caps.kind == "robot" else self.rollout_time)
        if w.caps.kind == "robot":
            est = max(est, self.robot_time)
        return max(self.deadline_min, self.slack * n * est)

    def _usable(self, w: WorkerState, now: float) -> bool:
        return not w.stalled or now >= w.retry_at

    def _issue(self, w: WorkerState, take: tuple[int, ...], now: float, backup_of: int | None = None) -> Ticket:
        t = Ticket(self.next_ticket, w.caps.worker, take, now, now + self._deadline(w, len(take)), backup_of=backup_of)
        self.next_ticket += 1
        self.tickets[t.ticket] = t
        return t

    def assign(self, now: float) -> list[Ticket]:
        """New tickets for the pending rollouts, and backups of suspect workers' tickets for idle
        workers (possibly none)."""
        eligible = [w for w in self.workers.values() if w.caps.supports(self.task) and not w.declined]
        free = {w.caps.worker: w.caps.concurrency - self.inflight(w.caps.worker) for w in eligible}
        cands = [w for w in eligible if free[w.caps.worker] > 0]
        if not self.pending:
            return self._backups(cands, free, now)
        fresh = [w for w in cands if self._usable(w, now)]
        # a stalled worker in its cool-off gets work only if no usable worker exists at all: one that is
        # merely busy (at its concurrency) frees up soon, a stalled one may never deliver
        cands = fresh if fresh or any(self._usable(w, now) for w in eligible) else cands
        if not cands:
            return []
        cands.sort(key=lambda w: (self.inflight(w.caps.worker), w.caps.worker))
        queue = sorted(self.pending, key=self.order.__getitem__)
        out = []
        for k, w in enumerate(cands):
            if not queue:
                break
            share = min(math.ceil(len(queue) / (len(cands) - k)), free[w.caps.worker])
            take, queue = tuple(queue[:share]), queue[share:]
            self.pending.difference_update(take)
            out.append(self._issue(w, take, now))
        return out

    def _backups(self, cands: list[WorkerState], free: dict[str, int], now: float) -> list[Ticket]:
        """Nothing pending: copy the open tickets of suspect workers (they missed a deadline before)
        to idle, trusted workers. The first result wins; the other ticket is voided."""
        suspects = [t for t in self.tickets.values() if t.state == "active" and not t.backed and t.backup_of is None
                    and self.workers.get(t.worker) is not None and self.workers[t.worker].penalty > 0]
        idle = sorted((w for w in cands if self.inflight(w.caps.worker) == 0 and not w.stalled and w.penalty == 0),
                      key=lambda w: w.caps.worker)
        out = []
        for t in sorted(suspects, key=lambda t: t.ticket):
            w = next((w for w in idle if free[w.caps.worker] >= len(t.indices)), None)
            if w is None:
                break
            idle.remove(w)
            t.backed = True
            self.stats.backups += 1
            out.append(self._issue(w, t.indices, now, backup_of=t.ticket))
        return out

    def expire(self, now: float) -> list[Ticket]:
        """Void the tickets past their deadline; their workers become stalled."""
        late = [t for t in self.tickets.values() if t.state == "active" and now > t.deadline]
        for t in late:
            self._missed(t.worker, now)
            self.stats.expired += 1
        gone = {t.ticket for t in late}
        self._void(lambda t: t.ticket in gone)
        return late

    def _missed(self, worker: str, now: float) -> None:
        w = self.workers.get(worker)
        if w is not None:
            w.stalled = True
            w.penalty += 1
            w.retry_at = now + self.deadline_min * 2.0 ** min(w.penalty - 1, 6)  # doubling cool-off

    def decline(self, worker: str, ticket: int) -> bool:
        t = self.tickets.get(ticket)
        if t is None or t.worker != worker or t.state != "active":
            return False
        w = self.workers.get(worker)
        if w is not None:
            w.declined = True
        self._void(lambda x: x is t)
        return True

    def _void(self, pred) -> int:
        """Void the active tickets matching ``pred``; their rollouts that no other active ticket
        covers go back to the pending pool. Returns how many went back."""
        n = 0
        for t in self.tickets.values():
            if t.state == "active" and pred(t):
                t.state = "voided"
        covered = {i for t in self.tickets.values() if t.state == "active" for i in t.indices}
        back = set(self.order) - set(self.done) - covered - self.pending
        n = len(back)
        self.pending.update(back)
        self.stats.reassigned += n
        return n

    # --- results -------------------------------------------------------------------------------------
    def accept(self, r: Result, now: float) -> str | None:
        """Take a (validated) result of this run; returns None, or the reason it was dropped."""
        w = self.workers.get(r.worker)
        if r.update != self.update:
            return "stale" if r.update < self.update else "future"
        t = self.tickets.get(r.ticket)
        if t is None:
            return "unknown_ticket"
        if t.worker != r.worker:
            return "wrong_worker"
        if w is not None and tuple(r.indices) == t.indices and t.state != "done":
            w.stalled = False  # it is alive and delivering its own work, late or not (a replay of a done
            # ticket says nothing of its speed: anyone holding its result can send it again)
            per = max(now - t.issued, 0.0) / len(t.indices)  # and we learn its speed
            w.est = per if w.est is None else 0.7 * w.est + 0.3 * per
        if t.state == "done":
            # rollouts are pure functions of the job: a second, *different* result for a done ticket means a peer
            # on the network publishes altered results (only authentication, transport/secure.py, stops that)
            same = tuple(r.indices) == t.indices and all(
                self.done.get(i) is not None and np.array_equal(r.q[k], self.done[i].q)
                and float(r.phi[k]) == self.done[i].phi for k, i in enumerate(t.indices))
            return "duplicate" if same else "conflict"
        if t.state == "voided":
            self.stats.late += 1
            return "late"
        if tuple(r.indices) != t.indices:
            return "mismatch"
        if r.q.shape[1] != self.n_steps:
            return "shape"
        if any(i in self.done for i in t.indices):  # cannot happen by construction; refuse anyway
            return "duplicate"
        t.state = "done"
        for other in self.tickets.values():  # the losing copy of a backed-up ticket
            if other.state == "active" and set(other.indices) & set(t.indices):
                other.state = "voided"
                if t.backup_of == other.ticket:  # the suspect lost again: as good as a missed deadline
                    self._missed(other.worker, now)
        for k, i in enumerate(t.indices):
            self.done[i] = AcceptedRollout(r.q[k], float(r.phi[k]), r.status[k], r.reason[k],
                               {m: float(v[k]) for m, v in r.metrics.items()}, float(r.start[k]), float(r.end[k]),
                               r.worker)
        if w is not None:
            if t.backup_of is None:
                w.penalty = 0  # on time with its own ticket: trusted again
            w.rollouts += len(t.indices)
        return None

    def rows(self) -> list[tuple[int, AcceptedRollout]]:
        """Accepted rollouts in batch order (call when :attr:`complete`)."""
        return sorted(self.done.items(), key=lambda kv: self.order[kv[0]])
