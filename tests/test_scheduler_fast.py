"""The indexed :class:`Scheduler` against the plain :class:`ReferenceScheduler`: both are driven with the
same random event sequences (joins with varying concurrency / tasks / kind, losses, updates, assignments
at increasing times, expiries, genuine, late, duplicate, conflicting and spoofed results, declines,
backups after missed deadlines) and must give the same outputs and the same observable state after
every step; the fast one's indexes are also checked against a brute-force recount."""

from __future__ import annotations

import random
from collections import Counter
from dataclasses import fields
from typing import ClassVar

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pi2_dist.protocol import codec
from pi2_dist.protocol.keys import Capabilities
from pi2_dist.learner.scheduler import AcceptedRollout, Scheduler, Ticket, WorkerState
from support.scheduler_reference import ReferenceScheduler

N = 5
TASK = "viapoint-kin-2"


def _row(r: AcceptedRollout) -> tuple:
    return (r.q.tolist(), r.phi, r.status, r.reason, sorted(r.metrics.items()), r.start, r.end, r.worker)


def _worker(w: WorkerState) -> tuple:
    return tuple(getattr(w, f.name) for f in fields(WorkerState))


def observable(s, names: list[str]) -> dict:
    """Everything a caller can see of a scheduler (both classes share the attributes)."""
    out = {
        "workers": [(n, _worker(w)) for n, w in s.workers.items()],  # caps, flags, est, counts, in join order
        "tickets": list(s.tickets.items()),  # every field, state included
        "next_ticket": s.next_ticket, "update": s.update, "order": list(s.order.items()),
        "pending": set(s.pending), "done": [(i, _row(r)) for i, r in s.done.items()], "stats": s.stats,
        "inflight": {n: s.inflight(n) for n in names}, "complete": s.complete,
        "eligible": s.eligible_count(), "alive": s.alive(),
    }
    if s.complete:
        out["rows"] = [(i, _row(r)) for i, r in s.rows()]
    return out


def check_partition(s) -> None:
    """Every rollout of the open update is exactly one of pending, done, covered by an active ticket."""
    active = [t for t in s.tickets.values() if t.state == "active"]
    covered = {i for t in active for i in t.indices}
    assert not (s.pending & covered) and not (s.pending & s.done.keys()) and not (covered & s.done.keys())
    assert s.pending | covered | s.done.keys() == set(s.order)


def check_indexes(s: Scheduler) -> None:
    """The fast scheduler's indexes equal a recount from its tickets and workers."""
    active = [t for t in s.tickets.values() if t.state == "active"]
    by_worker, inflight, by_index = {}, Counter(), {}
    for t in active:
        by_worker.setdefault(t.worker, set()).add(t.ticket)
        inflight[t.worker] += len(t.indices)
        for i in t.indices:
            by_index.setdefault(i, set()).add(t.ticket)
    assert s._by_worker == by_worker and s._inflight == dict(inflight) and s._by_index == by_index
    assert s._free == {n for n, w in s.workers.items() if w.caps.concurrency - inflight[n] > 0}
    assert sorted(s._queue) == sorted((s.order[i], i) for i in s.pending) and len(s._queue) == len(s.pending)
    in_heap = {tid for _, tid in s._deadlines}
    assert all(t.ticket in in_heap for t in active)
    assert s._suspects == {t.ticket for t in active if not t.backed and t.backup_of is None
                           and s.workers[t.worker].penalty > 0}
    assert all(isinstance(w, WorkerState) and w.watch == s._penalty_set for w in s.workers.values())
    assert s._penalized == {n for n, w in s.workers.items() if w.penalty > 0}


class Driver:
    """One random event sequence applied to both schedulers, compared after every step."""

    def __init__(self, rng: random.Random, n_names: int = 6, max_batch: int = 12) -> None:
        self.rng = rng
        self.names = [f"w{i}" for i in range(n_names)]
        self.max_batch = max_batch
        kw = {"deadline_min": rng.choice([0.5, 1.0, 2.0]), "slack": rng.choice([1.0, 4.0]),
              "rollout_time": rng.choice([0.01, 0.2]), "robot_time": rng.choice([0.0, 0.3])}
        self.fast = Scheduler(TASK, N, **kw)
        self.ref = ReferenceScheduler(TASK, N, **kw)
        self.now = 0.0
        self.issued: list[Ticket] = []  # every ticket the reference gave out, all updates
        self.reasons: Counter = Counter()

    def both(self, method: str, *args):
        a = getattr(self.fast, method)(*args)
        b = getattr(self.ref, method)(*args)
        assert a == b, (method, args, a, b)
        return b

    def check(self) -> None:
        assert observable(self.fast, self.names) == observable(self.ref, self.names)
        check_indexes(self.fast)
        check_partition(self.ref)

    # --- events ------------------------------------------------------------------------------------------
    def up(self) -> None:
        rng = self.rng
        tasks = rng.choice([(TASK,), (TASK,), (TASK,), ("viapoint-2",), (TASK, "viapoint-2")])
        caps = Capabilities(rng.choice(self.names), rng.choice(["sim", "sim", "robot"]),
                            rng.choice([1, 1, 2, 3, 1024]), tasks)
        self.both("worker_up", caps)

    def down(self) -> None:
        self.both("worker_down", self.rng.choice(self.names))

    def begin(self) -> None:
        rng = self.rng
        u = self.ref.update + rng.choice([1, 1, 1, 1, 2, 0, -1])
        if rng.random() < 0.7:
            indices = tuple(range(-1, rng.randrange(0, self.max_batch)))
        else:
            indices = tuple(rng.sample(range(-1, 3 * self.max_batch), rng.randrange(0, self.max_batch)))
        self.both("begin", u, indices)

    def tick(self) -> None:
        self.now += self.rng.choice([0.0, 0.01, 0.1, 0.3]) if self.rng.random() < 0.8 else self.rng.uniform(0.5, 12)

    def assign(self) -> None:
        self.issued.extend(self.both("assign", self.now))

    def expire(self) -> None:
        self.both("expire", self.now)

    def _result(self, t: Ticket, *, worker=None, update=None, ticket=None, indices=None, shift=0.0,
                cols=N) -> codec.Result:
        u = self.ref.update if update is None else update
        idx = t.indices if indices is None else indices
        n = len(idx)
        # a rollout's result is a function of (update, index): copies of a ticket carry the same numbers
        q = np.array([[100.0 * u + i + shift + 0.01 * c for c in range(cols)] for i in idx]).reshape(n, cols)
        phi = np.array([float(i) + shift for i in idx])
        return codec.Result("r", "e", u, worker or t.worker, t.ticket if ticket is None else ticket, tuple(idx), q,
                            phi, ("ok",) * n, ("",) * n, {"m": np.arange(n, dtype=float)},
                            np.full(n, self.now), np.full(n, self.now + 0.5))

    def accept(self) -> None:
        rng = self.rng
        active = [t for t in self.ref.tickets.values() if t.state == "active"]
        current = list(self.ref.tickets.values())
        if active and rng.random() < 0.6:
            t = rng.choice(active)
        elif current and rng.random() < 0.7:
            t = rng.choice(current)  # done (duplicate / conflict) or voided (late)
        elif self.issued:
            t = rng.choice(self.issued)  # possibly an older update's
        else:
            return
        kind = rng.choices(["genuine", "conflict", "worker", "update", "ticket", "indices", "shape"],
                           [14, 2, 1, 1, 1, 1, 1])[0]
        if kind == "genuine":
            r = self._result(t, update=None if t.ticket in self.ref.tickets else rng.choice([0, self.ref.update]))
        elif kind == "conflict":
            r = self._result(t, shift=1e-3)
        elif kind == "worker":
            r = self._result(t, worker=rng.choice(self.names))
        elif kind == "update":
            r = self._result(t, update=self.ref.update + rng.choice([-1, 1]))
        elif kind == "ticket":
            r = self._result(t, ticket=rng.choice([0, self.ref.next_ticket, t.ticket + 1, t.ticket - 1]))
        elif kind == "indices":
            idx = list(t.indices)
            variants = [idx[:-1], idx[::-1], idx + [max(idx) + 1], [i + 1 for i in idx]]
            r = self._result(t, indices=tuple(rng.choice(variants)))
        else:
            r = self._result(t, cols=N + 1)
        self.reasons[self.both("accept", r, self.now)] += 1

    def decline(self) -> None:
        rng = self.rng
        if not self.issued:
            return
        t = rng.choice(self.issued)
        self.both("decline", t.worker if rng.random() < 0.8 else rng.choice(self.names), t.ticket)

    def poke(self) -> None:
        """The caller may set a worker's flags (tests set ``penalty``): both schedulers must read them live."""
        name = self.rng.choice(self.names)
        if name in self.ref.workers:
            attr, value = self.rng.choice([("penalty", 0), ("penalty", 1), ("penalty", 2), ("stalled", False),
                                           ("stalled", True)])
            setattr(self.fast.workers[name], attr, value)
            setattr(self.ref.workers[name], attr, value)

    EVENTS: ClassVar[dict[str, float]] = {"up": 3, "down": 1, "begin": 2, "tick": 6, "assign": 6, "expire": 4,
                                          "accept": 10, "decline": 0.5, "poke": 1}

    def run(self, steps: int) -> None:
        names, weights = zip(*self.EVENTS.items())
        for _ in range(self.rng.randrange(1, 4)):
            self.up()
        self.begin()
        self.check()
        for _ in range(steps):
            getattr(self, self.rng.choices(names, weights)[0])()
            self.check()


def test_same_outputs_and_state_on_random_event_sequences():
    totals, backups, expired, lost = Counter(), 0, 0, 0
    for seed in range(120):
        d = Driver(random.Random(seed))
        d.run(300)
        totals.update(d.reasons)
        backups += d.ref.stats.backups
        expired += d.ref.stats.expired
        lost += d.ref.stats.lost
    # the sequences reach every path: all drop reasons, backups, expiries, losses
    for why in (None, "stale", "future", "unknown_ticket", "wrong_worker", "duplicate", "conflict", "late",
                "mismatch", "shape"):
        assert totals[why] > 0, (why, totals)
    assert backups > 0 and expired > 0 and lost > 0


@pytest.mark.parametrize("seed", range(6))
def test_same_outputs_and_state_with_many_workers_and_large_batches(seed):
    Driver(random.Random(1000 + seed), n_names=40, max_batch=120).run(400)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.randoms(use_true_random=False), st.integers(2, 12))
def test_same_outputs_and_state_hypothesis(rng, n_names):
    Driver(rng, n_names=n_names).run(150)


def test_a_backup_pair_resolves_the_same_way_in_both():
    """The backup rules step by step (a suspect's ticket copied to an idle worker; the copy wins)."""
    d = Driver(random.Random(0))
    for name in ("a", "bad"):
        d.both("worker_up", Capabilities(name, "sim", 1024, (TASK,)))
    d.names = ["a", "bad"]
    d.both("begin", 0, tuple(range(-1, 10)))
    ta, tbad = d.both("assign", 0.0)
    d.fast.workers["bad"].penalty = d.ref.workers["bad"].penalty = 1
    d.check()
    d.now = 0.1
    assert d.both("accept", d._result(ta), 0.1) is None
    (backup,) = d.both("assign", 0.1)
    assert backup.backup_of == tbad.ticket
    d.check()
    assert d.both("accept", d._result(backup), 0.2) is None
    assert d.fast.tickets[tbad.ticket].state == "voided" and d.fast.workers["bad"].penalty == 2
    d.check()
    assert d.both("accept", d._result(tbad), 0.3) == "late"
    d.check()
