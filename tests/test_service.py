"""Integration tests of the distributed service: real `pi2` processes, real Zenoh on 127.0.0.1 with
free ports, no mocks. The property: curve.csv's costs are bit-identical to the in-process runner's
whatever the fleet does (1, 2, 3 workers on two routers, a worker SIGKILLed or joining mid-run, the
learner killed and resumed, two runs on one router)."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pi2_dist.core import registry
from pi2_dist.optim.factory import make_optimizer
from pi2_dist.learner.inprocess import run_inprocess
from pi2_dist.optim.rundir import read_curve
from pi2_dist.transport.session import free_port
from support.fleet import Fleet, updates_done, wait_for

PI2 = [sys.executable, "-m", "pi2_dist.cli"]
KIN = "viapoint-kin-2"


@functools.lru_cache(maxsize=None)
def reference(task: str, updates: int, rollouts: int, seed: int, algo: str = "pi2") -> tuple[float, ...]:
    """The in-process learning curve (costs) the distributed runs must reproduce bit for bit."""
    t = registry.make(task)
    opt = make_optimizer(algo, t, n_updates=updates, n_rollouts=rollouts, n_reuse=min(5, rollouts - 1), seed=seed,
                         noise_mode="rollout", annealing="linear")
    run_inprocess(t, opt)
    return tuple(r.cost for r in opt.curve)


def costs(out: Path) -> tuple[float, ...]:
    return tuple(r["cost"] for r in read_curve(out / "curve.csv"))


def rollout_workers(out: Path) -> list[str]:
    lines = (out / "rollouts.csv").read_text().splitlines()[1:]
    return [ln.split(",")[2] for ln in lines]


@pytest.fixture
def fleet(tmp_path):
    f = Fleet(tmp_path)
    try:
        yield f
    finally:
        f.close()


def assert_same_curve(out: Path, task: str, updates: int, rollouts: int, seed: int, log: str = "") -> None:
    got, want = costs(out), reference(task, updates, rollouts, seed)
    assert got == want, f"curve differs from the in-process run\n{log[-3000:]}"


def test_the_fleet_audit_counts_update_numbers_not_rows(tmp_path):
    """The audit of the fault tests (``support.fleet.audit``): a complete run directory is clean; one
    whose curve.csv holds an update twice and misses another (as many rows as updates) loses an update."""
    from support.fleet import audit, reference

    want, batches = reference(KIN, 3, 4, 0)

    def run_dir(updates) -> Path:
        d = tmp_path / "-".join(map(str, updates))
        d.mkdir()
        (d / "curve.csv").write_text("update,cost\n" + "".join(f"{u},{want[u]!r}\n" for u in updates))
        (d / "rollouts.csv").write_text("update,index\n" + "".join(f"{u},{i}\n" for u in sorted(batches)
                                                                   for i in batches[u]))
        return d

    clean = {"identical": True, "updates_lost": 0, "lost": 0, "doubled": 0, "extra": 0}
    assert audit(run_dir([0, 1, 2, 3]), KIN, 3, 4, 0) == clean
    assert audit(run_dir([0, 1, 1, 3]), KIN, 3, 4, 0)["updates_lost"] == 1
    assert audit(run_dir([0, 1, 3]), KIN, 3, 4, 0) == {**clean, "identical": False, "updates_lost": 1}


# --- pi2 local -------------------------------------------------------------------------------------
@pytest.mark.parametrize("workers", [1, 2])
def test_local_matches_inprocess(tmp_path, workers):
    out = tmp_path / "run"
    p = subprocess.run([*PI2, "local", "--task", KIN, "--workers", str(workers), "--updates", "6", "--rollouts", "8",
                        "--seed", "3", "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=90)
    assert p.returncode == 0, p.stderr
    assert_same_curve(out, KIN, 6, 8, 3, p.stderr)
    assert {"curve.csv", "rollouts.csv", "config.toml", "theta.npy", "checkpoint.npz"} <= set(os.listdir(out))
    names = rollout_workers(out)
    assert len(names) == 1 + 8 + 5 * (1 + 3) + 1  # eval + K new, then eval + K-reuse, final eval
    assert set(names) == {f"local-{i}" for i in range(workers)}  # every worker took part
    header = (out / "curve.csv").read_text().splitlines()[0]
    assert header.startswith("update,rollouts,cost")
    assert (out / "rollouts.csv").read_text().startswith("update,index,worker,start,end,status\n")


def test_other_algorithms_over_the_wire(tmp_path):
    """pi2-cma sends a covariance factor, cma-es explicit samples; both runs at once, each 2 workers."""
    from pi2_dist.optim.factory import algo_names

    algos = ("pi2-cma", "cma-es")
    assert set(algos) <= set(algo_names())
    procs = {a: subprocess.Popen([*PI2, "local", "--task", KIN, "--workers", "2", "--updates", "3", "--rollouts", "8",
                                  "--seed", "2", "--out", str(tmp_path / a), "--algo", a, "--no-progress"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for a in algos}
    try:
        for a, p in procs.items():
            _, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
            assert costs(tmp_path / a) == reference(KIN, 3, 8, 2, a), (a, err)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()


def test_local_mujoco_arm(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([*PI2, "local", "--task", "viapoint-2", "--workers", "2", "--updates", "3", "--rollouts", "6",
                        "--seed", "0", "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=90)
    assert p.returncode == 0, p.stderr
    assert_same_curve(out, "viapoint-2", 3, 6, 0, p.stderr)


def test_local_restarts_a_worker_killed_mid_run_and_the_curve_is_unchanged(tmp_path):
    import re

    from support import tasks
    from support.fleet import env

    out, err_path = tmp_path / "run", tmp_path / "stderr.log"
    with open(err_path, "w") as err:
        p = subprocess.Popen([*PI2, "local", "--task", tasks.SLOW, "--workers", "2", "--updates", "150", "--rollouts",
                              "6", "--seed", "5", "--out", str(out), "--no-progress"], stdout=subprocess.PIPE,
                             stderr=err, text=True, env=env())
    try:
        log = lambda: err_path.read_text()  # noqa: E731
        wait_for(lambda: updates_done(out) >= 1, 60, "the first update")
        pid0, pid1 = (int(re.search(rf"local-{i} pid (\d+)", log()).group(1)) for i in (0, 1))
        os.kill(pid0, signal.SIGKILL)
        # local-1 holds still until the replacement has joined (a loaded machine starts it slowly): the
        # run cannot end before local-0-r1 took part; local-1's ticket goes to it if the deadline passes
        wait_for(lambda: "restarted as local-0-r1" in log(), 60, "the restart")
        os.kill(pid1, signal.SIGSTOP)
        try:
            wait_for(lambda: "worker local-0-r1 joined" in log(), 60, "local-0-r1 joined")
        finally:
            os.kill(pid1, signal.SIGCONT)
        stdout, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, log()
    assert re.search(r"local worker local-0 \(pid \d+\) was killed by SIGKILL.*; restarted as local-0-r1", log()), log()
    assert "Traceback" not in log()
    assert_same_curve(out, KIN, 150, 6, 5, log())  # the same arm without the sleep: the same curve
    names = set(rollout_workers(out))
    assert {"local-0", "local-1", "local-0-r1"} <= names, names  # the restarted worker took part
    assert (out / "logs" / "worker-0.log").exists() and (out / "logs" / "worker-0-r1.log").exists()


def test_local_worker_restarts_are_bounded(tmp_path, caplog):
    """Restarts up to the budget; past it a death is reported once and the run goes on with the workers
    left; when none is left the run stops with the reason."""
    import multiprocessing as mp

    from pi2_dist.supervisor.local import LocalWorkers, stop_processes

    ws = LocalWorkers(mp.get_context("spawn"), 2, f"tcp/127.0.0.1:{free_port()}", tmp_path, restarts=1)

    def kill(i):
        ws.procs[i].kill()
        ws.procs[i].join(10)
        ws._next_watch = 0.0

    try:
        ws._next_watch = 0.0
        ws.watch()  # alive: nothing happens
        assert ws.ids == ["local-0", "local-1"] and ws.restarts_left == 1
        kill(0)
        ws.watch()
        assert ws.ids == ["local-0-r1", "local-1"] and ws.restarts_left == 0
        assert ws.logs[0] == tmp_path / "worker-0-r1.log"
        kill(0)
        ws.watch()  # the budget is used up: reported, not restarted, the other worker goes on
        assert ws.ids == ["local-0-r1", "local-1"] and not ws.procs[0].is_alive() and ws.procs[1].is_alive()
        ws._next_watch = 0.0
        ws.watch()  # reported once only
        assert caplog.text.count("not restarted (the run's 1 restarts are used up); 1 of 2 local workers left") == 1
        kill(1)
        with pytest.raises(RuntimeError, match=r"local worker local-1 \(pid \d+\) was killed by SIGKILL; every "
                                               r"local worker is gone and the run's 1 worker restarts are used up"):
            ws.watch()
    finally:
        stop_processes(ws.procs)


# --- fleets ----------------------------------------------------------------------------------------
def test_three_workers_on_two_routers(fleet, tmp_path):
    a = fleet.router("router-a")
    b = fleet.router("router-b", connect=a)
    fleet.worker("w0", a)
    fleet.worker("w1", b)
    fleet.worker("w2", b)
    out = tmp_path / "run"
    # the learner is on router A; w1 and w2 reach it only through router B
    wait_for(lambda: all("up:" in fleet.log(w) for w in ("w0", "w1", "w2")), 30, "workers up")
    fleet.learner("learner", a, out, updates=6, rollouts=9, seed=2)
    assert fleet.wait("learner") == 0, fleet.log("learner")
    assert_same_curve(out, KIN, 6, 9, 2, fleet.log("learner"))
    assert {"w1", "w2"} & set(rollout_workers(out))


def test_sigkilled_worker_mid_run(fleet, tmp_path):
    ep = fleet.router()
    w0 = fleet.worker("w0", ep, "--delay", "0.03")
    fleet.worker("w1", ep, "--delay", "0.03")
    wait_for(lambda: all("up:" in fleet.log(w) for w in ("w0", "w1")), 30, "workers up")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, updates=40, rollouts=6, seed=4)  # seconds left at the kill, even loaded
    wait_for(lambda: updates_done(out) >= 4, 60, "4 updates")
    w0.send_signal(signal.SIGKILL)
    assert fleet.wait("learner") == 0, fleet.log("learner")
    assert updates_done(out) == 41
    assert_same_curve(out, KIN, 40, 6, 4, fleet.log("learner"))
    assert "worker w0 left" in fleet.log("learner")
    lines = (out / "rollouts.csv").read_text().splitlines()[1:]
    assert int(lines[-1].split(",")[0]) == 40 and lines[-1].split(",")[2] == "w1"


def test_worker_joining_mid_run(fleet, tmp_path):
    ep = fleet.router()
    w0 = fleet.worker("w0", ep, "--delay", "0.1")
    wait_for(lambda: "up:" in fleet.log("w0"), 30, "w0 up")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, updates=30, rollouts=6, seed=5)
    wait_for(lambda: updates_done(out) >= 3, 60, "3 updates")
    # w0 holds still until w1 has joined (a loaded machine starts a process slower than the run goes on);
    # a ticket of w0 whose deadline passes meanwhile goes to w1, the curve is the same either way
    w0.send_signal(signal.SIGSTOP)
    try:
        fleet.worker("w1", ep, "--delay", "0.1")
        wait_for(lambda: "worker w1 joined" in fleet.log("learner"), 60, "w1 joined")
    finally:
        w0.send_signal(signal.SIGCONT)
    assert fleet.wait("learner") == 0, fleet.log("learner")
    assert_same_curve(out, KIN, 30, 6, 5, fleet.log("learner"))
    names = rollout_workers(out)
    assert "w1" in names and names[0] == "w0"


def test_learner_killed_and_resumed_continues_the_same_curve(fleet, tmp_path):
    ep = fleet.router()
    fleet.worker("w0", ep, "--delay", "0.03")
    fleet.worker("w1", ep, "--delay", "0.03")
    out = tmp_path / "run"
    lr = fleet.learner("learner", ep, out, updates=30, rollouts=6, seed=6)
    wait_for(lambda: updates_done(out) >= 5, 60, "5 updates")
    lr.send_signal(signal.SIGKILL)
    lr.wait(10)
    done = updates_done(out)
    assert 5 <= done < 31
    fleet.start("resumed", "learner", "--resume", str(out), "--connect", ep, "--no-progress")
    assert fleet.wait("resumed") == 0, fleet.log("resumed")
    assert_same_curve(out, KIN, 30, 6, 6, fleet.log("resumed"))
    # rollouts.csv: one row per rollout of each update, none lost or doubled by the crash
    ups = [int(ln.split(",")[0]) for ln in (out / "rollouts.csv").read_text().splitlines()[1:]]
    assert sorted(set(ups)) == list(range(31))
    assert ups.count(0) == 7 and all(ups.count(u) == 2 for u in range(1, 30)) and ups.count(30) == 1


def test_two_runs_share_one_router(fleet, tmp_path):
    ep = fleet.router()
    fleet.worker("w0", ep)
    fleet.worker("w1", ep)
    a, b = tmp_path / "a", tmp_path / "b"
    fleet.learner("la", ep, a, updates=8, rollouts=6, seed=7)
    fleet.learner("lb", ep, b, task="viapoint-kin-10", updates=8, rollouts=6, seed=8)
    assert fleet.wait("la") == 0, fleet.log("la")
    assert fleet.wait("lb") == 0, fleet.log("lb")
    assert_same_curve(a, KIN, 8, 6, 7, fleet.log("la"))
    assert_same_curve(b, "viapoint-kin-10", 8, 6, 8, fleet.log("lb"))
    assert "dropped none" in fleet.log("la") and "dropped none" in fleet.log("lb")


# --- user experience -------------------------------------------------------------------------------
def test_worker_and_learner_started_before_the_router_wait_for_it(fleet, tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run"
    fleet.worker("w0", ep)
    fleet.learner("learner", ep, out, updates=3, rollouts=4, seed=9)
    wait_for(lambda: "no router" in fleet.log("w0") and "no router" in fleet.log("learner"), 30, "retry messages")
    fleet.router(port=port)
    assert fleet.wait("learner") == 0, fleet.log("learner")
    assert_same_curve(out, KIN, 3, 4, 9)


def test_learner_without_workers_says_so_waits_and_stops_cleanly_on_ctrl_c(fleet, tmp_path):
    ep = fleet.router()
    out = tmp_path / "run"
    lr = fleet.learner("learner", ep, out, updates=3, rollouts=4, seed=9)
    wait_for(lambda: "no workers serving" in fleet.log("learner"), 30, "the no-workers message")
    lr.send_signal(signal.SIGINT)
    assert fleet.wait("learner", 20) == 130
    log = fleet.log("learner")
    assert "Traceback" not in log and "checkpoint kept" in log
    # a worker arriving later lets the resumed run finish
    fleet.worker("w0", ep)
    fleet.start("resumed", "learner", "--resume", str(out), "--connect", ep, "--no-progress")
    assert fleet.wait("resumed") == 0, fleet.log("resumed")
    assert_same_curve(out, KIN, 3, 4, 9)
    assert (out / "rollouts.csv").read_text().startswith("update,index,worker,start,end,status\n")


@pytest.mark.parametrize("args, needle", [
    (["learner", "--task", "nope", "--updates", "1", "--rollouts", "2", "--seed", "0", "--out", "X"], "unknown task"),
    (["learner", "--task", KIN, "--updates", "1", "--rollouts", "0", "--seed", "0", "--out", "X"], "--rollouts"),
    (["learner", "--task", KIN, "--reuse", "10"], "--reuse must be in [0, rollouts) = [0, 10)"),  # default K
    (["learner", "--connect", "tcp/nohost", "--task", KIN, "--updates", "1", "--rollouts", "4", "--seed", "0",
      "--out", "X"], "bad endpoint"),
    (["learner", "--resume", "nowhere"], "no checkpoint"),
    (["local", "--task", "nope", "--workers", "2", "--updates", "1", "--rollouts", "2", "--seed", "0", "--out", "X"],
     "unknown task"),
    (["local", "--task", KIN, "--workers", "0", "--updates", "1", "--rollouts", "2", "--seed", "0", "--out", "X"],
     "--workers"),
    (["local", "--task", KIN, "--restarts", "-1", "--updates", "1", "--rollouts", "2", "--seed", "0", "--out", "X"],
     "--restarts"),
    (["worker", "--tasks", "nope"], "unknown task"),
    (["worker", "--threads", "0"], "--threads"),
    (["worker", "--config", "missing.json5"], "cannot read config"),
    (["router", "--listen", "bogus"], "bad endpoint"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, monkeypatch, args, needle):
    from typer.testing import CliRunner

    from pi2_dist.cli import app

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, (r.stdout, r.stderr, r.exception)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("pi2: error:") and needle in lines[0], r.stderr


def test_bad_input_in_a_real_process_has_no_traceback(tmp_path):
    p = subprocess.run([*PI2, "local", "--task", "nope", "--workers", "2", "--updates", "1", "--rollouts", "2",
                        "--seed", "0", "--out", "X"], capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.startswith("pi2: error: unknown task") and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "X").exists()


def _no_double_counting(out: Path) -> None:
    keys_ = [tuple(ln.split(",")[:2]) for ln in (out / "rollouts.csv").read_text().splitlines()[1:]]
    assert len(keys_) == len(set(keys_)), "a rollout was counted twice"


def test_stalled_worker_loses_its_share_after_the_deadline(fleet, tmp_path):
    ep = fleet.router()
    w0 = fleet.worker("w0", ep, "--delay", "0.03")
    fleet.worker("w1", ep, "--delay", "0.03")
    wait_for(lambda: all("up:" in fleet.log(w) for w in ("w0", "w1")), 30, "workers up")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, updates=25, rollouts=6, seed=10, extra=("--deadline", "1"))
    wait_for(lambda: updates_done(out) >= 4, 60, "4 updates")
    w0.send_signal(signal.SIGSTOP)
    try:
        wait_for(lambda: "missed its deadline" in fleet.log("learner"), 20, "the deadline to pass")
        time.sleep(1.0)
    finally:
        w0.send_signal(signal.SIGCONT)
    assert fleet.wait("learner") == 0, fleet.log("learner")
    assert_same_curve(out, KIN, 25, 6, 10, fleet.log("learner"))
    _no_double_counting(out)


def test_router_restart_mid_run(fleet, tmp_path):
    port = free_port()
    ep = fleet.router(port=port)
    fleet.worker("w0", ep, "--delay", "0.03")
    fleet.worker("w1", ep, "--delay", "0.03")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, updates=30, rollouts=6, seed=11)
    wait_for(lambda: updates_done(out) >= 4, 60, "4 updates")
    fleet.procs["router"].kill()
    fleet.procs["router"].wait(10)
    at = updates_done(out)
    fleet.router("router2", port=port)
    assert fleet.wait("learner", 90) == 0, fleet.log("learner")
    assert at < 31
    assert_same_curve(out, KIN, 30, 6, 11, fleet.log("learner"))
    _no_double_counting(out)


FOREIGN_WORKER = r'''
"""A worker written from docs/protocol.md: raw zenoh + msgpack, noise=params (it never regenerates
noise). Only the simulation itself borrows the task's code, so its curve can be compared bitwise."""
import queue, sys, time
import msgpack, numpy as np, zenoh

EP, ME, TASK = sys.argv[1], sys.argv[2], sys.argv[3]
def arr(a):
    a = np.ascontiguousarray(a, "<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "bytes": a.tobytes()}
def unarr(d):
    return np.frombuffer(d["bytes"], "<f8").reshape(d["shape"])

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", f'["{EP}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
work = queue.Queue()
waves = set()
def on_job(smp):  # the first wave of assignments travels inside the job (first broadcast per update)
    j = msgpack.unpackb(smp.payload.to_bytes())
    if (j["run"], j["epoch"], j["update"]) in waves:
        return
    waves.add((j["run"], j["epoch"], j["update"]))
    for e in j.get("assign", []):
        if e["worker"] == ME:
            print("ticket from a wave", flush=True)
            work.put({**e, "run": j["run"], "epoch": j["epoch"], "update": j["update"]})
def on_assign(smp):
    print("ticket from an assign message", flush=True)
    work.put(msgpack.unpackb(smp.payload.to_bytes()))
jsub = s.declare_subscriber("pi2/v1/run/*/job", on_job)
sub = s.declare_subscriber(f"pi2/v1/run/*/assign/{ME}", on_assign)
WAVES = sys.argv[4] == "1"  # advertise waves=1: it reads its first-wave tickets from the job
tok = s.liveliness().declare_token(f"pi2/v1/worker/{ME}/kind=sim/concurrency=64/tasks={TASK}/noise=params"
                                   + ("/waves=1" if WAVES else ""))
print("up:", ME, flush=True)
from pi2_dist.core import registry   # the simulator only
task = registry.make(TASK)
while True:
    a = work.get()
    req = {"v": 1, "type": "params_request", "run": a["run"], "epoch": a["epoch"], "update": a["update"],
           "worker": ME, "indices": a["indices"]}
    p = None
    for r in s.get(f"pi2/v1/run/{a['run']}/params", payload=msgpack.packb(req),
                   consolidation=zenoh.ConsolidationMode.NONE, timeout=5):
        if r.ok is not None:
            p = unarr(msgpack.unpackb(r.ok.payload.to_bytes())["params"])
    if p is None:
        continue
    t0 = time.time()
    out = task.rollout(p)
    t1 = time.time()
    n = len(a["indices"])
    res = {"v": 1, "type": "result", "run": a["run"], "epoch": a["epoch"], "update": a["update"], "worker": ME,
           "ticket": a["ticket"], "indices": a["indices"], "q": arr(out.q), "phi": arr(out.phi),
           "status": list(out.status), "reason": list(out.reason) or [""] * n,
           "metrics": {k: arr(v) for k, v in out.metrics.items()}, "start": arr(np.full(n, t0)),
           "end": arr(np.full(n, t1))}
    s.put(f"pi2/v1/run/{a['run']}/result/{ME}", msgpack.packb(res), congestion_control=zenoh.CongestionControl.BLOCK)
'''


@pytest.mark.parametrize("waves", ["1", "0"])
def test_a_worker_written_from_the_protocol_doc(fleet, tmp_path, waves):
    """With ``waves=1`` in its token its tickets travel inside the jobs; without (an older worker), as
    assign messages — the same curve either way."""
    ep = fleet.router()
    script = tmp_path / "foreign_worker.py"
    script.write_text(FOREIGN_WORKER)
    log = open(tmp_path / "foreign.log", "w")
    fleet.procs["foreign"] = subprocess.Popen([sys.executable, str(script), ep, "foreign-0", KIN, waves], stdout=log,
                                              stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wait_for(lambda: "up:" in fleet.log("foreign"), 30, "the foreign worker")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, updates=4, rollouts=6, seed=12)
    assert fleet.wait("learner") == 0, fleet.log("learner") + fleet.log("foreign")
    assert_same_curve(out, KIN, 4, 6, 12, fleet.log("learner"))
    assert set(rollout_workers(out)) == {"foreign-0"}
    flog = fleet.log("foreign")
    # (update 0 may start before the learner has seen the worker: that ticket is an assign message)
    assert ("ticket from a wave" in flog) == (waves == "1"), flog


def test_config_toml_with_flags_overriding_it(tmp_path):
    out = tmp_path / "run"
    (tmp_path / "run.toml").write_text(f'[run]\ntask = "{KIN}"\nupdates = 50\nrollouts = 5\nseed = 13\n'
                                       f'out = "{out}"\n')
    p = subprocess.run([*PI2, "local", "--config", str(tmp_path / "run.toml"), "--workers", "1", "--updates", "3",
                        "--no-progress"], capture_output=True, text=True, timeout=90)
    assert p.returncode == 0, p.stderr
    assert_same_curve(out, KIN, 3, 5, 13, p.stderr)
    import tomllib

    resolved = tomllib.loads((out / "config.toml").read_text())["run"]
    assert resolved["updates"] == 3 and resolved["rollouts"] == 5 and resolved["reuse"] == 4 and resolved["run_id"]


def test_ctrl_c_on_pi2_local_then_resume_it(tmp_path):
    """Ctrl-C in the middle of a ``pi2 local`` run, then ``--resume``: the curve of one uninterrupted run
    and every rollout in rollouts.csv once. The workers are held with SIGSTOP before the Ctrl-C, so the
    run cannot end first."""
    import re

    from support import tasks
    from support.fleet import env

    out, log_path = tmp_path / "run", tmp_path / "local.log"
    U = 60  # each update of the slow arm sleeps >= 20 ms: more than a second of run left after 2 updates
    cmd = [*PI2, "local", "--task", tasks.SLOW, "--workers", "2", "--updates", str(U), "--rollouts", "6", "--seed",
           "14", "--out", str(out), "--no-progress"]
    with open(log_path, "w") as f:  # a terminal's Ctrl-C reaches the whole process group (learner, router, workers)
        p = subprocess.Popen(cmd, start_new_session=True, stdout=f, stderr=subprocess.STDOUT, env=env())
    log = lambda: log_path.read_text()  # noqa: E731
    pids = []
    try:
        wait_for(lambda: updates_done(out) >= 2, 60, "2 updates")
        pids = [int(re.search(rf"local-{i} pid (\d+)", log()).group(1)) for i in (0, 1)]
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)  # no rollout is run from here on
        held = updates_done(out)
        assert p.poll() is None and held < U + 1, log()  # the run is held in the middle
        os.killpg(p.pid, signal.SIGINT)
        for pid in pids:  # the SIGTERM of pi2 local's shutdown reaches them
            os.kill(pid, signal.SIGCONT)
        p.wait(30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130 and "Traceback" not in log() and "pi2 local --resume" in log(), log()
    stopped_at = updates_done(out)
    assert held <= stopped_at < U + 1, (held, stopped_at)
    r = subprocess.run([*PI2, "local", "--resume", str(out), "--workers", "1", "--no-progress"], capture_output=True,
                       text=True, timeout=120, env=env())
    assert r.returncode == 0, r.stderr
    assert_same_curve(out, KIN, U, 6, 14, r.stderr)  # the same arm without the sleep: the same curve
    ups = [int(ln.split(",")[0]) for ln in (out / "rollouts.csv").read_text().splitlines()[1:]]
    assert ups.count(0) == 7 and all(ups.count(u) == 2 for u in range(1, U)) and ups.count(U) == 1
    assert len(ups) == 7 + 2 * (U - 1) + 1


def test_a_worker_that_never_delivers_costs_one_deadline_not_one_per_update(fleet, tmp_path):
    ep = fleet.router()
    fleet.worker("honest", ep, "--delay", "0.05")
    fleet.worker("sink", ep, "--delay", "100000")  # takes assignments, never answers
    wait_for(lambda: all("up:" in fleet.log(w) for w in ("honest", "sink")), 30, "workers up")
    out = tmp_path / "run"
    t0 = time.monotonic()
    fleet.learner("learner", ep, out, updates=40, rollouts=6, seed=15, extra=("--deadline", "1"))
    assert fleet.wait("learner") == 0, fleet.log("learner")
    took = time.monotonic() - t0
    assert_same_curve(out, KIN, 40, 6, 15, fleet.log("learner"))
    log = fleet.log("learner")
    assert "backup of ticket" in log and set(rollout_workers(out)) == {"honest"}
    assert took < 30, f"{took:.1f} s"
    _no_double_counting(out)


CORRUPTER = r'''
"""Republishes a valid but altered copy of every job, assignment and result it sees: jobs with θ
shifted (assignments name their job by digest), assignments with indices rotated (results must match
their ticket), results re-addressed to another ticket or another learner incarnation.
None of them may change the learning curve, whatever order they arrive in. (A result copy that keeps
ticket and indices and only changes the costs is a consistent forgery: if it beats the genuine result
the learner cannot tell them apart and counts the second as a 'conflict'. Only authentication —
`pi2 local --secure`, deploy/ — keeps such a peer off the network; tests/test_hostile_peer.py has the
'conflict' case.)"""
import sys, time
import msgpack, numpy as np, zenoh

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", f'["{sys.argv[1]}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
seen = 0

def bend(arr, delta):
    a = np.frombuffer(arr["bytes"], "<f8") + delta
    return {**arr, "bytes": a.tobytes()}

def on(sample):
    global seen
    try:
        m = msgpack.unpackb(sample.payload.to_bytes())
        if m.get("corrupted"):
            return
        m["corrupted"] = True
        if m["type"] == "job":
            m["theta"] = bend(m["theta"], 1.0)
        elif m["type"] == "assign":
            m["indices"] = m["indices"][1:] + m["indices"][:1]
        elif m["type"] == "result":
            # (not rotated indices: rotating the result of a rotated 2-rollout assignment would restore
            # the genuine order — a consistent forgery, which only authentication stops)
            m["q"] = bend(m["q"], -1e6)
            if seen % 2:
                m["ticket"] = m["ticket"] + 1000
            else:
                m["epoch"] = "f" * len(m["epoch"])
        else:
            return
        seen += 1
        s.put(str(sample.key_expr), msgpack.packb(m), congestion_control=zenoh.CongestionControl.BLOCK)
        if seen % 20 == 1:
            print("corrupted", seen, flush=True)
    except Exception as e:
        print("error", e, flush=True)

sub = s.declare_subscriber("pi2/v1/run/**", on)
print("up:", flush=True)
while True:
    time.sleep(1)
'''


def test_corrupted_copies_of_jobs_assignments_and_results_do_not_bend_theta(fleet, tmp_path):
    ep = fleet.router()
    script = tmp_path / "corrupter.py"
    script.write_text(CORRUPTER)
    log = open(tmp_path / "corrupter.log", "w")
    fleet.procs["corrupter"] = subprocess.Popen([sys.executable, str(script), ep], stdout=log,
                                                stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    fleet.worker("w0", ep)
    fleet.worker("w1", ep)
    wait_for(lambda: all("up:" in fleet.log(w) for w in ("w0", "w1", "corrupter")), 30, "fleet up")
    out = tmp_path / "run"
    fleet.learner("learner", ep, out, updates=10, rollouts=8, seed=16)
    assert fleet.wait("learner") == 0, fleet.log("learner")
    assert "corrupted" in fleet.log("corrupter")
    assert_same_curve(out, KIN, 10, 8, 16, fleet.log("learner"))
    _no_double_counting(out)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def test_pi2_local_children_exit_when_the_parent_is_killed(tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen([*PI2, "local", "--task", KIN, "--workers", "2", "--updates", "100000", "--rollouts", "4",
                          "--seed", "0", "--out", str(out), "--no-progress"], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: updates_done(out) >= 3, 60, "a few updates")
        p.kill()
        p.wait(10)
        wait_for(lambda: not _group_alive(p.pid), 15, "the router and workers to stop")
    finally:
        if _group_alive(p.pid):
            os.killpg(p.pid, signal.SIGKILL)


def test_a_first_wave_too_large_for_the_job_goes_out_as_assign_messages(tmp_path, monkeypatch):
    """Past WAVE_MAX tickets the job carries no wave and each worker gets an assign message (a large
    fleet must not make every worker decode every other worker's tickets); same curve either way."""
    from pi2_dist.learner import distributed
    from pi2_dist.learner.distributed import LearnerConfig
    from pi2_dist.supervisor.local import run_local

    monkeypatch.setattr(distributed, "WAVE_MAX", 1)  # 2 workers: 2 tickets > 1
    sent = []
    cfg = LearnerConfig(task=KIN, updates=6, rollouts=8, seed=3, out=tmp_path / "run", progress=False)

    def spy(learner):
        put = learner._put
        learner._put = lambda key, payload: (sent.append(key), put(key, payload))

    run_local(cfg, workers=2, on_learner=spy)
    assert sum("/assign/" in k for k in sent) >= 2 * 6  # every update's tickets as messages
    assert_same_curve(cfg.out, KIN, 6, 8, 3)


def test_a_worker_runs_its_first_wave_once_even_if_it_fetched_the_job_first():
    """The broadcast may still be decoding when a reassigned ticket makes the worker fetch the same job
    from the queryable: the broadcast's wave is still its to run (once), an altered copy's never."""
    import numpy as np

    from pi2_dist.protocol import codec, keys
    from pi2_dist.worker.service import Worker, WorkerConfig

    job = codec.Job("r1", "e1", 3, KIN, "pi2", 7, np.zeros((2, 10)), np.ones(2), "rollout", (-1, 0, 1), False,
                    None, None, (codec.WaveTicket("me", 5, (-1, 0), 5.0), codec.WaveTicket("other", 6, (1,), 5.0)))
    data = codec.encode(job)

    class Sample:
        def __init__(self, b):
            self.payload, self.key_expr = type("P", (), {"to_bytes": lambda s: b})(), keys.job("r1")

    w = Worker(WorkerConfig(connect=["tcp/127.0.0.1:7447"], worker_id="me"))
    w._remember(codec.digest(data), codec.decode(data, codec.Job))  # fetched from the queryable first
    w._on_job(Sample(data))  # then its broadcast
    w._on_job(Sample(data))  # a duplicate delivery
    altered = codec.encode(codec.Job(**{**job.__dict__, "theta": np.ones((2, 10))}))
    w._on_job(Sample(altered))  # a republished, altered copy
    got = [w.assignments.get_nowait() for _ in range(w.assignments.qsize())]
    assert [(a.ticket, a.indices, a.job) for a in got] == [(5, (-1, 0), codec.digest(data))]


def test_a_result_against_another_job_copy_is_refused_and_its_ticket_sent_again_once(tmp_path):
    """A worker that took the wave of a forged job copy (broadcast before the genuine one) names that
    copy in its result: refused (``mismatch``), the ticket re-sent once naming the genuine job."""
    import numpy as np

    from pi2_dist.learner.distributed import LearnerConfig, prepare
    from pi2_dist.protocol import codec, keys

    lr = prepare(LearnerConfig(task=KIN, updates=2, rollouts=2, seed=1, out=tmp_path / "run", progress=False,
                               reuse=0))
    sent = []
    lr._put = lambda key, payload: sent.append((key, codec.decode(payload)))
    lr.sched.worker_up(keys.Capabilities("w0", tasks=(KIN,), waves=True))
    lr.sched.begin(0, (-1, 0))
    (t,) = lr.sched.assign(0.0)
    lr._job_digest = "a" * 32
    N = lr.task.layout.n_steps

    def result(job):
        return codec.Result(lr.run_id, lr.epoch, 0, "w0", t.ticket, t.indices, np.zeros((2, N)), np.zeros(2),
                            ("ok",) * 2, ("",) * 2, {}, np.zeros(2), np.ones(2), job)

    lr._handle("result", result("b" * 32), 0.1)
    lr._handle("result", result("b" * 32), 0.2)  # again: not re-sent twice
    assert [(k, m.ticket, m.job) for k, m in sent] == [(keys.assign(lr.run_id, "w0"), t.ticket, "a" * 32)]
    assert lr.rejects.snapshot() == {"mismatch": 2} and not lr.sched.complete
    decline = codec.Decline(lr.run_id, lr.epoch, 0, "w0", t.ticket, "task renamed in the copy", "b" * 32)
    lr._handle("decline", decline, 0.25)  # a decline about the forged copy: refused, the worker stays in
    assert lr.sched.eligible_count() == 1 and lr.rejects.snapshot() == {"mismatch": 3}
    lr._handle("result", result("a" * 32), 0.3)  # the genuine job's result is accepted
    assert lr.sched.complete
