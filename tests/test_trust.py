"""A worker that lies about its own rollouts, over real processes and real Zenoh on loopback: it is
found by recomputation, quarantined, and the curve is the one of an honest fleet, bit for bit —
whether the lie is caught at once (probation) or only after updates built on it were applied (then
the learner rolls back and replays)."""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

from support.fleet import KIN, TESTS, Fleet, audit, checkpoint_meta, costs, reference, wait_for

LIAR = [sys.executable, "-m", "support.liar"]


def _fleet(tmp, *, liar_from: int, fraction: float = 1.0):
    f = Fleet(tmp)
    ep = f.router()
    for n in ("w0", "w1"):
        f.worker(n, ep)
    f.spawn("liar", [*LIAR, str(liar_from), str(fraction), "--", "--connect", ep, "--id", "liar"])
    f.workers_up("w0", "w1", "liar")
    return f, ep


def test_a_worker_lying_from_its_first_rollout_is_quarantined_in_probation(tmp_path):
    f, ep = _fleet(tmp_path, liar_from=0)
    try:
        out = tmp_path / "run"
        f.learner("learner", ep, out, task=KIN, updates=12, rollouts=6, seed=21)
        assert f.wait("learner") == 0, f.log("learner")[-3000:]
        log = f.log("learner")
        assert "LIE update 0" in f.log("liar")  # it did lie
        assert "worker liar quarantined for the run at update 0" in log
        assert audit(out, KIN, 12, 6, 21) == {"identical": True, "updates_lost": 0, "lost": 0, "doubled": 0,
                                               "extra": 0}
        meta = checkpoint_meta(out)
        assert list(meta["verify"]["quarantined"]) == ["liar"] and meta["rollbacks"] == 0
        assert "quarantined liar" in log  # the closing line says so
    finally:
        f.close()


def test_a_lie_found_only_later_rolls_back_and_replays_to_the_honest_curve(tmp_path):
    """Checks are off (rate 0) until update 7, so the liar's lies from update 3 on are applied; at
    update 7 every rollout is checked, the liar is caught, and the learner goes back to the first
    update it delivered an unchecked row to and runs the rest again."""
    from pi2_dist.learner.distributed import LearnerConfig, prepare

    f, ep = _fleet(tmp_path, liar_from=3)
    try:
        U, K, seed, reuse = 12, 6, 21, 2
        lr = prepare(LearnerConfig(task=KIN, updates=U, rollouts=K, seed=seed, out=tmp_path / "run", connect=[ep],
                                   progress=False, reuse=reuse, verify=0.0, probation=4))
        seen = []

        def on_update(row, learner):
            seen.append(row.update)
            if row.update >= 6:
                learner.verifier.rate = 1.0

        lr.run(on_update=on_update, wait_workers=3)
        assert "LIE update 3" in f.log("liar")
        assert lr.verifier.quarantined("liar") and lr.rollbacks == 1
        assert any(seen.count(u) == 2 for u in range(1, 8))  # updates were applied twice: once voided
        want, _ = reference(KIN, U, K, seed, reuse)
        assert np.array_equal(np.array([r.cost for r in lr.opt.curve]), np.array(want))
        assert np.array_equal(np.array(costs(lr.cfg.out)), np.array(want))  # and so does curve.csv
        assert checkpoint_meta(lr.cfg.out)["rollbacks"] == 1
    finally:
        f.close()
