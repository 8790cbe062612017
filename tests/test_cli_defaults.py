"""One set of run defaults for ``pi2 run``, ``pi2 local``, ``pi2 learner`` and ``pi2 compare``, a run
directory named after task and seed without ``--out``, errors in the order a user fixes them, and
help text without typer's ``<int>``-style type tags."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pi2_dist.cli import app
from pi2_dist.cli.common import RUN_DEFAULTS

PI2 = str(Path(sys.executable).with_name("pi2"))
COMMANDS = ("run", "local", "learner", "compare")
#: run setting → its flag in each command (compare's seed is its first seed)
SETTINGS = {"updates": "--updates", "rollouts": "--rollouts", "reuse": "--reuse", "seed": "--seed",
            "noise": "--noise", "annealing": "--annealing"}


def _click_commands() -> dict:
    group = typer.main.get_command(app)
    ctx = group.make_context("pi2", ["--help"], resilient_parsing=True)
    return {name: group.get_command(ctx, name) for name in group.list_commands(ctx)}


def _defaults(cmd) -> dict:
    by_flag = {opt: p.default for p in cmd.params for opt in getattr(p, "opts", ())}
    return {k: by_flag.get(flag, by_flag.get("--first-seed") if k == "seed" else None) for k, flag in SETTINGS.items()}


def test_the_four_commands_default_alike_and_to_the_shared_defaults():
    cmds = _click_commands()
    got = {name: _defaults(cmds[name]) for name in COMMANDS}
    assert all(v is not None for v in got["run"].values()), got["run"]
    for name in COMMANDS:
        assert got[name] == got["run"], (name, got[name], got["run"])
    # what they all read is the one table of defaults (the paper's K = 10, reuse 5, 100 updates)
    assert got["run"] == {k: getattr(RUN_DEFAULTS, k) for k in SETTINGS}
    algo = {name: next(p.default for p in cmds[name].params if "--algo" in getattr(p, "opts", ()))
            for name in ("run", "local", "learner")}
    assert set(algo.values()) == {RUN_DEFAULTS.algo}


def test_local_runs_without_rollouts_or_seed_into_the_run_directory_of_task_and_seed(tmp_path):
    p = subprocess.run([PI2, "local", "--task", "viapoint-kin-2", "--workers", "2", "--updates", "2", "--no-progress"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    out = tmp_path / "runs" / f"viapoint-kin-2-seed{RUN_DEFAULTS.seed}"
    assert f"run directory {out.relative_to(tmp_path)}" in p.stdout.strip().splitlines()[-1]
    run = tomllib.loads((out / "config.toml").read_text())["run"]
    assert (run["updates"], run["rollouts"], run["seed"], run["reuse"]) == (2, RUN_DEFAULTS.rollouts,
                                                                            RUN_DEFAULTS.seed, RUN_DEFAULTS.reuse)
    assert len((out / "curve.csv").read_text().splitlines()) == 1 + 3  # header, updates 0..2
    assert (out / "theta.npy").is_file()


def test_run_without_out_writes_the_same_directory_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["run", "--task", "viapoint-kin-2", "--updates", "1", "--seed", "3"])
    assert r.exit_code == 0, r.output
    out = Path("runs") / "viapoint-kin-2-seed3"
    assert (out / "theta.npy").is_file() and f"run directory {out}" in r.stdout
    assert tomllib.loads((out / "config.toml").read_text())["run"]["reuse"] == RUN_DEFAULTS.reuse


def test_a_small_k_without_reuse_reuses_k_minus_1_in_every_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["run", "--task", "viapoint-kin-2", "-U", "1", "-K", "3", "--out", "a"])
    assert r.exit_code == 0, r.output
    assert tomllib.loads(Path("a/config.toml").read_text())["run"]["reuse"] == 2
    r = CliRunner().invoke(app, ["run", "--task", "viapoint-kin-2", "-U", "1", "-K", "3", "--reuse", "5", "--out", "b"])
    assert r.exit_code == 2 and "reuse" in r.stderr and not Path("b").exists()  # a given --reuse is kept


@pytest.mark.parametrize("cmd", COMMANDS)
def test_an_unknown_task_is_named_before_any_bad_value(cmd, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    extra = ["--workers", "1"] if cmd == "local" else []
    r = CliRunner().invoke(app, [cmd, *extra, "--task", "nope", "--rollouts", "-3", "--updates", "-1"])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("pi2: error: unknown task 'nope'; known tasks:"), lines
    assert not any(tmp_path.iterdir())


def test_learner_with_an_unknown_task_only_names_the_task():
    p = subprocess.run([PI2, "learner", "--task", "nope"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.startswith("pi2: error: unknown task 'nope'"), p.stderr
    assert "--rollouts" not in p.stderr and "--seed" not in p.stderr


def test_resume_takes_its_settings_from_the_run_directory(tmp_path, monkeypatch):
    from pi2_dist.learner.distributed import LearnerConfig, prepare

    monkeypatch.chdir(tmp_path)
    prepare(LearnerConfig(task="viapoint-kin-2", updates=2, rollouts=4, seed=7, out=tmp_path / "r", reuse=3))._save()
    from pi2_dist.cli.service import _resume_config

    cfg = _resume_config(tmp_path / "r", {}, None)  # no flag given: nothing is compared with the defaults
    assert (cfg.updates, cfg.rollouts, cfg.seed, cfg.reuse) == (2, 4, 7, 3)
    r = CliRunner().invoke(app, ["learner", "--resume", "r", "--seed", "0"])
    assert r.exit_code == 2 and "--seed 0 differs from its 7" in r.stderr


# --- help ---------------------------------------------------------------------------------------
TAG = re.compile(r"<(bool|str|int|float|path|list\[\w+\])>")


def test_no_command_help_shows_a_type_tag():
    cmds = _click_commands()
    assert {"run", "local", "learner", "worker", "router", "render"} <= set(cmds)
    seen = {}
    for name in ["", *cmds]:
        r = CliRunner().invoke(app, [name, "--help"] if name else ["--help"], terminal_width=100)
        assert r.exit_code == 0, (name, r.output)
        seen[name] = r.stdout
        assert not TAG.search(r.stdout), (name, TAG.findall(r.stdout))
    # the options still say which take a value: a hint after --updates, none after a flag
    assert re.search(r"--updates\s+-U\s+N\s", seen["local"]), seen["local"]
    assert re.search(r"--no-progress\s+log lines", seen["local"]), seen["local"]
    assert re.search(r"--help\s+Show this message", seen[""]), seen[""]
