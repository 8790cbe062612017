"""The ROS 2 driver (pi2_dist.robot.ros2.Ros2Arm) against the stand-in arm of tests/support/ros2_standin.py,
which reads commands as rmw_zenoh does: the driver as a node of the ROS graph (its tokens, withdrawn on close),
the attachment formats and what a version mismatch does, and the safety rules of docs/robots.md §3 (limits,
abort, home when the learner leaves) through the ROS 2 path, with a real router, worker and learner."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from pi2_dist.core import registry
from pi2_dist.robot import ros2
from support import ros2_standin as standin
from support import ros2_upstream as up
from support.fleet import Fleet, wait_for

pytest.importorskip("pycdr2")

ARM = "viapoint-2"
V_LIMIT = 8.0  # rad/s: seed 3 update 0 has rollouts 1 (9.3) and 3 (8.3) above it (as in test_robot_worker.py)
HOME_TIME = 0.4

DRIVERS = r'''
"""ROS 2 drivers for the stand-in arm, loaded with --robot ros2_fixtures:CLASS."""
import os
import numpy as np
from pi2_dist.robot.driver import Limits
from pi2_dist.robot.ros2 import Ros2Arm

class RosArm(Ros2Arm):
    command_topic = "/arm/joint_trajectory"
    home_time = 0.4
    tasks = ("viapoint-2",)
    def limits(self):
        return Limits(np.tile([-2.6, 2.6], (2, 1)), np.full(2, 20.0))

class TightRosArm(RosArm):
    """A velocity limit some exploration violates."""
    def limits(self):
        return Limits(np.tile([-2.6, 2.6], (2, 1)), np.full(2, float(os.environ["V_LIMIT"])))
'''


class Arm(ros2.Ros2Arm):
    command_topic = "/arm/joint_trajectory"
    home_time = HOME_TIME
    tasks = (ARM,)

    def limits(self):
        from pi2_dist.robot.driver import Limits

        return Limits(np.tile([-2.6, 2.6], (2, 1)), np.full(2, 20.0))


@pytest.fixture
def fleet(tmp_path, monkeypatch):
    (tmp_path / "ros2_fixtures.py").write_text(DRIVERS)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("V_LIMIT", str(V_LIMIT))
    for k in [k for k in os.environ if k.startswith("PI2_ROS2_")]:
        monkeypatch.delenv(k)
    f = Fleet(tmp_path)
    try:
        yield f
    finally:
        f.close()


def start_standin(fleet: Fleet, ep: str, *extra: str) -> Path:
    events = fleet.tmp / "standin.jsonl"
    fleet.spawn("standin", [sys.executable, "-m", "support.ros2_standin", ep, "--events", str(events), *extra])
    wait_for(lambda: "up" in fleet.log("standin"), 30, "the stand-in arm")
    return events


def events(path: Path, kind: str | None = None) -> list[dict]:
    ev = [json.loads(ln) for ln in path.read_text().splitlines()] if path.exists() else []
    return [e for e in ev if kind is None or e["event"] == kind]


def session(ep: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def graph(s: zenoh.Session) -> list[str]:
    return [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None]


# --- in process: the driver, a router, the stand-in ------------------------------------------------------------
def test_the_driver_is_a_node_of_the_ros_graph_and_leaves_it_on_close(fleet):
    ep = fleet.router()
    ev = start_standin(fleet, ep)
    arm = Arm()
    arm.connect = ep
    task = registry.make(ARM)
    try:
        arm.prepare(task)
        zid = str(arm.session.info.zid())
        cmd = f"%arm%joint_trajectory/trajectory_msgs::msg::dds_::JointTrajectory_/{standin.H_CMD}"
        st = f"%joint_states/sensor_msgs::msg::dds_::JointState_/{standin.H_ST}"
        want = {f"@ros2_lv/0/{zid}/0/0/NN/%/%/pi2_robot_worker",
                f"@ros2_lv/0/{zid}/0/1/MP/%/%/pi2_robot_worker/{cmd}/:2:2,:,:,:,,",  # volatile, keep-all
                f"@ros2_lv/0/{zid}/0/2/MS/%/%/pi2_robot_worker/{st}/:2:,:,:,:,,"}  # volatile, keep-last 42
        with session(ep) as s:
            seen = {k for k in graph(s) if f"/{zid}/" in k}
        assert seen == want == set(arm.tokens.values())
        for k in want:  # rmw_zenoh's graph cache takes them; the endpoints are reliable and volatile
            e = up.parse_entity(k)
            assert e.kind == "NN" or (e.qos["reliability"], e.qos["durability"]) == ("reliable", "volatile")
        assert arm.gid == up.gid_of(arm.tokens["MP"]) and arm.robot_attachment == "current"
        home = np.array([0.3, -0.2])
        arm.go_home(home, lambda: False)
        (tr,) = events(ev, "trajectory")
        assert tr["seq"] == 1 and tr["publisher"] == arm.tokens["MP"] and tr["n"] == 1 and tr["t_end"] == HOME_TIME
        assert np.allclose(tr["last"], home)
        wait_for(lambda: events(ev, "settled"), 5, "the arm at rest")
        assert np.allclose(events(ev, "settled")[-1]["q"], home, atol=2e-3)
    finally:
        arm.close()
    assert arm.session is None
    with session(ep) as s:
        wait_for(lambda: not [k for k in graph(s) if f"/{zid}/" in k], 5, "the driver's tokens withdrawn")
    gone = {e["key"] for e in events(ev, "token_gone")}
    assert want <= gone and not events(ev, "rejected")


@pytest.mark.parametrize("robot_legacy", [True, False], ids=["robot-legacy", "robot-current"])
def test_a_robot_on_the_other_attachment_format_is_refused_before_anything_moves(fleet, robot_legacy):
    ep = fleet.router()
    ev = start_standin(fleet, ep, *(["--legacy"] if robot_legacy else []))
    task = registry.make(ARM)
    wrong = Arm(legacy_attachment=not robot_legacy)
    wrong.connect = ep
    with pytest.raises(RuntimeError) as e:
        wrong.prepare(task)
    msg = str(e.value)
    assert f"uses the {'legacy' if robot_legacy else 'current'} attachment format" in msg
    assert ("set PI2_ROS2_LEGACY_ATTACHMENT=1" if robot_legacy else "unset PI2_ROS2_LEGACY_ATTACHMENT") in msg
    assert wrong.session is None and not events(ev, "trajectory") and not events(ev, "rejected")  # nothing sent
    with session(ep) as s:  # and the refused driver left the graph
        wait_for(lambda: not [k for k in graph(s) if "pi2_robot_worker" in k], 5, "the refused driver's tokens gone")
    right = Arm(legacy_attachment=robot_legacy)
    right.connect = ep
    try:
        right.prepare(task)
        right.go_home(np.array([0.1, 0.1]), lambda: False)
    finally:
        right.close()
    (tr,) = events(ev, "trajectory")
    assert tr["seq"] == 1 and not events(ev, "rejected")


def test_the_legacy_setting_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("PI2_ROS2_LEGACY_ATTACHMENT", "1")
    assert Arm().legacy_attachment and not Arm(legacy_attachment=False).legacy_attachment
    monkeypatch.setenv("PI2_ROS2_LEGACY_ATTACHMENT", "0")
    assert not Arm().legacy_attachment and Arm(legacy_attachment=True).legacy_attachment
    monkeypatch.setenv("PI2_ROS2_LEGACY_ATTACHMENT", "maybe")
    with pytest.raises(ValueError, match="PI2_ROS2_LEGACY_ATTACHMENT"):
        Arm()
    monkeypatch.delenv("PI2_ROS2_LEGACY_ATTACHMENT")
    monkeypatch.setenv("PI2_ROS2_NODE", "pi2-worker")
    with pytest.raises(ValueError, match="not a valid ROS 2 name"):
        Arm()


@pytest.mark.parametrize("legacy", [False, True], ids=["current", "legacy"])
def test_the_stand_in_rejects_what_its_rmw_zenoh_cannot_read(fleet, legacy):
    """Commands put by hand on the stand-in's command key: only a well-formed attachment of its own format, from a
    publisher whose MP token is in the graph, moves it."""
    ep = fleet.router()
    ev = start_standin(fleet, ep, *(["--legacy"] if legacy else []))
    key = up.topic_keyexpr(0, "/arm/joint_trajectory", standin.DDS_TRAJECTORY, standin.H_CMD)
    payload = ros2.trajectory(standin.JOINTS, [[0.2, 0.2]], times=[0.3])
    with session(ep) as s:
        zid = str(s.info.zid())
        tok = ros2.entity_token(0, zid, 0, 1, "MP", "hand", "/arm/joint_trajectory", standin.DDS_TRAJECTORY,
                                standin.H_CMD, ros2.qos_keyexpr())
        gid = ros2.entity_gid(tok)
        t = s.liveliness().declare_token(tok)
        wait_for(lambda: [e for e in events(ev, "token") if e["key"] == tok], 5, "the hand publisher's token")
        bad = [None, ros2.attachment(1, gid, legacy=not legacy), ros2.attachment(2, gid, legacy=legacy) + b"\x00",
               ros2.attachment(3, gid, legacy=legacy)[:-1], ros2.attachment(4, bytes(16), legacy=legacy)]
        for att in bad:
            s.put(key, payload, **({} if att is None else {"attachment": att}))
        wait_for(lambda: len(events(ev, "rejected")) == len(bad), 10, "the stand-in rejecting every bad command")
        assert not events(ev, "trajectory")
        s.put(key, payload, attachment=ros2.attachment(5, gid, legacy=legacy))
        wait_for(lambda: events(ev, "trajectory"), 10, "the good command")
        t.undeclare()
    reasons = [e["reason"] for e in events(ev, "rejected")]
    assert reasons[0] == "Unable to obtain attachment"
    assert ("sequence_number is not found" in reasons[1]) if legacy else ("Incorrect sequence size" in reasons[1])
    assert "after the GID" in reasons[2] and "GID is not that of an MP token" in reasons[4]
    assert [e["seq"] for e in events(ev, "trajectory")] == [5]


# --- real processes: the safety rules of docs/robots.md §3 through the ROS 2 driver --------------------------------
def learn(fleet: Fleet, ep: str, out: Path, *, updates: int, rollouts: int, seed: int, reuse: int):
    return fleet.learner("learner", ep, out, task=ARM, updates=updates, rollouts=rollouts, seed=seed,
                         extra=("--reuse", str(reuse)))


def rollouts(out: Path) -> list[dict]:
    import csv

    with open(out / "rollouts.csv") as f:
        return [dict(r, update=int(r["update"]), index=int(r["index"])) for r in csv.DictReader(f)]


def ros2_worker(fleet: Fleet, ep: str, cls: str):
    os.environ["PI2_ROS2_CONNECT"] = ep  # the driver joins the robot's router (here the same one)
    try:
        return fleet.worker("robot-0", ep, "--robot", f"ros2_fixtures:{cls}")
    finally:
        del os.environ["PI2_ROS2_CONNECT"]


def test_a_reference_outside_the_limits_never_reaches_the_ros2_arm(fleet, tmp_path):
    ep = fleet.router()
    ev = start_standin(fleet, ep)
    ros2_worker(fleet, ep, "TightRosArm")
    out = tmp_path / "run"
    learn(fleet, ep, out, updates=1, rollouts=5, seed=3, reuse=4)
    assert fleet.wait("learner", 120) == 0, fleet.log("learner") + fleet.log("robot-0") + fleet.log("standin")
    rows = rollouts(out)
    rejected = {(r["update"], r["index"]) for r in rows if r["status"] == "rejected"}
    assert rejected == {(0, 1), (0, 3)}, rows
    moves = [e for e in events(ev, "trajectory") if e["n"] == 50]  # the movements the arm was sent
    assert len(moves) == len(rows) - 2 and all(e["vmax"] <= V_LIMIT for e in moves)
    assert "velocity" in fleet.log("learner") and not events(ev, "rejected")


def test_the_learner_leaving_stops_the_ros2_arm_and_sends_it_home(fleet, tmp_path):
    ep = fleet.router()
    ev = start_standin(fleet, ep)
    w = ros2_worker(fleet, ep, "RosArm")
    out = tmp_path / "run"
    lr = learn(fleet, ep, out, updates=20, rollouts=4, seed=5, reuse=2)
    wait_for(lambda: fleet.log("robot-0").count("executing rollout") >= 2, 60, "the second movement", poll=0.005)
    time.sleep(0.1)  # into the movement
    t_kill = time.time()
    lr.send_signal(signal.SIGKILL)
    wait_for(lambda: "stopping the robot" in fleet.log("robot-0")
             and "robot home" in fleet.log("robot-0").split("stopping the robot")[-1], 15, "the robot going home")
    log = fleet.log("robot-0")
    assert "the learner of run" in log and "aborted" in log and "stopped" in log, log
    home = registry.make(ARM).dmp().y0
    wait_for(lambda: [e for e in events(ev, "settled") if e["time"] > t_kill], 5, "the arm at rest")
    trs = events(ev, "trajectory")
    last_move = max(i for i, e in enumerate(trs) if e["n"] == 50)
    assert trs[last_move]["time"] < t_kill
    stop, back = trs[last_move + 1], trs[last_move + 2]
    assert stop["n"] == 1 and stop["t_end"] == pytest.approx(0.05) and stop["time"] > t_kill  # hold where it is
    assert back["n"] == 1 and back["t_end"] == pytest.approx(HOME_TIME) and np.allclose(back["last"], home)
    assert np.allclose(trs[-1]["last"], home)  # nothing sent it anywhere else afterwards
    settled = [e for e in events(ev, "settled") if e["time"] > back["time"]]
    assert settled and np.allclose(settled[-1]["q"], home, atol=2e-3)
    assert back["time"] - t_kill < 3.0, back["time"] - t_kill
    assert [e["seq"] for e in trs] == list(range(1, len(trs) + 1)) and not events(ev, "rejected")
    time.sleep(0.5)
    assert w.poll() is None and log.count("executing rollout") == fleet.log("robot-0").count("executing rollout")


def test_a_version_mismatch_is_a_decline_with_the_fix_in_the_learners_log(fleet, tmp_path):
    """An old Jazzy robot (legacy attachments) and a driver left at the current format: the worker declines the
    task before anything moves, and the learner's log says why and what to set."""
    ep = fleet.router()
    ev = start_standin(fleet, ep, "--legacy")
    ros2_worker(fleet, ep, "RosArm")
    learn(fleet, ep, tmp_path / "run", updates=1, rollouts=2, seed=8, reuse=1)
    wait_for(lambda: "declined" in fleet.log("learner"), 60, "the worker declining")
    line = next(ln for ln in fleet.log("learner").splitlines() if "declined" in ln)
    assert "uses the legacy attachment format" in line and "set PI2_ROS2_LEGACY_ATTACHMENT=1" in line, line
    assert not events(ev, "trajectory") and not events(ev, "rejected")


# --- the first step of docs/robots.md §7: `python -m pi2_dist.robot.ros2`, echoed by the robot's ROS 2 ------------
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # rmw_zenoh docs/design.md


def echo_and_hello(ep: str, *, legacy_robot: bool, args: list[str]):
    """``ros2 topic echo /pi2_hello std_msgs/msg/String`` as a node on rmw_zenoh would run it (an NN and an MS
    token, every message's attachment decoded as rmw_zenoh does), while ``python -m pi2_dist.robot.ros2`` runs."""
    import subprocess

    from support.fleet import env

    got, bad, tokens = [], [], {}
    dds = ros2.dds_type_name(ros2.STRING_TYPE)
    with session(ep) as s:
        zid = str(s.info.zid())

        def on_msg(sample):
            raw = sample.attachment.to_bytes() if sample.attachment is not None else None
            try:
                at = up.decode_attachment(raw, legacy=legacy_robot)
            except up.Rejected as e:
                bad.append(str(e))
                return
            b = sample.payload.to_bytes()
            n = int.from_bytes(b[4:8], "little")
            got.append((at.sequence_number, at.source_gid, b[8:8 + n - 1].decode(), b[:4]))

        def on_token(sample):
            if sample.kind == zenoh.SampleKind.PUT:
                e = up.parse_entity(str(sample.key_expr))
                tokens[e.gid] = e

        decl = [s.liveliness().declare_subscriber("@ros2_lv/0/**", on_token, history=True),
                s.declare_subscriber(up.topic_keyexpr(0, "/pi2_hello", dds, STRING_HASH), on_msg)]
        decl += [s.liveliness().declare_token(t) for t in (
            ros2.node_token(0, zid, 0, "echo"),
            ros2.entity_token(0, zid, 0, 10, "MS", "echo", "/pi2_hello", dds, STRING_HASH, "::,10:,:,:,,"))]
        r = subprocess.run([sys.executable, "-m", "pi2_dist.robot.ros2", "--connect", ep, "--period", "0.05", *args],
                           capture_output=True, text=True, timeout=60, env={k: v for k, v in env().items()
                                                                           if not k.startswith("PI2_ROS2_")})
        time.sleep(0.3)
        for d in reversed(decl):
            d.undeclare()
    return r, got, bad, tokens


@pytest.mark.parametrize("legacy_robot, flag", [(False, []), (True, ["--legacy"])], ids=["current", "legacy"])
def test_the_first_step_is_echoed_by_the_robots_ros2(fleet, legacy_robot, flag):
    ep = fleet.router()
    start_standin(fleet, ep, *(["--legacy"] if legacy_robot else []))  # the robot's /joint_states publisher
    r, got, bad, tokens = echo_and_hello(ep, legacy_robot=legacy_robot, args=["--count", "3", *flag])
    assert r.returncode == 0, r.stdout + r.stderr
    fmt = "legacy" if legacy_robot else "current"
    assert f"/joint_states: {fmt} attachment" in r.stdout and f"uses the {fmt} attachment format" in r.stdout
    assert "WARNING" not in r.stdout and not bad
    assert [(g[0], g[2], g[3]) for g in got] == [(i, f"pi2 hello {i}", b"\x00\x01\x00\x00") for i in (1, 2, 3)]
    pub = tokens[got[0][1]]  # the GID is that of the tool's MP token in the graph
    assert (pub.kind, pub.node, pub.topic, pub.type_hash) == ("MP", "pi2_hello", "/pi2_hello", STRING_HASH)
    assert got[0][1].hex() in r.stdout and "/pi2_hello" in r.stdout.splitlines()[0] + r.stdout


def test_the_first_step_shows_a_version_mismatch(fleet):
    ep = fleet.router()
    start_standin(fleet, ep, "--legacy")  # an old Jazzy robot; the tool left at the current format
    r, got, bad, _ = echo_and_hello(ep, legacy_robot=True, args=["--count", "3"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "uses the legacy attachment format" in r.stdout and "WARNING" in r.stdout
    assert "set PI2_ROS2_LEGACY_ATTACHMENT=1" in r.stdout
    assert not got and len(bad) == 3 and all("sequence_number is not found" in b for b in bad)


def test_the_first_step_without_an_echo_says_what_to_start(fleet):
    import subprocess

    from support.fleet import env

    ep = fleet.router()
    r = subprocess.run([sys.executable, "-m", "pi2_dist.robot.ros2", "--connect", ep, "--wait", "1"],
                       capture_output=True, text=True, timeout=60, env=env())
    assert r.returncode == 1 and "ros2 topic echo /pi2_hello std_msgs/msg/String" in r.stdout, r.stdout + r.stderr
    assert "cannot tell the robot's attachment format" in r.stdout
