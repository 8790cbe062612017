"""``pi2 compare`` / ``pi2 sweep`` / ``pi2 plot``: a short comparison keeps the whole path working."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pi2_dist.optim.optimizer import CurveRow
from pi2_dist.experiments.compare import CompareConfig, first_below, markdown_table, run_compare, stays_below
from pi2_dist.experiments.sweep import SweepConfig, run_sweep
from pi2_dist.optim.tuned import tuned_params

PI2 = [sys.executable, "-m", "pi2_dist.cli"]
ALL = ("pi2", "pi2-cma", "pibb", "cma-es", "reinforce", "enac")


def rows(errors):
    return [CurveRow(update=i, rollouts=10 * i, cost=1.0, sigma=1.0, metrics={"via_error": e})
            for i, e in enumerate(errors)]


def test_threshold_first_hit_and_stays():
    c = rows([0.5, 0.005, 0.02, 0.009, 0.001])
    assert first_below(c, "via_error", 0.01) == 10
    assert stays_below(c, "via_error", 0.01) == 30
    assert first_below(rows([0.5, 0.2]), "via_error", 0.01) is None
    assert stays_below(rows([0.005, 0.5]), "via_error", 0.01) is None


def test_short_comparison_writes_summary_runs_and_plots(tmp_path):
    cfg = CompareConfig(task="viapoint-kin-2", algos=ALL, seeds=(0,), updates=4, out=tmp_path)
    doc = run_compare(cfg)
    on_disk = json.loads((tmp_path / "compare.json").read_text())
    assert on_disk["task"] == "viapoint-kin-2" and list(on_disk["algos"]) == list(ALL)
    for algo in ALL:
        a = on_disk["algos"][algo]
        assert len(a["curve"]["cost_mean"]) == len(a["curve"]["rollouts"]) == 5
        assert a["rollouts_to_threshold"]["of"] == 1 and "final_cost" in a and "wall_s" in a
        assert a["final_via_error"]["mean"] > 0
        seed_dir = tmp_path / algo / "seed0"
        assert (seed_dir / "curve.csv").is_file() and (seed_dir / "theta.npy").is_file()
        assert json.loads((seed_dir / "run.json").read_text())["algo"] == algo
    assert doc["algos"]["reinforce"]["settings"]["alpha"] == tuned_params("viapoint-kin-2", "reinforce")["alpha"]
    assert doc["algos"]["cma-es"]["settings"]["n_reuse"] == 5  # the registry forces 0 for cma-es itself
    table = markdown_table([doc])
    assert table.count("\n") == 1 + len(ALL) and "| viapoint-kin-2 | enac | not reached (> 40) | — |" in table
    assert "(25) |" in table  # cost at the equal budget: PI²'s 10 + 3·5 rollouts
    from pi2_dist.experiments.plots import plot_dirs

    files = plot_dirs([tmp_path, tmp_path / "pi2" / "seed0"], tmp_path / "img", name="t")
    names = {f.name for f in files}
    assert {"t-curves.png", "t-paths.png", "curve.png", "path.png"} <= names
    assert all(f.stat().st_size > 1000 for f in files)


def test_sweep_picks_a_point(tmp_path):
    doc = run_sweep(SweepConfig(task="viapoint-kin-2", algo="enac", alphas=(0.1, 1.0), steps=("normalized",),
                                seeds=(100,), updates=3, out=tmp_path))
    assert len(doc["points"]) == 2 and doc["best"] in doc["points"]
    assert (tmp_path / "sweep-viapoint-kin-2-enac-normalized.json").is_file()


def test_cli_compare_and_plot(tmp_path):
    out = tmp_path / "cmp"
    r = subprocess.run(PI2 + ["compare", "--task", "viapoint-kin-2", "--algos", "pi2,enac", "--seeds", "1",
                              "--updates", "3", "--out", str(out), "--set", "enac.alpha=0.5"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "first hit" in r.stdout and (out / "compare.json").is_file() and (out / "cmp-curves.png").is_file()
    assert json.loads((out / "compare.json").read_text())["algos"]["enac"]["settings"]["alpha"] == 0.5
    r = subprocess.run(PI2 + ["plot", str(out), "--out", str(tmp_path / "img")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "img" / "cmp-paths.png").is_file()


@pytest.mark.parametrize("args,msg", [
    (["compare", "--task", "viapoint-kin-2", "--algos", "pi2,sgd", "--out", "X"], "unknown algorithm 'sgd'"),
    (["compare", "--task", "nope", "--out", "X"], "unknown task 'nope'"),
    (["compare", "--task", "viapoint-kin-2", "--set", "pi2.h", "--out", "X"], "ALGO.KEY=VALUE"),
    (["sweep", "--task", "viapoint-kin-2", "--algo", "pi2", "--alphas", "1", "--out", "X"], "gradient methods"),
    (["plot", "/nonexistent-dir"], "no such directory"),
])
def test_cli_errors_are_one_line(args, msg, tmp_path):
    r = subprocess.run(PI2 + args, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not Path(tmp_path / "X").exists()


def test_plot_rejects_a_directory_that_is_not_a_run(tmp_path):
    r = subprocess.run(PI2 + ["plot", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a compare or run directory" in r.stderr


def test_compare_through_the_service_equals_in_process(tmp_path):
    """``--local-workers 2``: real router and worker processes on loopback; the curves are bitwise
    those of the in-process runner (seeded noise / explicit samples travel, not noise)."""
    algos = ("pi2", "pi2-cma", "cma-es", "enac")
    out = tmp_path / "dist"
    r = subprocess.run(PI2 + ["compare", "--task", "viapoint-kin-2", "--algos", ",".join(algos), "--seeds", "1",
                              "--updates", "3", "--local-workers", "2", "--no-plots", "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    dist = json.loads((out / "compare.json").read_text())
    local = run_compare(CompareConfig(task="viapoint-kin-2", algos=algos, seeds=(0,), updates=3, out=tmp_path / "loc"))
    for a in algos:
        assert dist["algos"][a]["curve"]["cost_mean"] == local["algos"][a]["curve"]["cost_mean"], a
        assert (out / a / "seed0" / "rollouts.csv").is_file()  # written by the distributed learner
