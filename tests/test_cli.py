"""The pi2 command line: help, tasks, and one-line errors for usage mistakes (no traceback)."""

import subprocess
import sys
from pathlib import Path

import pytest

PI2 = str(Path(sys.executable).with_name("pi2"))


def run(*args, timeout=60):
    return subprocess.run([PI2, *args], capture_output=True, text=True, timeout=timeout)


def test_help_and_tasks():
    p = run("--help")
    assert p.returncode == 0 and "local" in p.stdout and "tasks" in p.stdout
    p = run("tasks")
    assert p.returncode == 0
    names = [line.split()[0] for line in p.stdout.splitlines()]
    for d in (2, 10, 50):
        assert f"viapoint-kin-{d}" in names and f"viapoint-{d}" in names


@pytest.mark.parametrize("args,needle", [
    (["run", "--task", "viapoint-kin-2", "--updates", "x"], "Invalid value for '--updates'"),
    (["run", "--task", "viapoint-kin-2", "--bogus"], "No such option: --bogus"),
    (["nocmd"], "No such command 'nocmd'"),
    (["run"], "Missing option '--task'"),
    (["run", "--task", "nope"], "unknown task 'nope'; known tasks:"),
    (["run", "--task", "viapoint-kin-2", "--rollouts", "-3"], "rollouts >= 1"),
])
def test_usage_errors_are_one_line(args, needle):
    p = run(*args)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("pi2: error: ") and needle in lines[0]
    assert "Traceback" not in p.stderr


def test_run_writes_a_run_directory(tmp_path):
    p = run("run", "--task", "viapoint-kin-2", "--updates", "3", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    for f in ("curve.csv", "theta.npy", "config.toml"):
        assert (tmp_path / f).is_file()
    assert (tmp_path / "curve.csv").read_text().startswith("update,rollouts,cost")
