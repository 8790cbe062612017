"""The scheduler's rules without transport: fair shares, concurrency, reassignment on loss and on
deadline, and late / duplicate / foreign results never counted twice."""

from __future__ import annotations

import numpy as np

from pi2_dist.protocol import codec
from pi2_dist.protocol.keys import Capabilities
from pi2_dist.learner.scheduler import Scheduler

N = 5
TASK = "viapoint-kin-2"


def caps(w, conc=1024, kind="sim", tasks=(TASK,)):
    return Capabilities(w, kind, conc, tasks)


def res(t, worker=None, update=0, indices=None):
    idx = t.indices if indices is None else indices
    n = len(idx)
    q = np.array([[float(i)] * N for i in idx])
    return codec.Result("r", "e", update, worker or t.worker, t.ticket, tuple(idx), q, np.zeros(n), ("ok",) * n,
                        ("",) * n, {}, np.zeros(n), np.ones(n))


def sched(*workers, indices=range(-1, 10)):
    s = Scheduler(TASK, N, deadline_min=1.0)
    for w in workers:
        s.worker_up(w)
    s.begin(0, tuple(indices))
    return s


def test_even_shares_in_batch_order():
    s = sched(caps("a"), caps("b"))
    ts = s.assign(0.0)
    assert [t.indices for t in ts] == [tuple(range(-1, 5)), tuple(range(5, 10))]
    assert s.assign(0.0) == []  # nothing pending
    for t in ts:
        assert s.accept(res(t), 0.1) is None
    assert s.complete
    assert [i for i, _ in s.rows()] == list(range(-1, 10))
    assert [r.q[0] for _, r in s.rows()] == [float(i) for i in range(-1, 10)]


def test_concurrency_one_gets_one_at_a_time_and_unsupported_workers_get_nothing():
    s = sched(caps("robot", 1, "robot"), caps("other", tasks=("viapoint-2",)), indices=(-1, 0, 1))
    ts = s.assign(0.0)
    assert [(t.worker, t.indices) for t in ts] == [("robot", (-1,))]
    assert s.assign(0.0) == []
    s.accept(res(ts[0]), 0.5)
    (t2,) = s.assign(0.5)
    assert t2.indices == (0,)


def test_lost_worker_share_goes_to_the_others_and_its_late_result_is_dropped():
    s = sched(caps("a"), caps("b"))
    ta, tb = s.assign(0.0)
    assert s.worker_down("a") == len(ta.indices)
    (tb2,) = s.assign(0.1)
    assert tb2.worker == "b" and tb2.indices == ta.indices
    assert s.accept(res(ta), 0.2) == "late"
    assert s.accept(res(tb), 0.2) is None and s.accept(res(tb2), 0.3) is None
    assert s.accept(res(tb2), 0.3) == "duplicate"
    assert s.complete and s.stats.reassigned == len(ta.indices)


def test_deadline_reassigns_and_the_stalled_worker_is_used_last():
    s = sched(caps("a"), caps("b"))
    ta, tb = s.assign(0.0)
    assert s.accept(res(tb), 0.5) is None
    late = s.expire(ta.deadline + 0.01)
    assert late == [ta] and s.workers["a"].stalled
    (t,) = s.assign(ta.deadline + 0.02)
    assert t.worker == "b"  # the fresh worker takes the stalled one's share
    assert s.accept(res(ta), 2.0) == "late" and s.stats.late == 1
    assert not s.workers["a"].stalled  # it delivered (late): usable again
    assert s.accept(res(t), 2.1) is None and s.complete


def test_a_lone_slow_worker_is_retried_and_its_late_result_sizes_the_next_deadline():
    s = sched(caps("a"))
    (t1,) = s.assign(0.0)
    s.expire(t1.deadline + 0.1)
    (t2,) = s.assign(t1.deadline + 0.1)
    assert t2.worker == "a"
    assert s.accept(res(t1), 10.0) == "late"  # 10 s for 11 rollouts: much slower than the 1 s floor
    s.expire(t2.deadline + 0.1)
    (t3,) = s.assign(t2.deadline + 0.1)
    assert t3.deadline - t3.issued >= 4 * 10.0 * 0.9  # slack x measured time: no livelock
    assert s.accept(res(t3), t3.issued + 9.0) is None and s.complete


def test_a_suspect_workers_ticket_gets_a_backup_and_the_first_result_wins():
    s = sched(caps("a"), caps("bad"))
    ta, tbad = s.assign(0.0)
    assert s.accept(res(ta), 0.2) is None
    s.expire(tbad.deadline + 0.01)  # "bad" never delivers: stalled and suspect
    (t,) = s.assign(tbad.deadline + 0.01)
    assert t.worker == "a" and s.accept(res(t), 1.5) is None and s.complete
    # next update, after the cool-off "bad" is tried again; "a" idles once done and gets a backup
    s.begin(1, tuple(range(-1, 10)))
    now = s.workers["bad"].retry_at + 0.01
    ta, tbad = sorted(s.assign(now), key=lambda t: t.worker != "a")
    assert tbad.worker == "bad"
    assert s.assign(now) == []  # "a" is still busy: no backup yet
    assert s.accept(res(ta, update=1), now + 0.1) is None
    (backup,) = s.assign(now + 0.1)
    assert backup.worker == "a" and backup.indices == tbad.indices and backup.backup_of == tbad.ticket
    assert s.assign(now + 0.1) == []  # one backup per ticket
    assert s.accept(res(backup, update=1), now + 0.2) is None and s.complete
    assert s.accept(res(tbad, update=1), now + 0.3) == "late"  # the losing copy
    assert s.stats.backups == 1


def test_expiry_of_a_backed_up_ticket_does_not_reassign_what_the_backup_covers():
    s = sched(caps("a"), caps("bad"))
    ta, tbad = s.assign(0.0)
    s.workers["bad"].penalty = 1  # suspect
    s.accept(res(ta), 0.1)
    (backup,) = s.assign(0.1)
    s.expire(tbad.deadline + 0.01)
    assert s.pending == set() and s.assign(tbad.deadline + 0.01) == []
    assert s.accept(res(backup), 2.0) is None and s.complete


def test_foreign_stale_and_spoofed_results_are_dropped():
    s = sched(caps("a"), caps("b"))
    ta, tb = s.assign(0.0)
    assert s.accept(res(ta, update=1), 0.1) == "future"
    assert s.accept(res(ta, worker="b"), 0.1) == "wrong_worker"
    assert s.accept(res(ta, indices=ta.indices[:2]), 0.1) == "mismatch"
    s.begin(1, (-1, 0))
    assert s.accept(res(ta), 0.2) == "stale"
    assert not s.done


def test_decline_excludes_the_worker_for_this_run():
    s = sched(caps("a"), caps("b"))
    ta, tb = s.assign(0.0)
    assert s.decline("a", ta.ticket)
    (t,) = s.assign(0.1)
    assert t.worker == "b" and s.workers["a"].declined


def test_no_worker_no_assignment_then_a_joiner_gets_everything():
    s = sched()
    assert s.assign(0.0) == [] and s.eligible_count() == 0
    s.worker_up(caps("late"))
    (t,) = s.assign(1.0)
    assert t.indices == tuple(range(-1, 10))


def test_a_stalled_worker_is_tried_again_after_a_cool_off():
    s = sched(caps("a"), caps("b"))
    ta, tb = s.assign(0.0)
    s.accept(res(tb), 0.1)
    now = ta.deadline + 0.01
    s.expire(now)
    (t,) = s.assign(now)
    assert t.worker == "b"
    s.accept(res(t), now + 0.1)
    s.begin(1, tuple(range(-1, 10)))
    later = s.workers["a"].retry_at + 0.01
    assert {t.worker for t in s.assign(later)} == {"a", "b"}


def test_max_share_keeps_a_worker_below_its_share_while_another_could_take_the_rollouts():
    """K = 11, max_share 0.5: the fast worker holds at most 6 while the one-at-a-time worker keeps coming
    back idle; once that one is gone, the cap yields (nobody else could take them)."""
    s = Scheduler(TASK, N, deadline_min=1.0, max_share=0.5)
    s.worker_up(caps("fast"))
    s.worker_up(caps("slow", 1))
    s.begin(0, tuple(range(-1, 10)))
    now, held = 0.0, []
    while s.pending:
        for t in s.assign(now):
            now += 0.01
            held.append(s.inflight("fast") + sum(r.worker == "fast" for r in s.done.values()))
            assert s.accept(res(t), now) is None
    assert s.complete and max(held) == 6  # ceil(0.5 × 11)
    assert sum(r.worker == "slow" for r in s.done.values()) == 5
    # alone, the fast worker takes everything
    s2 = Scheduler(TASK, N, deadline_min=1.0, max_share=0.5)
    s2.worker_up(caps("fast"))
    s2.begin(0, tuple(range(-1, 10)))
    (t,) = s2.assign(0.0)
    assert len(t.indices) == 11


def test_a_revoked_rollout_goes_back_to_the_pool_and_known_rows_start_done():
    s = sched(caps("a"), caps("b"))
    ta, tb = s.assign(0.0)
    assert s.accept(res(ta), 0.1) is None and s.accept(res(tb), 0.1) is None
    assert s.revoke(ta.indices) == len(ta.indices) and s.pending == set(ta.indices) and not s.complete
    again = s.assign(0.2)
    assert sorted(i for t in again for i in t.indices) == sorted(ta.indices)
    known = dict(s.done)
    s.begin(1, tuple(range(-1, 10)), known)
    assert s.pending == set(range(-1, 10)) - known.keys() and set(s.done) == set(known)


def test_guarding_newcomers_tokens_that_never_deliver_do_not_hold_a_proven_worker_at_its_share():
    """max_share 0.5 with newcomers guarded: a worker that has delivered and a stream of tokens that never do
    (each gets a ticket, misses it and is given no more). The cap counts only workers that have delivered,
    so the proven worker takes the update within a few deadlines instead of one ghost's ticket at a time."""
    s = Scheduler(TASK, N, deadline_min=1.0, max_share=0.5, guard_newcomers=True)
    s.worker_up(caps("a"))
    s.begin(0, tuple(range(-1, 24)))
    for t in s.assign(0.0):
        assert s.accept(res(t), 0.01) is None
    s.begin(1, tuple(range(-1, 24)))
    for k in range(200):
        s.worker_up(caps(f"g{k}", 1))
    now, deadlines = 1.0, 0
    while not s.complete and deadlines < 200:
        for t in s.assign(now):
            if t.worker == "a":
                assert s.accept(res(t, update=1), now + 0.001) is None
        now += 1.01  # past every open ticket's deadline: the ghosts' tickets expire
        deadlines += 1
        s.expire(now)
    assert s.complete, f"{len(s.pending)} rollouts still pending after {deadlines} deadlines"
    assert deadlines <= 6, deadlines
    assert all(r.worker == "a" for r in s.done.values())


def test_guarding_newcomers_a_newcomer_that_answers_late_is_not_ranked_behind_untried_tokens():
    """A newcomer whose result arrives after its deadline (the learner was busy) is alive: it gets the next
    tickets before tokens that were never tried, and with a deadline stretched to its measured speed."""
    s = Scheduler(TASK, N, deadline_min=0.2, guard_newcomers=True)
    s.worker_up(caps("honest"))
    s.begin(0, (0,))
    (t,) = s.assign(0.0)
    assert t.worker == "honest"
    s.expire(0.3)
    assert s.accept(res(t), 0.5) == "late"
    for k in range(50):
        s.worker_up(caps(f"g{k:02d}"))
    (again,) = s.assign(0.6)
    assert again.worker == "honest" and again.deadline - again.issued > 0.2
