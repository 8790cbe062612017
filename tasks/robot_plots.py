"""Figures of the robot tasks (paper Figs. 2b and 4). matplotlib is imported lazily (``plot`` extra).

- :func:`plot_quadruped_run` / :func:`plot_phantom_run`: one run directory (``curve.csv``,
  ``theta.npy``) → its learning curve and the task's own figure (trunk path over the gap; joint
  trajectories and gain schedules, initial dashed vs learned). ``task.plot_run`` calls these.
- :func:`plot_seeds`: several seeds of one task → mean ± 1 std of the cost and of a metric over
  updates (Fig. 2b style).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pi2_dist.optim.rundir import read_curve


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _curve_axes(ax, rows, metric: str | None, label: str):
    x = [r["update"] for r in rows]
    ax.plot(x, [r["cost"] for r in rows], color="C3")
    ax.set_xlabel("update")
    ax.set_ylabel("cost of θ (noiseless)")
    ax.grid(alpha=0.3)
    if metric and metric in rows[0]:
        ax2 = ax.twinx()
        ax2.plot(x, [r[metric] for r in rows], color="C0", lw=1)
        ax2.set_ylabel(label, color="C0")


def _noiseless_signals(task, theta):
    traj = task.dmp().run(np.asarray(theta, float)[None])
    sig, ok = task.execute(traj)
    return traj, sig


# --- quadruped ------------------------------------------------------------------------------------
def plot_quadruped_run(task, run_dir: Path, out_dir: Path) -> list[Path]:
    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    rows = read_curve(run_dir / "curve.csv")
    fig, ax = plt.subplots(figsize=(5, 3.4))
    _curve_axes(ax, rows, "jump_distance", "jump distance (m)")
    ax.set_title(f"{task.name}: {run_dir.name}", fontsize=10)
    fig.tight_layout()
    written.append(out_dir / "quadruped-curve.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)
    if (run_dir / "theta.npy").is_file():
        written.append(plot_quadruped_paths(task, {"initial (hand-made)": task.initial_theta(),
                                                   "learned": np.load(run_dir / "theta.npy")},
                                            out_dir / "quadruped-path.png"))
    return written


def plot_quadruped_paths(task, thetas: dict, out: Path) -> Path:
    """Side view: trunk path and lowest body point of each θ, with the gap drawn."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3))
    gap = task.gap
    from .quadruped_model import PIT_DEPTH

    ax.fill_between([-0.6, 0.0], -PIT_DEPTH - 0.03, 0.0, color="0.6")
    ax.fill_between([gap, 1.2], -PIT_DEPTH - 0.03, 0.0, color="0.6")
    ax.fill_between([0.0, gap], -PIT_DEPTH - 0.03, -PIT_DEPTH, color="C3", alpha=0.6)
    for (label, theta), style in zip(thetas.items(), ("--", "-")):
        _, sig = _noiseless_signals(task, theta)
        m = task.metrics(sig)
        p = sig["trunk_pos"][0]
        ax.plot(p[:, 0], p[:, 2], style, color="C0",
                label=f"{label}: {m['jump_distance'][0] * 100:.0f} cm, clears={int(m['clears_gap'][0])}")
        for f in range(4):
            ax.plot(sig["feet_x"][0, -1, f], 0.0, "v" if style == "-" else "x", color="k", ms=5)
    ax.set_xlim(-0.6, 1.0)
    ax.set_ylim(-0.3, 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("trunk z (m)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"quadruped-gap: trunk path, final feet (gap {gap * 100:.0f} cm)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --- phantom --------------------------------------------------------------------------------------
def plot_phantom_run(task, run_dir: Path, out_dir: Path) -> list[Path]:
    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    rows = read_curve(run_dir / "curve.csv")
    fig, ax = plt.subplots(figsize=(5, 3.4))
    _curve_axes(ax, rows, "gain_ratio", "gain ratio near/away via-point")
    ax.set_yscale("log")
    ax.set_title(f"{task.name}: {run_dir.name}", fontsize=10)
    fig.tight_layout()
    written.append(out_dir / "phantom-curve.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)
    if (run_dir / "theta.npy").is_file():
        written.append(plot_phantom_schedules(task, task.initial_theta(), np.load(run_dir / "theta.npy"),
                                              out_dir / "phantom-gains.png"))
    return written


def plot_phantom_schedules(task, theta0, theta1, out: Path, extra: list | None = None) -> Path:
    """Fig. 4: per joint, the trajectory (top) and the gain schedule K_p (bottom), initial dashed,
    learned solid; the via-point time and window shaded. ``extra``: more learned θ (thin lines)."""
    from . import phantom_gains as pg

    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(10, 5), sharex=True)
    t = (np.arange(task.layout.n_steps) + 1) * task.layout.dt
    for k, theta in enumerate([theta0, theta1] + list(extra or [])):
        traj, sig = _noiseless_signals(task, theta)
        style = "--" if k == 0 else "-"
        lw = 1.5 if k <= 1 else 0.6
        alpha = 1.0 if k <= 1 else 0.5
        for j in range(3):
            axes[0, j].plot(t, sig["qpos"][0, :, 0, j], style, color="C0", lw=lw, alpha=alpha)
            axes[1, j].plot(t, sig["kp"][0, :, j], style, color="C3", lw=lw, alpha=alpha)
    for j, name in enumerate(("yaw", "shoulder", "elbow")):
        for i in range(2):
            axes[i, j].axvspan(pg.VIA_TIME - pg.WINDOW, pg.VIA_TIME + pg.WINDOW, color="0.9")
            axes[i, j].axvline(pg.VIA_TIME, color="0.5", lw=0.8)
            axes[i, j].grid(alpha=0.3)
        axes[0, j].plot(pg.VIA_TIME, pg.Q_VIA[j], "o", color="k", ms=4)
        axes[0, j].set_title(f"joint {j + 1} ({name})", fontsize=9)
        axes[1, j].set_yscale("log")
        axes[1, j].set_ylim(8, 1200)
        axes[1, j].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("q (rad), lowest friction")
    axes[1, 0].set_ylabel("K_p (Nm/rad)")
    fig.suptitle("phantom-gains: joint trajectories and gain schedules (dashed initial, solid learned)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --- several seeds --------------------------------------------------------------------------------
def plot_seeds(run_dirs: list[Path], out: Path, *, metric: str, metric_label: str, title: str,
               log_cost: bool = False, metric_scale: float = 1.0) -> Path:
    """Mean ± 1 std over seeds of the noiseless cost and of ``metric`` per update."""
    plt = _plt()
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
        written.append(plot_quadruped_paths(task, {"initial (hand-made)": task.initial_theta(),
                                                   f"learned ({q_dirs[0].name})": np.load(q_dirs[0] / "theta.npy")},
                                            out_dir / "quadruped-gap-path.png"))
    p_dirs = sorted((runs / "phantom-gains").glob("seed*"))
    if p_dirs:
        task = registry.make("phantom-gains")
        written.append(plot_seeds(p_dirs, out_dir / "phantom-gains-curve.png", metric="gain_ratio",
                                  metric_label="gain ratio near / away from via-point", log_cost=True,
                                  title="phantom-gains"))
        thetas = [np.load(d / "theta.npy") for d in p_dirs]
        written.append(plot_phantom_schedules(task, task.initial_theta(), thetas[0],
                                              out_dir / "phantom-gains-schedules.png", extra=thetas[1:]))
    return written


if __name__ == "__main__":  # pragma: no cover
    import sys

    for p in docs_figures(Path(sys.argv[1]), Path(sys.argv[2])):
        print(p)
