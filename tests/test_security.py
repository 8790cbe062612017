"""The secured Zenoh network (TLS + user/password + ACL) over real sessions on 127.0.0.1.

A router runs in its own process (the Python zenoh package in ``mode: "router"``) with the config
of :func:`pi2_dist.transport.secure.router_config`; clients are real sessions in this process.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from pi2_dist.protocol import keys
from pi2_dist.transport.secure import (
    CertFiles, acl_config, client_config, make_certs, router_config, secure_local_configs,
)
from pi2_dist.transport.session import free_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")

ROUTER_SCRIPT = """
import sys, time, zenoh
s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
print("up", flush=True)
sys.stdin.read()  # until the test closes our stdin
s.close()
"""
BLOCK = zenoh.CongestionControl.BLOCK
RUN, W1, W2 = "r1", "w1", "w2"


class Router:
    """A zenoh router process; stops when the test closes its stdin (or is killed)."""

    def __init__(self, conf: dict, path: Path):
        path.write_text(json.dumps(conf))
        self.p = subprocess.Popen([sys.executable, "-c", ROUTER_SCRIPT, str(path)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.p.stdout.readline()
        if line.strip() != "up":
            self.stop()
            raise RuntimeError(f"router did not start: {self.p.stderr.read()[-2000:]}")

    def stop(self) -> None:
        if self.p.poll() is None:
            try:
                self.p.stdin.close()
                self.p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()


def _open(conf: dict) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def _refused(conf: dict) -> bool:
    try:
        s = _open(conf)
    except zenoh.ZError:
        return True
    s.close()
    return False


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    """Certificates of the lab CA, a foreign CA's, and one secured router on a free port."""
    d = tmp_path_factory.mktemp("secure")
    certs, foreign = make_certs(d / "lab", workers=(W1, W2)), make_certs(d / "foreign", workers=(W1,))
    ep = f"tls/127.0.0.1:{free_port()}"
    r = Router(router_config(certs, listen=[ep]), d / "router.json5")
    yield certs, foreign, ep
    r.stop()


def test_acl_denies_by_default_and_names_every_rule():
    acl = acl_config((W1, W2))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    ids = {r["id"] for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert {i for p in acl["policies"] for i in p["rules"]} == ids
    assert {s["id"] for s in acl["subjects"]} == {i for p in acl["policies"] for i in p["subjects"]}
    # the protocol's real keys are covered by the rules meant for them
    inc = lambda pat, key: zenoh.KeyExpr(pat).includes(zenoh.KeyExpr(key))  # noqa: E731
    by = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    caps = keys.Capabilities(W1, tasks=("viapoint-10",))
    for rid, key in [("learner-publish", keys.job(RUN)), ("learner-publish", keys.assign(RUN, W1)),
                     ("learner-answer", keys.params(RUN)), ("learner-token", keys.learner_token(RUN)),
                     ("learner-listen", keys.all_results(RUN)), ("learner-members", keys.WORKERS),
                     ("worker:w1:publish", keys.result(RUN, W1)), ("worker:w1:token", keys.worker_token(caps)),
                     ("workers-listen", keys.ALL_JOBS), ("worker:w1:listen", keys.all_assign(W1)),
                     ("worker:w1:receive", keys.assign(RUN, W1)),
                     ("workers-ask", keys.job(RUN)), ("workers-members", keys.worker_prefix(W1))]:
        assert any(inc(p, key) for p in by[rid]), (rid, key)
    # a worker's own rules cover nothing a learner publishes, nor anything of another worker
    w2_caps = keys.Capabilities(W2, tasks=("viapoint-10",))
    for key in (keys.job(RUN), keys.assign(RUN, W1), keys.params(RUN), keys.result(RUN, W2)):
        assert not any(inc(p, key) for p in by["worker:w1:publish"]), key
    for key in (keys.worker_token(w2_caps), keys.WORKERS, keys.learner_token(RUN)):
        assert not any(inc(p, key) for p in by["worker:w1:token"]), key
    for rid in ("worker:w1:listen", "worker:w1:receive"):
        assert not any(inc(p, keys.assign(RUN, W2)) for p in by[rid]), rid
    # each worker's subject is its certificate CN and its user, both pi2-worker-<id>
    (w1,) = [s for s in acl["subjects"] if s["id"] == "worker:w1"]
    assert w1["cert_common_names"] == w1["usernames"] == ["pi2-worker-w1"]
    # without workers nobody but the learner, the routers and the status reader may do anything
    assert {s["id"] for s in acl_config()["subjects"]} == {"learner", "router", "status"}
    # the status reader's rules only ask (query) and receive: nothing it could send changes a run
    status = [r for r in acl["rules"] if r["id"].startswith("status-")]
    assert {m for r in status if r["flows"] == ["ingress"] for m in r["messages"]} == {"query", "liveliness_query"}
    for rid, key in [("status-ask", keys.run_status(RUN)), ("status-ask", keys.worker_status(W1)),
                     ("learner-status", keys.run_status(RUN)), ("worker:w1:status", keys.worker_status(W1))]:
        assert any(inc(p, key) for p in by[rid]), (rid, key)
    for key in (keys.worker_status(W2), keys.run_status(RUN)):
        assert not any(inc(p, key) for p in by["worker:w1:status"]), key


def test_client_without_credentials_cannot_connect(net):
    certs, _, ep = net
    plain = {"mode": "client", "connect": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}}}
    assert _refused(plain)  # no CA, no certificate, no password
    ca_only = json.loads(json.dumps(plain))
    ca_only["transport"] = {"link": {"tls": {"root_ca_certificate": certs.ca}}}
    assert _refused(ca_only)  # trusts the router but shows neither certificate nor password
    no_pw = client_config("worker", certs, connect=[ep], worker=W1)
    del no_pw["transport"]["auth"]
    assert _refused(no_pw)  # certificate, no password
    wrong_pw = client_config("worker", certs, connect=[ep], worker=W1)
    wrong_pw["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    assert _refused(wrong_pw)
    no_cert = client_config("worker", certs, connect=[ep], worker=W1)
    for k in ("connect_certificate", "connect_private_key"):
        del no_cert["transport"]["link"]["tls"][k]
    assert _refused(no_cert)  # password, no certificate
    tcp = client_config("worker", certs, connect=[ep.replace("tls/", "tcp/")], worker=W1)
    assert _refused(tcp)  # the router speaks only TLS
    assert not _refused(client_config("worker", certs, connect=[ep], worker=W1))  # the real thing connects


def test_untrusted_certificate_is_refused(net):
    certs, foreign, ep = net
    # a worker certificate from another CA, with the right password: the router refuses it
    rogue = client_config("worker", foreign, connect=[ep], worker=W1)
    rogue["transport"]["link"]["tls"]["root_ca_certificate"] = certs.ca
    rogue["transport"]["auth"]["usrpwd"]["password"] = certs.password("worker", W1)
    assert _refused(rogue)
    # a client that trusts only another CA refuses our router (its server certificate)
    wary = client_config("worker", certs, connect=[ep], worker=W1)
    wary["transport"]["link"]["tls"]["root_ca_certificate"] = foreign.ca
    assert _refused(wary)


class Inbox:
    """Samples received by a callback subscriber, with a wait."""

    def __init__(self):
        self.got: list[tuple[str, bytes]] = []
        self.cv = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cv:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cv.notify_all()

    def wait(self, n: int, timeout: float = 3.0) -> list[tuple[str, bytes]]:
        with self.cv:
            self.cv.wait_for(lambda: len(self.got) >= n, timeout)
            return list(self.got)


def test_worker_cannot_publish_jobs_or_theta_but_results_flow(net):
    certs, _, ep = net
    learner = _open(client_config("learner", certs, connect=[ep]))
    w1 = _open(client_config("worker", certs, connect=[ep], worker=W1))
    w2 = _open(client_config("worker", certs, connect=[ep], worker=W2))
    at_learner, at_w2 = Inbox(), Inbox()
    decl = [learner.declare_subscriber(keys.all_results(RUN), at_learner),
            w2.declare_subscriber(keys.ALL_JOBS, at_w2), w2.declare_subscriber(keys.all_assign(W2), at_w2),
            learner.declare_queryable(keys.params(RUN), lambda q: q.reply(keys.params(RUN), b"learner-theta"))]
    try:
        time.sleep(0.5)
        job_pub = w1.declare_publisher(keys.job(RUN), congestion_control=BLOCK)
        decl.append(job_pub)
        time.sleep(0.3)
        # w1 knows somebody subscribes to jobs, so its put does leave w1: the router must drop it
        assert job_pub.matching_status.matching
        job_pub.put(b"job-from-worker")
        w1.put(keys.assign(RUN, W2), b"assign-from-worker", congestion_control=BLOCK)
        w1.put(keys.params(RUN), b"theta-from-worker", congestion_control=BLOCK)
        # a worker may not answer θ queries either
        decl.append(w1.declare_queryable(keys.params(RUN), lambda q: q.reply(keys.params(RUN), b"worker-theta")))
        time.sleep(0.3)
        replies = [r.ok.payload.to_bytes() for r in
                   w2.get(keys.params(RUN), consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0) if r.ok]
        assert replies == [b"learner-theta"]
        # the controls: the learner's job and assignment, the worker's result, all get through
        learner.put(keys.job(RUN), b"job-from-learner", congestion_control=BLOCK)
        learner.put(keys.assign(RUN, W2), b"assign-from-learner", congestion_control=BLOCK)
        w1.put(keys.result(RUN, W1), b"result-from-worker", congestion_control=BLOCK)
        assert at_learner.wait(1) == [(keys.result(RUN, W1), b"result-from-worker")]
        assert sorted(at_w2.wait(2)) == [(keys.assign(RUN, W2), b"assign-from-learner"), (keys.job(RUN), b"job-from-learner")]
        time.sleep(0.3)
        assert len(at_w2.got) == 2 and len(at_learner.got) == 1  # nothing late from the worker
    finally:
        for d in decl:
            d.undeclare()
        for s in (learner, w1, w2):
            s.close()


def test_liveliness_both_ways(net):
    certs, _, ep = net
    learner = _open(client_config("learner", certs, connect=[ep]))
    w1 = _open(client_config("worker", certs, connect=[ep], worker=W1))
    w2 = _open(client_config("worker", certs, connect=[ep], worker=W2))
    caps = keys.Capabilities(W1, tasks=("viapoint-10",))
    toks = [w1.liveliness().declare_token(keys.worker_token(caps)),
            learner.liveliness().declare_token(keys.learner_token(RUN))]
    rogue = w1.liveliness().declare_token(keys.learner_token("r2"))  # a worker posing as a learner
    try:
        time.sleep(0.5)
        seen = [str(r.ok.key_expr) for r in learner.liveliness().get(keys.WORKERS, timeout=2.0) if r.ok]
        assert seen == [keys.worker_token(caps)]
        seen = [str(r.ok.key_expr) for r in w2.liveliness().get(f"{keys.PREFIX}/run/*/learner", timeout=2.0) if r.ok]
        assert seen == [keys.learner_token(RUN)]
    finally:
        for t in toks + [rogue]:
            t.undeclare()
        for s in (learner, w1, w2):
            s.close()


def test_two_secured_routers_relay_between_sites(tmp_path):
    """Site 1: router r1 and the learner; site 2: router r2 (dials r1) and workers."""
    certs = make_certs(tmp_path / "lab", workers=(W1, W2, "w3"))
    ep1, ep2 = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    r1 = Router(router_config(certs, listen=[ep1]), tmp_path / "r1.json5")
    r2 = Router(router_config(certs, listen=[ep2], connect=[ep1]), tmp_path / "r2.json5")
    sessions = []
    try:
        learner, w, forger, w_site1 = sessions = [
            _open(client_config(role, certs, connect=[ep], worker=worker)) for role, worker, ep in
            (("learner", None, ep1), ("worker", W1, ep2), ("worker", W2, ep2), ("worker", "w3", ep1))]
        at_learner, at_w, at_w1 = Inbox(), Inbox(), Inbox()
        decl = [learner.declare_subscriber(keys.all_results(RUN), at_learner),
                w.declare_subscriber(keys.ALL_JOBS, at_w), w_site1.declare_subscriber(keys.ALL_JOBS, at_w1)]
        time.sleep(1.0)
        forger.put(keys.job(RUN), b"forged", congestion_control=BLOCK)
        learner.put(keys.job(RUN), b"job", congestion_control=BLOCK)
        w.put(keys.result(RUN, W1), b"result", congestion_control=BLOCK)
        assert at_w.wait(1) == [(keys.job(RUN), b"job")]
        assert at_w1.wait(1) == [(keys.job(RUN), b"job")]
        assert at_learner.wait(1) == [(keys.result(RUN, W1), b"result")]
        time.sleep(0.3)
        assert len(at_w.got) == len(at_w1.got) == 1
        for d in decl:
            d.undeclare()
    finally:
        for s in sessions:
            s.close()
        r2.stop()
        r1.stop()


def test_secure_local_configs_are_valid_zenoh_configs(tmp_path):
    sc = secure_local_configs(tmp_path, workers=("local-0", "local-1"))
    assert sc.endpoint.startswith("tls/127.0.0.1:")
    assert set(sc.worker_files) == {"local-0", "local-1"}
    for name, path in [*sc.files.items(), *sc.worker_files.items()]:
        conf = zenoh.Config.from_file(str(path))
        assert json.loads(conf.get_json("mode")) == ("router" if name == "router" else "client")
        assert path.stat().st_mode & 0o077 == 0
    assert (tmp_path / "certs" / "workers" / "local-0" / "worker.key").stat().st_mode & 0o077 == 0
    assert CertFiles.load(tmp_path / "certs").passwords.keys() == {"pi2-learner", "pi2-router", "pi2-status",
                                                                    "pi2-worker-local-0", "pi2-worker-local-1"}
    assert set(sc.files) == {"router", "learner", "status"}
    # a later call with fewer workers revokes the others (pi2 local --resume with fewer workers)
    sc = secure_local_configs(tmp_path, workers=("local-0",))
    assert sc.certs.workers == ("local-0",) and set(sc.worker_files) == {"local-0"}


def _costs(path: Path) -> list[str]:
    lines = path.read_text().splitlines()
    col = lines[0].split(",").index("cost")
    return [ln.split(",")[col] for ln in lines[1:]]


def test_secured_run_completes_with_the_same_curve(tmp_path):
    """pi2 router / worker / learner over TLS + user/password + ACL: same costs as the in-process run."""
    pi2 = str(Path(sys.executable).with_name("pi2"))
    sc = secure_local_configs(tmp_path / "secure", workers=("w0", "w1"))
    ep, f = sc.endpoint, sc.files
    run = ["--task", "viapoint-kin-10", "--updates", "6", "--rollouts", "8", "--seed", "3"]
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = []
    try:
        procs.append(subprocess.Popen([pi2, "router", "--config", str(f["router"]), "--listen", ep],
                                      stdout=open(logs / "router.log", "w"), stderr=subprocess.STDOUT))
        for i in range(2):
            procs.append(subprocess.Popen([pi2, "worker", "--config", str(sc.worker_files[f"w{i}"]), "--connect", ep,
                                           "--id", f"w{i}", "--tasks", "viapoint-kin-10", "-q"],
                                          stdout=open(logs / f"w{i}.log", "w"), stderr=subprocess.STDOUT))
        lr = subprocess.run([pi2, "learner", "--config", str(f["learner"]), "--connect", ep, *run,
                             "--out", str(tmp_path / "secured"), "--no-progress"],
                            capture_output=True, text=True, timeout=90)
        assert lr.returncode == 0, lr.stderr[-2000:]
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    ref = subprocess.run([pi2, "run", *run, "--out", str(tmp_path / "inprocess")], capture_output=True, text=True,
                         timeout=60)
    assert ref.returncode == 0, ref.stderr[-2000:]
    secured = _costs(tmp_path / "secured" / "curve.csv")
    assert len(secured) == 7
    assert secured == _costs(tmp_path / "inprocess" / "curve.csv")


def test_pi2_local_secure(tmp_path):
    """``pi2 local --secure``: the whole run over TLS + user/password + ACL on loopback."""
    pi2 = str(Path(sys.executable).with_name("pi2"))
    run = ["--task", "viapoint-kin-10", "--updates", "5", "--rollouts", "8", "--seed", "4"]
    p = subprocess.run([pi2, "local", "--secure", "--workers", "2", *run, "--out", str(tmp_path / "sec"),
                        "--no-progress"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "tls/127.0.0.1:" in (tmp_path / "sec" / "logs" / "router.log").read_text()
    assert (tmp_path / "sec" / "secure").stat().st_mode & 0o077 == 0
    ref = subprocess.run([pi2, "run", *run, "--out", str(tmp_path / "ref")], capture_output=True, text=True, timeout=60)
    assert ref.returncode == 0, ref.stderr[-2000:]
    assert _costs(tmp_path / "sec" / "curve.csv") == _costs(tmp_path / "ref" / "curve.csv")


def test_mixed_identity_connects_but_may_do_nothing(net):
    """A learner certificate with the worker's user name matches no ACL subject: default deny."""
    certs, _, ep = net
    mixed = client_config("learner", certs, connect=[ep])
    mixed["transport"]["auth"]["usrpwd"] = {"user": "pi2-worker-w1", "password": certs.password("worker", W1)}
    learner = _open(client_config("learner", certs, connect=[ep]))
    w = _open(client_config("worker", certs, connect=[ep], worker=W1))
    nobody = _open(mixed)
    at_learner, at_nobody = Inbox(), Inbox()
    decl = [learner.declare_subscriber(keys.all_results(RUN), at_learner),
            nobody.declare_subscriber(keys.ALL_JOBS, at_nobody)]
    try:
        time.sleep(0.5)
        nobody.put(keys.result(RUN, W1), b"result-from-nobody", congestion_control=BLOCK)
        learner.put(keys.job(RUN), b"job", congestion_control=BLOCK)
        w.put(keys.result(RUN, W1), b"result", congestion_control=BLOCK)
        assert at_learner.wait(1) == [(keys.result(RUN, W1), b"result")]
        time.sleep(0.3)
        assert at_nobody.got == [] and len(at_learner.got) == 1
    finally:
        for d in decl:
            d.undeclare()
        for s in (learner, w, nobody):
            s.close()


def test_the_status_reader_may_ask_and_nothing_else(net):
    """pi2-status gets the learner's and the workers' status replies; it cannot put a job, hold a
    token or answer a query, and a worker cannot answer for a run's status or another worker's."""
    certs, _, ep = net
    learner = _open(client_config("learner", certs, connect=[ep]))
    w1 = _open(client_config("worker", certs, connect=[ep], worker=W1))
    reader = _open(client_config("status", certs, connect=[ep]))
    jobs, tokens = Inbox(), Inbox()
    decl = [learner.declare_queryable(keys.run_status(RUN), lambda q: q.reply(keys.run_status(RUN), b"run")),
            w1.declare_queryable(keys.worker_status(W1), lambda q: q.reply(keys.worker_status(W1), b"w1")),
            # a worker answering for a run, or for another worker: the router refuses both
            w1.declare_queryable(keys.run_status("other"), lambda q: q.reply(keys.run_status("other"), b"forged")),
            w1.declare_queryable(keys.worker_status(W2), lambda q: q.reply(keys.worker_status(W2), b"forged")),
            w1.declare_subscriber(keys.ALL_JOBS, jobs),  # a worker may receive jobs: the reader's must not come
            learner.liveliness().declare_subscriber(keys.WORKERS, tokens),
            learner.declare_queryable(keys.job(RUN), lambda q: q.reply(keys.job(RUN), b"learner-job")),
            learner.declare_queryable(keys.params(RUN), lambda q: q.reply(keys.params(RUN), b"learner-theta"))]
    try:
        def ask(session, key):
            return sorted(r.ok.payload.to_bytes() for r in session.get(
                key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0) if r.ok)

        deadline = time.monotonic() + 20  # declarations reach the router in their own time
        while (got := ask(reader, keys.STATUS_RUNS) + ask(reader, keys.STATUS_WORKERS)) != [b"run", b"w1"]:
            assert time.monotonic() < deadline and all(g in (b"run", b"w1") for g in got), got
            time.sleep(0.2)
        # the control: a worker gets the learner's job; the reader may not read jobs or θ
        assert ask(w1, keys.job(RUN)) == [b"learner-job"]
        assert ask(reader, keys.job(RUN)) == [] and ask(reader, keys.params(RUN)) == []
        pub = reader.declare_publisher(keys.job(RUN), congestion_control=BLOCK)
        decl.append(pub)
        time.sleep(0.3)
        pub.put(b"job-from-status")
        decl.append(reader.liveliness().declare_token(keys.worker_prefix("ghost") + "/kind=sim/concurrency=1/tasks=x"))
        decl.append(reader.declare_queryable(keys.job(RUN), lambda q: q.reply(keys.job(RUN), b"status-job")))
        learner.put(keys.job(RUN), b"job-from-learner", congestion_control=BLOCK)  # the control, sent last
        assert jobs.wait(1) == [(keys.job(RUN), b"job-from-learner")]
        time.sleep(0.3)
        assert jobs.got == [(keys.job(RUN), b"job-from-learner")] and tokens.got == []
        assert ask(w1, keys.job(RUN)) == [b"learner-job"]  # the reader's job queryable never answers
    finally:
        for d in decl:
            d.undeclare()
        for s in (learner, w1, reader):
            s.close()
