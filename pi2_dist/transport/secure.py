"""A secured Zenoh network for pi2-dist: mutual TLS, user/password and access control.

Three layers, each enough to keep a stranger out and all three on by default:

- **TLS with client certificates** (``tls/host:port``, ``transport/link/tls``, ``enable_mtls``): every
  node shows a certificate of the lab CA (``deploy/make-certs.sh``); the router's certificate names
  the addresses clients dial, clients verify it. A link closes when the certificate it was opened
  with expires (``close_link_on_expiration``).
- **user/password** (``transport/auth/usrpwd``): the router checks clients against a dictionary
  file (``user:password`` lines); routers authenticate to each other the same way.
- **access control** (``access_control``, ``default_permission: "deny"``): subjects are matched by
  certificate common name *and* user name. The learner (``pi2-learner``) may publish jobs and
  assignments, answer job and parameter queries and hold the run's liveliness token. Every worker
  has its own identity, bound to its worker id: worker ``<id>`` (certificate CN and user
  ``pi2-worker-<id>``) may publish only ``pi2/v1/run/*/result/<id>``, hold only liveliness tokens
  under ``pi2/v1/worker/<id>/**``, subscribe only to jobs and ``pi2/v1/run/*/assign/<id>``, and the
  router delivers it no other worker's assignments. Worker ``<id>`` may answer status queries about
  itself only (``pi2/v1/status/worker/<id>``), the learner identity those about runs
  (``pi2/v1/status/run/*``). The status reader (``pi2-status``, what ``pi2
  status`` uses) may only ask: status queries and the worker tokens, no put, no token, no queryable.
  Routers (CN ``pi2-router``) relay everything under ``pi2/v1/**``; nothing else is allowed to anyone.

The rules follow the key layout of :mod:`pi2_dist.protocol.keys` (``pi2/v1/...``). Zenoh's ACL allows
a message when an allow rule's key expression *includes* the message's key expression, so a worker
declaring the token ``pi2/v1/worker/**`` or another worker's token is not covered by
``pi2/v1/worker/<id>/**`` and is denied. Zenoh clients only send a put when they know of a matching
subscriber, so every role may *see* (egress) all subscriber and queryable declarations under
``pi2/v1``: a worker's forbidden put then does leave the worker and is dropped by the router's ACL
(what the tests check), not by client courtesy.

``deploy/make-certs.sh DIR --workers ID,...`` writes one directory per role (``DIR/router``,
``DIR/learner``, ``DIR/workers/<id>``); :class:`CertFiles` reads them. :func:`secure_local_configs`
builds throwaway certificates and the router/learner/per-worker configs for ``pi2 local --secure`` on
loopback. ``deploy/zenoh/*-secure.json5`` are the same configs for operators. ``python -m
pi2_dist.transport.secure acl ID...`` prints :func:`acl_config` as JSON (make-certs.sh writes it to the
router's ``acl.json5``); this module needs only the standard library for that.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pi2_dist.protocol.keys import PREFIX, InvalidName, check_name

ROLES = ("learner", "worker", "status")
CN = {"learner": "pi2-learner", "router": "pi2-router", "status": "pi2-status"}
USER = dict(CN)  # user names in users.txt equal the certificate common names
WORKER_NAME = "pi2-worker-{}"  # certificate CN and user name of worker <id>
# X.509 caps a common name at 64 characters (RFC 5280 ub-common-name; openssl refuses more), so a
# worker id with an identity has at most 64 - len("pi2-worker-") = 53 of the protocol's 64.
MAX_IDENTITY_ID = 64 - len(WORKER_NAME.format(""))

# Zenoh's limit on one reassembled message (default 1 GiB): the codec's cap (64 MiB,
# codec.MAX_MESSAGE_BYTES) plus room for the key and Zenoh's headers, which a codec-sized payload
# needs (at exactly 64 MiB such a message is dropped).
RX_MAX_MESSAGE_SIZE = (64 << 20) + (64 << 10)

MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "make-certs.sh"

# Key expressions of the protocol (see keys.py), with `*` for run and worker ids.
RUN = f"{PREFIX}/run/*"
K_JOB = f"{RUN}/job"
K_ASSIGN = f"{RUN}/assign/*"
K_RESULT = f"{RUN}/result/*"
K_PARAMS = f"{RUN}/params"
K_LEARNER = f"{RUN}/learner"
K_WORKERS = f"{PREFIX}/worker/**"
K_STATUS = f"{PREFIX}/status/**"
K_RUN_STATUS = f"{PREFIX}/status/run/*"
K_ALL = f"{PREFIX}/**"

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class SecureSetupError(RuntimeError):
    """Certificates or configs for a secured network could not be made (missing openssl, ...)."""


def check_worker_id(worker: str) -> str:
    """A worker id that can carry an identity: a protocol name (``[A-Za-z0-9_.-]``) of at most
    :data:`MAX_IDENTITY_ID` characters that is also a directory name (not ``.`` or ``..``)."""
    check_name("worker id", worker)
    if worker in (".", ".."):
        raise InvalidName(f"worker id {worker!r} cannot name a directory of make-certs.sh")
    if len(worker) > MAX_IDENTITY_ID:
        raise InvalidName(f"worker id {worker[:20]!r}... has {len(worker)} characters; one with an identity has at most "
                        f"{MAX_IDENTITY_ID} (its certificate name pi2-worker-ID holds 64)")
    return worker


def worker_name(worker: str) -> str:
    """Certificate common name and user name of worker ``worker``: ``pi2-worker-<id>``."""
    return WORKER_NAME.format(check_worker_id(worker))


def _rule(rid: str, flow: str, messages: tuple[str, ...], keys: tuple[str, ...]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def worker_rules(worker: str) -> list[dict[str, Any]]:
    """The rules of one worker id (policy ``worker:<id>``): its results, its token, its assignments."""
    w = check_worker_id(worker)
    return [
        _rule(f"worker:{w}:publish", "ingress", ("put",), (f"{RUN}/result/{w}",)),
        _rule(f"worker:{w}:token", "ingress", ("liveliness_token",), (f"{PREFIX}/worker/{w}/**",)),
        _rule(f"worker:{w}:listen", "ingress", ("declare_subscriber",), (f"{RUN}/assign/{w}",)),
        _rule(f"worker:{w}:receive", "egress", ("put",), (f"{RUN}/assign/{w}",)),
        _rule(f"worker:{w}:status", "ingress", ("declare_queryable", "reply"), (f"{PREFIX}/status/worker/{w}",)),
        # a status query names every worker (pi2/v1/status/worker/*): the ACL judges its key expression
        _rule(f"worker:{w}:status-queries", "egress", ("query",), (f"{PREFIX}/status/worker/*",)),
    ]


def acl_rules(workers: Iterable[str] = ()) -> list[dict[str, Any]]:
    """The allow rules; ``ingress`` = what a role may send into the router, ``egress`` = what the
    router may deliver to it. Everything not listed is denied (``default_permission: "deny"``).
    Rules named ``workers-*`` hold for every worker, ``worker:<id>:*`` for worker ``<id>`` only."""
    ids = _unique_workers(workers)
    rules = [
        # learner -> router
        _rule("learner-publish", "ingress", ("put",), (K_JOB, K_ASSIGN)),
        _rule("learner-answer", "ingress", ("declare_queryable", "reply"), (K_JOB, K_PARAMS)),
        _rule("learner-token", "ingress", ("liveliness_token",), (K_LEARNER,)),
        _rule("learner-listen", "ingress", ("declare_subscriber",), (K_RESULT,)),
        _rule("learner-members", "ingress", ("declare_liveliness_subscriber", "liveliness_query"),
              (K_WORKERS, K_LEARNER)),
        # router -> learner
        _rule("learner-receive", "egress", ("put",), (K_RESULT,)),
        _rule("learner-queries", "egress", ("query",), (K_JOB, K_PARAMS)),
        # the learner answers status queries about its runs
        _rule("learner-status", "ingress", ("declare_queryable", "reply"), (K_RUN_STATUS,)),
        _rule("learner-status-queries", "egress", ("query",), (K_RUN_STATUS,)),
        # the status reader asks, and may do nothing else
        _rule("status-ask", "ingress", ("query",), (K_STATUS,)),
        _rule("status-members", "ingress", ("liveliness_query",), (K_WORKERS,)),
        _rule("status-replies", "egress", ("reply",), (K_STATUS,)),
        _rule("status-see", "egress", ("declare_queryable",), (K_STATUS,)),
        _rule("status-see-tokens", "egress", ("liveliness_token",), (K_WORKERS,)),
        _rule("learner-see", "egress", ("declare_subscriber", "declare_queryable"), (K_ALL,)),
        _rule("learner-see-tokens", "egress", ("liveliness_token",), (K_WORKERS, K_LEARNER)),
        # router <-> router: relays everything of the protocol (each router enforces its own clients)
        _rule("router-relay-in", "ingress", ALL_MESSAGES, (K_ALL,)),
        _rule("router-relay-out", "egress", ALL_MESSAGES, (K_ALL,)),
    ]
    if ids:
        rules += [
            # every worker -> router: listens to jobs, asks for jobs and θ, watches who is alive
            _rule("workers-listen", "ingress", ("declare_subscriber",), (K_JOB,)),
            _rule("workers-ask", "ingress", ("query",), (K_JOB, K_PARAMS)),
            _rule("workers-members", "ingress", ("declare_liveliness_subscriber", "liveliness_query"),
                  (K_WORKERS, K_LEARNER)),
            # router -> every worker: jobs, replies to its queries, tokens
            _rule("workers-receive", "egress", ("put",), (K_JOB,)),
            _rule("workers-replies", "egress", ("reply",), (K_JOB, K_PARAMS)),
            _rule("workers-see", "egress", ("declare_subscriber", "declare_queryable"), (K_ALL,)),
            _rule("workers-see-tokens", "egress", ("liveliness_token",), (K_WORKERS, K_LEARNER)),
        ]
        for w in ids:
            rules += worker_rules(w)
    return rules


def _unique_workers(workers: Iterable[str]) -> list[str]:
    ids = [check_worker_id(w) for w in workers]
    seen: set[str] = set()
    dup = [w for w in ids if w in seen or seen.add(w)]
    if dup:
        raise InvalidName(f"worker id {dup[0]!r} is given twice")
    return ids


def acl_config(workers: Iterable[str] = ()) -> dict[str, Any]:
    """The ``access_control`` section for every router of a secured pi2-dist network whose workers
    are ``workers`` (ids). Without workers, only the learner and routers may do anything."""
    ids = _unique_workers(workers)
    rules = acl_rules(ids)
    by = lambda p: [r["id"] for r in rules if r["id"].startswith(p)]  # noqa: E731
    subjects = [
        {"id": "learner", "cert_common_names": [CN["learner"]], "usernames": [USER["learner"]]},
        # a router dialling us authenticates with its password; one we dial only shows its
        # certificate (usrpwd is checked by the accepting side), so routers match by CN alone
        {"id": "router", "cert_common_names": [CN["router"]]},
        {"id": "status", "cert_common_names": [CN["status"]], "usernames": [USER["status"]]},
    ]
    policies = [
        {"id": "learner", "rules": by("learner-"), "subjects": ["learner"]},
        {"id": "router", "rules": by("router-"), "subjects": ["router"]},
        {"id": "status", "rules": by("status-"), "subjects": ["status"]},
    ]
    if ids:
        subjects += [{"id": f"worker:{w}", "cert_common_names": [worker_name(w)], "usernames": [worker_name(w)]}
                     for w in ids]
        policies.append({"id": "workers", "rules": by("workers-"), "subjects": [f"worker:{w}" for w in ids]})
        policies += [{"id": f"worker:{w}", "rules": by(f"worker:{w}:"), "subjects": [f"worker:{w}"]} for w in ids]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True)
class CertFiles:
    """What ``deploy/make-certs.sh DIR`` writes: ``ca.pem`` (and ``ca.key``) on top, one directory
    per role with only that role's files::

        DIR/router/          ca.pem router.pem router.key user password users.txt acl.json5 router.json5
        DIR/learner/         ca.pem learner.pem learner.key user password learner.json5
        DIR/status/          ca.pem status.pem status.key user password status.json5 (pi2 status)
        DIR/workers/<id>/    ca.pem worker.pem worker.key user password worker.json5

    ``passwords`` maps every user of ``router/users.txt`` to its password; ``workers`` are the ids
    with an identity."""

    directory: Path
    passwords: dict[str, str] = field(repr=False)
    workers: tuple[str, ...] = ()

    def role_dir(self, role: str, worker: str | None = None) -> Path:
        """``router``/``learner``: ``DIR/<role>``; ``worker``: ``DIR/workers/<worker>``."""
        if role == "worker":
            if worker is None:
                raise ValueError("a worker's files need its worker id")
            return self.directory / "workers" / check_worker_id(worker)
        if role not in ("router", "learner", "status"):
            raise ValueError(f"role must be router, learner, status or worker, got {role!r}")
        return self.directory / role

    def pem(self, role: str, worker: str | None = None) -> str:
        return str(self.role_dir(role, worker) / f"{role}.pem")

    def key(self, role: str, worker: str | None = None) -> str:
        return str(self.role_dir(role, worker) / f"{role}.key")

    def ca_of(self, role: str, worker: str | None = None) -> str:
        """The CA certificate in a role's own directory (what that host has)."""
        return str(self.role_dir(role, worker) / "ca.pem")

    @staticmethod
    def user(role: str, worker: str | None = None) -> str:
        return worker_name(worker) if role == "worker" else USER[role]

    def password(self, role: str, worker: str | None = None) -> str:
        u = self.user(role, worker)
        if u not in self.passwords:
            raise SecureSetupError(f"{self.users} has no user {u} (revoked, or not issued: make-certs.sh --workers)")
        return self.passwords[u]

    @property
    def ca(self) -> str:
        return str(self.directory / "ca.pem")

    @property
    def users(self) -> str:
        return str(self.directory / "router" / "users.txt")

    @classmethod
    def load(cls, directory: Path) -> CertFiles:
        """Read an existing make-certs directory (checks that every file is there)."""
        directory = Path(directory).resolve()
        if not (directory / "router").is_dir() and (directory / "users.txt").is_file():
            raise SecureSetupError(f"{directory} has the old shared-identity layout: run deploy/make-certs.sh "
                                   f"{directory} --workers ID,... to move it to one directory per role")
        need = ["ca.pem"] + [f"{r}/{f}" for r in ("router", "learner")
                             for f in ("ca.pem", f"{r}.pem", f"{r}.key", "password")] + ["router/users.txt"]
        wdir = directory / "workers"
        workers = tuple(sorted(p.name for p in wdir.iterdir() if p.is_dir())) if wdir.is_dir() else ()
        for w in workers:
            try:
                check_worker_id(w)
            except InvalidName as e:
                raise SecureSetupError(f"{wdir / w} is no worker identity: {e}") from None
        need += [f"workers/{w}/{f}" for w in workers for f in ("ca.pem", "worker.pem", "worker.key", "password")]
        missing = [n for n in need if not (directory / n).is_file()]
        if missing:
            raise SecureSetupError(f"{directory} lacks {', '.join(missing[:6])} (run deploy/make-certs.sh)")
        pw: dict[str, str] = {}
        for line in (directory / "router" / "users.txt").read_text().splitlines():
            user, sep, password = line.strip().partition(":")
            if sep:
                pw[user] = password
        return cls(directory, pw, workers)


def make_certs(directory: Path, sans: Sequence[str] = (), *, workers: Sequence[str] = (),
               revoke: Sequence[str] = ()) -> CertFiles:
    """Run ``deploy/make-certs.sh DIR [--workers ...] [--revoke ...] SAN...`` (openssl) and load the
    result. For this machine: the configs it renders into the role directories name the files where
    they are (``--install-dir DIR``), not where an operator would install them."""
    if shutil.which("openssl") is None:
        raise SecureSetupError("openssl is needed to make certificates (apt-get install openssl)")
    if not MAKE_CERTS.is_file():
        raise SecureSetupError(f"{MAKE_CERTS} not found: secured mode needs the source tree's deploy/")
    directory = Path(directory).resolve()
    argv = ["bash", str(MAKE_CERTS), str(directory), "--install-dir", str(directory)]
    if workers:
        argv += ["--workers", ",".join(_unique_workers(workers))]
    if revoke:
        argv += ["--revoke", ",".join(_unique_workers(revoke))]
    # the ACL step of make-certs.sh runs this module: with this interpreter
    p = subprocess.run([*argv, *sans], capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable})
    if p.returncode != 0:
        raise SecureSetupError(f"make-certs.sh failed: {(p.stderr or p.stdout).strip()[-300:]}")
    return CertFiles.load(directory)


def _tls(certs: CertFiles, role: str, *, worker: str | None = None, listen: bool) -> dict[str, Any]:
    tls: dict[str, Any] = {"root_ca_certificate": certs.ca_of(role, worker), "enable_mtls": True,
                           "verify_name_on_connect": True, "close_link_on_expiration": True,
                           "connect_certificate": certs.pem(role, worker),
                           "connect_private_key": certs.key(role, worker)}
    if listen:
        tls.update(listen_certificate=certs.pem(role, worker), listen_private_key=certs.key(role, worker))
    return tls


def router_config(certs: CertFiles, *, listen: list[str], connect: list[str] = ()) -> dict[str, Any]:
    """A secured router: ``tls/`` endpoints, mTLS, the users dictionary and the ACL of
    ``certs.workers``.

    ``connect`` lists other routers (another site); this router authenticates to them as pi2-router.
    """
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"tls": _tls(certs, "router", listen=True), "rx": {"max_message_size": RX_MAX_MESSAGE_SIZE}},
            "auth": {"usrpwd": {"user": USER["router"], "password": certs.password("router"),
                                "dictionary_file": certs.users}},
        },
        "access_control": acl_config(certs.workers),
    }


def client_config(role: str, certs: CertFiles, *, connect: list[str], worker: str | None = None) -> dict[str, Any]:
    """A learner, worker or status-reader client of a secured router (its certificate, user and
    password). A worker's identity is that of its worker id ``worker``."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if (role == "worker") != (worker is not None):
        raise ValueError("a worker's config needs its worker id (worker=...), a learner's or status reader's none")
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": _tls(certs, role, worker=worker, listen=False),
                     "rx": {"max_message_size": RX_MAX_MESSAGE_SIZE}},
            "auth": {"usrpwd": {"user": certs.user(role, worker), "password": certs.password(role, worker)}},
        },
    }


@dataclass(frozen=True)
class SecureConfigs:
    """Zenoh configs (dicts, JSON-compatible hence JSON5) of a secured local network, and the
    files they were written to: ``files`` holds ``router`` and ``learner``, ``worker_files`` one
    config per worker id (each with that worker's own certificate, user and password)."""

    endpoint: str  # what learner and workers dial, e.g. tls/127.0.0.1:40123
    router: dict[str, Any]
    learner: dict[str, Any]
    workers: dict[str, dict[str, Any]]
    files: dict[str, Path]
    worker_files: dict[str, Path]
    certs: CertFiles


def secure_local_configs(workdir: Path, *, workers: Sequence[str] = (), host: str = "127.0.0.1",
                         port: int | None = None) -> SecureConfigs:
    """Throwaway CA, certificates, passwords and configs for a secured run on ``host`` (loopback),
    with one identity per worker id in ``workers``.

    Writes ``workdir/certs/`` (make-certs.sh) and ``workdir/router.json5``, ``workdir/learner.json5``,
    ``workdir/status.json5`` (``pi2 status --config``), ``workdir/workers/<id>.json5`` (mode 600: they
    hold passwords). ``port`` defaults to a free one.
    Workers issued earlier in ``workdir`` and not listed now are revoked.
    """
    from .session import free_port

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    workdir.chmod(0o700)  # certificates, keys and passwords
    ids = _unique_workers(workers)
    old = workdir / "certs" / "workers"
    stale = sorted(p.name for p in old.iterdir() if p.is_dir() and p.name not in ids) if old.is_dir() else []
    certs = make_certs(workdir / "certs", (f"IP:{host}",) if host not in ("127.0.0.1", "localhost") else (),
                       workers=ids, revoke=stale)
    endpoint = f"tls/{host}:{port or free_port(host)}"
    router = router_config(certs, listen=[endpoint])
    learner = client_config("learner", certs, connect=[endpoint])
    confs = {w: client_config("worker", certs, connect=[endpoint], worker=w) for w in ids}
    (workdir / "workers").mkdir(mode=0o700, exist_ok=True)
    for w in stale:
        (workdir / "workers" / f"{w}.json5").unlink(missing_ok=True)
    status = client_config("status", certs, connect=[endpoint])
    paths = {"router": workdir / "router.json5", "learner": workdir / "learner.json5",
             "status": workdir / "status.json5"}
    paths.update({f"worker:{w}": workdir / "workers" / f"{w}.json5" for w in ids})
    for name, conf in (("router", router), ("learner", learner), ("status", status),
                       *((f"worker:{w}", c) for w, c in confs.items())):
        _write_private(paths[name], json.dumps(conf, indent=2) + "\n")  # holds a password
    files = {"router": paths["router"], "learner": paths["learner"], "status": paths["status"]}
    return SecureConfigs(endpoint, router, learner, confs, files, {w: paths[f"worker:{w}"] for w in ids}, certs)


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable by its owner only from the start."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(fd, 0o600)  # an existing file keeps its mode under O_CREAT
        f.write(text)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pi2_dist.transport.secure acl [ID ...]``: the router's ``access_control`` section
    for these worker ids, as JSON on stdout (what make-certs.sh writes to ``router/acl.json5``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] != "acl":
        print("usage: python -m pi2_dist.transport.secure acl [WORKER_ID ...]", file=sys.stderr)
        return 2
    try:
        print(json.dumps(acl_config(args[1:]), indent=1))
    except InvalidName as e:
        print(f"secure: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
