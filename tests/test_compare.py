"""``pi2 compare`` / ``pi2 sweep`` / ``pi2 plot``: a short comparison keeps the whole path working."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pi2_dist.experiments.compare import (CompareConfig, first_below, inprocess_executor, markdown_table, run_compare,
                                          seed_summary, stays_below, summarize)
from pi2_dist.experiments.sweep import SweepConfig, run_sweep
from pi2_dist.optim.base import CurveRow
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


def table_cells(table: str) -> list[list[str]]:
    """The body rows of a markdown table, as stripped cells."""
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in table.splitlines()[2:]]


def test_short_comparison_writes_summary_runs_and_plots(tmp_path):
    cfg = CompareConfig(task="viapoint-kin-2", algos=ALL, seeds=(0,), updates=4, out=tmp_path)
    ran = {}

    def executor(task, opt, out):
        ran[opt.algo] = opt
        return inprocess_executor(task, opt, out)

    doc = run_compare(cfg, executor=executor)
    on_disk = json.loads((tmp_path / "compare.json").read_text())
    assert on_disk["task"] == "viapoint-kin-2" and list(on_disk["algos"]) == list(ALL)
    for algo in ALL:
        a = on_disk["algos"][algo]
        opt = ran[algo]
        assert len(a["curve"]["cost_mean"]) == len(a["curve"]["rollouts"]) == 5
        assert a["curve"]["cost_mean"] == [row.cost for row in opt.curve]
        assert a["rollouts_to_threshold"]["of"] == 1 and "final_cost" in a and "wall_s" in a
        assert a["final_via_error"]["mean"] > 0
        seed_dir = tmp_path / algo / "seed0"
        assert (seed_dir / "curve.csv").is_file() and np.array_equal(np.load(seed_dir / "theta.npy"), opt.theta)
        run = json.loads((seed_dir / "run.json").read_text())
        assert run["algo"] == algo
        # the settings recorded are those the optimizer ran with (cma-es, reinforce and enac run without
        # reuse whatever the shared setting), and they are what happened: K − n_reuse new rollouts per
        # update after the first
        settings = a["settings"]
        assert settings == run["settings"] == json.loads(json.dumps(opt.settings()))
        assert settings["n_reuse"] == opt.n_reuse and settings["annealing"] == opt.annealing
        K, reuse = settings["n_rollouts"], settings["n_reuse"]
        assert np.diff(a["curve"]["rollouts"]).tolist() == [K] + [K - reuse] * 3
    assert {a for a in ALL if doc["algos"][a]["settings"]["n_reuse"] != cfg.reuse} == {"cma-es", "reinforce", "enac"}
    tuned = tuned_params("viapoint-kin-2", "reinforce")
    assert {k: doc["algos"]["reinforce"]["settings"][k] for k in tuned} == tuned
    cells = table_cells(markdown_table([doc]))
    assert [c[:2] for c in cells] == [["viapoint-kin-2", a] for a in ALL] and all(len(c) == 10 for c in cells)
    # cost at an equal budget (the fewest rollouts any run executed): of each run's last θ within it
    budget = min(opt.rollouts_done for opt in ran.values())
    for c, algo in zip(cells, ALL):
        n = int(c[6].rsplit("(", 1)[1].rstrip(")"))
        within = [row for row in ran[algo].curve if row.rollouts <= budget]
        assert n == within[-1].rollouts and c[6] == f"{within[-1].cost:.3g} ({n})", (algo, c[6])
    assert any(c[6].endswith(f"({budget})") for c in cells)
    from pi2_dist.experiments.plots import plot_dirs

    files = plot_dirs([tmp_path, tmp_path / "pi2" / "seed0"], tmp_path / "img", name="t")
    names = {f.name for f in files}
    assert {"t-curves.png", "t-paths.png", "curve.png", "path.png"} <= names
    assert all(f.stat().st_size > 1000 for f in files)


def test_sweep_picks_a_point(tmp_path):
    doc = run_sweep(SweepConfig(task="viapoint-kin-2", algo="enac", alphas=(0.1, 1.0), steps=("normalized",),
                                seeds=(100,), updates=3, out=tmp_path))
    assert len(doc["points"]) == 2 and doc["best"] in doc["points"]
    assert [(p["step"], p["alpha"]) for p in doc["points"]] == [("normalized", 0.1), ("normalized", 1.0)]
    assert json.loads((tmp_path / "sweep-viapoint-kin-2-enac-normalized.json").read_text()) == doc


def test_results_table_reads_the_curves():
    """The table's cells from summaries whose answers follow from their curves: rollouts to the threshold
    (first hit, stays below), ratios to PI², the cost at the budget every run reached, the final values."""
    def summary(errors, costs):
        curve = [CurveRow(update=i, rollouts=10 * i, cost=c, sigma=1.0, metrics={"via_error": e})
                 for i, (e, c) in enumerate(zip(errors, costs))]
        return summarize([{**seed_summary(curve, "via_error", 0.01), "seed": 0, "wall_s": 2.0, "_curve": curve}], {})

    doc = {"task": "t", "algos": {
        "pi2": summary([0.5, 0.02, 0.005, 0.004, 0.003], [9.0, 8.0, 7.0, 6.0, 5.0]),  # below 1 cm from 20 rollouts on
        "enac": summary([0.5, 0.4, 0.3, 0.2, 0.1], [9.0] * 5),  # never below: 40 rollouts are not enough
        "pibb": summary([0.5, 0.005, 0.5, 0.004], [9.0, 4.0, 3.0, 2.0]),  # below at 10, above, below from 30 (the end)
    }}
    rows = {c[1]: c for c in table_cells(markdown_table([doc]))}
    assert rows["pi2"][2:6] == ["20 (1/1)", "", "20 (1/1)", ""]
    assert rows["enac"][2:6] == ["not reached (> 40)", "> 2.0×", "not reached (> 40)", "> 2.0×"]
    assert rows["pibb"][2:6] == ["10 (1/1)", "0.5×", "30 (1/1)", "1.5×"]
    # pibb's run is the shortest (30 rollouts): every method's cost is read at 30
    assert [rows[a][6] for a in ("pi2", "enac", "pibb")] == ["6 (30)", "9 (30)", "2 (30)"]
    assert rows["pi2"][7] == "5 ± 0" and rows["pi2"][8] == "0.30 ± 0.00" and rows["pi2"][9] == "2.0"


def test_cli_compare_and_plot(tmp_path):
    out = tmp_path / "cmp"
    r = subprocess.run(PI2 + ["compare", "--task", "viapoint-kin-2", "--algos", "pi2,enac", "--seeds", "1",
                              "--updates", "3", "--out", str(out), "--set", "enac.alpha=0.5"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (out / "compare.json").is_file() and (out / "cmp-curves.png").is_file()
    doc = json.loads((out / "compare.json").read_text())
    assert doc["algos"]["enac"]["settings"]["alpha"] == 0.5  # --set overrides the tuned rate
    lines = r.stdout.splitlines()
    for algo in ("pi2", "enac"):  # a log line per run, and a summary line per algorithm
        assert sum(line.startswith(f"viapoint-kin-2 {algo} ") for line in lines) == 1
        assert sum(line.split()[:1] == [algo] for line in lines) == 1
    r = subprocess.run(PI2 + ["plot", str(out), "--out", str(tmp_path / "img")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "img" / "cmp-paths.png").is_file()


@pytest.mark.parametrize("args,msg", [
    (["compare", "--task", "viapoint-kin-2", "--algos", "pi2,sgd", "--out", "X"], "unknown algorithm 'sgd'"),
    (["compare", "--task", "nope", "--out", "X"], "unknown task 'nope'"),
    (["compare", "--task", "viapoint-kin-2", "--set", "pi2.h", "--out", "X"], "'pi2.h'"),
    (["sweep", "--task", "viapoint-kin-2", "--algo", "pi2", "--alphas", "1", "--out", "X"], "'pi2'"),
    (["plot", "/nonexistent-dir"], "no such directory"),
])
def test_cli_errors_are_one_line(args, msg, tmp_path):
    r = subprocess.run(PI2 + args, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not Path(tmp_path / "X").exists()


def test_plot_rejects_a_directory_that_is_not_a_run(tmp_path):
    r = subprocess.run(PI2 + ["plot", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(tmp_path) in r.stderr and len(r.stderr.strip().splitlines()) == 1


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
