"""A stand-in for a ROS 2 arm on rmw_zenoh: the MuJoCo via-point arm (2 links) behind a trajectory
controller, speaking rmw_zenoh's layout — a node with its ``NN`` token, a ``MS`` token for its command
subscription and a ``MP`` token for its joint-state publisher, topic keys with type hashes, CDR, attachments
with the GID rmw_zenoh would give its publisher. Not ROS 2 itself: what ``Ros2Arm`` is tested against here.

Commands are read as rmw_zenoh reads them (:mod:`support.ros2_upstream`): an attachment that rmw_zenoh's
subscription cannot decode (of the other format, truncated, missing) is **rejected** and the trajectory is not
executed — on a real robot that is an exception thrown in the Zenoh callback, which nothing in rmw_zenoh
catches. Stricter than a robot on purpose: the source GID must be the GID of an ``MP`` token of the graph on
this topic with this type, and no byte may follow the GID.

``python -m support.ros2_standin ENDPOINT [--legacy] [--events FILE]``: ``--legacy`` plays an rmw_zenoh of the
labelled-attachment releases (Jazzy 0.2.0–0.2.3); ``--events`` appends one JSON line per event (``token``,
``token_gone``, ``bad_token``, ``rejected``, ``trajectory``, ``settled``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import mujoco
import numpy as np
import zenoh

from pi2_dist.robot import ros2_msgs as M
from support import ros2_upstream as up
from tasks import planar_arm

DDS_TRAJECTORY = "trajectory_msgs::msg::dds_::JointTrajectory_"
DDS_JOINT_STATE = "sensor_msgs::msg::dds_::JointState_"
H_CMD, H_ST = "RIHS01_" + "ab" * 32, "RIHS01_" + "cd" * 32  # stand-in type hashes: the driver reads them
JOINTS = ["joint_1", "joint_2"]
QOS = "::,10:,:,:,,"  # a QoS(10) endpoint, as rmw_zenoh writes it


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("--legacy", action="store_true")
    ap.add_argument("--events", default=None)
    ap.add_argument("--node", default="arm_standin")
    ap.add_argument("--command", default="/arm/joint_trajectory")
    ap.add_argument("--states", default="/joint_states")
    ap.add_argument("--domain", type=int, default=0)
    a = ap.parse_args(argv)
    legacy, dom = a.legacy, a.domain
    events_lock = threading.Lock()

    def emit(event: str, **kw) -> None:
        if a.events:
            with events_lock, open(a.events, "a") as f:
                f.write(json.dumps({"event": event, "time": time.time(), **kw}) + "\n")

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(conf)
    zid = str(s.info.zid())
    mg = lambda n: n.replace("/", "%")  # noqa: E731
    node_tok = f"@ros2_lv/{dom}/{zid}/0/0/NN/%/%/{a.node}"
    ms_tok = f"@ros2_lv/{dom}/{zid}/0/10/MS/%/%/{a.node}/{mg(a.command)}/{DDS_TRAJECTORY}/{H_CMD}/{QOS}"
    mp_tok = f"@ros2_lv/{dom}/{zid}/0/11/MP/%/%/{a.node}/{mg(a.states)}/{DDS_JOINT_STATE}/{H_ST}/{QOS}"
    my_gid = up.gid_of(mp_tok)
    cmd_key = up.topic_keyexpr(dom, a.command, DDS_TRAJECTORY, H_CMD)
    state_key = up.topic_keyexpr(dom, a.states, DDS_JOINT_STATE, H_ST)

    graph: dict[str, up.Entity] = {}
    graph_lock = threading.Lock()

    def on_token(sample) -> None:
        k = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            try:
                e = up.parse_entity(k)
            except up.Rejected as err:
                emit("bad_token", key=k, reason=str(err))
                return
            with graph_lock:
                graph[k] = e
            emit("token", key=k, kind=e.kind, node=e.node, zid=e.zid)
        else:
            with graph_lock:
                graph.pop(k, None)
            emit("token_gone", key=k)

    m = planar_arm.load(2)
    d = mujoco.MjData(m)
    h = m.opt.timestep
    lock = threading.Lock()
    plan = {"t0": time.monotonic(), "q0": d.qpos.copy(), "times": np.array([0.0]), "q": d.qpos.copy()[None],
            "settled": True}
    last_seq: dict[bytes, int] = {}

    def publisher_of(gid: bytes, key: str) -> up.Entity | None:
        for _ in range(50):  # the token may arrive a moment after the data: wait for the graph to catch up
            with graph_lock:
                pubs = [e for e in graph.values() if e.kind == "MP" and e.gid == gid]
            if pubs:
                p = pubs[0]
                ok = p.topic == a.command and p.type == DDS_TRAJECTORY and p.type_hash == H_CMD
                return p if ok and up.topic_keyexpr(p.domain, p.topic, p.type, p.type_hash) == key else None
            time.sleep(0.01)
        return None

    def on_cmd(sample) -> None:
        att = sample.attachment
        raw = None if att is None else att.to_bytes()
        try:
            at = up.decode_attachment(raw, legacy=legacy)
        except up.Rejected as err:
            emit("rejected", reason=str(err), size=None if raw is None else len(raw))
            print("rejected:", err, flush=True)
            return
        pub = publisher_of(at.source_gid, str(sample.key_expr))
        if pub is None:
            emit("rejected", reason="the source GID is not that of an MP token for this topic in the graph",
                 gid=at.source_gid.hex())
            print("rejected: unknown publisher GID", flush=True)
            return
        prev = last_seq.get(at.source_gid, 0)
        last_seq[at.source_gid] = at.sequence_number
        try:
            tr = M.JointTrajectory.deserialize(sample.payload.to_bytes())
        except Exception as err:  # noqa: BLE001
            emit("rejected", reason=f"not a JointTrajectory: {err}")
            return
        if list(tr.joint_names) != JOINTS:
            emit("rejected", reason=f"joint names {list(tr.joint_names)}")
            return
        times = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in tr.points])
        q = np.array([list(p.positions) for p in tr.points])
        vel = [abs(v) for p in tr.points for v in p.velocities]
        with lock:
            at_q = d.qpos.tolist()
            plan.update(t0=time.monotonic(), q0=d.ctrl.copy(), times=times, q=q, settled=False)
        emit("trajectory", n=len(times), seq=at.sequence_number, seq_prev=prev,
             skew=(at.source_timestamp - time.time_ns()) / 1e9, publisher=pub.keyexpr, node=pub.node,
             first=q[0].tolist(), last=q[-1].tolist(), t_end=float(times[-1]), vmax=max(vel) if vel else None, at=at_q)
        print("trajectory", len(times), "points", flush=True)

    lv_sub = s.liveliness().declare_subscriber(f"@ros2_lv/{dom}/**", on_token, history=True)
    tokens = [s.liveliness().declare_token(k) for k in (node_tok, ms_tok, mp_tok)]
    sub = s.declare_subscriber(cmd_key, on_cmd)
    JS, HD, TM = M.JointState, M.Header, M.Time
    print("up", zid, flush=True)
    tick, seq = time.monotonic(), 0
    try:
        while True:
            for _ in range(5):
                with lock:
                    tau = time.monotonic() - plan["t0"]
                    ts, q = np.concatenate([[0.0], plan["times"]]), np.vstack([plan["q0"], plan["q"]])
                    d.ctrl[:] = [np.interp(tau, ts, q[:, j]) for j in range(2)]
                    mujoco.mj_step(m, d)
                    if not plan["settled"] and tau > ts[-1] + 0.05 and np.max(np.abs(d.qvel)) < 1e-3:
                        plan["settled"] = True
                        emit("settled", q=d.qpos.tolist(), target=q[-1].tolist())
            now = time.time()
            js = JS(HD(TM(int(now), int((now % 1) * 1e9)), ""), JOINTS, list(d.qpos), list(d.qvel), [])
            seq += 1
            att = up.encode_attachment(seq, time.time_ns(), my_gid, legacy=legacy)
            s.put(state_key, js.serialize(), attachment=att)
            tick += 5 * h
            time.sleep(max(0.0, tick - time.monotonic()))
    finally:
        sub.undeclare()
        for t in tokens:
            t.undeclare()
        lv_sub.undeclare()
        s.close()


if __name__ == "__main__":
    main(sys.argv[1:])
