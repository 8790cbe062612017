"""The task card (pi2_dist/protocol/card.py, docs/protocol.md "The task card"): what it says is what the task
computes, it is validated on receipt, and the learner serves it on the run's ``card`` key."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
import zenoh

from pi2_dist.core import registry
from pi2_dist.core.dmp import DMP
from pi2_dist.protocol import card, codec, keys

PAPER = ["viapoint-kin-2", "viapoint-kin-10", "viapoint-2", "phantom-gains", "quadruped-gap"]


@pytest.mark.parametrize("name", PAPER)
def test_the_card_round_trips_and_states_the_tasks_own_numbers(name):
    t = registry.make(name)
    c = card.decode(card.encode(card.build(t, "run-1")))
    d = t.dmp()
    assert (c.task, c.n_dof, c.n_basis, c.n_steps, c.dt) == (name, t.layout.n_dof, t.layout.n_basis,
                                                             t.layout.n_steps, t.layout.dt)
    assert np.array_equal(c.dmp.basis, d.g) and np.array_equal(c.dmp.phase, d.phase(d.n_steps))
    assert np.array_equal(c.dmp.most_active, d.most_active) and np.array_equal(c.control_cost, t.control_cost_matrix())
    assert c.dmp.integration == ("linear-map" if DMP.fast_path else "reference")
    assert c.execution.kind != "unspecified" and c.cost.kind != "unspecified"
    # the documented formula of the kernel centres and widths gives the card's numbers
    tc = np.linspace(0.0, c.duration, c.n_basis)
    assert np.array_equal(c.dmp.centers, np.exp(-c.dmp.alpha_x * tc / c.dmp.tau))
    dc = np.diff(c.dmp.centers)
    assert np.array_equal(c.dmp.widths, (0.55 * np.append(dc, dc[-1])) ** -2)
    # every curve column is a metric the task reports
    sig, _ = t.execute(d.run(t.initial_theta()[None]))
    assert set(c.curve.values()) == set(c.metrics) == set(t.metrics(sig))


def test_the_documented_phase_and_sum_order_give_the_cards_basis():
    """docs/protocol.md: the phase is Euler-integrated (not exp), and a kernel sum is numpy's pairwise sum."""
    c = card.build(registry.make("phantom-gains"), "r")
    x, xs = 1.0, []
    for _ in range(c.n_steps):
        xs.append(x)
        x = x - c.dmp.alpha_x * x / c.dmp.tau * c.dt
    assert xs == c.dmp.phase and xs[-1] != math.exp(-c.dmp.alpha_x * (c.n_steps - 1) * c.dt / c.dmp.tau)

    def pairwise(a):  # the documented algorithm (docs/protocol.md, "Sums")
        n = len(a)
        if n < 8:
            r = -0.0
            for v in a:
                r += v
            return r
        if n > 128:
            h = n // 2
            h -= h % 8
            return pairwise(a[:h]) + pairwise(a[h:])
        r = list(a[:8])
        i = 8
        while i < n - n % 8:
            for j in range(8):
                r[j] += a[i + j]
            i += 8
        s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for v in a[i:]:
            s += v
        return s

    rng = np.random.default_rng(0)
    for n in (2, 7, 8, 9, 10, 15, 16, 17, 129, 300):
        a = rng.standard_normal(n) * 10.0 ** rng.integers(-8, 8, n)
        assert pairwise(a.tolist()) == float(np.sum(a)), n
    psi = [[math.exp(-0.5 * w * (x - m) ** 2) for w, m in zip(c.dmp.widths, c.dmp.centers)] for x in xs]
    # exp itself is the C library's here: equal to numpy's within an ulp, not necessarily bit for bit
    g = [[p * x / pairwise(row) for p in row] for row, x in zip(psi, xs)]
    assert np.allclose(g, c.dmp.basis, rtol=1e-14, atol=0)


def bad(data: dict) -> str:
    with pytest.raises(codec.CodecError) as e:
        card.decode(msgpack.packb(data))
    return e.value.reason


def test_a_card_that_is_wrong_is_refused_with_a_reason():
    good = msgpack.unpackb(card.encode(card.build(registry.make("viapoint-kin-2"), "r")))
    assert card.decode(msgpack.packb(good)).task == "viapoint-kin-2"
    assert card.decode(msgpack.packb({**good, "future_field": 1})).task == "viapoint-kin-2"  # unknown: ignored
    assert bad({**good, "card_version": 2}) == "version"
    assert bad({**good, "n_dof": 3}) == "field"  # y0, goal, ... have 2 entries
    assert bad({**good, "dmp": {**good["dmp"], "basis": good["dmp"]["basis"][:-1]}}) == "field"
    assert bad({**good, "task": "no/slash"}) == "field"
    assert bad({**good, "type": "job"}) == "field"
    with pytest.raises(codec.CodecError):
        card.decode(b"\xc1")


def test_the_learner_serves_the_card_of_its_run(tmp_path):
    from support.fleet import Fleet, wait_for

    fleet = Fleet(tmp_path / "procs")
    try:
        ep = fleet.router()
        fleet.learner("learner", ep, tmp_path / "run", task="phantom-gains", updates=1, rollouts=2,
                      extra=("--run-id", "card-run"))
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{ep}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as s:
            got = []

            def ask() -> bool:
                got[:] = [r.ok.payload.to_bytes() for r in s.get(keys.card("card-run"), target=zenoh.QueryTarget.ALL,
                                                                  consolidation=zenoh.ConsolidationMode.NONE,
                                                                  timeout=2.0) if r.ok is not None]
                return bool(got)

            wait_for(ask, 30, "the card queryable")
        c = card.decode(got[0])
        t = registry.make("phantom-gains")
        assert c == card.build(t, "card-run") and c.execution.mjcf == [t.xml(k) for k in (
            (0.0, 0.01), (0.0, 0.2), (0.0, 0.4))]
    finally:
        fleet.close()


def test_a_phantom_gains_rollouts_costs_and_metrics_do_not_depend_on_its_batch():
    """The learner checks a sample of a result's rollouts, often one alone, and compares every metric's bits:
    a rollout run alone should give the bits it gives in a batch."""
    from pi2_dist.sim.execute import report_rollouts

    t = registry.make("phantom-gains")
    kw = dict(run_seed=3, update=1, theta=t.initial_theta(), sigma=t.sigma0(), noise_mode="rollout")
    batch = report_rollouts(t, indices=[-1, 0, 1, 2], **kw)
    for k, i in enumerate([-1, 0, 1, 2]):
        alone = report_rollouts(t, indices=[i], **kw)
        assert alone[0][0].tobytes() == batch[0][k].tobytes() and alone[1][0] == batch[1][k]
        assert {m: v[0] for m, v in alone[4].items()} == {m: v[k] for m, v in batch[4].items()}, i


def test_a_task_whose_card_cannot_be_built_does_not_stop_the_learner(tmp_path, caplog):
    """The card queryable answers an error instead; the run goes on."""
    import logging

    from pi2_dist.learner import card as task_card
    from support.fleet import Fleet

    class NoCard(type(registry.make("viapoint-kin-2"))):
        def card(self):
            raise RuntimeError("no card here")

    t = NoCard(2)
    fleet = Fleet(tmp_path / "procs")
    try:
        ep = fleet.router()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{ep}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as s, caplog.at_level(logging.WARNING):
            q = task_card.serve(s, "broken-card", t, logging.getLogger("test"))
            replies = list(s.get(keys.card("broken-card"), timeout=2.0))
            q.undeclare()
        assert replies and all(r.ok is None and b"no task card" in r.err.payload.to_bytes() for r in replies)
        assert "has no task card (RuntimeError: no card here)" in caplog.text
    finally:
        fleet.close()
