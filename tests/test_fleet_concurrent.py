"""Concurrent runs on one fleet: ``pi2 compare --concurrent`` and ``pi2 sweep --concurrent``.

The curves are those of the runs alone, bit for bit (rollouts are pure functions of their seeds, θ
and σ); the runs did overlap in time (from the workers' own timestamps in rollouts.csv).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pi2_dist.experiments.compare import (CompareConfig, RunSpec, ServiceExecutor, inprocess_executor,
                                          run_compare, run_concurrent)
from pi2_dist.experiments.sweep import SweepConfig, run_sweep

PI2 = [sys.executable, "-m", "pi2_dist.cli"]
KIN = "viapoint-kin-2"


def _curve(path: Path) -> list[tuple[str, str, str]]:
    """(update, cost, sigma) as written: text equality is bit equality."""
    with open(path) as f:
        return [(r["update"], r["cost"], r["sigma"]) for r in csv.DictReader(f)]


def _span(path: Path) -> tuple[float, float]:
    """First start and last end of a run's rollouts (the workers' clocks, rollouts.csv)."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return min(float(r["start"]) for r in rows), max(float(r["end"]) for r in rows)


def test_concurrent_comparison_gives_the_sequential_curves_and_its_runs_overlap(tmp_path):
    algos, seeds = ("pi2", "pibb"), (0, 1, 2)
    seq = CompareConfig(task=KIN, algos=algos, seeds=seeds, updates=25, rollouts=6, reuse=2, out=tmp_path / "seq")
    run_compare(seq, executor=lambda task, opt, out: inprocess_executor(task, opt, out))
    con = CompareConfig(task=KIN, algos=algos, seeds=seeds, updates=25, rollouts=6, reuse=2, out=tmp_path / "con",
                        local_workers=2, concurrent=6)
    doc = run_compare(con)
    for a in algos:
        for s in seeds:
            assert _curve(tmp_path / "con" / a / f"seed{s}" / "curve.csv") == \
                _curve(tmp_path / "seq" / a / f"seed{s}" / "curve.csv"), (a, s)
    spans = [_span(tmp_path / "con" / a / f"seed{s}" / "rollouts.csv") for a in algos for s in seeds]
    assert max(b for b, _ in spans) < min(e for _, e in spans), "the six runs did not all run at the same time"
    ran = sum(len((tmp_path / "con" / a / f"seed{s}" / "rollouts.csv").read_text().splitlines()) - 1
              for a in algos for s in seeds)  # every rollout the workers ran, noiseless evaluations included
    assert doc["rollouts_simulated"] == ran
    assert doc["config"]["concurrent"] == 6


def test_run_concurrent_keeps_the_order_of_its_specs_and_reports_each_run(tmp_path):
    specs = [RunSpec(KIN, "pi2", seed=s, out=tmp_path / f"s{s}",
                     kw=dict(n_updates=6, n_rollouts=4, n_reuse=0, noise_mode="rollout")) for s in (5, 3, 4)]
    seen = []
    with ServiceExecutor(workers=1, log_dir=tmp_path / "logs") as fleet:
        res = run_concurrent(fleet, specs, concurrent=3, on_done=lambda sp, r: seen.append(sp.seed))
    assert sorted(seen) == [3, 4, 5]
    for sp, r in zip(specs, res):
        assert r["seed"] == sp.seed
        assert [row.cost for row in r["_curve"]] == [float(c) for _, c, _ in _curve(sp.out / "curve.csv")]


def test_a_failing_run_is_raised_after_the_others_and_stops_new_ones(tmp_path):
    calls = []

    def executor(task, opt, out):
        calls.append(opt.seed)
        if opt.seed == 0:
            raise RuntimeError("seed 0 broke")
        return inprocess_executor(task, opt, out)

    specs = [RunSpec(KIN, "pi2", seed=s, kw=dict(n_updates=3, n_rollouts=4, n_reuse=0)) for s in range(6)]
    with pytest.raises(RuntimeError, match="seed 0 broke"):
        run_concurrent(executor, specs, concurrent=2)
    assert 0 in calls and len(calls) < 6  # the runs after the failure were not started


def test_concurrent_sweep_scores_the_grid_like_the_sequential_one(tmp_path):
    kw = dict(task=KIN, algo="reinforce", alphas=(0.1, 0.3), steps=("normalized",), seeds=(100, 101), updates=12)
    seq = run_sweep(SweepConfig(**kw, out=tmp_path / "seq"))
    con = run_sweep(SweepConfig(**kw, out=tmp_path / "con", local_workers=2, concurrent=4))
    assert con["points"] == seq["points"] and con["best"] == seq["best"]
    assert len(list((tmp_path / "con" / "runs").glob("*/seed*/curve.csv"))) == 4


@pytest.mark.parametrize("args, says", [
    (["--concurrent", "3"], "--concurrent runs go through the service"),
    (["--concurrent", "0", "--local-workers", "2"], "--concurrent must be >= 1"),
    (["--local-workers", "2", "--connect", "tcp/127.0.0.1:7447"], "not both"),
    (["--connect", "udp/nowhere"], "--connect"),
])
def test_bad_fleet_flags_are_one_line_errors_before_anything_runs(tmp_path, args, says):
    out = tmp_path / "cmp"
    p = subprocess.run([*PI2, "compare", "--task", KIN, "--algos", "pi2", "--seeds", "1", "--updates", "2",
                        "--out", str(out), *args], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and says in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not out.exists()


def test_ctrl_c_stops_every_concurrent_run_and_the_fleet(tmp_path):
    """SIGINT to a concurrent comparison: the learners stop at their next tick with their checkpoints,
    the workers and router go, and the command ends (130) instead of running the other runs out."""
    out = tmp_path / "cmp"
    p = subprocess.Popen([*PI2, "compare", "--task", KIN, "--algos", "pi2", "--seeds", "3", "--updates", "100000",
                          "--local-workers", "1", "--concurrent", "3", "--out", str(out), "--no-plots"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        deadline = time.monotonic() + 90
        curves = [out / "pi2" / f"seed{s}" / "rollouts.csv" for s in range(3)]
        while not all(c.is_file() and len(c.read_text().splitlines()) > 20 for c in curves):
            assert p.poll() is None and time.monotonic() < deadline, p.stderr.read().decode() if p.poll() else "slow"
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        assert p.wait(60) == 130
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    for s in range(3):
        assert (out / "pi2" / f"seed{s}" / "checkpoint.npz").is_file()
