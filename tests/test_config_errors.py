"""Invalid configuration: unknown task, negative K, unreadable files, bad endpoints, bad TOML
values, bad run directories — for `pi2 router`, `pi2 worker`, `pi2 learner` and `pi2 local`: exactly
one `pi2: error:` line, a non-zero exit, and nothing started or written before it (no run directory,
no router, no session). Most cases run in-process (CliRunner); a few run as real processes.
(test_service.py has 11 more such cases.)"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from support.fleet import env, free_port, listening, wait_for

KIN = "viapoint-kin-2"
RUN = ["--task", KIN, "--updates", "1", "--rollouts", "4", "--seed", "0"]
GOOD_TOML = f'[run]\ntask = "{KIN}"\nupdates = 2\nrollouts = 4\nseed = 0\nout = "o"\n'


def _toml(tmp: Path, name: str, body: str) -> str:
    (tmp / name).write_text(body)
    return name


def _without(key: str, line: str) -> str:
    return "".join(ln + "\n" for ln in GOOD_TOML.splitlines() if not ln.startswith(f"{key} ")) + line + "\n"


def _resumable(tmp: Path, name: str = "good") -> Path:
    """A run directory a learner could continue (config.toml + checkpoint.npz), made without a network."""
    from pi2_dist.learner.distributed import LearnerConfig, prepare

    cfg = LearnerConfig(task=KIN, updates=2, rollouts=4, seed=0, out=tmp / name, reuse=3)
    prepare(cfg)._save()
    return cfg.out


def _cases(tmp: Path) -> list[tuple[list[str], str]]:
    (tmp / "afile").write_text("x")
    (tmp / "adir").mkdir()
    bad_json5 = _toml(tmp, "bad.json5", '{ mode: "client", connect: ')
    bad_toml = _toml(tmp, "bad.toml", "not [valid toml")
    good = _resumable(tmp)
    bad_ck = _resumable(tmp, "badck")
    (bad_ck / "checkpoint.npz").write_bytes(b"garbage")
    gone = _resumable(tmp, "gone")
    (gone / "config.toml").write_text((gone / "config.toml").read_text().replace(f'"{KIN}"', '"no-such-task"'))
    other_k = _resumable(tmp, "otherk")
    (other_k / "config.toml").write_text((other_k / "config.toml").read_text().replace("rollouts = 4", "rollouts = 6"))
    t = {k: _toml(tmp, f"{k}.toml", v) for k, v in {
        "neg_k": _without("rollouts", "rollouts = -3"), "str_k": _without("rollouts", 'rollouts = "ten"'),
        "bool_seed": _without("seed", "seed = true"), "float_u": _without("updates", "updates = 2.5"),
        "deadline": GOOD_TOML + 'deadline = "soon"\n', "connect_int": GOOD_TOML + "connect = 5\n",
        "connect_bad": GOOD_TOML + 'connect = "bogus"\n', "unknown_key": GOOD_TOML + "colour = 1\n",
        "task": _without("task", 'task = "no-such-task"'), "zconf": GOOD_TOML + 'zenoh_config = "missing.json5"\n',
        "zconf_bad": GOOD_TOML + f'zenoh_config = "{bad_json5}"\n', "out_file": _without("out", 'out = "afile"'),
        "worker": '[worker]\nthreads = "two"\n', "worker_task": '[worker]\ntasks = ["no-such-task"]\n',
        "router": '[router]\nconnect = ["bogus"]\n',
    }.items()}
    cases = [
        # router
        (["router", "--listen", "tcp/127.0.0.1:99999"], "bad endpoint"),
        (["router", "--connect", "udp/nohost"], "bad endpoint"),
        (["router", "--config", "missing.json5"], "cannot read config file"),
        (["router", "--config", bad_json5], "cannot read Zenoh config"),
        (["router", "--config", "afile"], "must be .toml"),
        (["router", "--config", t["router"]], "bad endpoint"),
        # worker
        (["worker", "--connect", "bogus"], "bad endpoint"),
        (["worker", "--config", bad_toml], "cannot read config file"),
        (["worker", "--config", bad_json5], "cannot read Zenoh config"),
        (["worker", "--config", "adir"], "cannot read config file"),
        (["worker", "--config", t["worker"]], "--threads"),
        (["worker", "--config", t["worker_task"]], "unknown task"),
        (["worker", "--kind", "tank"], "--kind"),
        (["worker", "--concurrency", "0"], "--concurrency"),
        (["worker", "--threads", "-2"], "--threads"),
        (["worker", "--id", "a/b"], "worker id"),
        (["worker", "--run", "a b"], "run id"),
    ]
    for cmd in ("learner", "local"):
        w = ["--workers", "1"] if cmd == "local" else []
        cases += [
            ([cmd, *w, "--task", "no-such-task", *RUN[2:], "--out", "X"], "unknown task"),
            ([cmd, *w, *RUN[:4], "--rollouts", "-3", *RUN[6:], "--out", "X"], "--rollouts"),
            ([cmd, *w, *RUN[:2], "--updates", "-1", *RUN[4:], "--out", "X"], "--updates"),
            ([cmd, *w, *RUN[:6], "--seed", "-1", "--out", "X"], "--seed"),
            ([cmd, *w, *RUN, "--out", "X", "--reuse", "4"], "--reuse"),
            ([cmd, *w, *RUN, "--out", "X", "--noise", "loud"], "noise mode"),
            ([cmd, *w, *RUN, "--out", "X", "--annealing", "sudden"], "annealing"),
            ([cmd, *w, *RUN, "--out", "X", "--algo", "nope"], "unknown algorithm"),
            ([cmd, *w, *RUN, "--out", "X", "--deadline", "0"], "--deadline"),
            ([cmd, *w, *RUN, "--out", "afile"], "not a directory"),
            ([cmd, *w, *RUN, "--out", "afile/sub"], "cannot create a directory"),
            ([cmd, *w, "--config", "missing.toml"], "cannot read config file"),
            ([cmd, *w, "--config", bad_toml], "cannot read config file"),
            ([cmd, *w, "--config", t["neg_k"]], "--rollouts"),
            ([cmd, *w, "--config", t["str_k"]], "--rollouts must be an integer"),
            ([cmd, *w, "--config", t["bool_seed"]], "--seed must be an integer"),
            ([cmd, *w, "--config", t["float_u"]], "--updates must be an integer"),
            ([cmd, *w, "--config", t["deadline"]], "--deadline"),
            ([cmd, *w, "--config", t["connect_int"]], "connect must be"),
            ([cmd, *w, "--config", t["connect_bad"]], "bad endpoint"),
            ([cmd, *w, "--config", t["unknown_key"]], "unknown run settings: colour"),
            ([cmd, *w, "--config", t["task"]], "unknown task"),
            ([cmd, *w, "--config", t["zconf"]], "cannot read config file missing.json5"),
            ([cmd, *w, "--config", t["zconf_bad"]], "cannot read Zenoh config"),
            ([cmd, *w, "--config", t["out_file"]], "not a directory"),
            ([cmd, *w, "--resume", "adir"], "no checkpoint.npz"),
            ([cmd, *w, "--resume", str(bad_ck)], "cannot continue from checkpoint.npz"),
            ([cmd, *w, "--resume", str(gone)], "unknown task 'no-such-task'"),
            ([cmd, *w, "--resume", str(other_k)], "checkpoint is for"),
            ([cmd, *w, "--resume", str(good), "--rollouts", "9"], "differs"),
            ([cmd, *w, "--resume", str(good), "--deadline", "-1"], "--deadline"),
        ]
    cases += [(["learner", "--resume", str(good), "--connect", "tcp/x"], "bad endpoint"),
              (["local", "--workers", "0", *RUN, "--out", "X"], "--workers"),
              (["local", "--threads", "0", *RUN, "--out", "X"], "--threads")]
    return cases


def test_every_bad_configuration_is_one_line_exit_2_and_nothing_starts(tmp_path, monkeypatch):
    from pi2_dist.cli import app

    monkeypatch.chdir(tmp_path)
    cases = _cases(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    bad = []
    for args, needle in cases:
        r = CliRunner().invoke(app, args)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        if not (r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("pi2: error:") and needle in lines[0]):
            bad.append((args, r.exit_code, r.stderr[-500:], repr(r.exception)))
    assert not bad, "\n".join(map(str, bad))
    # nothing was created or changed by any of them: no run directory, no logs, no config written
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert len(cases) >= 80


def _run(args, cwd, timeout=30):
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "pi2_dist.cli", *args], capture_output=True, text=True,
                       timeout=timeout, cwd=cwd, env=env())
    return p, time.monotonic() - t0


def test_real_processes_fail_fast_with_one_line(tmp_path):
    """As real processes: no traceback, exit 2, quickly (no connection retries), nothing created."""
    _resumable(tmp_path, "good")
    (tmp_path / "good" / "checkpoint.npz").write_bytes(b"garbage")
    for args in (["learner", "--connect", "tcp/127.0.0.1", *RUN, "--out", "X"],
                 ["local", "--workers", "2", *RUN[:4], "--rollouts", "-3", *RUN[6:], "--out", "X"],
                 ["local", "--resume", "good", "--workers", "1"],
                 ["worker", "--connect", "tcp/127.0.0.1:7447", "--tasks", "no-such-task"]):
        p, took = _run(args, tmp_path)
        assert p.returncode == 2 and "Traceback" not in p.stderr, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("pi2: error:"), (args, p.stderr)
        assert took < 20, (args, took)
    assert not (tmp_path / "X").exists() and not (tmp_path / "good" / "logs").exists()


def test_a_router_on_a_port_in_use_says_so(tmp_path):
    port = free_port()
    first = subprocess.Popen([sys.executable, "-m", "pi2_dist.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env())
    try:
        wait_for(lambda: listening(port), 20, "the first router")
        p, _ = _run(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        lines = [ln for ln in p.stderr.splitlines() if ln.startswith("pi2: error:")]
        assert len(lines) == 1 and "cannot start" in lines[0], p.stderr
    finally:
        first.kill()
        first.wait(10)


@pytest.mark.parametrize("value", ["not a module", "no_such_plugin_module"])
def test_a_bad_plugin_is_one_line(tmp_path, value):
    p = subprocess.run([sys.executable, "-m", "pi2_dist.cli", "tasks"], capture_output=True, text=True, timeout=60,
                       env={**env(), "PI2_PLUGINS": value}, cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "PI2_PLUGINS" in p.stderr
