"""``pi2 check-task``: every registered task passes it; a task broken in one way fails the check of
that way, on its own line, and no other (checks that need the failed one are skipped); the output is
one line per check and the exit status says whether all passed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pi2_dist.core import registry
from pi2_dist.experiments.check_task import FAIL, NEEDS, ORDER, PASS, SKIP
from support.install import env_with, pi2

TESTS = Path(__file__).resolve().parent
NAMES = [e.name for e in registry.entries() if "test" not in e.tags]  # the installed tasks
#: the one check each task of tests/support/broken_tasks.py fails (not imported here: its tasks would
#: join this process's registry, which other test modules iterate)
FAILS = {"broken-random": "determinism", "broken-batch": "batch", "broken-threads": "threads",
         "broken-nan": "noisy", "broken-metric": "shapes"}
#: registered tasks known to fail a check, with the reason (none: every built-in task passes)
KNOWN: dict[str, str] = {}


@pytest.fixture(scope="module")
def registered_reports():
    """``pi2 check-task`` of every registered task, in one process (``--json``)."""
    p = pi2(["check-task", *NAMES, "--rollouts", "4", "--json"], env_with(), timeout=600)
    assert p.returncode in (0, 1), p.stderr
    reports = json.loads(p.stdout)
    assert [r["task"] for r in reports] == NAMES
    return {r["task"]: r for r in reports}, p.returncode


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(reason=KNOWN[n], strict=True))
                                  if n in KNOWN else n for n in NAMES])
def test_every_registered_task_passes(registered_reports, name):
    reports, _ = registered_reports
    checks = reports[name]["checks"]
    assert [c["name"] for c in checks] == list(ORDER)
    failed = [f"{c['name']}: {c['detail']}" for c in checks if c["status"] != PASS]
    assert not failed and reports[name]["ok"], failed


def test_the_exit_status_is_1_when_a_task_fails(registered_reports):
    reports, rc = registered_reports
    assert rc == (0 if all(r["ok"] for r in reports.values()) else 1)


def _needs(name: str) -> set[str]:
    """The checks ``name`` depends on, directly or through others."""
    out, todo = set(), list(NEEDS.get(name, ()))
    while todo:
        n = todo.pop()
        if n not in out:
            out.add(n)
            todo.extend(NEEDS.get(n, ()))
    return out


def test_each_broken_task_fails_its_check_and_only_that_one():
    names = sorted(FAILS)
    p = pi2(["check-task", *names, "--json"], env_with(TESTS, plugins="support.broken_tasks"))
    assert p.returncode == 1, p.stderr
    reports = {r["task"]: r for r in json.loads(p.stdout)}
    for name in names:
        status = {c["name"]: c["status"] for c in reports[name]["checks"]}
        broken = FAILS[name]
        assert status[broken] == FAIL, (name, reports[name])
        for check, st in status.items():
            if check == broken:
                continue
            want = SKIP if broken in _needs(check) else PASS
            assert st == want, (name, check, reports[name])
        assert not reports[name]["ok"]


def test_one_line_per_check_and_exit_0_when_all_pass():
    p = pi2(["check-task", "viapoint-kin-2", "--rollouts", "4"], env_with())
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert [ln.split()[:2] for ln in lines] == [[PASS, n] for n in ORDER]
    assert "ms per rollout" in lines[ORDER.index("time")] and "pi2 local" in lines[ORDER.index("estimate")]


def test_a_failing_check_says_what_differs():
    p = pi2(["check-task", "broken-batch"], env_with(TESTS, plugins="support.broken_tasks"))
    assert p.returncode == 1
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith(FAIL))
    assert line.split()[1] == "batch" and "alone differs" in line, line


@pytest.mark.parametrize("args, says", [
    (["no-such-task"], "unknown task 'no-such-task'; known tasks:"),
    (["viapoint-kin-2", "--rollouts", "1"], "--rollouts must be >= 2"),
    (["viapoint-kin-2", "--threads", "1"], "--threads must be >= 2"),
    (["viapoint-kin-2", "--noise", "pink"], "unknown noise mode 'pink'"),
])
def test_bad_input_is_one_line(args, says):
    p = pi2(["check-task", *args], env_with())
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("pi2: error: ") and says in lines[0], p.stderr
    assert p.stdout == ""
