"""Robot workers: real `pi2` processes, real Zenoh on 127.0.0.1 free ports, the `--robot sim`
driver (the MuJoCo via-point arm stepped in wall-clock time: a 0.5 s movement takes 0.5 s), user drivers
loaded by `--robot MODULE:CLASS` from a fixture module, and a worker written from docs/protocol.md that
does not import pi2_dist. Runs are short (few updates, small K)."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from pi2_dist.core import registry
from pi2_dist.optim.factory import make_optimizer
from pi2_dist.learner.inprocess import run_inprocess
from pi2_dist.optim.rundir import read_curve
from pi2_dist.robot.confirm import confirm_key, pending_key
from pi2_dist.robot.driver import Limits, Reference, check_reference
from pi2_dist.robot.runner import cost_of

from test_service import Fleet, wait_for

ARM = "viapoint-2"
MOVE = 0.5  # s, the task's movement
V_LIMIT = 8.0  # rad/s: seed 3 update 0 has rollouts 1 (9.3) and 3 (8.3) above it, the others below


def rollouts(out: Path) -> list[dict]:
    with open(out / "rollouts.csv") as f:
        return [dict(r, update=int(r["update"]), index=int(r["index"]), start=float(r["start"]), end=float(r["end"]))
                for r in csv.DictReader(f)]


DRIVERS = r'''
"""User drivers for the tests, loaded with --robot robot_fixtures:CLASS."""
import json, os
import numpy as np
from pi2_dist.robot.driver import Limits
from pi2_dist.robot.sim import SimRobot

def _note(**kw):
    with open(os.environ["ROBOT_LOG"], "a") as f:
        f.write(json.dumps(kw) + "\n")

class TightSim(SimRobot):
    """The sim arm with a velocity limit some exploration violates; notes every movement it executes."""
    def limits(self):
        lim = super().limits()
        return Limits(lim.position, np.full(self.D, float(os.environ["V_LIMIT"])), lim.torque)
    def execute(self, ref, should_stop):
        _note(update=ref.update, index=ref.index, vmax=float(np.abs(ref.qd).max()))
        return super().execute(ref, should_stop)

class FlakySim(SimRobot):
    """Raises on its third movement (an encoder fault half-way through)."""
    calls = 0
    def execute(self, ref, should_stop):
        FlakySim.calls += 1
        if FlakySim.calls == 3:
            raise RuntimeError("encoder fault (test)")
        return super().execute(ref, should_stop)

from pi2_dist.robot.ros2 import Ros2Arm

class StandinArm(Ros2Arm):
    """The ROS 2 driver, configured for the stand-in arm of ROS2_STANDIN."""
    command_topic = "/arm/joint_trajectory"
    home_time = 0.4
    tasks = ("viapoint-2",)
    def limits(self):
        return Limits(np.tile([-2.6, 2.6], (2, 1)), np.full(2, 20.0))

class HomeSim(SimRobot):
    """Notes every time it reaches home."""
    def go_home(self, home, should_stop):
        super().go_home(home, should_stop)
        _note(home=[float(x) for x in self.data.qpos], at=[float(x) for x in home])
'''


@pytest.fixture
def fleet(tmp_path, monkeypatch):
    (tmp_path / "robot_fixtures.py").write_text(DRIVERS)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("ROBOT_LOG", str(tmp_path / "robot.jsonl"))
    monkeypatch.setenv("V_LIMIT", str(V_LIMIT))
    f = Fleet(tmp_path)
    try:
        yield f
    finally:
        f.close()


def robot_notes(tmp_path: Path) -> list[dict]:
    import json

    p = tmp_path / "robot.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []


def learn(fleet, ep, out, *, updates, rollouts_, seed, reuse, extra=()):
    return fleet.learner("learner", ep, out, task=ARM, updates=updates, rollouts=rollouts_, seed=seed,
                         extra=("--reuse", str(reuse), *extra))


# --- in-process pieces -----------------------------------------------------------------------------
def test_limits_check_names_the_violation():
    lim = Limits(position=np.array([[-1.0, 1.0], [-2.0, 2.0]]), velocity=np.array([3.0, 3.0]),
                 torque=np.array([10.0, 5.0]))
    t = np.linspace(0, 1, 50)[:, None]
    ok = Reference(0.01, np.zeros(2), np.hstack([0.5 * t, t]), np.ones((50, 2)), np.zeros((50, 2)))
    assert check_reference(ok, lim, np.full((50, 2), 4.0)) == ""
    far = Reference(0.01, np.zeros(2), np.hstack([0.5 * t, 2.5 * t]), np.ones((50, 2)), np.zeros((50, 2)))
    assert "joint 1 position 2.5" in check_reference(far, lim)
    fast = Reference(0.01, np.zeros(2), ok.q, np.hstack([np.ones((50, 1)), 4 * t]), np.zeros((50, 2)))
    assert "joint 1 velocity 4" in check_reference(fast, lim)
    assert "joint 1 torque 6" in check_reference(ok, lim, np.hstack([np.zeros((50, 1)), 6 * t]))
    bad = Reference(0.01, np.zeros(2), ok.q.copy(), ok.qd, ok.qdd)
    bad.q[3, 0] = np.nan
    assert "non-finite" in check_reference(bad, lim)
    assert "shape" in check_reference(Reference(0.01, np.zeros(3), ok.q, ok.qd, ok.qdd), lim)


def test_sim_robot_moves_in_real_time_and_the_task_cost_reads_its_signals():
    from pi2_dist.robot.runner import references
    from pi2_dist.robot.sim import SimRobot
    from pi2_dist.protocol.codec import Job

    task = registry.make(ARM)
    job = Job("r", "e", 0, ARM, "pi2", 0, task.initial_theta(), task.sigma0(), "rollout", (-1, 0))
    refs = references(task, job, [-1, 0])
    robot = SimRobot(seed=0)
    robot.prepare(task)
    assert check_reference(refs[0], robot.limits(), robot.torques(refs[0])) == ""
    robot.go_home(refs[0].home, lambda: False)
    t0 = time.monotonic()
    sig = robot.execute(refs[0], lambda: False)
    assert time.monotonic() - t0 >= MOVE
    q, phi, mets = cost_of(task, sig, task.layout.n_steps)
    sim = task.rollout(np.broadcast_to(task.initial_theta(), (1, task.layout.n_steps) + task.initial_theta().shape))
    assert abs(mets["via_error"] - sim.metrics["via_error"][0]) < 5e-3  # the same arm, plus sensor noise
    assert q.sum() == pytest.approx(sim.q.sum(), rel=0.05)
    with pytest.raises(ValueError, match="signal 'ee'"):
        cost_of(task, {k: v for k, v in sig.items() if k != "ee"}, task.layout.n_steps)


# --- real processes ----------------------------------------------------------------------------------
def test_learner_trains_the_arm_through_one_sim_robot(fleet, tmp_path):
    ep = fleet.router()
    fleet.worker("robot-0", ep, "--robot", "sim")
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=3, rollouts_=4, seed=0, reuse=2)
    assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robot-0")
    assert "worker robot-0 joined (robot, concurrency 1)" in fleet.log("learner")
    rows = rollouts(out)
    assert len(rows) == 5 + 3 + 3 + 1 and {r["status"] for r in rows} == {"ok"}
    assert {r["worker"] for r in rows} == {"robot-0"}
    rows.sort(key=lambda r: r["start"])
    for r in rows:  # every movement takes at least its duration in real time ...
        assert r["end"] - r["start"] >= MOVE - 1e-3, r
    for a, b in zip(rows, rows[1:]):  # ... and never two at once
        assert b["start"] >= a["end"], (a, b)
    curve = [r["cost"] for r in read_curve(out / "curve.csv")]
    assert len(curve) == 4 and all(np.isfinite(curve)) and curve[-1] < 0.7 * curve[0]


def test_a_reference_outside_the_limits_is_rejected_not_executed(fleet, tmp_path):
    ep = fleet.router()
    fleet.worker("robot-0", ep, "--robot", "robot_fixtures:TightSim")
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=1, rollouts_=5, seed=3, reuse=4)
    assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robot-0")
    rows = rollouts(out)
    rejected = {(r["update"], r["index"]) for r in rows if r["status"] == "rejected"}
    assert rejected == {(0, 1), (0, 3)}, rows
    executed = robot_notes(tmp_path)
    assert {(n["update"], n["index"]) for n in executed}.isdisjoint(rejected)
    assert len(executed) == len(rows) - 2 and all(n["vmax"] <= V_LIMIT for n in executed)
    assert "rollout 1 rejected by robot-0" in fleet.log("learner") and "velocity" in fleet.log("learner")
    assert [r["n_used"] for r in read_curve(out / "curve.csv")][0] == 3  # 5 rollouts, 2 left out
    assert np.isfinite([r["cost"] for r in read_curve(out / "curve.csv")]).all()


def test_a_driver_that_raises_aborts_that_rollout_and_the_run_continues(fleet, tmp_path):
    ep = fleet.router()
    w = fleet.worker("robot-0", ep, "--robot", "robot_fixtures:FlakySim")
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=2, rollouts_=3, seed=4, reuse=1)
    assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robot-0")
    rows = rollouts(out)
    assert [(r["update"], r["index"]) for r in rows if r["status"] == "aborted"] == [(0, 1)], rows
    assert sum(r["status"] == "ok" for r in rows) == len(rows) - 1
    log = fleet.log("robot-0")
    assert "the driver raised RuntimeError: encoder fault (test)" in log and "robot home" in log
    assert "rollout 1 aborted by robot-0" in fleet.log("learner")
    assert w.poll() is None  # the worker stays up


def test_the_learner_leaving_stops_the_robot_and_sends_it_home(fleet, tmp_path):
    ep = fleet.router()
    w = fleet.worker("robot-0", ep, "--robot", "robot_fixtures:HomeSim")
    out = tmp_path / "run"
    lr = learn(fleet, ep, out, updates=20, rollouts_=4, seed=5, reuse=2)
    wait_for(lambda: fleet.log("robot-0").count("executing rollout") >= 2, 60, "the second movement", poll=0.005)
    t_kill = time.monotonic()
    lr.send_signal(signal.SIGKILL)
    wait_for(lambda: "robot home" in fleet.log("robot-0").split("stopping the robot")[-1]
             and "stopping the robot" in fleet.log("robot-0"), 15, "the robot going home")
    took = time.monotonic() - t_kill
    log = fleet.log("robot-0")
    assert "the learner of run" in log and "aborted" in log and "stopped at t=" in log, log
    print(f"robot home {took:.2f} s after the learner's SIGKILL")
    assert took < 3.0
    last = robot_notes(tmp_path)[-1]
    assert np.allclose(last["home"], last["at"], atol=2e-3)  # it is at home, at rest
    time.sleep(0.5)
    assert w.poll() is None and log.count("executing rollout") == fleet.log("robot-0").count("executing rollout")


def test_an_operator_confirms_on_a_key_and_a_skipped_rollout_is_not_executed(fleet, tmp_path):
    ep = fleet.router()
    fleet.worker("robot-0", ep, "--robot", "robot_fixtures:TightSim", "--confirm", "key")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{ep}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    asked = []
    with zenoh.open(conf) as s:
        def answer(sample):
            req = msgpack.unpackb(sample.payload.to_bytes())
            if req["request"] in [r["request"] for r in asked]:
                return  # re-announced
            asked.append(req)
            ans = "skip" if (req["update"], req["index"]) == (0, 0) else "go"
            s.put(confirm_key("robot-0"), msgpack.packb({"v": 1, "type": "confirm", "worker": "robot-0",
                                                         "request": req["request"], "answer": ans}))

        sub = s.declare_subscriber(pending_key("robot-0"), answer)
        out = tmp_path / "run"
        learn(fleet, ep, out, updates=1, rollouts_=2, seed=6, reuse=1)
        assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robot-0")
        sub.undeclare()
    rows = rollouts(out)
    assert [(r["update"], r["index"], r["status"]) for r in rows] == [(0, -1, "ok"), (0, 0, "rejected"),
                                                                     (0, 1, "ok"), (1, -1, "ok")]
    assert [(a["update"], a["index"]) for a in asked] == [(0, -1), (0, 0), (0, 1), (1, -1)]
    assert (0, 0) not in {(n["update"], n["index"]) for n in robot_notes(tmp_path)}
    assert "operator skipped it" in fleet.log("learner")


# --- a foreign worker: docs/protocol.md only, no pi2_dist ------------------------------------------------
FOREIGN_ROBOT = r'''
"""A robot-style worker written from docs/protocol.md alone (raw zenoh + msgpack + numpy): it advertises
kind=robot, concurrency=1, noise=params, asks the learner for the explicit θ+ε of its rollouts, integrates the
DMP itself (conventions of docs/protocol.md and pi2_dist/core/dmp.py) and computes the via-point cost of viapoint-kin-2.
Importing pi2_dist (or tasks) is made impossible."""
import importlib.abc, sys
class NoPi2(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("pi2_dist", "tasks"):
            raise ImportError(f"the foreign worker must not import {name}")
sys.meta_path.insert(0, NoPi2())
import queue, time
import msgpack, numpy as np, zenoh

EP, ME = sys.argv[1], sys.argv[2]
D, B, T, DT = 2, 10, 0.5, 0.01
N = int(round(T / DT))
AZ, BZ, AX, TAU = 25.0, 25.0 / 4, 25.0 / 3, 2 * T
Y0, GOAL = np.zeros(D), np.array([np.pi / 4, np.pi / 2])
c = np.exp(-AX * np.linspace(0, T, B) / TAU); dc = np.diff(c); dc = np.append(dc, dc[-1]); wid = (0.55 * dc) ** -2
x = np.empty(N); xt = 1.0
for t in range(N):
    x[t] = xt; xt = xt - AX * xt / TAU * DT
psi = np.exp(-0.5 * wid[None] * (x[:, None] - c[None]) ** 2)
G = psi * x[:, None] / psi.sum(1, keepdims=True)

def rollout(p):                                       # p (N,D,B) -> q (N,), via error
    f = np.sum(np.ascontiguousarray(p * G[:, None, :]), axis=-1)
    y, z = Y0.copy(), np.zeros(D); Y = np.empty((N, D)); YDD = np.empty((N, D))
    for t in range(N):
        zd = (AZ * (BZ * (GOAL - y) - z) + f[t]) / TAU; z = z + zd * DT; y = y + z / TAU * DT
        Y[t], YDD[t] = y, zd / TAU
    a = np.cumsum(Y, axis=-1); ee = np.stack([0.5 * np.cos(a).sum(-1), 0.5 * np.sin(a).sum(-1)], -1)
    w = np.array([2.0, 1.0]) / 3.0
    q = 1e-3 * np.sum(w * YDD ** 2, axis=-1); k = int(round(0.3 / DT)) - 1
    err = np.sum((ee[k] - 0.5) ** 2); q[k] += 1e8 * err
    return q, np.sqrt(err)

def arr(a):
    a = np.ascontiguousarray(a, "<f8"); return {"dtype": "<f8", "shape": list(a.shape), "bytes": a.tobytes()}

conf = zenoh.Config()
conf.insert_json5("mode", '"client"'); conf.insert_json5("connect/endpoints", f'["{EP}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
work = queue.Queue()
sub = s.declare_subscriber(f"pi2/v1/run/*/assign/{ME}", lambda smp: work.put(msgpack.unpackb(smp.payload.to_bytes())))
tok = s.liveliness().declare_token(f"pi2/v1/worker/{ME}/kind=robot/concurrency=1/tasks=viapoint-kin-2/noise=params")
print("up:", ME, flush=True)
while True:
    a = work.get()
    req = {"v": 1, "type": "params_request", "run": a["run"], "epoch": a["epoch"], "update": a["update"],
           "worker": ME, "indices": a["indices"]}
    p = None
    for r in s.get(f"pi2/v1/run/{a['run']}/params", payload=msgpack.packb(req),
                   consolidation=zenoh.ConsolidationMode.NONE, timeout=5):
        if r.ok is not None:
            m = msgpack.unpackb(r.ok.payload.to_bytes())["params"]
            p = np.frombuffer(m["bytes"], "<f8").reshape(m["shape"])
    if p is None:
        continue
    n = len(a["indices"]); t0 = time.time()
    out = [rollout(p[k]) for k in range(n)]
    t1 = time.time()
    res = {"v": 1, "type": "result", "run": a["run"], "epoch": a["epoch"], "update": a["update"], "worker": ME,
           "ticket": a["ticket"], "indices": a["indices"], "q": arr(np.stack([o[0] for o in out])),
           "phi": arr(np.zeros(n)), "status": ["ok"] * n, "reason": [""] * n,
           "metrics": {"via_error": arr([o[1] for o in out])}, "start": arr(np.full(n, t0)), "end": arr(np.full(n, t1))}
    s.put(f"pi2/v1/run/{a['run']}/result/{ME}", msgpack.packb(res), congestion_control=zenoh.CongestionControl.BLOCK)
    print("done", a["update"], a["indices"], flush=True)
'''


def test_a_foreign_robot_style_worker_without_pi2_dist_completes_updates(fleet, tmp_path):
    ep = fleet.router()
    script = tmp_path / "foreign_robot.py"
    script.write_text(FOREIGN_ROBOT)
    log = open(tmp_path / "foreign.log", "w")
    fleet.procs["foreign"] = subprocess.Popen([sys.executable, str(script), ep, "foreign-robot"], stdout=log,
                                              stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wait_for(lambda: "up:" in fleet.log("foreign"), 30, "the foreign worker")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, task="viapoint-kin-2", updates=3, rollouts=4, seed=7, extra=("--reuse", "2"))
    assert fleet.wait("learner", 60) == 0, fleet.log("learner") + fleet.log("foreign")
    assert "worker foreign-robot joined (robot, concurrency 1)" in fleet.log("learner")
    rows = rollouts(out)
    assert {r["worker"] for r in rows} == {"foreign-robot"} and {r["status"] for r in rows} == {"ok"}
    assert all(r["index"] == -1 or "[" not in r for r in rows) and "ImportError" not in fleet.log("foreign")
    assert fleet.log("foreign").count("done") == len(rows)  # one rollout per assignment: concurrency 1
    t = registry.make("viapoint-kin-2")
    opt = make_optimizer("pi2", t, n_updates=3, n_rollouts=4, n_reuse=2, seed=7, noise_mode="rollout",
                         annealing="linear")
    run_inprocess(t, opt)
    got = [r["cost"] for r in read_curve(out / "curve.csv")]
    assert np.allclose(got, [r.cost for r in opt.curve], rtol=1e-9, atol=0)


# --- ROS 2 through Zenoh -------------------------------------------------------------------------------
ROS2_STANDIN = r"""
# A stand-in for a ROS 2 arm on rmw_zenoh (tests/support/ros2_standin.py): the MuJoCo via-point arm (2 links)
# behind a trajectory controller, in rmw_zenoh's layout (graph tokens, topic keys with type hashes, CDR,
# attachments). It reads every command as rmw_zenoh's subscription does (tests/support/ros2_upstream.py) and
# rejects what rmw_zenoh could not read, so the test sees the driver's attachments, tokens and GIDs themselves.
import sys
from support.ros2_standin import main
main(sys.argv[1:])
"""


def test_a_ros2_style_arm_over_rmw_zenoh_keys(fleet, tmp_path):
    pytest.importorskip("pycdr2")
    import json

    from support import ros2_upstream as up

    ep = fleet.router()
    (tmp_path / "ros2_standin.py").write_text(ROS2_STANDIN)
    events = tmp_path / "standin.jsonl"
    fleet.spawn("standin", [sys.executable, str(tmp_path / "ros2_standin.py"), ep, "--events", str(events)])
    wait_for(lambda: "up" in fleet.log("standin"), 30, "the stand-in arm")
    os.environ["PI2_ROS2_CONNECT"] = ep  # the driver joins the robot's router (here the same one)
    try:
        fleet.worker("robot-0", ep, "--robot", "robot_fixtures:StandinArm")
    finally:
        del os.environ["PI2_ROS2_CONNECT"]
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=1, rollouts_=2, seed=8, reuse=1)
    assert fleet.wait("learner", 90) == 0, fleet.log("learner") + fleet.log("robot-0") + fleet.log("standin")
    rows = rollouts(out)
    assert [r["status"] for r in rows] == ["ok"] * 4, fleet.log("robot-0")
    assert all(r["end"] - r["start"] >= MOVE for r in rows)
    assert fleet.log("standin").count("trajectory 50 points") == 4  # one N-point trajectory per rollout
    curve = read_curve(out / "curve.csv")
    assert np.isfinite([r["cost"] for r in curve]).all() and 0.2 < curve[0]["via_error"] < 0.6
    ev = [json.loads(ln) for ln in events.read_text().splitlines()]
    assert not [e for e in ev if e["event"] in ("rejected", "bad_token")], ev
    # the driver is a node of the graph: its NN, MP (command) and MS (joint states) tokens, in rmw_zenoh's layout
    mine = {e["kind"]: up.parse_entity(e["key"]) for e in ev
            if e["event"] == "token" and e["node"] == "pi2_robot_worker"}
    assert sorted(mine) == ["MP", "MS", "NN"]
    assert (mine["MP"].topic, mine["MP"].type) == ("/arm/joint_trajectory",
                                                   "trajectory_msgs::msg::dds_::JointTrajectory_")
    assert (mine["MS"].topic, mine["MS"].type) == ("/joint_states", "sensor_msgs::msg::dds_::JointState_")
    # every command was decoded as rmw_zenoh decodes it (33-byte attachment), came from the driver's MP token (its
    # GID is XXH3-128 of that token) and was numbered 1, 2, 3 ... as rmw_zenoh numbers a publisher's messages
    trajs = [e for e in ev if e["event"] == "trajectory"]
    assert {e["publisher"] for e in trajs} == {mine["MP"].keyexpr}
    assert [e["seq"] for e in trajs] == list(range(1, len(trajs) + 1)) and len(trajs) >= 8  # 4 × (home, movement)
    assert all(abs(e["skew"]) < 5.0 for e in trajs)  # source timestamps: ns since the epoch


@pytest.mark.parametrize("args, needle", [
    (["worker", "--confirm", "tty"], "--confirm needs --robot"),
    (["worker", "--robot", "sim", "--confirm", "maybe"], "--confirm must be one of"),
    (["worker", "--robot", "nowhere_module:Arm"], "cannot import nowhere_module"),
    (["worker", "--robot", "pi2_dist.robot.sim:NotThere"], "not a RobotDriver subclass"),
    (["worker", "--robot", "justaname"], "'sim' or MODULE:CLASS"),
])
def test_bad_robot_flags_are_one_line_and_exit_2(tmp_path, monkeypatch, args, needle):
    from typer.testing import CliRunner

    from pi2_dist.cli import app

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, (r.stdout, r.stderr, r.exception)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("pi2: error:") and needle in lines[0], r.stderr


def test_an_operator_confirms_on_the_terminal(fleet, tmp_path):
    ep = fleet.router()
    log = open(tmp_path / "robot-0.log", "w")
    w = subprocess.Popen([sys.executable, "-m", "pi2_dist.cli", "worker", "--connect", ep, "--id", "robot-0", "--robot",
                          "sim", "--confirm", "tty"], stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                         text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    fleet.procs["robot-0"] = w
    w.stdin.write("y\nn\n\ny\n")  # go, skip, go (Enter), go
    w.stdin.flush()
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=1, rollouts_=2, seed=9, reuse=1)
    assert fleet.wait("learner", 90) == 0, fleet.log("learner") + fleet.log("robot-0")
    assert [r["status"] for r in rollouts(out)] == ["ok", "rejected", "ok", "ok"]
    assert fleet.log("robot-0").count("[Y/n]") == 4


def test_ctrl_c_during_a_movement_aborts_it_and_ctrl_c_while_idle_stops_the_worker(fleet, tmp_path):
    ep = fleet.router()
    w = fleet.worker("robot-0", ep, "--robot", "sim")
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=1, rollouts_=2, seed=10, reuse=1)
    wait_for(lambda: fleet.log("robot-0").count("executing rollout") >= 2, 60, "the second movement", poll=0.005)
    w.send_signal(signal.SIGINT)
    assert fleet.wait("learner", 90) == 0, fleet.log("learner") + fleet.log("robot-0")
    rows = rollouts(out)
    assert [r["status"] for r in rows] == ["ok", "aborted", "ok", "ok"], fleet.log("robot-0")
    assert "the operator pressed Ctrl-C" in fleet.log("learner") and w.poll() is None
    w.send_signal(signal.SIGINT)  # idle now: the worker stops
    assert w.wait(15) == 0 and "worker robot-0 stopped" in fleet.log("robot-0")


def test_a_ticket_reissued_after_its_deadline_is_answered_without_moving_again(fleet, tmp_path):
    """The operator answers the first rollout's confirm request only after the learner's deadline for it
    (8 s for this movement): the learner re-issues the ticket to the same robot, which answers it from the
    measurement it made instead of moving again (and asks the operator once)."""
    ep = fleet.router()
    fleet.worker("robot-0", ep, "--robot", "robot_fixtures:TightSim", "--confirm", "key")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{ep}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    asked: list[dict] = []
    with zenoh.open(conf) as s:
        def answer(sample):
            req = msgpack.unpackb(sample.payload.to_bytes())
            if req["request"] in [r["request"] for r in asked]:
                return
            asked.append(req)

            def go():
                if req["request"] == 1:
                    time.sleep(9.0)
                s.put(confirm_key("robot-0"), msgpack.packb({"v": 1, "type": "confirm", "worker": "robot-0",
                                                             "request": req["request"], "answer": "go"}))
            import threading
            threading.Thread(target=go, daemon=True).start()

        sub = s.declare_subscriber(pending_key("robot-0"), answer)
        out = tmp_path / "run"
        learn(fleet, ep, out, updates=1, rollouts_=2, seed=11, reuse=1, extra=("--deadline", "1"))
        assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robot-0")
        sub.undeclare()
    assert "missed its deadline" in fleet.log("learner")
    assert "were already measured; answering ticket" in fleet.log("robot-0")
    rows = rollouts(out)
    assert sorted((r["update"], r["index"]) for r in rows) == [(0, -1), (0, 0), (0, 1), (1, -1)]
    executed = [(n["update"], n["index"]) for n in robot_notes(tmp_path)]
    assert len(executed) == len(set(executed)) and (0, -1) in executed  # nothing moved twice
    assert [(a["update"], a["index"]) for a in asked].count((0, -1)) == 1


def test_sigterm_during_a_movement_sends_the_robot_home_before_the_worker_exits(fleet, tmp_path):
    ep = fleet.router()
    w = fleet.worker("robot-0", ep, "--robot", "robot_fixtures:HomeSim")
    learn(fleet, ep, tmp_path / "run", updates=5, rollouts_=3, seed=12, reuse=1)
    wait_for(lambda: "executing rollout" in fleet.log("robot-0"), 60, "a movement", poll=0.005)
    w.send_signal(signal.SIGTERM)
    assert w.wait(15) == 0, fleet.log("robot-0")
    log = fleet.log("robot-0")
    assert "rollout aborted (the worker is stopping)" in log and "robot home" in log and "stopped after" in log, log
    last = robot_notes(tmp_path)[-1]
    assert np.allclose(last["home"], last["at"], atol=2e-3)
