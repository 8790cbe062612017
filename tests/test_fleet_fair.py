"""A worker shared by several runs serves them in turn (pi2_dist/worker/fair.py).

"Fair" here: while several runs have assignments waiting at a worker, each gets its next one before
any gets a second, so a run that queues many assignments delays another by at most one of its own.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from queue import Empty, Full

import numpy as np
import pytest
import zenoh

from pi2_dist.core import registry
from pi2_dist.protocol import codec, keys
from pi2_dist.transport.session import free_port, make_config
from pi2_dist.worker.fair import FairQueue

KIN = "viapoint-kin-2"


def test_runs_take_turns_and_each_run_keeps_its_order():
    q = FairQueue(100)
    for k in range(5):
        q.put_nowait("a", ("a", k))
    q.put_nowait("b", ("b", 0))
    q.put_nowait("b", ("b", 1))
    q.put_nowait("c", ("c", 0))
    got = [q.get_nowait() for _ in range(8)]
    assert got == [("a", 0), ("b", 0), ("c", 0), ("a", 1), ("b", 1), ("a", 2), ("a", 3), ("a", 4)]
    with pytest.raises(Empty):
        q.get_nowait()
    with pytest.raises(Empty):
        q.get(timeout=0.01)


def test_a_run_that_comes_back_waits_for_the_others_turn():
    q = FairQueue(10)
    q.put_nowait("a", 1)
    q.put_nowait("b", 1)
    assert q.get_nowait() == 1  # a's turn; a has nothing left and leaves the rotation
    q.put_nowait("a", 2)  # a comes back behind b
    q.put_nowait("b", 2)
    assert [q.get_nowait(), q.get_nowait(), q.get_nowait()] == [1, 2, 2]


def test_the_bound_is_on_all_runs_together():
    q = FairQueue(3)
    q.put_nowait("a", 0)
    q.put_nowait("b", 0)
    q.put_nowait("c", 0)
    with pytest.raises(Full):
        q.put_nowait("d", 0)
    assert q.qsize() == 3
    q.get_nowait()
    q.put_nowait("d", 0)
    assert q.qsize() == 3


def test_get_wakes_up_when_another_thread_puts():
    q = FairQueue(3)
    threading.Timer(0.05, lambda: q.put_nowait("a", 7)).start()
    assert q.get(timeout=5) == 7


def _job(run: str, task) -> codec.Job:
    return codec.Job(run=run, epoch="e1", update=0, task=KIN, algo="pi2", seed=3, theta=task.initial_theta(),
                     sigma=np.full(task.layout.n_dof, 0.5), noise_mode="rollout", indices=tuple(range(-1, 40)))


def test_a_real_worker_process_serves_a_second_run_before_a_flooding_runs_backlog():
    """Real Zenoh, a real ``pi2 worker`` process (slowed to 0.1 s per assignment): run A queues 12
    assignments, then run B one. B's result comes back second or third — not after A's backlog, as a
    first-come-first-served queue would have it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[ep]))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "pi2_dist.cli", "worker", "--connect", ep, "--id", "fair-w",
                             "--tasks", KIN, "--delay", "0.1", "-q"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    peer = zenoh.open(make_config("client", connect=[ep]))
    order: list[tuple[str, int]] = []
    lock = threading.Lock()
    decl = []
    try:
        def on_result(sample):
            r = codec.decode(sample.payload.to_bytes())
            with lock:
                order.append((r.run, r.ticket))

        decl.append(peer.declare_subscriber(f"{keys.PREFIX}/run/*/result/*", on_result))
        deadline = time.monotonic() + 60
        while not list(peer.liveliness().get(keys.worker_prefix("fair-w"), timeout=1.0)):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the worker did not come up"
            time.sleep(0.1)
        task = registry.make(KIN)
        digests = {}
        for run in ("runa", "runb"):
            data = codec.encode(_job(run, task))
            digests[run] = codec.digest(data)
            pub = peer.declare_publisher(keys.job(run), congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(data)
            decl.append(pub)
        time.sleep(0.5)  # both jobs cached by the worker before their assignments
        pubs = {run: peer.declare_publisher(keys.assign(run, "fair-w"),
                                            congestion_control=zenoh.CongestionControl.BLOCK)
                for run in ("runa", "runb")}
        decl.extend(pubs.values())
        for t in range(12):
            pubs["runa"].put(codec.encode(codec.Assign("runa", "e1", 0, "fair-w", t, (t,), 60.0, digests["runa"])))
        time.sleep(0.05)  # A's backlog is queued at the worker before B's one assignment
        pubs["runb"].put(codec.encode(codec.Assign("runb", "e1", 0, "fair-w", 0, (0,), 60.0, digests["runb"])))
        deadline = time.monotonic() + 60
        while len(order) < 13:
            assert time.monotonic() < deadline, order
            time.sleep(0.05)
        assert sorted(order) == sorted([("runa", t) for t in range(12)] + [("runb", 0)])
        assert order.index(("runb", 0)) <= 2, order
        assert [t for r, t in order if r == "runa"] == list(range(12))  # within a run: first come, first served
    finally:
        for d in reversed(decl):
            d.undeclare()
        peer.close()
        proc.terminate()
        proc.wait(30)
        router.close()


def test_a_full_queue_makes_room_by_dropping_the_flooding_runs_newest():
    q = FairQueue(4)
    for k in range(4):
        assert q.put_nowait("flood", k) is None
    assert q.put_nowait("quiet", "q0") == 3  # the flooder's newest goes, the quiet run's one is queued
    assert q.put_nowait("quiet", "q1") == 2
    with pytest.raises(Full):  # now both have two waiting: a third of either is refused
        q.put_nowait("quiet", "q2")
    with pytest.raises(Full):
        q.put_nowait("flood", 9)
    assert q.qsize() == 4
    assert [q.get_nowait() for _ in range(4)] == [0, "q0", 1, "q1"]
