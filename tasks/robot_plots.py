"""Figure helpers shared by the robot tasks (paper Figs. 2b and 4). matplotlib is imported lazily
(``plot`` extra).

The figures of one task live on its class (``QuadrupedGap.plot_run``, ``PhantomGains.plot_run``,
called by ``pi2 plot``); this module holds what they share and what spans tasks:

- :func:`plot_curve`: a run's learning curve with one of its metrics on a second axis;
- :func:`plot_seeds`: several seeds of one task → mean ± 1 std of the cost and of a metric over
  updates (Fig. 2b style);
- :func:`docs_figures`: the committed figures of ``runs/<task>/seed*``
  (``python -m tasks.robot_plots RUNS OUT``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pi2_dist.optim.rundir import read_curve


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def noiseless_signals(task, theta):
    """``(trajectory, signals)`` of the noiseless rollout of ``theta (D,B)`` (a batch of one)."""
    traj = task.dmp().run(np.asarray(theta, float)[None])
    sig, ok = task.execute(traj)
    return traj, sig


def plot_curve(task, run_dir: Path, out: Path, *, metric: str | None, label: str, log_cost: bool = False) -> Path:
    """The noiseless cost of ``run_dir/curve.csv`` per update, ``metric`` on a second axis; saves ``out``."""
    plt = pyplot()
    rows = read_curve(run_dir / "curve.csv")
    x = [r["update"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.plot(x, [r["cost"] for r in rows], color="C3")
    ax.set_xlabel("update")
    ax.set_ylabel("cost of θ (noiseless)")
    ax.grid(alpha=0.3)
    if metric and metric in rows[0]:
        ax2 = ax.twinx()
        ax2.plot(x, [r[metric] for r in rows], color="C0", lw=1)
        ax2.set_ylabel(label, color="C0")
    if log_cost:
        ax.set_yscale("log")
    ax.set_title(f"{task.name}: {run_dir.name}", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


# --- several seeds --------------------------------------------------------------------------------
def plot_seeds(run_dirs: list[Path], out: Path, *, metric: str, metric_label: str, title: str,
               log_cost: bool = False, metric_scale: float = 1.0) -> Path:
    """Mean ± 1 std over seeds of the noiseless cost and of ``metric`` per update."""
    plt = pyplot()
    curves = [read_curve(d / "curve.csv") for d in run_dirs]
    n = min(len(c) for c in curves)
    x = np.array([r["update"] for r in curves[0][:n]])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label, scale in ((axes[0], "cost", "cost of θ", 1.0), (axes[1], metric, metric_label, metric_scale)):
        v = np.array([[r.get(key, math.nan) for r in c[:n]] for c in curves]) * scale
        mean, std = np.nanmean(v, axis=0), np.nanstd(v, axis=0)
        ax.plot(x, mean, color="C3" if key == "cost" else "C0")
        ax.fill_between(x, mean - std, mean + std, color="C3" if key == "cost" else "C0", alpha=0.2, lw=0)
        ax.set_xlabel("update (10 rollouts each, 5 of them new)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if log_cost:
        axes[0].set_yscale("log")
    fig.suptitle(f"{title} — mean ± 1 std over {len(run_dirs)} seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --- the committed figures ------------------------------------------------------------------------
def docs_figures(runs: Path, out_dir: Path) -> list[Path]:
    """Figures of ``runs/<task>/seed*`` (from ``pi2 run ... --out runs/<task>/seed<k>``) into ``out_dir``.

    ``python -m tasks.robot_plots RUNS OUT``.
    """
    from pi2_dist.core import registry

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    q_dirs = sorted((runs / "quadruped-gap").glob("seed*"))
    if q_dirs:
        task = registry.make("quadruped-gap")
        written.append(plot_seeds(q_dirs, out_dir / "quadruped-gap-curve.png", metric="jump_distance",
                                  metric_label="jump distance (cm)", metric_scale=100.0,
                                  title="quadruped-gap (Fig. 2b)"))
        written.append(task.plot_paths({"initial (hand-made)": task.initial_theta(),
                                        f"learned ({q_dirs[0].name})": np.load(q_dirs[0] / "theta.npy")},
                                       out_dir / "quadruped-gap-path.png"))
    p_dirs = sorted((runs / "phantom-gains").glob("seed*"))
    if p_dirs:
        task = registry.make("phantom-gains")
        written.append(plot_seeds(p_dirs, out_dir / "phantom-gains-curve.png", metric="gain_ratio",
                                  metric_label="gain ratio near / away from via-point", log_cost=True,
                                  title="phantom-gains"))
        thetas = [np.load(d / "theta.npy") for d in p_dirs]
        written.append(task.plot_schedules(task.initial_theta(), thetas[0], out_dir / "phantom-gains-schedules.png",
                                           extra=thetas[1:]))
    return written


if __name__ == "__main__":  # pragma: no cover
    import sys

    for p in docs_figures(Path(sys.argv[1]), Path(sys.argv[2])):
        print(p)
