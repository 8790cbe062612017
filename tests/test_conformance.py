"""``pi2 conformance`` against real workers on a real router: it passes ``pi2 worker``, ``pi2 worker --robot sim``
and the two workers of docs/examples/, and fails a deliberately broken worker (tests/support/broken_worker.py)
on exactly the rows it breaks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from support.fleet import PI2, Fleet, env

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ALL_ROWS = {"token", "first wave in the job", "assign message", "assign before its job", "job query (mid-update join)",
            "unknown fields ignored", "unknown task declined", "other epoch ignored", "new epoch served",
            "malformed ignored", "deadlines", "results equal reference", "duplicate id refused",
            "token withdrawn on SIGTERM"}


@pytest.fixture
def router(tmp_path):
    f = Fleet(tmp_path / "procs")
    yield f.router()
    f.close()


def conformance(ep: str, worker: str, start: str, *extra: str, reference: bool = False,
                timeout: float = 4.0) -> tuple[int, dict]:
    """``timeout``: each ticket's deadline; a worker that answers ends the wait at once, so a longer one
    costs time only where a row waits a deadline out."""
    e = {**env(), **({"PI2_DMP_REFERENCE": "1"} if reference else {})}
    p = subprocess.run([*PI2, "conformance", "--connect", ep, "--worker", worker, "--start", start, "--json",
                        "--timeout", str(timeout), *extra], capture_output=True, text=True, timeout=300, env=e)
    assert p.stdout, p.stderr[-3000:]
    return p.returncode, json.loads(p.stdout)


def statuses(rep: dict) -> dict[str, str]:
    return {r["name"]: r["status"] for r in rep["rows"]}


def example(name: str) -> str:
    return f"{PY} {ROOT / 'docs' / 'examples' / name} --connect {{connect}} --id {{id}}"


@pytest.mark.parametrize("who,start,extra,reference,skipped", [
    ("pi2-worker", f"{PY} -m pi2_dist.cli worker --connect {{connect}} --id {{id}}", (), False, set()),
    ("example", example("worker.py"), (), True, set()),
    ("example-robot", example("robot_worker.py"), (), True, {"first wave in the job"}),
])
def test_conformance_passes_the_reference_and_the_example_workers(router, who, start, extra, reference, skipped):
    rc, rep = conformance(router, who, start, *extra, reference=reference)
    st = statuses(rep)
    assert set(st) == ALL_ROWS, st
    assert {k for k, v in st.items() if v == "skip"} == skipped, rep
    assert rc == 0 and rep["ok"] and all(v in ("pass", "skip") for v in st.values()), \
        [r for r in rep["rows"] if r["status"] not in ("pass", "skip")]


def test_conformance_passes_the_simulated_robot(router):  # ~20 s: each rollout is a 0.5 s movement, in real time
    rc, rep = conformance(router, "robot-sim", f"{PY} -m pi2_dist.cli worker --connect {{connect}} --id {{id}} --robot sim",
                          "--task", "viapoint-2")
    st = statuses(rep)
    # a robot's rollouts are not a function of the seed (sensor noise): compared, not held against it
    assert st["results equal reference"] == "skip" and "kind=robot" in str(rep), rep
    assert rc == 0 and rep["ok"] and {k for k, v in st.items() if v != "pass"} == {"results equal reference"}, rep


@pytest.mark.parametrize("mode,broken", [
    ("unknown-task", {"unknown task declined"}),
    pytest.param("before-job", {"assign before its job", "job query (mid-update join)"},
                 marks=pytest.mark.slow),  # ~20 s: two tickets wait out their deadlines
    ("cost", {"results equal reference"}),
    pytest.param("sigterm", {"token withdrawn on SIGTERM"}, marks=pytest.mark.slow),  # ~17 s: the row waits 15 s
])
def test_a_broken_worker_fails_exactly_the_rows_it_breaks(router, mode, broken):
    start = f"{PY} {ROOT / 'tests' / 'support' / 'broken_worker.py'} --break {mode} --connect {{connect}} --id {{id}}"
    rc, rep = conformance(router, f"broken-{mode}", start, reference=True)
    st = statuses(rep)
    assert rc == 1 and not rep["ok"], rep
    assert {k for k, v in st.items() if v == "fail"} == broken, rep
    assert {k for k, v in st.items() if v == "pass"} == ALL_ROWS - broken, rep


def test_conformance_without_a_process_to_signal_says_how_to_check_by_hand(router, tmp_path):
    f = Fleet(tmp_path / "w")
    try:
        f.worker("w-hand", router)
        f.workers_up("w-hand")
        p = subprocess.run([*PI2, "conformance", "--connect", router, "--worker", "w-hand", "--timeout", "4"],
                           capture_output=True, text=True, timeout=120, env=env())
        assert p.returncode == 0, p.stdout + p.stderr
        lines = {ln.split("  ")[0]: ln for ln in p.stdout.splitlines()}
        assert "skip" in lines["duplicate id refused"] and "by hand" in lines["duplicate id refused"]
        assert "skip" in lines["token withdrawn on SIGTERM"] and "SIGTERM" in lines["token withdrawn on SIGTERM"]
        assert f.procs["w-hand"].poll() is None  # the kit did not stop a worker it did not start
        # with its pid, the kit stops it and sees the token go
        p = subprocess.run([*PI2, "conformance", "--connect", router, "--worker", "w-hand", "--timeout", "4", "--json",
                            "--pid", str(f.procs["w-hand"].pid)], capture_output=True, text=True, timeout=120, env=env())
        st = statuses(json.loads(p.stdout))
        assert p.returncode == 0 and st["token withdrawn on SIGTERM"] == "pass", p.stdout + p.stderr
        assert st["duplicate id refused"] == "skip" and f.procs["w-hand"].wait(20) == 0
    finally:
        f.close()


@pytest.mark.parametrize("args,msg", [
    (["--worker", "bad/id"], "worker id"),
    (["--worker", "w", "--task", "no-such-task"], "no-such-task"),
    (["--worker", "w", "--connect", "nonsense"], "nonsense"),
    (["--worker", "w", "--start", "x", "--pid", "1"], "exclude"),
])
def test_bad_input_is_one_line_and_exit_2(args, msg):
    p = subprocess.run([*PI2, "conformance", *args], capture_output=True, text=True, timeout=60, env=env())
    assert p.returncode == 2 and p.stderr.startswith("pi2: error:") and msg in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not p.stdout


def test_a_worker_that_is_not_there_fails_the_token_row(router):
    p = subprocess.run([*PI2, "conformance", "--connect", router, "--worker", "nobody-home", "--json"],
                       capture_output=True, text=True, timeout=60, env=env())
    rep = json.loads(p.stdout)
    assert p.returncode == 1 and [(r["name"], r["status"]) for r in rep["rows"]] == [("token", "fail")], rep
