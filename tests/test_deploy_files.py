"""deploy/: what can be checked without Docker, Kubernetes, systemd services or zenohd.

Zenoh configs parse with Zenoh's own parser and the secured router's ACL is the code's; TOML files
load as the commands read them; YAML files hold the objects the README promises; every command
line shipped (units, compose, manifests) is accepted by ``pi2 … --help``; the Dockerfile's steps
are the README's install steps.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import zenoh

from pi2_dist.core import registry
from pi2_dist.service.secure import acl_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
PI2 = Path(sys.executable).with_name("pi2")
ZENOH_FILES = sorted((DEPLOY / "zenoh").glob("*.json5"))
yaml = pytest.importorskip("yaml", reason="pyyaml (the [test] extra) parses the compose file and manifests")


def _zget(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_zenoh_configs_parse_with_zenohs_parser():
    assert {p.name for p in ZENOH_FILES} == {f"{r}{s}.json5" for r in ("router", "learner", "worker")
                                            for s in ("", "-secure")}
    for p in ZENOH_FILES:
        conf = zenoh.Config.from_file(str(p))
        mode = _zget(conf, "mode")
        assert mode == ("router" if p.name.startswith("router") else "client"), p
        assert _zget(conf, "scouting/multicast/enabled") is False, p
        eps = _zget(conf, "listen/endpoints" if mode == "router" else "connect/endpoints")
        assert eps and all(e.startswith("tls/" if "secure" in p.name else "tcp/") for e in eps), p


def test_secured_router_acl_is_the_codes_acl():
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router-secure.json5"))
    ref = zenoh.Config.from_json5(json.dumps({"access_control": acl_config()}))
    assert _zget(conf, "access_control") == _zget(ref, "access_control")
    assert _zget(conf, "access_control/default_permission") == "deny"
    tls = _zget(conf, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
    assert _zget(conf, "transport/auth/usrpwd/dictionary_file").endswith("users.txt")
    for role in ("learner", "worker"):
        c = zenoh.Config.from_file(str(DEPLOY / "zenoh" / f"{role}-secure.json5"))
        assert _zget(c, "transport/auth/usrpwd/user") == f"pi2-{role}"
        assert _zget(c, "transport/link/tls/connect_certificate").endswith(f"{role}.pem")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_install_configs_fills_every_placeholder(tmp_path):
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(tmp_path / "certs"), "DNS:router-a.lab"],
                   check=True, capture_output=True)
    subprocess.run(["bash", str(DEPLOY / "install-configs.sh"), str(tmp_path / "certs"), str(tmp_path / "etc")],
                   check=True, capture_output=True)
    for role in ("router", "learner", "worker"):
        p = tmp_path / "etc" / f"{role}.json5"
        text = p.read_text()
        assert "@" not in text, f"placeholder left in {p}"
        assert p.stat().st_mode & 0o077 == 0
        conf = zenoh.Config.from_file(str(p))
        for k, v in _zget(conf, "transport/link/tls").items():
            if k.endswith(("certificate", "private_key")) and v:
                assert Path(v).is_file(), (role, k, v)
    pw = dict(ln.split(":", 1) for ln in (tmp_path / "certs" / "users.txt").read_text().split())
    worker = zenoh.Config.from_file(str(tmp_path / "etc" / "worker.json5"))
    assert _zget(worker, "transport/auth/usrpwd/password") == pw["pi2-worker"]
    san = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "certs" / "router.pem"), "-noout", "-ext",
                          "subjectAltName"], capture_output=True, text=True, check=True).stdout
    assert "DNS:router-a.lab" in san and "IP Address:127.0.0.1" in san


def test_gitignore_keeps_secrets_out():
    ignored = (DEPLOY / ".gitignore").read_text().split()
    for pat in ("*.key", "users.txt", "passwords.env"):
        assert pat in ignored
    dockerignore = (DEPLOY / "Dockerfile.dockerignore").read_text()
    for pat in ("**/*.key", "**/users.txt", "**/passwords.env", ".venv", ".git"):
        assert pat in dockerignore.split()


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
    for svc in s.values():
        _accepts(svc["command"])


def test_secured_compose_override(tmp_path):
    base = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())["services"]
    sec = yaml.safe_load((DEPLOY / "docker-compose.secure.yml").read_text())["services"]
    assert set(sec) == set(base)
    for name, svc in sec.items():
        cmd = svc["command"]
        _accepts(cmd)
        assert cmd[cmd.index("--config") + 1] == f"/etc/pi2/{name}.json5"
        assert all(e.startswith("tls/") for i, e in enumerate(cmd) if cmd[i - 1] in ("--listen", "--connect"))
        assert "./secrets:/etc/pi2:ro" in svc["volumes"]
    if shutil.which("openssl"):
        subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(tmp_path / "certs")], check=True, capture_output=True)
        subprocess.run(["bash", str(DEPLOY / "install-configs.sh"), str(tmp_path / "certs"), str(tmp_path / "etc")],
                       check=True, capture_output=True, env={**os.environ, "PI2_CERTS_PATH": "/etc/pi2/certs"})
        conf = zenoh.Config.from_file(str(tmp_path / "etc" / "worker.json5"))
        assert _zget(conf, "transport/link/tls/root_ca_certificate") == "/etc/pi2/certs/ca.pem"
        san = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "certs" / "router.pem"), "-noout", "-ext",
                              "subjectAltName"], capture_output=True, text=True, check=True).stdout
        assert "DNS:pi2-router" in san  # the alias the compose clients dial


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
