"""A hostile peer on the run's network (support/hostile.py): it republishes corrupted copies of every
message it sees, replies garbage to every query from a *complete* queryable that keeps each query open,
and poses as an extra worker that takes assignments and never answers. The learner must finish with
the curve of the undisturbed run, within a bounded extra time, and nobody may crash."""

from __future__ import annotations

import math

import numpy as np

from pi2_dist.protocol import codec
from pi2_dist.protocol.keys import Capabilities
from pi2_dist.learner.scheduler import Scheduler
from support import scenarios

TASK = "viapoint-kin-2"


def _no_crash(o: scenarios.Outcome) -> None:
    for name, log in o.logs.items():
        assert "Traceback" not in log and "error in" not in log, f"{name}:\n{log[-3000:]}"


def test_hostile_peer_does_not_bend_theta_and_costs_bounded_time(tmp_path):
    calm = scenarios.calm(tmp_path / "calm", extra=("--deadline", "1"), workers=3)
    o = scenarios.hostile_peer(tmp_path / "hostile", hold=3.0)
    assert calm.ok and o.ok, (calm.audit, o.audit, o.logs["learner"][-3000:])
    _no_crash(o)
    d = o.meta["dropped"]
    # every kind of garbage was refused, each with its reason, at the learner and at the workers
    for reason in ("msgpack", "version", "type", "field", "shape", "finite", "foreign", "token"):
        assert d.get(reason, 0) >= 1, (reason, d)
    for w in ("w0", "w1"):
        assert "dropped job message" in o.logs[w] and "dropped assign message" in o.logs[w], o.logs[w][-2000:]
    # the fake worker was given work and never delivered it: its ticket ran out, or (a newcomer's ticket is
    # backed up once a fifth of its deadline has passed) an honest worker's copy of it won
    assert "sink-0 missed its deadline" in o.logs["learner"] or "(a suspect worker's) given to" in o.logs["learner"]
    extra = o.wall - calm.wall
    print(f"\nhostile peer: {o.wall:.1f} s vs {calm.wall:.1f} s undisturbed (+{extra:.1f} s); dropped {d}")
    # bounded: the never-delivering fake worker costs about one deadline (1 s) plus the cool-off
    # retries; corrupted copies and garbage replies cost decoding time only
    assert extra < 20.0, extra


def test_a_joiner_gets_its_job_past_a_complete_queryable_that_holds_every_query(tmp_path):
    """Found by the hostile peer: a worker's job query went only to the peer's *complete* queryable
    (QueryTarget.BEST_MATCHING) and waited for it to finalize; the ticket then expired and the
    stalled fake worker was handed new work while the honest one was merely busy."""
    o = scenarios.worker_joins_mid_update(tmp_path, hostile=4.0)
    assert o.ok, (o.audit, o.logs["learner"][-3000:])
    _no_crash(o)
    assert o.meta["fetched"], {w: o.logs[w][-1500:] for w in o.meta["joined"]}
    # the fake worker (sink-0) misses its first tickets' deadlines, then waits out its cool-off while the
    # honest worker is busy instead of being handed the pending rollouts again: its misses grow with the
    # log of the run's length (cool-offs double), not once per deadline (1 s)
    misses = o.logs["learner"].count("sink-0 missed its deadline")
    assert misses <= 2 + math.log2(max(o.wall, 2.0)), (misses, o.wall, o.logs["learner"])


def _caps(w: str, conc: int = 1024) -> Capabilities:
    return Capabilities(w, "sim", conc, (TASK,))


def test_a_busy_honest_worker_is_preferred_to_a_stalled_one():
    s = Scheduler(TASK, 5, deadline_min=1.0)
    s.worker_up(_caps("sink"))
    s.begin(0, tuple(range(-1, 9)))
    (ts,) = s.assign(0.0)
    s.worker_up(_caps("honest", conc=2))  # joins while the sink holds everything
    now = ts.deadline + 0.01
    s.expire(now)  # the sink never delivers: stalled, in its cool-off
    (th,) = s.assign(now)
    assert th.worker == "honest" and len(th.indices) == 2 and len(s.pending) == 8
    assert s.assign(now + 0.01) == []  # honest is busy: the sink does not get the 8 others back
    n = len(th.indices)
    r = codec.Result("r", "e", 0, "honest", th.ticket, th.indices, np.zeros((n, 5)), np.zeros(n), ("ok",) * n,
                     ("",) * n, {}, np.zeros(n), np.ones(n))
    assert s.accept(r, now + 0.1) is None
    (t,) = s.assign(now + 0.1)
    assert t.worker == "honest"
    # with only stalled workers left, they are still used (a lone slow worker is retried)
    s2 = Scheduler(TASK, 5, deadline_min=1.0)
    s2.worker_up(_caps("slow"))
    s2.begin(0, (-1, 0))
    (t1,) = s2.assign(0.0)
    s2.expire(t1.deadline + 0.01)
    (t2,) = s2.assign(t1.deadline + 0.02)
    assert t2.worker == "slow"


def test_a_different_second_result_for_a_done_ticket_is_a_conflict_not_a_duplicate():
    """Zenoh orders messages per publisher only: under load a peer's altered copy of a result can reach the
    learner before the genuine one (seen once in test_service's corrupter test) and bend θ; the genuine one
    then arrives second. Without authentication the learner cannot tell which is which, but it can tell
    that they differ: counted as ``conflict`` (a forger is on the network), not as a harmless duplicate."""
    s = Scheduler(TASK, 5, deadline_min=1.0)
    s.worker_up(_caps("w"))
    s.begin(0, (-1, 0))
    (t,) = s.assign(0.0)

    def res(q: float) -> codec.Result:
        return codec.Result("r", "e", 0, "w", t.ticket, t.indices, np.full((2, 5), q), np.zeros(2), ("ok",) * 2,
                            ("",) * 2, {}, np.zeros(2), np.ones(2))

    assert s.accept(res(1.0), 0.1) is None
    assert s.accept(res(1.0), 0.2) == "duplicate"
    assert s.accept(res(1.0 - 1e6), 0.3) == "conflict"
