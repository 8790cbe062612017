"""One identity per worker, bound to its worker id, over real certificates, routers and sessions.

``deploy/make-certs.sh --workers`` issues worker ``<id>`` a certificate (CN ``pi2-worker-<id>``), a
user and a password; the router's ACL (:func:`pi2_dist.transport.secure.acl_config`) lets that
identity publish only its own results, hold only its own liveliness tokens and subscribe only to its
own assignments. Revoking an identity locks it out at the router's next start, an expiring
certificate closes its link, and each link carries a codec-sized message and nothing bigger. Each
test also checks the allowed case, so a rule that let everything (or nothing) through fails it.
Routers run in their own process on a free 127.0.0.1 port (``test_security.Router``).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from pi2_dist.protocol import codec, keys
from pi2_dist.transport.secure import (
    RX_MAX_MESSAGE_SIZE, CertFiles, SecureSetupError, acl_config, client_config, make_certs, router_config,
    secure_local_configs,
)
from pi2_dist.transport.session import free_port
from test_security import BLOCK, Inbox, Router, _open, _refused

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
MAKE_CERTS = DEPLOY / "make-certs.sh"
RUN, W1, W2 = "r1", "w1", "w2"
CAPS = {w: keys.Capabilities(w, tasks=("viapoint-kin-10",)) for w in (W1, W2)}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Identities for the learner, w1 and w2, and one secured router on a free port."""
    d = tmp_path_factory.mktemp("identity")
    certs = make_certs(d / "lab", workers=(W1, W2))
    ep = f"tls/127.0.0.1:{free_port()}"
    r = Router(router_config(certs, listen=[ep]), d / "router.json5")
    yield certs, ep
    r.stop()


class Sessions:
    """Sessions and declarations of one test, undeclared and closed at the end."""

    def __init__(self, certs: CertFiles, ep: str):
        self.certs, self.ep, self.sessions, self.decl = certs, ep, [], []

    def open(self, role: str, worker: str | None = None) -> zenoh.Session:
        s = _open(client_config(role, self.certs, connect=[self.ep], worker=worker))
        self.sessions.append(s)
        return s

    def keep(self, d):
        self.decl.append(d)
        return d

    def close(self) -> None:
        for d in reversed(self.decl):
            d.undeclare()
        for s in self.sessions:
            s.close()


@pytest.fixture()
def net(lab):
    s = Sessions(*lab)
    yield s
    s.close()


def test_a_worker_publishes_results_only_under_its_own_id(net):
    learner, w1 = net.open("learner"), net.open("worker", W1)
    at_learner = Inbox()
    net.keep(learner.declare_subscriber(keys.all_results(RUN), at_learner))
    time.sleep(0.5)
    forged = net.keep(w1.declare_publisher(keys.result(RUN, W2), congestion_control=BLOCK))
    time.sleep(0.3)
    assert forged.matching_status.matching  # the learner's subscriber is known: the put leaves w1
    forged.put(b"forged-as-w2")
    w1.put(keys.result(RUN, W1), b"own-result", congestion_control=BLOCK)
    assert at_learner.wait(1) == [(keys.result(RUN, W1), b"own-result")]
    time.sleep(0.3)
    assert at_learner.got == [(keys.result(RUN, W1), b"own-result")]


def test_a_worker_holds_liveliness_tokens_only_under_its_own_id(net):
    learner, w1 = net.open("learner"), net.open("worker", W1)
    seen: list[str] = []
    cv = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        with cv:
            seen.append(str(sample.key_expr))
            cv.notify_all()

    net.keep(learner.liveliness().declare_subscriber(keys.WORKERS, on_token))
    time.sleep(0.3)
    own = keys.worker_token(CAPS[W1])
    for key in (keys.worker_token(CAPS[W2]),       # another worker's id (a ghost, or squatting w2)
                keys.WORKERS,                        # pi2/v1/worker/**: every worker id at once
                f"{keys.PREFIX}/worker/*/kind=sim",  # a wildcard over worker ids
                f"{keys.PREFIX}/worker/{W1}x/kind=sim",  # an id that merely starts with w1
                own):
        net.keep(w1.liveliness().declare_token(key))
    with cv:
        cv.wait_for(lambda: own in seen, 3.0)
    time.sleep(0.3)
    assert seen == [own]
    alive = [str(r.ok.key_expr) for r in learner.liveliness().get(keys.WORKERS, timeout=2.0) if r.ok]
    assert alive == [own]


def test_a_worker_receives_only_its_own_assignments(net):
    learner, w1, w2 = net.open("learner"), net.open("worker", W1), net.open("worker", W2)
    own, other, at_w2 = Inbox(), Inbox(), Inbox()
    net.keep(w1.declare_subscriber(keys.all_assign(W1), own))
    # w2's assignments, by name and by wildcard: the router refuses both subscriptions
    net.keep(w1.declare_subscriber(keys.assign(RUN, W2), other))
    net.keep(w1.declare_subscriber(f"{keys.PREFIX}/run/*/assign/*", other))
    net.keep(w2.declare_subscriber(keys.all_assign(W2), at_w2))
    time.sleep(0.5)
    learner.put(keys.assign(RUN, W2), b"for-w2", congestion_control=BLOCK)
    learner.put(keys.assign(RUN, W1), b"for-w1", congestion_control=BLOCK)
    assert own.wait(1) == [(keys.assign(RUN, W1), b"for-w1")]
    assert at_w2.wait(1) == [(keys.assign(RUN, W2), b"for-w2")]
    time.sleep(0.3)
    # the wildcard subscriber is w1's own, so w1's session hands it w1's assignment; never w2's
    assert (keys.assign(RUN, W2), b"for-w2") not in other.got
    assert own.got == [(keys.assign(RUN, W1), b"for-w1")]


def test_a_certificate_and_a_user_of_different_workers_may_do_nothing(net, lab):
    """w1's certificate with w2's user and password (two stolen credentials mixed) is neither worker."""
    certs, ep = lab
    mixed = client_config("worker", certs, connect=[ep], worker=W1)
    mixed["transport"]["auth"]["usrpwd"] = {"user": certs.user("worker", W2), "password": certs.password("worker", W2)}
    learner, w1 = net.open("learner"), net.open("worker", W1)
    nobody = _open(mixed)
    net.sessions.append(nobody)
    at_learner = Inbox()
    net.keep(learner.declare_subscriber(keys.all_results(RUN), at_learner))
    time.sleep(0.5)
    for w in (W1, W2):
        nobody.put(keys.result(RUN, w), b"from-nobody", congestion_control=BLOCK)
    w1.put(keys.result(RUN, W1), b"own", congestion_control=BLOCK)
    assert at_learner.wait(1) == [(keys.result(RUN, W1), b"own")]
    time.sleep(0.3)
    assert at_learner.got == [(keys.result(RUN, W1), b"own")]


def test_a_revoked_worker_cannot_connect_after_the_router_restarts(tmp_path):
    certs = make_certs(tmp_path / "lab", workers=(W1, W2))
    stolen = tmp_path / "stolen-w2"  # what a thief copied from w2's machine
    shutil.copytree(certs.role_dir("worker", W2), stolen)
    ep = f"tls/127.0.0.1:{free_port()}"

    def as_stolen(endpoint: str) -> dict:
        conf = client_config("worker", certs, connect=[endpoint], worker=W1)
        tls = conf["transport"]["link"]["tls"]
        for k in ("root_ca_certificate", "connect_certificate", "connect_private_key"):
            tls[k] = str(stolen / Path(tls[k]).name)
        conf["transport"]["auth"]["usrpwd"] = {"user": (stolen / "user").read_text().strip(),
                                               "password": (stolen / "password").read_text().strip()}
        return conf

    r = Router(router_config(certs, listen=[ep]), tmp_path / "router.json5")
    try:
        assert not _refused(as_stolen(ep))  # before the revocation the credential works
    finally:
        r.stop()
    certs = make_certs(tmp_path / "lab", revoke=(W2,))
    assert certs.workers == (W1,) and not certs.role_dir("worker", W2).exists()
    assert "pi2-worker-w2" not in certs.passwords
    assert "w2" not in (tmp_path / "lab" / "router" / "acl.json5").read_text()
    ep = f"tls/127.0.0.1:{free_port()}"
    r = Router(router_config(certs, listen=[ep]), tmp_path / "router.json5")
    try:
        assert _refused(as_stolen(ep))
        assert not _refused(client_config("worker", certs, connect=[ep], worker=W1))
    finally:
        r.stop()


CA_CONF = """[ca]
default_ca = lab
[lab]
database = {d}/index.txt
new_certs_dir = {d}
serial = {d}/serial
default_md = sha256
policy = any
[any]
commonName = supplied
organizationName = optional
[leaf]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature
extendedKeyUsage = clientAuth
"""


def _short_lived(certs: CertFiles, worker: str, d: Path, seconds: int) -> tuple[Path, float]:
    """Worker ``worker``'s key certified by the lab CA for ``seconds`` from now (``openssl ca``
    takes exact end dates, ``x509 -days`` only whole days); returns the file and its end (epoch)."""
    d.mkdir()
    (d / "ca.cnf").write_text(CA_CONF.format(d=d))
    (d / "index.txt").write_text("")
    (d / "serial").write_text("01\n")
    csr = subprocess.run(["openssl", "req", "-new", "-key", certs.key("worker", worker), "-subj",
                          f"/O=pi2-dist lab/CN=pi2-worker-{worker}"], capture_output=True, check=True).stdout
    end = int(time.time()) + seconds
    fmt = lambda t: time.strftime("%Y%m%d%H%M%SZ", time.gmtime(t))  # noqa: E731
    subprocess.run(["openssl", "ca", "-batch", "-config", str(d / "ca.cnf"), "-cert", certs.ca,
                    "-keyfile", str(certs.directory / "ca.key"), "-in", "/dev/stdin", "-out", str(d / "worker.pem"),
                    "-startdate", fmt(time.time() - 60), "-enddate", fmt(end), "-extensions", "leaf", "-notext"],
                   input=csr, capture_output=True, check=True)
    return d / "worker.pem", float(end)


def test_a_link_closes_when_the_certificate_expires(net, lab, tmp_path):
    """close_link_on_expiration: the router drops w1 when w1's certificate expires (the learner sees
    its token go), and the expired certificate cannot connect again."""
    certs, ep = lab
    pem, end = _short_lived(certs, W1, tmp_path / "ca", 6)
    conf = client_config("worker", certs, connect=[ep], worker=W1)
    conf["transport"]["link"]["tls"]["connect_certificate"] = str(pem)
    learner = net.open("learner")
    events: list[tuple[str, float]] = []
    cv = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        with cv:
            events.append(("PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE", time.time()))
            cv.notify_all()

    net.keep(learner.liveliness().declare_subscriber(keys.WORKERS, on_token))
    w1 = _open(conf)
    net.sessions.append(w1)
    net.keep(w1.liveliness().declare_token(keys.worker_token(CAPS[W1])))
    with cv:
        assert cv.wait_for(lambda: events, 5.0) and events[0][0] == "PUT", events
        assert events[0][1] < end, "the session took until its certificate expired to open"
        assert cv.wait_for(lambda: len(events) >= 2, end - time.time() + 10.0), events
    assert events[1][0] == "DELETE" and events[1][1] >= end - 1.0, (events, end)  # at expiry, not before
    assert _refused(conf)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_make_certs_gives_each_role_only_its_own_files(tmp_path):
    d = tmp_path / "lab"
    p = subprocess.run(["bash", str(MAKE_CERTS), str(d), "--workers", "w1,w2", "DNS:router-a.lab"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    worker_files = {"ca.pem", "worker.pem", "worker.key", "user", "password", "worker.json5"}
    for w in ("w1", "w2"):
        wd = d / "workers" / w
        assert {f.name for f in wd.iterdir()} == worker_files
        subject = subprocess.run(["openssl", "x509", "-in", str(wd / "worker.pem"), "-noout", "-subject"],
                                 capture_output=True, text=True, check=True).stdout
        assert subject.strip().endswith(f"CN = pi2-worker-{w}")
        assert (wd / "user").read_text().strip() == f"pi2-worker-{w}"
        assert (wd / "ca.pem").read_bytes() == (d / "ca.pem").read_bytes()
    assert {f.name for f in (d / "learner").iterdir()} == {"ca.pem", "learner.pem", "learner.key", "user", "password",
                                                           "learner.json5"}
    assert {f.name for f in (d / "router").iterdir()} == {"ca.pem", "router.pem", "router.key", "user", "password",
                                                          "users.txt", "acl.json5", "router.json5"}
    assert [p.relative_to(d) for p in d.rglob("ca.key")] == [Path("ca.key")]  # the CA key stays on top
    for f in d.rglob("*"):
        if f.is_dir():
            assert _mode(f) == 0o700, f
        elif f.suffix in (".key", ".json5") or f.name in ("password", "users.txt"):
            assert _mode(f) == 0o600, f  # a key, a password or a config holding one
    users = dict(ln.split(":", 1) for ln in (d / "router" / "users.txt").read_text().split())
    assert set(users) == {"pi2-router", "pi2-learner", "pi2-status", "pi2-worker-w1", "pi2-worker-w2"}
    assert {f.name for f in (d / "status").iterdir()} == {"ca.pem", "status.pem", "status.key", "user", "password",
                                                          "status.json5"}
    for w in ("w1", "w2"):
        assert users[f"pi2-worker-{w}"] == (d / "workers" / w / "password").read_text().strip()
    assert users["pi2-worker-w1"] != users["pi2-worker-w2"]
    # the configs name the files where each directory goes on its host (default /etc/pi2)
    conf = zenoh.Config.from_file(str(d / "workers" / "w1" / "worker.json5"))
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == "/etc/pi2/workers/w1/worker.pem"
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "pi2-worker-w1"


def test_make_certs_adds_and_revokes_workers_keeping_the_rest(tmp_path):
    d = tmp_path / "lab"
    certs = make_certs(d, workers=("w1", "w2"))
    before = {f: (d / f).read_bytes() for f in ("ca.pem", "ca.key", "router/router.pem", "learner/learner.pem",
                                                 "workers/w1/worker.pem", "workers/w1/worker.key",
                                                 "workers/w1/password")}
    certs = make_certs(d, workers=("w3",))
    assert certs.workers == ("w1", "w2", "w3")
    assert {f: (d / f).read_bytes() for f in before} == before
    assert {u for u in certs.passwords if u.startswith("pi2-worker-")} == {"pi2-worker-w1", "pi2-worker-w2",
                                                                            "pi2-worker-w3"}
    certs = make_certs(d, revoke=("w2",))
    assert certs.workers == ("w1", "w3") and "pi2-worker-w2" not in certs.passwords
    assert {f: (d / f).read_bytes() for f in before} == before
    acl = json.loads((d / "router" / "acl.json5").read_text())
    assert acl == acl_config(("w1", "w3"))
    # revoking a worker that was never issued is an error, not a silent no-op
    with pytest.raises(SecureSetupError, match="no worker 'w9' to revoke"):
        make_certs(d, revoke=("w9",))


@pytest.mark.parametrize("ids", ["a/b", "", "w1,", "..", ".", "x" * 54, "x" * 65, "a b", "w1;rm", "caf\u00e9",
                                 "w1,w1/x"])
def test_make_certs_refuses_malformed_worker_ids(tmp_path, ids):
    d = tmp_path / "lab"
    p = subprocess.run(["bash", str(MAKE_CERTS), str(d), "--workers", ids], capture_output=True, text=True)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("make-certs: bad worker id"), p.stderr
    assert not d.exists()  # refused before anything was written


def test_make_certs_accepts_every_well_formed_id(tmp_path):
    ids = ("x" * 53, "A_b.c-9", "-lead", ".dot", "local-0-r5")
    certs = make_certs(tmp_path / "lab", workers=ids)
    assert certs.workers == tuple(sorted(ids))
    for w in ids:
        subject = subprocess.run(["openssl", "x509", "-in", certs.pem("worker", w), "-noout", "-subject"],
                                 capture_output=True, text=True, check=True).stdout
        assert subject.strip().endswith(f"CN = pi2-worker-{w}")
    conf = zenoh.Config.from_file(str(certs.directory / "router" / "router.json5"))  # Zenoh takes every rule
    subjects = json.loads(conf.get_json("access_control/subjects"))
    assert {s["id"] for s in subjects} == {"learner", "router", "status", *(f"worker:{w}" for w in ids)}


def test_make_certs_takes_sans_and_options_in_any_order(tmp_path):
    for i, argv in enumerate([["--workers", "w1", "DNS:a.lab"], ["DNS:a.lab", "--workers=w1"],
                              ["IP:10.0.0.9", "--workers", "w1", "DNS:a.lab"]]):
        d = tmp_path / f"lab{i}"
        p = subprocess.run(["bash", str(MAKE_CERTS), str(d), *argv], capture_output=True, text=True)
        assert p.returncode == 0, (argv, p.stderr)
        san = subprocess.run(["openssl", "x509", "-in", str(d / "router" / "router.pem"), "-noout", "-ext",
                              "subjectAltName"], capture_output=True, text=True, check=True).stdout
        assert "DNS:a.lab" in san and "DNS:pi2-router" in san, (argv, san)
        assert (d / "workers" / "w1" / "worker.pem").is_file()


def _old_layout(d: Path, tmp: Path) -> dict[str, str]:
    """A directory as the shared-identity make-certs.sh left it (every file on top, one worker
    identity for all); returns its users' passwords."""
    src = make_certs(tmp / "src", workers=("any",))
    d.mkdir(mode=0o700)
    for name, f in [("ca.pem", "ca.pem"), ("ca.key", "ca.key"), ("router.pem", "router/router.pem"),
                    ("router.key", "router/router.key"), ("learner.pem", "learner/learner.pem"),
                    ("learner.key", "learner/learner.key"), ("worker.pem", "workers/any/worker.pem"),
                    ("worker.key", "workers/any/worker.key")]:
        shutil.copy(src.directory / f, d / name)
    pw = {"pi2-learner": "11aa", "pi2-worker": "22bb", "pi2-router": "33cc"}
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    (d / "passwords.env").write_text("PI2_LEARNER_PASSWORD=11aa\nPI2_WORKER_PASSWORD=22bb\nPI2_ROUTER_PASSWORD=33cc\n")
    return pw


def test_make_certs_moves_an_old_shared_identity_directory(tmp_path):
    """The router's and learner's certificates and passwords move into their directories; the
    shared worker identity is gone (files, user)."""
    d = tmp_path / "lab"
    pw = _old_layout(d, tmp_path)
    with pytest.raises(SecureSetupError, match="old shared-identity layout"):
        CertFiles.load(d)
    router_pem, learner_key = (d / "router.pem").read_bytes(), (d / "learner.key").read_bytes()
    certs = make_certs(d, workers=("w1",))
    assert (d / "router" / "router.pem").read_bytes() == router_pem
    assert (d / "learner" / "learner.key").read_bytes() == learner_key
    assert certs.passwords == {"pi2-learner": pw["pi2-learner"], "pi2-router": pw["pi2-router"],
                               "pi2-status": certs.password("status"), "pi2-worker-w1": certs.password("worker", "w1")}
    assert sorted(f.name for f in d.iterdir()) == ["ca.key", "ca.pem", "install-dir", "learner", "router", "status",
                                                   "workers"]


ROUTER_FROM_FILE = """
import sys, zenoh
c = zenoh.Config.from_file(sys.argv[1])
c.insert_json5("listen/endpoints", sys.argv[2])
s = zenoh.open(c)
print("up", flush=True)
sys.stdin.read()
s.close()
"""


def _from_file(path: Path, ep: str) -> zenoh.Session:
    c = zenoh.Config.from_file(str(path))
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    return zenoh.open(c)


def test_the_rendered_configs_are_the_codes_and_enforce_it(tmp_path):
    """The files an operator installs (make-certs.sh's router.json5, learner.json5, worker.json5)."""
    certs = make_certs(tmp_path / "lab", workers=(W1, W2))
    d = certs.directory
    conf = zenoh.Config.from_file(str(d / "router" / "router.json5"))
    ref = zenoh.Config.from_json5(json.dumps({"access_control": acl_config((W1, W2))}))
    assert json.loads(conf.get_json("access_control")) == json.loads(ref.get_json("access_control"))
    for f in (d / "router" / "router.json5", d / "learner" / "learner.json5", d / "workers" / W1 / "worker.json5"):
        c = zenoh.Config.from_file(str(f))
        assert json.loads(c.get_json("transport/link/tls/close_link_on_expiration")) is True, f
        assert json.loads(c.get_json("transport/link/rx/max_message_size")) == RX_MAX_MESSAGE_SIZE, f
    ep = f"tls/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-c", ROUTER_FROM_FILE, str(d / "router" / "router.json5"), json.dumps([ep])],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sessions, decl = [], []
    try:
        assert p.stdout.readline().strip() == "up", p.stderr.read()[-2000:]
        learner, w1 = sessions = [_from_file(d / "learner" / "learner.json5", ep),
                                  _from_file(d / "workers" / W1 / "worker.json5", ep)]
        inbox = Inbox()
        decl.append(learner.declare_subscriber(keys.all_results(RUN), inbox))
        time.sleep(0.5)
        w1.put(keys.result(RUN, W2), b"forged", congestion_control=BLOCK)
        w1.put(keys.result(RUN, W1), b"own", congestion_control=BLOCK)
        assert inbox.wait(1) == [(keys.result(RUN, W1), b"own")]
        time.sleep(0.3)
        assert len(inbox.got) == 1
    finally:
        for x in decl:
            x.undeclare()
        for s in sessions:
            s.close()
        p.stdin.close()
        p.wait(10)


def test_a_secured_link_carries_a_codec_sized_message_and_no_more(net):
    assert RX_MAX_MESSAGE_SIZE > codec.MAX_MESSAGE_BYTES  # room for the key and Zenoh's headers
    learner, w1 = net.open("learner"), net.open("worker", W1)
    sizes: list[int] = []
    cv = threading.Condition()

    def on_result(sample: zenoh.Sample) -> None:
        with cv:
            sizes.append(len(sample.payload.to_bytes()))
            cv.notify_all()

    net.keep(learner.declare_subscriber(keys.all_results(RUN), on_result))
    time.sleep(0.5)
    w1.put(keys.result(RUN, W1), bytes(codec.MAX_MESSAGE_BYTES), congestion_control=BLOCK)
    with cv:
        cv.wait_for(lambda: sizes, 20.0)
    w1.put(keys.result(RUN, W1), bytes(RX_MAX_MESSAGE_SIZE + 1), congestion_control=BLOCK)
    w1.put(keys.result(RUN, W1), b"after", congestion_control=BLOCK)
    with cv:
        cv.wait_for(lambda: len(sizes) >= 2, 20.0)
    time.sleep(0.3)
    assert sizes == [codec.MAX_MESSAGE_BYTES, len(b"after")]  # the oversized one is dropped, the link stays


def test_local_workers_run_under_their_own_identities_across_a_restart(tmp_path):
    """``pi2 local --secure``'s plumbing: every local worker id, restarts included, has an identity,
    and each worker process connects with its own (the router would drop a token under another id)."""
    from pi2_dist.supervisor.local import LocalWorkers, local_worker_ids, start_router, stop_processes

    ids = local_worker_ids(2, restarts=1)
    assert ids == ["local-0", "local-0-r1", "local-1", "local-1-r1"]
    sec = secure_local_configs(tmp_path / "secure", workers=ids)
    assert set(sec.worker_files) == set(ids) and sec.certs.workers == tuple(sorted(ids))
    for w, f in sec.worker_files.items():
        conf = json.loads(f.read_text())
        assert conf["transport"]["auth"]["usrpwd"]["user"] == f"pi2-worker-{w}"
        assert conf["transport"]["link"]["tls"]["connect_certificate"] == sec.certs.pem("worker", w)
        assert _mode(f) == 0o600
    ctx = mp.get_context("spawn")
    rproc, ep = start_router(ctx, tmp_path, config_file=sec.files["router"])
    procs, ws, learner, sub = [rproc], None, None, None
    up: set[str] = set()
    cv = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with cv:
                up.add(keys.parse_worker_token(str(sample.key_expr)).worker)
                cv.notify_all()

    def wait_up(wid: str) -> None:
        with cv:
            assert cv.wait_for(lambda: wid in up, 60.0), (wid, up, ws.logs if ws else None)

    try:
        learner = _open({**sec.learner, "connect": {"endpoints": [ep]}})
        sub = learner.liveliness().declare_subscriber(keys.WORKERS, on_token, history=True)
        ws = LocalWorkers(ctx, 2, ep, tmp_path, zenoh_configs=sec.worker_files, restarts=1)
        procs += ws.procs
        wait_up("local-0")
        wait_up("local-1")
        ws.procs[0].kill()
        ws.procs[0].join(10)
        ws._next_watch = 0.0
        ws.watch()
        assert ws.ids[0] == "local-0-r1"
        procs.append(ws.procs[0])
        wait_up("local-0-r1")
    finally:
        if sub is not None:
            sub.undeclare()
        if learner is not None:
            learner.close()
        stop_processes([p for p in procs if p is not None])
    assert up == {"local-0", "local-1", "local-0-r1"}
    assert os.path.exists(tmp_path / "worker-0-r1.log")
