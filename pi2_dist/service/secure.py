"""A secured Zenoh network for pi2-dist: mutual TLS, user/password and access control.

Three layers, each enough to keep a stranger out and all three on by default:

- **TLS with client certificates** (``tls/host:port``, ``transport/link/tls``, ``enable_mtls``): every
  node shows a certificate of the lab CA (``deploy/make-certs.sh``); the router's certificate names
  the addresses clients dial, clients verify it.
- **user/password** (``transport/auth/usrpwd``): the router checks clients against a dictionary
  file (``user:password`` lines); routers authenticate to each other the same way.
- **access control** (``access_control``, ``default_permission: "deny"``): subjects are matched by
  certificate common name *and* user name; the learner may publish jobs and assignments, answer job
  and parameter queries and hold the run's liveliness token; workers may publish results and their
  liveliness token and subscribe/query what they need; routers (CN ``pi2-router``) relay everything
  under ``pi2/v1/**``; nothing else is allowed to anyone.

The rules follow the key layout of :mod:`pi2_dist.service.keys` (``pi2/v1/...``). Zenoh clients
only send a put when they know of a matching subscriber, so every role may *see* (egress) all
subscriber and queryable declarations under ``pi2/v1``: a worker's forbidden put then does leave the
worker and is dropped by the router's ACL (what the tests check), not by client courtesy.

:func:`secure_local_configs` builds throwaway certificates and the router/learner/worker configs for
``pi2 local --secure`` on loopback. ``deploy/zenoh/*.json5`` are the same configs for operators.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .keys import PREFIX

ROLES = ("learner", "worker")
CN = {"learner": "pi2-learner", "worker": "pi2-worker", "router": "pi2-router"}
USER = dict(CN)  # user names in users.txt equal the certificate common names

MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "make-certs.sh"

# Key expressions of the protocol (see keys.py), with `*` for run and worker ids.
RUN = f"{PREFIX}/run/*"
K_JOB = f"{RUN}/job"
K_ASSIGN = f"{RUN}/assign/*"
K_RESULT = f"{RUN}/result/*"
K_PARAMS = f"{RUN}/params"
K_LEARNER = f"{RUN}/learner"
K_WORKERS = f"{PREFIX}/worker/**"
K_ALL = f"{PREFIX}/**"

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class SecureSetupError(RuntimeError):
    """Certificates or configs for a secured network could not be made (missing openssl, ...)."""


def _rule(rid: str, flow: str, messages: tuple[str, ...], keys: tuple[str, ...]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def acl_rules() -> list[dict[str, Any]]:
    """The allow rules; ``ingress`` = what a role may send into the router, ``egress`` = what the
    router may deliver to it. Everything not listed is denied (``default_permission: "deny"``)."""
    return [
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
        _rule("learner-see", "egress", ("declare_subscriber", "declare_queryable"), (K_ALL,)),
        _rule("learner-see-tokens", "egress", ("liveliness_token",), (K_WORKERS, K_LEARNER)),
        # worker -> router
        _rule("worker-publish", "ingress", ("put",), (K_RESULT,)),
        _rule("worker-token", "ingress", ("liveliness_token",), (K_WORKERS,)),
        _rule("worker-listen", "ingress", ("declare_subscriber",), (K_JOB, K_ASSIGN)),
        _rule("worker-ask", "ingress", ("query",), (K_JOB, K_PARAMS)),
        _rule("worker-members", "ingress", ("declare_liveliness_subscriber", "liveliness_query"),
              (K_WORKERS, K_LEARNER)),
        # router -> worker
        _rule("worker-receive", "egress", ("put",), (K_JOB, K_ASSIGN)),
        _rule("worker-replies", "egress", ("reply",), (K_JOB, K_PARAMS)),
        _rule("worker-see", "egress", ("declare_subscriber", "declare_queryable"), (K_ALL,)),
        _rule("worker-see-tokens", "egress", ("liveliness_token",), (K_WORKERS, K_LEARNER)),
        # router <-> router: relays everything of the protocol (each router enforces its own clients)
        _rule("router-relay-in", "ingress", ALL_MESSAGES, (K_ALL,)),
        _rule("router-relay-out", "egress", ALL_MESSAGES, (K_ALL,)),
    ]


def acl_config() -> dict[str, Any]:
    """The ``access_control`` section for every router of a secured pi2-dist network."""
    rules = acl_rules()
    by = lambda p: [r["id"] for r in rules if r["id"].startswith(p)]  # noqa: E731
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [
            {"id": "learner", "cert_common_names": [CN["learner"]], "usernames": [USER["learner"]]},
            {"id": "worker", "cert_common_names": [CN["worker"]], "usernames": [USER["worker"]]},
            # a router dialling us authenticates with its password; one we dial only shows its
            # certificate (usrpwd is checked by the accepting side), so routers match by CN alone
            {"id": "router", "cert_common_names": [CN["router"]]},
        ],
        "policies": [
            {"id": "learner", "rules": by("learner-"), "subjects": ["learner"]},
            {"id": "worker", "rules": by("worker-"), "subjects": ["worker"]},
            {"id": "router", "rules": by("router-"), "subjects": ["router"]},
        ],
    }


@dataclass(frozen=True)
class CertFiles:
    """What ``deploy/make-certs.sh DIR`` writes: PEM files, the users dictionary and passwords."""

    directory: Path
    passwords: dict[str, str] = field(repr=False)

    def pem(self, name: str) -> str:
        return str(self.directory / f"{name}.pem")

    def key(self, name: str) -> str:
        return str(self.directory / f"{name}.key")

    @property
    def ca(self) -> str:
        return self.pem("ca")

    @property
    def users(self) -> str:
        return str(self.directory / "users.txt")

    @classmethod
    def load(cls, directory: Path) -> CertFiles:
        """Read an existing make-certs directory (checks that every file is there)."""
        directory = Path(directory).resolve()
        need = [f"{n}.{e}" for n in ("ca", "router", "learner", "worker") for e in ("pem", "key")]
        missing = [n for n in need + ["users.txt"] if not (directory / n).is_file()]
        if missing:
            raise SecureSetupError(f"{directory} lacks {', '.join(missing)} (run deploy/make-certs.sh)")
        pw: dict[str, str] = {}
        for line in (directory / "users.txt").read_text().splitlines():
            user, sep, password = line.strip().partition(":")
            if sep:
                pw[user] = password
        return cls(directory, pw)


def make_certs(directory: Path, sans: tuple[str, ...] = ()) -> CertFiles:
    """Run ``deploy/make-certs.sh DIR SAN...`` (openssl) and load the result."""
    if shutil.which("openssl") is None:
        raise SecureSetupError("openssl is needed to make certificates (apt-get install openssl)")
    if not MAKE_CERTS.is_file():
        raise SecureSetupError(f"{MAKE_CERTS} not found: secured mode needs the source tree's deploy/")
    p = subprocess.run(["bash", str(MAKE_CERTS), str(directory), *sans], capture_output=True, text=True)
    if p.returncode != 0:
        raise SecureSetupError(f"make-certs.sh failed: {(p.stderr or p.stdout).strip()[-300:]}")
    return CertFiles.load(directory)


def _tls(certs: CertFiles, name: str, *, listen: bool) -> dict[str, Any]:
    tls: dict[str, Any] = {"root_ca_certificate": certs.ca, "enable_mtls": True,
                           "verify_name_on_connect": True,
                           "connect_certificate": certs.pem(name), "connect_private_key": certs.key(name)}
    if listen:
        tls.update(listen_certificate=certs.pem(name), listen_private_key=certs.key(name))
    return tls


def router_config(certs: CertFiles, *, listen: list[str], connect: list[str] = ()) -> dict[str, Any]:
    """A secured router: ``tls/`` endpoints, mTLS, the users dictionary and the ACL.

    ``connect`` lists other routers (another site); this router authenticates to them as pi2-router.
    """
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"tls": _tls(certs, "router", listen=True)},
            "auth": {"usrpwd": {"user": USER["router"], "password": certs.passwords[USER["router"]],
                                "dictionary_file": certs.users}},
        },
        "access_control": acl_config(),
    }


def client_config(role: str, certs: CertFiles, *, connect: list[str]) -> dict[str, Any]:
    """A learner or worker client of a secured router (its certificate, user and password)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": _tls(certs, role, listen=False)},
            "auth": {"usrpwd": {"user": USER[role], "password": certs.passwords[USER[role]]}},
        },
    }


@dataclass(frozen=True)
class SecureConfigs:
    """Zenoh configs (dicts, JSON-compatible hence JSON5) of a secured local network, and the
    files they were written to (``router.json5``, ``learner.json5``, ``worker.json5``)."""

    endpoint: str  # what learner and workers dial, e.g. tls/127.0.0.1:40123
    router: dict[str, Any]
    learner: dict[str, Any]
    worker: dict[str, Any]
    files: dict[str, Path]
    certs: CertFiles


def secure_local_configs(workdir: Path, *, host: str = "127.0.0.1", port: int | None = None) -> SecureConfigs:
    """Throwaway CA, certificates, passwords and configs for a secured run on ``host`` (loopback).

    Writes ``workdir/certs/`` and ``workdir/{router,learner,worker}.json5`` (private keys mode 600).
    ``port`` defaults to a free one.
    """
    from .session import free_port

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    workdir.chmod(0o700)  # certificates, keys and passwords
    certs = make_certs(workdir / "certs", (f"IP:{host}",) if host not in ("127.0.0.1", "localhost") else ())
    endpoint = f"tls/{host}:{port or free_port(host)}"
    router = router_config(certs, listen=[endpoint])
    learner = client_config("learner", certs, connect=[endpoint])
    worker = client_config("worker", certs, connect=[endpoint])
    files = {}
    for name, conf in (("router", router), ("learner", learner), ("worker", worker)):
        path = workdir / f"{name}.json5"
        path.write_text(json.dumps(conf, indent=2) + "\n")
        path.chmod(0o600)  # holds a password
        files[name] = path
    return SecureConfigs(endpoint, router, learner, worker, files, certs)
