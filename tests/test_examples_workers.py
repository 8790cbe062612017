"""The workers of docs/examples/ (numpy + msgpack + zenoh, pi2_dist made impossible to import) against a real
learner and router: they read everything about the task from the run's task card and reproduce the in-process
curve bit for bit — cost and every metric column.

The learner runs with ``PI2_DMP_REFERENCE=1`` (docs/protocol.md, "DMP integration"): the examples integrate the
DMP with the documented step-by-step loop, whose bits are the reference integration's; the in-process run here
uses the same integration. The learner checks every rollout of a worker on probation by recomputing it, so a
single bit of difference would also get the example quarantined."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from support.fleet import curve_rows, rollout_rows, wait_for

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"

# Runs an example with pi2_dist and tasks impossible to import.
RUNNER = r"""
import importlib.abc, runpy, sys
class NoPi2(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("pi2_dist", "tasks", "support"):
            raise ImportError(f"the example must not import {name}")
sys.meta_path.insert(0, NoPi2())
script = sys.argv[1]
sys.argv = sys.argv[1:]
runpy.run_path(script, run_name="__main__")
"""


def start_example(fleet, name: str, script: str, ep: str, *extra: str) -> subprocess.Popen:
    return fleet.spawn(name, [sys.executable, "-c", RUNNER, str(EXAMPLES / script), "--connect", ep, "--id", name,
                              *extra])


def in_process_curve(task: str, updates: int, rollouts: int, seed: int, reuse: int) -> list:
    """The in-process curve with the reference DMP integration (what PI2_DMP_REFERENCE=1 selects)."""
    from pi2_dist.core import registry
    from pi2_dist.core.dmp import DMP
    from pi2_dist.optim.factory import make_optimizer
    from pi2_dist.sim.execute import run_batch

    old, DMP.fast_path = DMP.fast_path, False
    try:
        t = registry.make(task)
        opt = make_optimizer("pi2", t, n_updates=updates, n_rollouts=rollouts, n_reuse=reuse, seed=seed,
                             noise_mode="rollout", annealing="linear")
        while not opt.done:
            b = opt.ask()
            r = run_batch(t, b)
            opt.tell(b.update, r.q, r.phi, r.status, r.metrics)
        return list(opt.curve)
    finally:
        DMP.fast_path = old


def same_bits(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def assert_curve_equal(out: Path, curve, log: str) -> None:
    rows = curve_rows(out)
    assert len(rows) == len(curve), log[-3000:]
    for row, ref in zip(rows, curve):
        assert same_bits(float(row["cost"]), ref.cost), (row, ref, log[-3000:])
        assert ref.metrics and set(ref.metrics) <= set(row), (row, ref)  # every metric column is there
        for k, v in ref.metrics.items():
            assert same_bits(float(row[k]), v), (k, row, ref)


@pytest.fixture
def fleet(tmp_path, monkeypatch):
    from support.fleet import Fleet

    monkeypatch.setenv("PI2_DMP_REFERENCE", "1")
    f = Fleet(tmp_path / "procs")
    yield f
    f.close()


@pytest.mark.parametrize("task,updates,rollouts,seed", [("viapoint-kin-2", 4, 6, 21), ("viapoint-2", 3, 5, 24),
                                                        ("phantom-gains", 2, 4, 22)])
def test_example_worker_reproduces_the_in_process_curve(fleet, tmp_path, task, updates, rollouts, seed):
    ep = fleet.router()
    start_example(fleet, "ex-0", "worker.py", ep, "--threads", "2")
    fleet.workers_up("ex-0", timeout=30)
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, task=task, updates=updates, rollouts=rollouts, seed=seed,
                  extra=("--reuse", str(rollouts - 1), "--verify", "all"))
    # a second example joins while the run is under way: it is given work as an assign message, without
    # the update's broadcast, and fetches the job from the job queryable
    wait_for(lambda: (out / "curve.csv").exists(), 60, "the first update")
    start_example(fleet, "ex-1", "worker.py", ep)
    assert fleet.wait("learner", 240) == 0, fleet.log("learner") + fleet.log("ex-0")
    log = fleet.log("learner")
    assert "quarantined" not in log.replace("quarantined none", ""), log
    assert_curve_equal(out, in_process_curve(task, updates, rollouts, seed, rollouts - 1), log)
    assert {r["worker"] for r in rollout_rows(out)} <= {"ex-0", "ex-1"}
    assert "ImportError" not in fleet.log("ex-0") + fleet.log("ex-1")
    # SIGTERM withdraws the token: the example says goodbye and exits 0
    fleet.procs["ex-0"].send_signal(signal.SIGTERM)
    assert fleet.procs["ex-0"].wait(20) == 0 and "bye: ex-0" in fleet.log("ex-0")


def test_example_robot_worker_reproduces_the_in_process_curve(fleet, tmp_path):
    task, updates, rollouts, seed = "viapoint-kin-2", 3, 4, 23
    ep = fleet.router()
    start_example(fleet, "robo-0", "robot_worker.py", ep)
    fleet.workers_up("robo-0", timeout=30)
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, task=task, updates=updates, rollouts=rollouts, seed=seed, extra=("--reuse", "2"))
    assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robo-0")
    log = fleet.log("learner")
    assert "worker robo-0 joined (robot, concurrency 1)" in log
    assert_curve_equal(out, in_process_curve(task, updates, rollouts, seed, 2), log)
    rows = rollout_rows(out)
    assert {r["worker"] for r in rows} == {"robo-0"} and fleet.log("robo-0").count("moved") == len(rows)
    assert "ImportError" not in fleet.log("robo-0")


def test_example_worker_declines_a_task_its_card_does_not_describe(fleet, tmp_path):
    """quadruped-gap's card names an execution the example does not implement: it declines, the learner goes
    on with a pi2 worker."""
    ep = fleet.router()
    start_example(fleet, "ex-q", "worker.py", ep, "--tasks", "quadruped-gap")
    fleet.workers_up("ex-q", timeout=30)
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, task="quadruped-gap", updates=1, rollouts=2, seed=1)
    wait_for(lambda: "declining" in fleet.log("ex-q"), 60, "the decline")
    fleet.worker("w-q", ep)
    assert fleet.wait("learner", 240) == 0, fleet.log("learner")
    assert "execution 'mujoco-quadruped' not implemented here" in fleet.log("ex-q")
    assert "worker ex-q declined" in fleet.log("learner")
    assert {r["worker"] for r in rollout_rows(out)} == {"w-q"}
