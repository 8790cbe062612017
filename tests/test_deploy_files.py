"""deploy/: what can be checked without Docker, Kubernetes, systemd services or zenohd.

Zenoh configs parse with Zenoh's own parser and the secured router's ACL is the code's; TOML files
load as the commands read them; YAML files hold the objects the README promises; every command
line shipped (units, compose, manifests) is accepted by ``pi2 … --help``; each secured service
(unit, container, pod) gets only its own role's files and no password on its command line; the
Dockerfile's steps are the README's install steps.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from pi2_dist.core import registry
import tomllib
from pi2_dist.transport.secure import RX_MAX_MESSAGE_SIZE, acl_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
PI2 = Path(sys.executable).with_name("pi2")
ZENOH_FILES = sorted((DEPLOY / "zenoh").glob("*.json5"))
yaml = pytest.importorskip("yaml", reason="pyyaml (the [test] extra) parses the compose file and manifests")


def _zget(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_zenoh_configs_parse_with_zenohs_parser():
    assert {p.name for p in ZENOH_FILES} == {f"{r}{s}.json5" for r in ("router", "learner", "worker")
                                            for s in ("", "-secure")} | {"status-secure.json5"}
    for p in ZENOH_FILES:
        conf = zenoh.Config.from_file(str(p))
        mode = _zget(conf, "mode")
        assert mode == ("router" if p.name.startswith("router") else "client"), p
        assert _zget(conf, "scouting/multicast/enabled") is False, p
        eps = _zget(conf, "listen/endpoints" if mode == "router" else "connect/endpoints")
        assert eps and all(e.startswith("tls/" if "secure" in p.name else "tcp/") for e in eps), p
        assert _zget(conf, "transport/link/rx/max_message_size") == RX_MAX_MESSAGE_SIZE, p
        if "secure" in p.name:
            assert _zget(conf, "transport/link/tls/close_link_on_expiration") is True, p


def test_the_message_size_cap_holds_on_a_link(tmp_path):
    """Sessions open with the plain configs' transport/link/rx/max_message_size, and it holds: a
    message of the codec's cap arrives, a bigger one is dropped (a router and two clients on loopback)."""
    import threading

    from pi2_dist.protocol.codec import MAX_MESSAGE_BYTES

    ep = f"tcp/127.0.0.1:{_free_port()}"
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    router.insert_json5("listen/endpoints", json.dumps([ep]))
    sessions, sizes, got = [zenoh.open(router)], [], threading.Event()
    try:
        for name in ("learner", "worker"):
            c = zenoh.Config.from_file(str(DEPLOY / "zenoh" / f"{name}.json5"))
            c.insert_json5("connect/endpoints", json.dumps([ep]))
            sessions.append(zenoh.open(c))
        learner, worker = sessions[1:]
        sub = learner.declare_subscriber("pi2/v1/run/r/result/w", lambda s: (sizes.append(len(s.payload.to_bytes())),
                                                                          got.set()))
        try:
            import time

            time.sleep(0.5)
            block = zenoh.CongestionControl.BLOCK
            worker.put("pi2/v1/run/r/result/w", bytes(RX_MAX_MESSAGE_SIZE + 1), congestion_control=block)
            worker.put("pi2/v1/run/r/result/w", bytes(MAX_MESSAGE_BYTES), congestion_control=block)
            got.wait(20)
            time.sleep(0.3)
        finally:
            sub.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
    assert sizes == [MAX_MESSAGE_BYTES]


def _free_port() -> int:
    from pi2_dist.transport.session import free_port

    return free_port()


def test_secured_router_acl_is_the_codes_acl():
    """The template's access control is acl_config() without workers (make-certs.sh puts the
    issued workers' rules in its place)."""
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router-secure.json5"))
    ref = zenoh.Config.from_json5(json.dumps({"access_control": acl_config()}))
    assert _zget(conf, "access_control") == _zget(ref, "access_control")
    assert _zget(conf, "access_control/default_permission") == "deny"
    tls = _zget(conf, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
    assert _zget(conf, "transport/auth/usrpwd/dictionary_file").endswith("users.txt")
    for role in ("learner", "worker", "status"):
        c = zenoh.Config.from_file(str(DEPLOY / "zenoh" / f"{role}-secure.json5"))
        assert _zget(c, "transport/auth/usrpwd/user") == "@USER@"
        assert _zget(c, "transport/link/tls/connect_certificate").endswith(f"{role}.pem")


def _make_certs(d: Path, *args: str, **env: str) -> None:
    p = subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(d), *args], capture_output=True, text=True,
                       env={**os.environ, "PYTHON": sys.executable, **env})
    assert p.returncode == 0, p.stderr


def _role_dirs(d: Path) -> list[Path]:
    return [d / "router", d / "learner", d / "status", *sorted((d / "workers").iterdir())]


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_install_configs_fills_every_placeholder(tmp_path):
    d = tmp_path / "certs"
    _make_certs(d, "--workers", "w1,w2", "DNS:router-a.lab")
    users = dict(ln.split(":", 1) for ln in (d / "router" / "users.txt").read_text().split())
    for rd in _role_dirs(d):
        role = next(r for r in ("router", "learner", "status", "worker") if (rd / f"{r}.pem").is_file())
        out = tmp_path / "etc" / rd.name
        p = subprocess.run(["bash", str(DEPLOY / "install-configs.sh"), str(rd), str(out)], capture_output=True,
                           text=True)
        assert p.returncode == 0, p.stderr
        path = out / f"{role}.json5"
        assert not re.findall(r"@[A-Z_]+@", path.read_text()), f"placeholder left in {path}"
        assert path.stat().st_mode & 0o077 == 0
        conf = zenoh.Config.from_file(str(path))
        for k, v in _zget(conf, "transport/link/tls").items():
            if k.endswith(("certificate", "private_key")) and v:
                assert Path(v).parent == rd and Path(v).is_file(), (role, k, v)
        user = _zget(conf, "transport/auth/usrpwd/user")
        assert user == (rd / "user").read_text().strip()
        assert _zget(conf, "transport/auth/usrpwd/password") == users[user]
    assert set(users) == {"pi2-router", "pi2-learner", "pi2-status", "pi2-worker-w1", "pi2-worker-w2"}
    router = zenoh.Config.from_file(str(tmp_path / "etc" / "router" / "router.json5"))
    ref = zenoh.Config.from_json5(json.dumps({"access_control": acl_config(("w1", "w2"))}))
    assert _zget(router, "access_control") == _zget(ref, "access_control")
    san = subprocess.run(["openssl", "x509", "-in", str(d / "router" / "router.pem"), "-noout", "-ext",
                          "subjectAltName"], capture_output=True, text=True, check=True).stdout
    assert "DNS:router-a.lab" in san and "IP Address:127.0.0.1" in san
    # the whole make-certs directory is no role directory: a one-line error
    p = subprocess.run(["bash", str(DEPLOY / "install-configs.sh"), str(d), str(tmp_path / "x")], capture_output=True,
                       text=True)
    assert p.returncode == 2 and len(p.stderr.splitlines()) == 1 and "give one role directory" in p.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_gitignore_keeps_secrets_out(tmp_path):
    ignored = (DEPLOY / ".gitignore").read_text().split()
    for pat in ("*.key", "users.txt", "passwords.env", "password"):
        assert pat in ignored
    dockerignore = (DEPLOY / "Dockerfile.dockerignore").read_text()
    for pat in ("**/*.key", "**/users.txt", "**/passwords.env", "**/password", ".venv", ".git"):
        assert pat in dockerignore.split()
    # every secret make-certs.sh writes is ignored by git wherever under deploy/ the directory is
    d = tmp_path / "lab"
    _make_certs(d, "--workers", "w1")
    secret = [f.relative_to(d) for f in d.rglob("*") if f.is_file() and f.stat().st_mode & 0o077 == 0
              and f.name != "install-dir"]
    assert len(secret) >= 10  # keys, passwords, users.txt, acl.json5, configs
    if shutil.which("git") is None or not (DEPLOY.parent / ".git").exists():
        pytest.skip("not a git checkout")
    paths = [f"deploy/lab/{f}" for f in secret]
    p = subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=DEPLOY.parent, capture_output=True, text=True)
    not_ignored = set(paths) - set(p.stdout.split())
    assert not_ignored <= {"deploy/lab/router/acl.json5"}, not_ignored  # the rules name ids, no secret


def test_learner_toml_is_a_valid_run_config():
    from pi2_dist.learner.distributed import LearnerConfig

    with open(DEPLOY / "learner.toml", "rb") as f:
        cfg = LearnerConfig.from_toml(tomllib.load(f))
    assert cfg.task in registry.names() and cfg.updates > 0 and 0 <= cfg.reuse < cfg.rollouts
    assert all(e.startswith("tls/") for e in cfg.connect) and str(cfg.zenoh_config).endswith(".json5")


def test_worker_toml_uses_only_keys_the_worker_reads():
    with open(DEPLOY / "worker.toml", "rb") as f:
        w = tomllib.load(f)["worker"]
    assert set(w) <= {"connect", "id", "threads", "kind", "concurrency", "tasks", "run"}
    assert all(t in registry.names() for t in w["tasks"])


def _accepts(argv: list[str]) -> None:
    """``pi2 CMD ARGS --help``: click rejects unknown options before printing the help (values and
    positional arguments are not checked). In-process (typer's runner) to keep the test fast."""
    from typer.testing import CliRunner

    from pi2_dist.cli import app

    assert argv[0] in ("router", "worker", "learner", "local"), argv
    r = CliRunner().invoke(app, [*argv, "--help"])
    assert r.exit_code == 0, (argv, r.output[-500:])


ENV = {"PI2_ROUTER_ARGS": "--listen tls/0.0.0.0:7447 --connect tls/router-a.lab:7447",
       "PI2_ROUTER": "tls/router-a.lab:7447", "PI2_WORKER_ARGS": "--threads 1", "PI2_RUN_DIR": "/tmp/x"}


def _unit_commands(unit: Path) -> list[list[str]]:
    """The pi2 command lines of a unit's ExecStart, with the example environment substituted."""
    line = next(ln for ln in unit.read_text().splitlines() if ln.startswith("ExecStart="))[len("ExecStart="):]
    line = line.replace("%H", "host").replace("%i", "1").replace("$$", "$")
    line = re.sub(r"\$\{?(\w+)\}?", lambda m: ENV.get(m.group(1), m.group(0)), line)
    argv = shlex.split(line)
    if argv[:2] == ["/bin/sh", "-c"]:
        return [shlex.split(part.split("exec ", 1)[1]) for part in re.split(r";|then|else", argv[2]) if "exec " in part]
    return [argv]


def test_systemd_units_and_their_commands():
    units = sorted((DEPLOY / "systemd").glob("*.service"))
    assert {u.name for u in units} == {"pi2-router.service", "pi2-learner.service", "pi2-worker@.service"}
    for u in units:
        for argv in _unit_commands(u):
            assert argv[0] == "/opt/pi2-dist/.venv/bin/pi2", (u, argv)
            _accepts(argv[1:])
    env = dict(ln.split("=", 1) for ln in (DEPLOY / "systemd" / "pi2.env").read_text().splitlines()
               if ln and not ln.startswith("#"))
    assert set(env) == set(ENV)
    _no_password("pi2.env", *env, *env.values())


def _unit_settings(unit: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for ln in unit.read_text().splitlines():
        k, sep, v = ln.partition("=")
        if sep and not ln.startswith("#"):
            out.setdefault(k, []).append(v)
    return out


def test_systemd_units_see_only_their_roles_files():
    """Of /etc/pi2 each unit sees only its role's directory (a tmpfs over /etc/pi2 with that one
    directory bound in): a worker instance not even the other workers' identities on its machine."""
    own = {"pi2-router.service": ["/etc/pi2/router"],
           "pi2-learner.service": ["/etc/pi2/learner", "/etc/pi2/learner.toml"],
           "pi2-worker@.service": ["/etc/pi2/workers/%i"]}
    for name, paths in own.items():
        unit = DEPLOY / "systemd" / name
        st = _unit_settings(unit)
        assert st["TemporaryFileSystem"] == ["/etc/pi2:ro"], name
        assert [p for v in st["BindReadOnlyPaths"] for p in v.split()] == paths, name
        assert "BindPaths" not in st and "ReadWritePaths" not in st, name
        assert st["User"] == ["pi2"], name
        for key in ("ExecStart", "Environment"):
            _no_password(name, *st.get(key, []))
        for argv in _unit_commands(unit):
            if "--config" in argv and argv[1] != "learner":
                config = argv[argv.index("--config") + 1]
                assert Path(config).parent == Path(paths[0].replace("%i", "1")), (name, config)
    worker = _unit_commands(DEPLOY / "systemd" / "pi2-worker@.service")[0]
    assert worker[worker.index("--id") + 1] == "1"  # the instance name is the worker id of its identity
    with open(DEPLOY / "learner.toml", "rb") as f:
        assert tomllib.load(f)["run"]["zenoh_config"] == "/etc/pi2/learner/learner.json5"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path):
    env_file = tmp_path / "pi2.env"
    env_file.write_text((DEPLOY / "systemd" / "pi2.env").read_text())
    names = []
    for u in (DEPLOY / "systemd").glob("*.service"):
        text = u.read_text().replace("/opt/pi2-dist/.venv/bin/pi2", str(PI2)).replace("/etc/pi2/pi2.env", str(env_file))
        name = u.name.replace("@.", "@1.")
        (tmp_path / name).write_text(text)
        if "@" in u.name:
            (tmp_path / u.name).write_text(text)
        names.append(name)
    p = subprocess.run(["systemd-analyze", "verify", *names], cwd=tmp_path, capture_output=True, text=True,
                       env={**os.environ, "SYSTEMD_LOG_LEVEL": "warning"})
    assert p.returncode == 0, p.stderr
    assert "Unknown" not in p.stderr and "Invalid" not in p.stderr, p.stderr


def test_compose_file():
    doc = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    s = doc["services"]
    assert set(s) == {"router", "worker", "learner"}
    assert s["router"]["build"]["dockerfile"] == "deploy/Dockerfile"
    assert s["worker"]["deploy"]["replicas"] >= 2
    assert len({svc["image"] for svc in s.values()}) == 1
    for name, svc in s.items():
        _accepts(svc["command"])
        _no_password(name, *svc["command"])


def _pi2_argv(cmd: list[str]) -> list[str]:
    return cmd[1:] if cmd[0].endswith("pi2") else cmd


def _no_password(where: str, *texts: str) -> None:
    """Passwords live in mode-600 files only: never on a command line or in an environment."""
    for t in texts:
        assert "password" not in t.lower() and not re.search(r"\b[0-9a-f]{32}\b", t), (where, t)


def test_secured_compose_mounts_only_each_roles_files():
    doc = yaml.safe_load((DEPLOY / "docker-compose.secure.yml").read_text())
    sec = doc["services"]
    workers = {n for n in sec if n.startswith("worker-")}
    assert set(sec) == {"router", "learner"} | workers and len(workers) >= 2
    assert len({svc["image"] for svc in sec.values()}) == 1
    for name, svc in sec.items():
        cmd = svc["command"]
        _accepts(cmd)
        _no_password(name, *cmd, *map(str, svc.get("environment", [])), *svc.get("env_file", []))
        assert all(e.startswith("tls/") for i, e in enumerate(cmd) if cmd[i - 1] in ("--listen", "--connect"))
        config = Path(cmd[cmd.index("--config") + 1])
        if name in workers:
            wid = name[len("worker-"):]
            assert cmd[cmd.index("--id") + 1] == wid  # its identity's id
            src, dst = f"./secrets/workers/{wid}", f"/etc/pi2/workers/{wid}"
            assert config == Path(dst) / "worker.json5"
        else:
            src, dst = f"./secrets/{name}", f"/etc/pi2/{name}"
            assert config == Path(dst) / f"{name}.json5"
        secrets = [v for v in svc["volumes"] if "secrets" in v]
        assert secrets == [f"{src}:{dst}:ro"], (name, svc["volumes"])  # its own directory, read-only
        for v in svc["volumes"]:
            assert not re.search(r"ca\.key|passwords\.env|users\.txt", v) and v.split(":")[0] != "./secrets", (name, v)
    assert sec["router"]["networks"]["default"]["aliases"] == ["pi2-router"]  # the name the router certificate carries


def test_secured_kubernetes_manifests_mount_only_each_roles_secret():
    docs = [d for d in yaml.safe_load_all((DEPLOY / "k8s" / "pi2-secure.yaml").read_text()) if d]
    by = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    assert ("Service", "pi2-router") in by and ("Job", "pi2-learner-viapoint-10") in by
    workers = [d for (kind, name), d in by.items() if kind == "Deployment" and name.startswith("pi2-worker-")]
    assert len(workers) >= 2
    svc = by[("Service", "pi2-router")]
    assert svc["spec"]["selector"] == by[("Deployment", "pi2-router")]["spec"]["template"]["metadata"]["labels"]
    images = set()
    for d in [by[("Deployment", "pi2-router")], *workers, by[("Job", "pi2-learner-viapoint-10")]]:
        spec = d["spec"]["template"]["spec"]
        (c,) = spec["containers"]
        images.add(c["image"])
        argv = c["args"] if c["args"][0] in ("router", "worker") else None
        _no_password(d["metadata"]["name"], *c["args"], *map(str, c.get("env", [])))
        secrets = {v["name"]: v["secret"]["secretName"] for v in spec["volumes"] if "secret" in v}
        mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"] if m["name"] in secrets}
        assert all(m["readOnly"] for m in c["volumeMounts"] if m["name"] in secrets)
        ((vol, secret),) = secrets.items()  # exactly one Secret: its role's
        if d["kind"] == "Job":
            assert (secret, mounts[vol]) == ("pi2-learner", "/etc/pi2/learner")
            script = c["args"][0]
            assert subprocess.run(["sh", "-n", "-c", script]).returncode == 0
            assert "--config /etc/pi2/learner/learner.json5" in script
            for part in re.split(r";|then|else", script):
                if "exec pi2 " in part:
                    _accepts(shlex.split(part.split("exec pi2 ", 1)[1].replace('"$d"', "/tmp/x")))
            continue
        _accepts(argv)
        assert d["spec"]["selector"]["matchLabels"] == d["spec"]["template"]["metadata"]["labels"]
        config = argv[argv.index("--config") + 1]
        if argv[0] == "router":
            assert (secret, mounts[vol]) == ("pi2-router", "/etc/pi2/router")
        else:
            wid = argv[argv.index("--id") + 1]
            assert d["metadata"]["name"] == secret == f"pi2-worker-{wid}"
            assert mounts[vol] == f"/etc/pi2/workers/{wid}" and d["spec"]["replicas"] == 1
            assert d["spec"]["strategy"]["type"] == "Recreate"  # never two pods with one id
        assert Path(config).parent == Path(mounts[vol])
    assert len(images) == 1


def test_kubernetes_manifests():
    docs = [d for d in yaml.safe_load_all((DEPLOY / "k8s" / "pi2.yaml").read_text()) if d]
    by = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    assert ("Service", "pi2-router") in by and ("Job", "pi2-learner-viapoint-10") in by
    router, worker = by[("Deployment", "pi2-router")], by[("Deployment", "pi2-worker")]
    assert worker["spec"]["replicas"] >= 2
    svc = by[("Service", "pi2-router")]
    assert svc["spec"]["selector"] == router["spec"]["template"]["metadata"]["labels"]
    for d in (router, worker):
        assert d["spec"]["selector"]["matchLabels"] == d["spec"]["template"]["metadata"]["labels"]
        (c,) = d["spec"]["template"]["spec"]["containers"]
        _accepts([a.replace("$(POD_NAME)", "pod-1") for a in c["args"]])
        _no_password(d["metadata"]["name"], *c["args"], *map(str, c.get("env", [])))
    (job,) = by[("Job", "pi2-learner-viapoint-10")]["spec"]["template"]["spec"]["containers"]
    script = job["args"][0]
    assert subprocess.run(["sh", "-n", "-c", script]).returncode == 0
    for part in re.split(r";|then|else", script):
        if "exec pi2 " in part:
            _accepts(shlex.split(part.split("exec pi2 ", 1)[1].replace('"$d"', "/tmp/x")))
    images = {c["image"] for d in docs if d["kind"] in ("Deployment", "Job")
              for c in d["spec"]["template"]["spec"]["containers"]}
    assert len(images) == 1


def _readme_install_steps() -> list[str]:
    text = (DEPLOY / "README.md").read_text()
    block = text.split("<!-- install-steps -->", 1)[1].split("<!-- /install-steps -->", 1)[0]
    lines = [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.startswith("```")]
    return [ln.replace("sudo ", "") for ln in lines]


def _dockerfile_steps() -> list[str]:
    """RUN/COPY steps as shell commands (COPY of the tree = git clone; WORKDIR = cd)."""
    steps, workdir = [], None
    for ln in (DEPLOY / "Dockerfile").read_text().splitlines():
        if ln.startswith("RUN "):
            cmd = ln[4:].replace(" && rm -rf /var/lib/apt/lists/*", "")  # image hygiene only
            steps.append(f"cd {workdir} && {cmd}" if workdir and cmd.startswith("make") else cmd)
        elif ln.startswith("COPY . "):
            steps.append(f"git clone REPO {ln.split()[2]}")
        elif ln.startswith("WORKDIR "):
            workdir = ln.split()[1]
    return steps


def test_dockerfile_steps_are_the_readme_steps():
    readme = [re.sub(r"git clone \S+", "git clone REPO", s) for s in _readme_install_steps()]
    assert _dockerfile_steps() == readme


@pytest.mark.skipif(shutil.which("bash") is None, reason="bash")
def test_shell_scripts_parse():
    for sh in ("make-certs.sh", "install-configs.sh", "test-multihost.sh"):
        p = DEPLOY / sh
        assert os.access(p, os.X_OK), f"{sh} is not executable"
        assert subprocess.run(["bash", "-n", str(p)]).returncode == 0, sh


def test_every_pi2_command_in_the_deploy_readme_is_accepted():
    text = (DEPLOY / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    cmds = [ln.split("#", 1)[0].strip() for b in blocks for ln in b.splitlines()]
    cmds += re.findall(r"By hand: `([^`]+)`", text)
    found = 0
    for c in cmds:
        m = re.match(r"^(?:sudo )?(?:\S*/)?pi2 (router|worker|learner|local)\b(.*?)(?:&)?$", c)
        if m:
            argv = [m.group(1), *shlex.split(m.group(2).replace("$(hostname)", "host").replace("…", "x"))]
            _accepts(argv)
            found += 1
    assert found >= 6


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_the_readmes_make_certs_commands_work_in_order(tmp_path):
    """Issue, add, revoke as deploy/README.md tells it (its directories replaced by temporary ones)."""
    text = (DEPLOY / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    cmds = [ln.split("#", 1)[0].strip() for b in blocks for ln in b.splitlines()]
    cmds += [c for c in re.findall(r"`([^`]*make-certs\.sh [^`]*)`", text) if c.startswith("deploy/make-certs.sh ")
             and "--help" not in c]
    cmds = [c for c in cmds if c.startswith("deploy/make-certs.sh ")]
    assert any("--revoke" in c for c in cmds) and sum("--workers" in c for c in cmds) >= 3
    dirs = {"~/pi2-lab": tmp_path / "lab", "deploy/secrets": tmp_path / "secrets", "DIR": tmp_path / "dir"}
    for c in cmds:
        argv = shlex.split(c)[1:]
        argv[0] = str(dirs[argv[0]])
        _make_certs(Path(argv[0]), *argv[1:])
    lab = tmp_path / "lab"
    issued = {p.name for p in (lab / "workers").iterdir()}
    assert "pc3-1" in issued and "pc2-2" not in issued  # added, revoked
    assert "pi2-worker-pc2-2" not in (lab / "router" / "users.txt").read_text()
