"""Faults survived, measured: real `pi2` processes, real Zenoh on loopback, every run audited
against the calm in-process run — curve bit-identical, no update lost, every ``(update, index)`` of
rollouts.csv exactly once (:func:`support.fleet.audit`). Scenarios live in :mod:`support.scenarios`
(shared with ``tests/support/faults_table.py``). Already covered in test_service.py and not repeated here:
a worker SIGKILLed, the router restarted mid-run, a worker that never delivers."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest

from support import scenarios
from support.fleet import ROOT, env, updates_done


def _ok(o: scenarios.Outcome) -> None:
    assert o.ok, f"{o.name}: {o.audit}\n" + "\n".join(f"--- {k}\n{v[-2000:]}" for k, v in o.logs.items())
    for name, log in o.logs.items():
        assert "Traceback" not in log and "error in" not in log, f"{name}:\n{log[-3000:]}"


def test_worker_frozen_past_the_deadline_then_resumed_its_late_result_is_dropped(tmp_path):
    o = scenarios.worker_sigstop(tmp_path)
    _ok(o)
    d = o.meta["dropped"]
    # the frozen worker finished its voided ticket (late) or ran an assignment of an update that had
    # already moved on (stale); either way it was dropped and counted, never added a second time
    assert d.get("late", 0) + d.get("stale", 0) >= 1, d
    assert "w0 missed its deadline" in o.logs["learner"]


def test_learner_sigkilled_mid_update_and_resumed(tmp_path):
    o = scenarios.learner_sigkill_resume(tmp_path)
    _ok(o)
    with open(tmp_path / "run" / "curve.csv") as f:
        assert [int(r["update"]) for r in csv.DictReader(f)] == list(range(17))  # none lost, none twice


def test_worker_joining_mid_update_fetches_the_open_job(tmp_path):
    o = scenarios.worker_joins_mid_update(tmp_path)
    _ok(o)
    assert o.meta["fetched"], {w: o.logs[w][-1500:] for w in o.meta["joined"]}


def test_diverging_rollouts_are_left_out_and_the_run_goes_on(tmp_path):
    from pi2_dist.core import registry
    from pi2_dist.optim.factory import make_optimizer
    from pi2_dist.learner.inprocess import run_inprocess

    o = scenarios.diverging_rollouts(tmp_path, updates=12, rollouts=8, seed=1)
    _ok(o)
    assert o.meta["diverged"] >= 3
    t = registry.make("diverge-kin-2")
    opt = make_optimizer("pi2", t, n_updates=12, n_rollouts=8, n_reuse=5, seed=1, noise_mode="rollout",
                         annealing="linear")
    run_inprocess(t, opt)
    with open(tmp_path / "run" / "curve.csv") as f:
        used = [r["n_used"] for r in csv.DictReader(f)]
    want = [str(r.n_used) if r.n_used is not None else "" for r in opt.curve]
    assert used[:-1] == want[:-1] and any(int(u) < 8 for u in used[:-1])  # fewer rows used where rollouts diverged
    with open(tmp_path / "run" / "rollouts.csv") as f:
        assert {r["status"] for r in csv.DictReader(f)} == {"ok", "diverged"}


@pytest.mark.slow
def test_soak_two_minutes(tmp_path):
    """The soak (scripts/soak.py) for 2 minutes; run it for 20 with the script itself."""
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--minutes", "2", "--updates", "200",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=900, env=env())
    assert p.returncode == 0 and "PASS" in p.stdout, p.stdout[-3000:] + p.stderr[-3000:]
    assert updates_done(next(tmp_path.glob("run-s*"))) == 201  # curve rows of θ_0 … θ_200
