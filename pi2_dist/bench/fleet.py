"""Many runs on one fleet: how busy ``pi2 compare --concurrent N`` keeps the simulator.

One local fleet (a router and ``cfg.workers`` worker processes) serves, in interleaved rounds:

- ``sim_only``: the simulator's batch limit (one batch of 64 on ``cfg.workers`` threads, no learner);
- ``sequential``: a comparison of one updater over ``fleet_seeds_sequential`` seeds, one run at a time;
- ``concurrent``: the same updater over ``fleet_seeds`` seeds, ``fleet_concurrent`` runs at once.

Throughput is every simulated rollout (noisy ones and each update's noiseless evaluation) over the
comparison's wall time; the ratio to ``sim_only`` of the same round is the share of the batch limit
the fleet reaches. The curves of the seeds both modes ran are compared bit for bit.
"""

from __future__ import annotations

import statistics
import tempfile
from collections.abc import Callable
from pathlib import Path

from pi2_dist.experiments.compare import CompareConfig, ServiceExecutor, run_compare

from .common import BenchConfig
from .raw import run_sim_only


def _compare(cfg: BenchConfig, ex: ServiceExecutor, out: Path, seeds: int, concurrent: int) -> dict:
    cc = CompareConfig(task=cfg.task, algos=(cfg.fleet_algo,), seeds=tuple(range(seeds)), updates=cfg.fleet_updates,
                       out=out, rollouts=cfg.rollouts, reuse=cfg.reuse, concurrent=concurrent,
                       local_workers=cfg.workers)
    doc = run_compare(cc, executor=ex)
    return {"wall_s": doc["wall_s"], "rollouts": doc["rollouts_simulated"],
            "rollouts_per_s": doc["rollouts_simulated"] / doc["wall_s"],
            "costs": {s: _costs(out / cfg.fleet_algo / f"seed{s}" / "curve.csv") for s in range(seeds)}}


def _costs(path: Path) -> list[str]:
    """The cost column of a curve.csv as written (text: equality is bit equality)."""
    lines = path.read_text().splitlines()
    col = lines[0].split(",").index("cost")
    return [ln.split(",")[col] for ln in lines[1:]]


def run_fleet(cfg: BenchConfig, *, say: Callable[[str], None] = print) -> dict:
    rounds = []
    with tempfile.TemporaryDirectory(prefix="pi2-bench-fleet-") as tmp:
        with ServiceExecutor(cfg.workers, Path(tmp) / "logs") as ex:
            for r in range(cfg.rounds):
                sim = run_sim_only(cfg).summary()["rollouts_per_s"]
                seq = _compare(cfg, ex, Path(tmp) / f"seq{r}", cfg.fleet_seeds_sequential, 1)
                con = _compare(cfg, ex, Path(tmp) / f"con{r}", cfg.fleet_seeds, cfg.fleet_concurrent)
                same = all(con["costs"][s] == c for s, c in seq["costs"].items())
                rd = {"sim_only_per_s": sim, "sequential_per_s": seq["rollouts_per_s"],
                      "concurrent_per_s": con["rollouts_per_s"], "sequential_of_limit": seq["rollouts_per_s"] / sim,
                      "concurrent_of_limit": con["rollouts_per_s"] / sim, "concurrent_wall_s": con["wall_s"],
                      "concurrent_rollouts": con["rollouts"], "curves_equal": same}
                rounds.append(rd)
                say(f"  [{r + 1}/{cfg.rounds}] fleet: sim_only {sim:.0f}/s; one run at a time "
                    f"{seq['rollouts_per_s']:.0f}/s ({100 * rd['sequential_of_limit']:.0f} %); "
                    f"{cfg.fleet_concurrent} at once {con['rollouts_per_s']:.0f}/s "
                    f"({100 * rd['concurrent_of_limit']:.0f} %); curves equal: {same}")
    med = {k: statistics.median(rd[k] for rd in rounds)
           for k in ("sim_only_per_s", "sequential_per_s", "concurrent_per_s", "sequential_of_limit",
                     "concurrent_of_limit")}
    return {"algo": cfg.fleet_algo, "seeds": cfg.fleet_seeds, "seeds_sequential": cfg.fleet_seeds_sequential,
            "concurrent": cfg.fleet_concurrent, "updates": cfg.fleet_updates, "rounds": rounds, "median": med,
            "curves_equal": all(rd["curves_equal"] for rd in rounds)}
