"""A worker that lies about its own rollouts, over real processes and real Zenoh on loopback: it is
found by recomputation, quarantined, and the curve is the one of an honest fleet, bit for bit —
whether the lie is caught at once (probation) or only after updates built on it were applied (then
the learner rolls back and replays)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from support.fleet import KIN, Fleet, audit, checkpoint_meta, costs, reference, wait_for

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


@pytest.mark.parametrize("liar_from,switch", [(3, 6), (11, 10)], ids=["mid-run", "last-update"])
def test_a_lie_found_only_later_rolls_back_and_replays_to_the_honest_curve(tmp_path, liar_from, switch):
    """Sampling is off (rate 0) until update ``switch``, so the liar's lies from update ``liar_from`` on are
    applied; then every rollout is checked (while later updates run), the liar is caught, and the
    learner goes back to the first update it delivered an unchecked row to and runs the rest again —
    also when the lie is in the last update with noise and is found only after it was applied."""
    from pi2_dist.learner.distributed import LearnerConfig, prepare

    f, ep = _fleet(tmp_path, liar_from=liar_from)
    try:
        U, K, seed, reuse = 12, 6, 21, 2
        lr = prepare(LearnerConfig(task=KIN, updates=U, rollouts=K, seed=seed, out=tmp_path / "run", connect=[ep],
                                   progress=False, reuse=reuse, verify=0.0, probation=4))
        seen = []

        def on_update(row, learner):
            seen.append(row.update)
            if row.update >= switch:
                learner.verifier.rate = 1.0

        lr.run(on_update=on_update, wait_workers=3)
        assert f"LIE update {liar_from}" in f.log("liar")
        assert lr.verifier.quarantined("liar") and lr.rollbacks == 1
        assert any(seen.count(u) == 2 for u in range(1, U + 1))  # updates were applied twice: once voided
        want, _ = reference(KIN, U, K, seed, reuse)
        assert np.array_equal(np.array([r.cost for r in lr.opt.curve]), np.array(want))
        assert np.array_equal(np.array(costs(lr.cfg.out)), np.array(want))  # and so does curve.csv
        assert checkpoint_meta(lr.cfg.out)["rollbacks"] == 1
    finally:
        f.close()


def test_with_a_stolen_worker_credential_a_secured_run_keeps_the_honest_curve(tmp_path):
    """Secured network (TLS, user/password, per-worker ACL), real certificates. The holder of worker
    ``thief``'s credential runs a worker that lies about its own rollouts, and at the same time poses as
    ``w0`` (tokens under w0's id, withdrawn and re-declared; forged results on w0's key and ghosts'):
    the router drops everything under other ids, the lies are found and the thief is quarantined, w0
    never leaves, and the curve is the in-process one bit for bit."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed for the certificates (apt-get install openssl)")
    from pi2_dist.transport.secure import secure_local_configs

    sec = secure_local_configs(tmp_path / "secure", workers=("w0", "w1", "thief"))
    f = Fleet(tmp_path)
    try:
        f.start("router", "router", "--config", str(sec.files["router"]))
        for n in ("w0", "w1"):  # (a little slower than the liar: its tickets are not all won by backups)
            f.start(n, "worker", "--config", str(sec.worker_files[n]), "--connect", sec.endpoint, "--id", n,
                    "--delay", "0.02")
        f.spawn("liar", [*LIAR, "0", "1.0", "--", "--config", str(sec.worker_files["thief"]), "--connect",
                         sec.endpoint, "--id", "thief"])
        f.workers_up("w0", "w1", "liar")
        run, out = "stolen", tmp_path / "run"
        f.spawn("forger", [sys.executable, "-m", "support.forger", str(sec.worker_files["thief"]), run, "w0", "6"])
        wait_for(lambda: "up:" in f.log("forger"), 30, "the forger's session")
        f.learner("learner", sec.endpoint, out, task=KIN, updates=30, rollouts=6, seed=21,
                  extra=("--config", str(sec.files["learner"]), "--run-id", run, "--deadline", "2", "--reuse", "0"))
        assert f.wait("learner", 120) == 0, f.log("learner")[-3000:]
        f.wait("forger", 60)
        log = f.log("learner")
        sent = int(f.log("forger").split("sent ")[1].split()[0])
        assert sent > 100  # the forger did put its results (the router dropped them)
        assert "worker thief quarantined for the run" in log and "LIE update 0" in f.log("liar")
        assert "worker w0 left" not in log and "ghost" not in log
        dropped = log.rsplit("dropped ", 1)[1]
        for reason in ("member", "foreign", "token", "conflict", "unknown_ticket", "wrong_worker"):
            assert reason not in dropped, dropped  # nothing under another id reached the learner
        assert audit(out, KIN, 30, 6, 21, 0)["identical"]
    finally:
        f.close()
