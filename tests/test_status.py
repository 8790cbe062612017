"""``pi2 status``: a real router, two worker processes, two learner processes (two runs), read by the
command itself (``--json``), by its live view in a real terminal (tmux), and against a forged reply."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid

import msgspec
import pytest
import zenoh

from pi2_dist.protocol import keys
from pi2_dist.protocol import status as st
from pi2_dist.protocol.codec import CodecError
from pi2_dist.transport.session import free_port, make_config

PI2 = [sys.executable, "-m", "pi2_dist.cli"]
KIN = "viapoint-kin-2"


def _status(ep: str) -> dict:
    p = subprocess.run([*PI2, "status", "--connect", ep, "--json"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """A router (this process), workers w1 (threads 2) and w2, and two runs: pi2 and pibb (shared by
    the tests of this module: the runs are long, the tests only read them)."""
    tmp_path = tmp_path_factory.mktemp("status")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[ep]))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = []
    try:
        for wid, threads in (("w1", "2"), ("w2", "1")):
            procs.append(subprocess.Popen([*PI2, "worker", "--connect", ep, "--id", wid, "--threads", threads,
                                           "--tasks", KIN, "--delay", "0.02", "-q"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        runs = {}
        for algo in ("pi2", "pibb"):
            run = f"st-{algo}"
            procs.append(subprocess.Popen([*PI2, "learner", "--connect", ep, "--task", KIN, "--algo", algo,
                                           "--rollouts", "6", "--seed", "1", "--updates", "100000", "--run-id", run,
                                           "--out", str(tmp_path / run), "--no-progress"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            runs[run] = algo
        yield ep, runs
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(30)
        router.close()


def _wait(ep: str, ok, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        snap = _status(ep)
        if ok(snap):
            return snap
        assert time.monotonic() < deadline, snap
        time.sleep(0.5)


def test_status_json_lists_both_workers_and_both_runs_as_they_progress(fleet):
    ep, runs = fleet
    snap = _wait(ep, lambda s: len(s["runs"]) == 2 and all(r["update"] >= 3 and len(r["workers"]) == 2
                                                           for r in s["runs"]) and len(s["workers"]) == 2)
    by_run = {r["run"]: r for r in snap["runs"]}
    assert set(by_run) == set(runs)
    for run, algo in runs.items():
        r = by_run[run]
        assert (r["task"], r["algo"], r["state"], r["updates"]) == (KIN, algo, "running", 100000)
        assert sorted(r["workers"]) == ["w1", "w2"]
        assert r["cost"] is not None and r["cost"] > 0 and r["eta_s"] is not None and r["eta_s"] > 0
        assert r["rollouts"] > 0
    by_worker = {w["worker"]: w for w in snap["workers"]}
    assert set(by_worker) == {"w1", "w2"}
    assert (by_worker["w1"]["threads"], by_worker["w2"]["threads"]) == (2, 1)
    for w in by_worker.values():
        assert w["status"] == "up" and w["kind"] == "sim" and w["tasks"] == [KIN]
        assert sorted(w["serving"]) == sorted(runs) and w["executed"] > 0
        assert 0 < w["busy"] <= 1 and w["rollouts_per_s"] > 0
        assert sorted(w["runs"]) == sorted(runs)  # what the worker itself says it served
    later = _wait(ep, lambda s: all(r["update"] > by_run[r["run"]]["update"] for r in s["runs"]))
    assert len(later["runs"]) == 2


def test_the_live_view_refreshes_in_a_terminal(fleet):
    if shutil.which("tmux") is None:
        pytest.fail("tmux is needed for the live view test (.ci/run installs it)")
    ep, runs = fleet
    _wait(ep, lambda s: len(s["runs"]) == 2 and len(s["workers"]) == 2)
    name = f"pi2st-{uuid.uuid4().hex[:8]}"
    # COLUMNS/LINES of the test process (pytest sets them) would override the terminal's own size
    cmd = " ".join(["env", "-u", "COLUMNS", "-u", "LINES", sys.executable, "-m", "pi2_dist.cli", "status",
                    "--connect", ep, "--watch", "--interval", "0.3"])
    subprocess.run(["tmux", "new-session", "-d", "-s", name, "-x", "220", "-y", "60", cmd], check=True)
    subprocess.run(["tmux", "resize-window", "-t", name, "-x", "220", "-y", "60"], capture_output=True)
    try:
        def screen() -> str:
            return subprocess.run(["tmux", "capture-pane", "-p", "-t", name], capture_output=True, text=True,
                                  check=True).stdout

        def updates(text: str) -> dict[str, int]:
            out = {}
            for line in text.splitlines():
                cells = line.split()
                for run in runs:
                    if run in cells:
                        done = [c for c in cells if c.endswith("/100000")]
                        if done:
                            out[run] = int(done[0].split("/")[0])
            return out

        deadline = time.monotonic() + 30
        first = {}
        while len(first) < 2:
            assert time.monotonic() < deadline, screen()
            time.sleep(0.3)
            first = updates(screen())
        text = screen()
        assert "w1" in text and "w2" in text and "workers (2)" in text and "runs (2)" in text
        deadline = time.monotonic() + 30
        while True:  # the same screen, redrawn in place with newer updates
            now = updates(screen())
            if len(now) == 2 and all(now[r] > first[r] for r in runs):
                break
            assert time.monotonic() < deadline, (first, screen())
            time.sleep(0.3)
        assert screen().count("workers (2)") == 1  # refreshed in place, not printed again below
    finally:
        subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)


def test_a_forged_or_mislabelled_status_reply_is_refused_and_counted():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[ep]))
    peer = zenoh.open(make_config("client", connect=[ep]))
    good = st.WorkerStatus(v=1, worker="real", kind="sim", host="h", threads=1, concurrency=4, tasks=(KIN,),
                           executed=3, rollouts_per_s=1.0, busy=0.5, queued=0, runs=(), uptime_s=2.0)
    enc = msgspec.msgpack.Encoder()
    bad_busy = enc.encode({**msgspec.structs.asdict(good), "type": "worker_status", "busy": 7.0})
    decl = []
    try:
        def answer(key, data):
            return lambda q: q.reply(key, data)

        decl.append(peer.declare_queryable(keys.worker_status("real"), answer(keys.worker_status("real"), st.encode(good))))
        # a reply that says it is another worker than its key names
        decl.append(peer.declare_queryable(keys.worker_status("liar"), answer(keys.worker_status("liar"), st.encode(good))))
        decl.append(peer.declare_queryable(keys.worker_status("bad"), answer(keys.worker_status("bad"), bad_busy)))
        decl.append(peer.declare_queryable(keys.run_status("junk"), answer(keys.run_status("junk"), b"\xc1garbage")))
        snap = _status(ep)
        assert [w["worker"] for w in snap["workers"]] == ["real"] and snap["runs"] == []
        assert snap["refused"] == 3
    finally:
        for d in decl:
            d.undeclare()
        peer.close()
        router.close()


@pytest.mark.parametrize("field, value", [("busy", 1.5), ("rollouts_per_s", float("nan")), ("worker", "a/b"),
                                          ("threads", 0), ("kind", "drone"), ("worker", "w\n"),
                                          ("host", "a[/]b"), ("host", "\x1b]0;pwned\x07")])
def test_the_status_decoder_refuses_out_of_range_fields(field, value):
    d = {"v": 1, "type": "worker_status", "worker": "w", "kind": "sim", "host": "h", "threads": 1, "concurrency": 1,
         "tasks": [], "executed": 0, "rollouts_per_s": 0.0, "busy": 0.0, "queued": 0, "runs": [], "uptime_s": 0.0}
    assert isinstance(st.decode(msgspec.msgpack.encode(d)), st.WorkerStatus)
    with pytest.raises(CodecError) as e:
        st.decode(msgspec.msgpack.encode({**d, field: value}))
    assert e.value.reason == "status"


def test_bad_flags_are_one_line_errors():
    p = subprocess.run([*PI2, "status", "--watch", "--json"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "do not go together" in p.stderr
    p = subprocess.run([*PI2, "status", "--connect", "udp/x"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1


def test_a_huge_fleets_run_status_is_cut_to_fit_and_still_decodes():
    names = tuple(f"worker-{k:057d}" for k in range(st.MAX_LISTED))  # 64 characters each
    big = st.RunStatus(v=1, run="r", task=KIN, algo="pi2", state="running", update=1, updates=2, rollouts=3,
                       elapsed_s=1.0, eta_s=1.0, cost=1.0, sigma=1.0, via_error=None, workers=names,
                       missed={n: 1 for n in names}, probation=names, quarantined=names, reassigned=0,
                       rollouts_per_s=1.0)
    assert len(st.encode(big)) > st.MAX_STATUS_BYTES  # as built, a reader would refuse it
    data = st.fit(big)
    assert len(data) <= st.MAX_STATUS_BYTES
    m = st.decode(data)
    assert 0 < len(m.workers) < len(names) and m.workers == names[: len(m.workers)] and m.update == 1
