"""Sharing one update's rollouts among the live workers: pure bookkeeping, no transport, no clock.

Rules (the determinism of the run never depends on them: a rollout's result is a pure function of
``(seed, update, index, θ, σ)``, whoever computes it):

- Every assignment is a *ticket*: a worker, some rollout indices of the open update, a deadline.
  Only the ticket's own worker can complete it, once; a result for a voided ticket is *late* and is
  dropped (counted), so no rollout is ever counted twice.
- Pending rollouts are split evenly among eligible workers (task supported, free capacity; a worker
  with concurrency 1 gets one rollout at a time).
- A worker whose token vanishes loses its tickets at once; a ticket past its deadline is voided and
  its worker is marked *stalled*: used only when no one else can take work, until it delivers
  something or a cool-off (doubling with each missed deadline) has passed. Voided rollouts go
  back to the pending pool.
- A worker that missed a deadline stays *suspect* until it delivers on time: once nothing is
  pending, an idle trusted worker gets a backup copy of a suspect's ticket, and the first result
  wins (a never-delivering peer costs at most the backup's compute time, not a deadline). (A worker frozen for longer than the Zenoh lease loses its
  token and comes back as a new member when it resumes.)
- With ``guard_newcomers`` (the learner's setting), a worker that has not delivered yet is a
  *newcomer*: workers that have delivered go first, at most as many newcomers as them get tickets at
  once, and a newcomer's ticket is a suspect once a fifth of its deadline has passed; before anyone
  has delivered, every idle worker gets a copy of a held ticket. A flood of tokens that never deliver
  then costs backups rather than deadlines.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from pi2_dist.protocol.codec import Result
from pi2_dist.protocol.keys import Capabilities


@dataclass
class Ticket:
    ticket: int
    worker: str
    indices: tuple[int, ...]
    issued: float
    deadline: float  # absolute, same clock as ``now``
    state: str = "active"  # active | done | voided
    backup_of: int | None = None  # a copy of a suspect worker's ticket given to an idle worker
    backed: bool = False  # a backup of this ticket was issued


@dataclass
class AcceptedRollout:
    """One accepted rollout: q ``(N,)``, its terminal cost and what the worker reported."""

    q: np.ndarray
    phi: float
    status: str
    reason: str
    metrics: dict[str, float]
    start: float
    end: float
    worker: str


@dataclass
class WorkerState:
    caps: Capabilities
    stalled: bool = False
    retry_at: float = 0.0  # a stalled worker is tried again (as a fresh one) from this time on
    penalty: int = 0  # consecutive missed deadlines: the cool-off doubles with each, and the worker is a
    # *suspect* (its tickets get backups on idle workers) until it delivers on time again
    declined: bool = False  # refused this run's task
    est: float | None = None  # seconds per rollout, measured (None: not yet)
    rollouts: int = 0  # rollouts accepted from it


@dataclass
class Stats:
    reassigned: int = 0  # rollouts taken back from a worker (lost, stalled or declined)
    expired: int = 0  # tickets past their deadline
    lost: int = 0  # workers whose token vanished while they held work
    late: int = 0  # results for voided tickets (dropped)
    backups: int = 0  # tickets of suspect workers copied to idle workers
    dropped: dict[str, int] = field(default_factory=dict)


NEWCOMER_WAIT = 0.2  # (guard_newcomers) share of its deadline a newcomer's ticket runs before a backup


class _Penalty:
    """``penalty`` of a :class:`_Tracked` worker: every write (the scheduler's or a caller's) is reported to
    the scheduler that holds the worker, so it knows the suspects' tickets without scanning the fleet."""

    def __get__(self, w: WorkerState | None, owner: type | None = None) -> int:
        return 0 if w is None else w.__dict__["_penalty"]  # (0: the dataclass default)

    def __set__(self, w: WorkerState, value: int) -> None:
        w.__dict__["_penalty"] = value
        watch = w.__dict__.get("watch")
        if watch is not None:
            watch(w)


class _Tracked(WorkerState):
    """The :class:`WorkerState` a :class:`Scheduler` keeps: the same fields, ``penalty`` watched."""

    penalty = _Penalty()


class Scheduler:
    """Bookkeeping of one run's updates.

    The rules are those of the module docstring; the reference scheduler of the tests (``tests/support/scheduler_reference.py``)
    states them as plain scans over all tickets and workers, and this class gives the same results
    (``tests/test_scheduler_fast.py``) from indexes kept up to date as tickets open and close. Costs
    (W workers, n rollouts of the ticket): ``accept`` O(n), ``expire`` O(log T) per ticket it voids and
    O(1) when none is due, ``assign`` O(F log F) over the F workers with free capacity while rollouts are
    pending and O(1) when none is (O(W) only while a suspect's ticket waits for a backup); :meth:`begin`
    is O(W + K). The indexes:

    - ``_by_worker`` worker → ids of its *active* tickets, ``_inflight`` worker → rollouts in them;
    - ``_free`` the workers with free capacity (concurrency − in flight > 0);
    - ``_by_index`` rollout index → ids of the active tickets covering it (one, or two while a
      suspect's ticket and its backup copy, with the same indices, are both active). A rollout of the
      open update is exactly one of pending, done or covered, so voiding a ticket puts back just its
      indices left uncovered (the reference recomputes this over all tickets);
    - ``_deadlines`` a heap of (deadline, ticket id) of issued tickets, entries of closed tickets
      (and the first entry of a restarted ticket) dropped lazily when they reach the top;
    - ``_queue`` a heap of (batch position, index) holding exactly :attr:`pending`;
    - ``_penalized`` the workers whose ``penalty`` > 0 (suspects), ``_suspects`` the active tickets that
      may get a backup: neither a backup nor backed, of a penalized worker (both kept up to date by
      :meth:`_penalty_set`, which :class:`_Tracked` calls on every write of ``penalty``).

    Every ticket opens through :meth:`_issue` and closes through :meth:`_close` (the only writers of
    ``Ticket.state`` besides :meth:`begin`); a new method that changes tickets must use them. The
    workers' ``stalled`` and ``declined`` are read live, never cached.

    Args:
        task: the task name (workers must advertise it).
        n_steps: N, the length of q rows a result must carry.
        deadline_min: the smallest deadline of a ticket, seconds.
        slack: a ticket's deadline is at least ``slack × n × (measured seconds per rollout)``.
        rollout_time: expected seconds per rollout before any is measured (robots: the movement).
        max_share: no worker holds (in flight plus done) more than this fraction of an update's
            rollouts while another worker could take them (1.0: no cap); with ``guard_newcomers``,
            another worker that has delivered.
        guard_newcomers: a worker that has not delivered a rollout yet is a newcomer: while workers
            that have are at hand, at most as many newcomers as them get tickets at once, after them,
            and a newcomer's tickets are suspects (backed up on an idle proven worker once nothing is
            pending) — so tokens that never deliver cost backups, not deadlines.
    """

    def __init__(self, task: str, n_steps: int, *, deadline_min: float = 5.0, slack: float = 4.0,
                 rollout_time: float = 0.01, robot_time: float = 0.0, max_share: float = 1.0,
                 guard_newcomers: bool = False) -> None:
        self.guard_newcomers = bool(guard_newcomers)
        self._rotation = 0
        if not 0.0 < max_share <= 1.0:
            raise ValueError(f"max_share must be in (0, 1], got {max_share}")
        self.max_share = float(max_share)
        self.task = task
        self.n_steps = n_steps
        self.deadline_min = float(deadline_min)
        self.slack = float(slack)
        self.rollout_time = float(rollout_time)
        self.robot_time = float(robot_time)
        self.workers: dict[str, WorkerState] = {}
        self.tickets: dict[int, Ticket] = {}  # every ticket of the open update, whatever its state
        self.next_ticket = 1
        self.update = -1
        self.order: dict[int, int] = {}  # rollout index -> position in the batch
        self.pending: set[int] = set()  # read-only outside this class (``_queue`` mirrors it)
        self.done: dict[int, AcceptedRollout] = {}
        self.stats = Stats()
        self._by_worker: dict[str, set[int]] = {}  # worker -> active ticket ids (no empty sets)
        self._inflight: dict[str, int] = {}  # worker -> rollouts in its active tickets (no zeros)
        self._free: set[str] = set()  # known workers with concurrency - inflight > 0
        self._by_index: dict[int, set[int]] = {}  # rollout index -> active ticket ids (no empty sets)
        self._deadlines: list[tuple[float, int]] = []  # heap (deadline, ticket id), lazily pruned
        self._queue: list[tuple[int, int]] = []  # heap (batch position, index), exactly ``pending``
        self._suspects: set[int] = set()  # active tickets that may get a backup
        self._penalized: set[str] = set()  # known workers with penalty > 0
        self._held: dict[str, int] = {}  # worker -> rollouts of the open update it delivered (max_share)

    # --- membership ----------------------------------------------------------------------------
    def worker_up(self, caps: Capabilities) -> None:
        w = self.workers.get(caps.worker)
        if w is None:
            w = self.workers[caps.worker] = _Tracked(caps)
            w.watch = self._penalty_set
        else:
            w.caps = caps
        self._refresh_free(caps.worker)

    def worker_down(self, worker: str) -> int:
        """Forget a worker; returns how many of its rollouts went back to the pool."""
        if worker not in self.workers:
            return 0
        self.workers.pop(worker).watch = None
        self._free.discard(worker)
        self._penalized.discard(worker)
        n = self._void([self.tickets[i] for i in self._by_worker.get(worker, ())])
        if n:
            self.stats.lost += 1
        return n

    def alive(self) -> list[Capabilities]:
        return [w.caps for w in self.workers.values()]

    def _eligible(self, w: WorkerState) -> bool:
        return w.caps.supports(self.task) and not w.declined

    def eligible_count(self) -> int:
        return sum(1 for w in self.workers.values() if self._eligible(w))

    # --- an update ---------------------------------------------------------------------------------
    def begin(self, update: int, indices, known: dict[int, AcceptedRollout] | None = None) -> None:
        """Open update ``update`` with rollouts ``indices`` (older tickets become stale); ``known``:
        rows already at hand (an update replayed after a rollback keeps its honest results)."""
        for ids in self._by_worker.values():
            for i in ids:
                self.tickets[i].state = "voided"
        self.tickets.clear()
        self._by_worker.clear()
        self._inflight.clear()
        self._by_index.clear()
        self._deadlines.clear()
        self._suspects.clear()
        self._free = {name for name, w in self.workers.items() if w.caps.concurrency > 0}
        self.update = int(update)
        self.order = {int(i): k for k, i in enumerate(indices)}
        self.done = {int(i): r for i, r in (known or {}).items() if int(i) in self.order}
        self.pending = set(self.order) - self.done.keys()
        self._queue = [(k, i) for i, k in self.order.items() if i in self.pending]
        heapq.heapify(self._queue)
        self._held = {}
        for r in self.done.values():
            self._held[r.worker] = self._held.get(r.worker, 0) + 1

    @property
    def complete(self) -> bool:
        return len(self.done) == len(self.order)

    def inflight(self, worker: str) -> int:
        return self._inflight.get(worker, 0)

    def _deadline(self, w: WorkerState, n: int) -> float:
        est = w.est if w.est is not None else (self.robot_time if w.caps.kind == "robot" else self.rollout_time)
        if w.caps.kind == "robot":
            est = max(est, self.robot_time)
        return max(self.deadline_min, self.slack * n * est)

    def _usable(self, w: WorkerState, now: float) -> bool:
        return not w.stalled or now >= w.retry_at

    # --- the indexes: every ticket opens in _issue and closes in _close ---------------------------------
    def _refresh_free(self, worker: str) -> None:
        w = self.workers.get(worker)
        if w is not None and w.caps.concurrency - self._inflight.get(worker, 0) > 0:
            self._free.add(worker)
        else:
            self._free.discard(worker)

    def _penalty_set(self, w: WorkerState) -> None:
        """``w.penalty`` was written: it is a suspect, and its active own tickets are, iff it is > 0."""
        name = w.caps.worker
        if self.workers.get(name) is not w:
            return  # a worker that left
        ids = self._by_worker.get(name, ())
        if w.penalty > 0:
            self._penalized.add(name)
            self._suspects.update(i for i in ids if not self.tickets[i].backed and self.tickets[i].backup_of is None)
        else:
            self._penalized.discard(name)
            self._suspects.difference_update(ids)

    def _issue(self, w: WorkerState, take: tuple[int, ...], now: float, backup_of: int | None = None) -> Ticket:
        tid, name = self.next_ticket, w.caps.worker
        t = Ticket(tid, name, take, now, now + self._deadline(w, len(take)), backup_of=backup_of)
        self.next_ticket = tid + 1
        self.tickets[tid] = t
        ids = self._by_worker.get(name)
        if ids is None:
            self._by_worker[name] = {tid}
        else:
            ids.add(tid)
        n = self._inflight[name] = self._inflight.get(name, 0) + len(take)
        if w.caps.concurrency - n <= 0:
            self._free.discard(name)
        by_index = self._by_index
        for i in take:
            cover = by_index.get(i)
            if cover is None:
                by_index[i] = {tid}
            else:
                cover.add(tid)
        heapq.heappush(self._deadlines, (t.deadline, tid))
        if backup_of is None and (name in self._penalized or (self.guard_newcomers and w.rollouts == 0)):
            self._suspects.add(tid)
        return t

    def _close(self, t: Ticket, state: str) -> tuple[list[int], set[int]]:
        """Move active ticket ``t`` to ``state`` (done | voided). Returns its indices that no active ticket
        covers any more, and the ids of the active tickets that still cover some of its indices."""
        t.state = state
        self._suspects.discard(t.ticket)
        ids = self._by_worker[t.worker]
        ids.discard(t.ticket)
        if not ids:
            del self._by_worker[t.worker]
        left = self._inflight[t.worker] - len(t.indices)
        if left:
            self._inflight[t.worker] = left
        else:
            del self._inflight[t.worker]
        self._refresh_free(t.worker)
        uncovered, others = [], set()
        for i in t.indices:
            cover = self._by_index[i]
            cover.discard(t.ticket)
            if cover:
                others.update(cover)
            else:
                del self._by_index[i]
                uncovered.append(i)
        return uncovered, others

    def _to_pending(self, indices: Iterable[int]) -> int:
        """Put back the given indices that are neither done, pending nor covered; returns how many."""
        back = {i for i in indices if i not in self._by_index and i not in self.done and i not in self.pending}
        for i in back:
            heapq.heappush(self._queue, (self.order[i], i))
        self.pending.update(back)
        return len(back)

    # --- assignment ------------------------------------------------------------------------------------
    def assign(self, now: float) -> list[Ticket]:
        """New tickets for the pending rollouts, and backups of suspect workers' tickets for idle
        workers (possibly none)."""
        if not self.pending:
            return self._backups(now)
        workers = self.workers
        task = self.task
        cands = [w for w in (workers[name] for name in self._free) if w.caps.supports(task) and not w.declined]
        fresh = [w for w in cands if not w.stalled or now >= w.retry_at]  # _usable
        # a stalled worker in its cool-off gets work only if no usable worker exists at all: one that is
        # merely busy (at its concurrency) frees up soon, a stalled one may never deliver
        if not fresh and any(self._eligible(w) and self._usable(w, now) for w in workers.values()):
            return []
        cands = fresh or cands
        if self.guard_newcomers:
            proven = [w for w in cands if w.rollouts > 0]
            if proven:
                # newcomers that never missed first, in a rotating order: a name early in the alphabet
                # gives a flood of tokens no precedence over a worker that joined among them
                fresh_ones = [w for w in cands if w.rollouts == 0]
                self._rotation = (self._rotation + 1) % max(1, len(fresh_ones))
                fresh_ones = fresh_ones[self._rotation:] + fresh_ones[:self._rotation]
                fresh_ones.sort(key=lambda w: (w.penalty > 0, w.est is None))  # (a stable sort keeps the rotation;
                # one that has answered a ticket of its own, even late, before the untried)
                cands = proven + fresh_ones[:len(proven)]
        if not cands:
            return []
        inflight = self._inflight
        free = {w.caps.worker: w.caps.concurrency - inflight.get(w.caps.worker, 0) for w in cands}
        if self.guard_newcomers:  # proven workers first: the even split's rounding favours them
            cands.sort(key=lambda w: (w.rollouts == 0, w.penalty > 0, w.est is None, inflight.get(w.caps.worker, 0),
                                      w.caps.worker))
        else:
            cands.sort(key=lambda w: (inflight.get(w.caps.worker, 0), w.caps.worker))
        # the cap holds while another worker could take the rollouts; guarding newcomers, only one that has
        # delivered counts (a flood of tokens that never deliver must not keep the proven worker at its share)
        takers = sum(1 for w in cands if w.rollouts > 0) if self.guard_newcomers else len(cands)
        cap = math.ceil(self.max_share * len(self.order)) if takers > 1 else len(self.order)
        shares = self._shares(cands, free, cap)
        if not any(shares):  # every candidate holds its share already: the cap yields rather than stall
            shares = self._shares(cands, free, len(self.order))
        total, queue = sum(shares), self._queue
        if 4 * total >= len(queue):  # most of the queue (the first wave): one sort beats popping each
            queue.sort()
            taken = [i for _, i in queue[:total]]
            del queue[:total]  # a sorted list is a heap
        else:
            taken = [heapq.heappop(queue)[1] for _ in range(total)]
        self.pending.difference_update(taken)
        out, pos = [], 0
        for w, share in zip(cands, shares):
            if share:
                out.append(self._issue(w, tuple(taken[pos:pos + share]), now))
            pos += share
        return out

    def _shares(self, cands: list[WorkerState], free: dict[str, int], cap: int) -> list[int]:
        """The pending rollouts split evenly over ``cands`` (in order), each share within the worker's free
        capacity and its ``cap`` of the update (in flight plus delivered)."""
        shares, left, inflight = [], len(self.pending), self._inflight
        for k, w in enumerate(cands):
            if not left:
                break
            name = w.caps.worker
            share = min(math.ceil(left / (len(cands) - k)), free[name],
                        max(0, cap - inflight.get(name, 0) - self._held.get(name, 0)))
            shares.append(share)
            left -= share
        return shares

    def _backups(self, now: float) -> list[Ticket]:
        """Nothing pending: copy the open tickets of suspect workers (they missed a deadline before)
        to idle, trusted workers. The first result wins; the other ticket is voided."""
        if not self._suspects:
            return []
        suspects = [self.tickets[i] for i in self._suspects]
        if self.guard_newcomers:  # a newcomer's ticket is backed up only after a fifth of its deadline: an
            # honest one delivers long before (no copy wasted), one that never delivers costs a fifth
            suspects = [t for t in suspects if self._worker_penalty(t.worker) > 0
                        or now - t.issued >= NEWCOMER_WAIT * (t.deadline - t.issued)]
            if not suspects:
                return []
        idle = sorted((w for w in self.workers.values()
                       if self._eligible(w) and w.caps.concurrency > 0 and w.caps.worker not in self._inflight
                       and not w.stalled and w.penalty == 0), key=lambda w: w.caps.worker)
        if self.guard_newcomers:
            if any(w.rollouts > 0 for w in self.workers.values()):
                idle = [w for w in idle if w.rollouts > 0]  # newcomers back up others only while none delivered
            else:
                return self._probe(suspects, idle, now)
        out = []
        for t in sorted(suspects, key=lambda t: t.ticket):
            w = next((w for w in idle if w.caps.concurrency >= len(t.indices)), None)
            if w is None:
                break
            idle.remove(w)
            t.backed = True
            self._suspects.discard(t.ticket)
            self.stats.backups += 1
            out.append(self._issue(w, t.indices, now, backup_of=t.ticket))
        return out

    def _worker_penalty(self, name: str) -> int:
        w = self.workers.get(name)
        return 0 if w is None else w.penalty

    def _probe(self, suspects: list[Ticket], idle: list[WorkerState], now: float) -> list[Ticket]:
        """No worker has delivered yet (``guard_newcomers``): every idle one gets a copy of a suspect ticket,
        round robin, so the first that delivers — whichever of possibly many tokens it is — ends the wait;
        the other copies are voided when it does."""
        out = []
        tickets = sorted(suspects, key=lambda t: t.ticket)
        for k, w in enumerate(idle):
            t = tickets[k % len(tickets)]
            if w.caps.concurrency >= len(t.indices):
                self.stats.backups += 1
                out.append(self._issue(w, t.indices, now, backup_of=t.ticket))
                t.backed = True  # (only a ticket that got a copy stops being a suspect)
                self._suspects.discard(t.ticket)
        return out

    # --- voiding ---------------------------------------------------------------------------------------
    def expire(self, now: float) -> list[Ticket]:
        """Void the tickets past their deadline; their workers become stalled."""
        heap = self._deadlines
        late = []
        while heap and now > heap[0][0]:
            t = self.tickets.get(heapq.heappop(heap)[1])
            if t is not None and t.state == "active" and now > t.deadline:  # (a restarted ticket: its later entry)
                late.append(t)
        if not late:
            return late
        late.sort(key=lambda t: t.ticket)
        for t in late:
            self._missed(t.worker, now)
            self.stats.expired += 1
        self._void(late)
        return late

    def restart(self, t: Ticket, now: float) -> None:
        """Start an active ticket's clock again at ``now``, its deadline as far ahead as when it was
        issued (its assignment leaves the learner only now)."""
        if t.state != "active" or now <= t.issued:
            return
        t.deadline += now - t.issued
        t.issued = now
        heapq.heappush(self._deadlines, (t.deadline, t.ticket))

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
        self._void([t])
        return True

    def revoke(self, indices: Iterable[int]) -> int:
        """Take accepted rollouts of the open update back to the pending pool (their results were found
        to be untrustworthy); returns how many went back."""
        back = []
        for i in indices:
            r = self.done.pop(int(i), None)
            if r is not None:
                back.append(int(i))
                left = self._held.get(r.worker, 0) - 1
                if left > 0:
                    self._held[r.worker] = left
                else:
                    self._held.pop(r.worker, None)
        n = self._to_pending(back)
        self.stats.reassigned += n
        return n

    def _void(self, tickets: Iterable[Ticket]) -> int:
        """Void the given tickets that are active; their rollouts that no other active ticket
        covers go back to the pending pool. Returns how many went back."""
        uncovered = []
        for t in tickets:
            if t.state == "active":
                uncovered.extend(self._close(t, "voided")[0])
        n = self._to_pending(uncovered)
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
            if self.guard_newcomers and w is not None and w.rollouts == 0 and tuple(r.indices) == t.indices:
                w.penalty = 0  # a newcomer that answers its own ticket, even late, is no silent token: it is not
                # ranked behind untried ones (its measured speed lengthens its next deadline)
            return "late"
        if tuple(r.indices) != t.indices:
            return "mismatch"
        if r.q.shape[1] != self.n_steps:
            return "shape"
        if any(i in self.done for i in t.indices):  # cannot happen by construction; refuse anyway
            return "duplicate"
        _, others = self._close(t, "done")
        for oid in sorted(others) if others else ():  # the losing copy of a backed-up ticket (same indices)
            other = self.tickets[oid]
            self._close(other, "voided")
            if t.backup_of == other.ticket:  # the suspect lost again: as good as a missed deadline
                loser = self.workers.get(other.worker)
                if self.guard_newcomers and loser is not None and loser.rollouts == 0 and not loser.stalled:
                    loser.penalty += 1  # a newcomer that lost a race by a hair is not held back for a
                    # cool-off (its tickets stay suspects until it delivers one on time)
                else:
                    self._missed(other.worker, now)
        for k, i in enumerate(t.indices):
            self.done[i] = AcceptedRollout(r.q[k], float(r.phi[k]), r.status[k], r.reason[k],
                               {m: float(v[k]) for m, v in r.metrics.items()}, float(r.start[k]), float(r.end[k]),
                               r.worker)
        self._held[r.worker] = self._held.get(r.worker, 0) + len(t.indices)
        if w is not None:
            if t.backup_of is None and w.penalty:
                w.penalty = 0  # on time with its own ticket: trusted again
            first = w.rollouts == 0
            w.rollouts += len(t.indices)
            if first and self.guard_newcomers and not w.penalty:  # no longer a newcomer: not a suspect
                self._suspects.difference_update(self._by_worker.get(r.worker, ()))
        return None

    def rows(self) -> list[tuple[int, AcceptedRollout]]:
        """Accepted rollouts in batch order (call when :attr:`complete`)."""
        return sorted(self.done.items(), key=lambda kv: self.order[kv[0]])
