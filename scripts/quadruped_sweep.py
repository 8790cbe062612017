"""One variant of ``quadruped-gap`` learned in this process over several seeds, for the exploration table
of docs/results.md §3 (read the runs with ``scripts/quadruped_check.py``).

A variant is a list of ``NAME=VALUE``:

- a constant of :mod:`tasks.quadruped_gap` listed in ``TUNABLE`` (``PIT_CAP=0.02``, ``W_PIT=300``,
  ``ABD_SIGMA=0``, ``W_FINAL_SPEED=600``, ``SPEED_FREE=0.2``, ``SETTLE=0.4``, ...);
- a servo constant of :mod:`tasks.quadruped_model` listed in ``MODEL`` (``qm.KV=2.0``: every joint's
  damping; ``qm.KV_ABD=3.0``: the hip abduction servos' only);
- ``sigma`` (the task's σ) or a run setting (``h``, ``reuse``, ``K``, ``U``, ``annealing``, ``decay``,
  ``seeds=0,1,2``);
- a change of the task that is not one of its constants (:class:`Variant`): ``starts=M:DX`` (every
  rollout run from M trunk positions spread evenly over ±DX m around the nominal one, its cost the mean
  of theirs; the metrics are the nominal start's), ``dist_cap=X`` (the distance term stops paying beyond
  X m of jump), ``speed_window=W:WEIGHT`` (the final-speed term replaced by WEIGHT per m/s of the trunk's
  mean speed over the last W steps), ``frictions=S1,S2,...`` (every rollout run under several contact
  frictions: each geom's sliding friction times each S, one of them 1; its cost the mean of theirs, its
  metrics those at S = 1).

With none of these it is ``pi2 run --task quadruped-gap`` bit for bit. Each seed's ``curve.csv`` (the
columns of ``pi2 run``'s, without the timings) and ``theta.npy`` go to ``OUT/seedS``.

Usage::

    python scripts/quadruped_sweep.py OUT PIT_CAP=0.02 [h=20] [reuse=0] [starts=3:0.01] [seeds=0,1,2,3,4]
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pi2_dist.learner.inprocess import run_inprocess  # noqa: E402
from pi2_dist.optim.factory import make_optimizer  # noqa: E402
from tasks import quadruped_gap as qg  # noqa: E402
from tasks import quadruped_model as qm  # noqa: E402

#: the constants of tasks.quadruped_gap that a task or its cost reads when it is built or called (others,
#: e.g. GAP, START_X, DT or the model's TIMESTEP, are bound at import or as default arguments: setting
#: them here would change a part of the task and not the rest)
TUNABLE = ("DURATION", "N_BASIS", "SETTLE", "W_EFFORT", "W_TILT", "W_PIT", "PIT_CAP", "W_DIST", "W_LAND",
           "W_FINAL_TILT", "W_FINAL_SPEED", "SPEED_FREE", "ABD_SIGMA", "W_FINAL_HEIGHT")
#: the servo constants of tasks.quadruped_model, read when the model's MJCF is written (a task is built)
MODEL = ("KV", "KV_ABD")
RUN = {"seeds": "0,1,2,3,4", "U": "150", "K": "10", "reuse": "5", "h": "10", "annealing": "linear",
       "decay": "0.98", "sigma": "90"}
VARIANT = {"starts": "1:0", "dist_cap": "inf", "speed_window": "0:0", "frictions": "1"}


def _mean_rows(q: np.ndarray, phi: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """``q (K·M,N)``, ``φ (K·M,)`` of M rows per rollout → each rollout's mean over its rows."""
    K = q.shape[0] // M
    return q.reshape(K, M, -1).mean(axis=1), phi.reshape(K, M).mean(axis=1)


def _row_of(metrics: dict, M: int, i: int) -> dict:
    """Each metric of M rows per rollout → its value on row ``i`` of every rollout."""
    return {k: v.reshape(-1, M)[:, i] for k, v in metrics.items()}


class Variant(qg.QuadrupedGap):
    """``quadruped-gap`` with the table's changes that are not constants of the task (module docstring).

    Rollout ``k`` of a batch runs as rows ``k·M … k·M+M−1``, one per start offset ``dx``; the distance
    of each row is counted from its own start, and ``q``, ``φ`` are the mean over the M rows.
    """

    def __init__(self, *, sigma: float, offsets=(0.0,), dist_cap: float = float("inf"),
                 speed_window: int = 0, speed_weight: float = 0.0) -> None:
        super().__init__(sigma=sigma)
        self.offsets = tuple(float(x) for x in offsets)
        if 0.0 not in self.offsets:
            raise ValueError("the start offsets must include the nominal start (an odd M)")
        self.dist_cap, self.speed_window, self.speed_weight = float(dist_cap), int(speed_window), float(speed_weight)

    def execute(self, traj, *, threads: int = 1):
        M, K = len(self.offsets), traj.y.shape[0]
        s0 = []
        for dx in self.offsets:
            qpos = self.initial_qpos()
            qpos[0] += dx
            s0.append(self.simulator().initial_state(qpos=qpos))
        signals, ok = self.record(np.repeat(self.controls(traj), M, axis=0), np.tile(np.stack(s0), (K, 1)),
                                  threads=threads)
        signals["dx"] = np.tile(np.array(self.offsets), K)
        return signals, ok.reshape(K, M).all(axis=1) & np.all(np.isfinite(traj.y), axis=(1, 2))

    def cost(self, s):
        M = len(self.offsets)
        q, phi = self._cost(s)
        phi = phi + qg.W_DIST * s["dx"]  # the distance of each row from its own start
        phi = phi + qg.W_DIST * np.maximum(0.0, self._cost.distance(s) - s["dx"] - self.dist_cap)
        if self.speed_window > 0:
            speed = np.linalg.norm(s["trunk_vel"], axis=-1)
            phi = (phi - qg.W_FINAL_SPEED * np.maximum(0.0, speed[:, -1] - qg.SPEED_FREE)
                   + self.speed_weight * speed[:, -self.speed_window:].mean(axis=1))
        return _mean_rows(q, phi, M)

    def metrics(self, s):
        m = self._cost.metrics(s)
        m["jump_distance"] = m["jump_distance"] - s["dx"]
        return _row_of(m, len(self.offsets), self.offsets.index(0.0))


class _Scaled(qg.QuadrupedGap):
    """``quadruped-gap`` with every geom's sliding friction times ``scale`` (MuJoCo takes the larger of
    the two geoms' at a contact, so every contact's friction scales with it)."""

    def __init__(self, *, sigma: float, scale: float) -> None:
        self.scale = float(scale)
        super().__init__(sigma=sigma)

    def model(self):
        m = super().model()
        m.geom_friction[:, 0] *= self.scale
        return m


class Frictions(qg.QuadrupedGap):
    """``quadruped-gap`` whose rollouts run once under each friction scale: rollout ``k`` of a batch is
    rows ``k·M … k·M+M−1`` of the signals, one per scale; ``q``, ``φ`` the mean over them."""

    def __init__(self, *, sigma: float, scales) -> None:
        super().__init__(sigma=sigma)
        self.scales = tuple(float(x) for x in scales)
        if 1.0 not in self.scales:
            raise ValueError("the friction scales must include 1 (the task's own friction)")
        self._tasks = [self if x == 1.0 else _Scaled(sigma=sigma, scale=x) for x in self.scales]

    def execute(self, traj, *, threads: int = 1):
        runs = [qg.QuadrupedGap.execute(t, traj, threads=threads) for t in self._tasks]
        M = len(runs)
        signals = {k: np.stack([r[0][k] for r in runs], axis=1).reshape(-1, *runs[0][0][k].shape[1:])
                   for k in runs[0][0]}
        ok = np.stack([r[1] for r in runs], axis=1).reshape(-1, M).all(axis=1)
        return signals, ok

    def cost(self, s):
        return _mean_rows(*self._cost(s), len(self.scales))

    def metrics(self, s):
        return _row_of(self._cost.metrics(s), len(self.scales), self.scales.index(1.0))


def main(argv: list[str]) -> int:
    if not argv or "=" in argv[0]:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(argv[0])
    run, var = dict(RUN), dict(VARIANT)
    for a in argv[1:]:
        k, v = a.split("=", 1)
        if k in run:
            run[k] = v
        elif k in var:
            var[k] = v
        elif k in TUNABLE:
            setattr(qg, k, type(getattr(qg, k))(float(v)))
        elif k.startswith("qm.") and k[3:] in MODEL:
            setattr(qm, k[3:], float(v))
        else:
            raise SystemExit(f"unknown setting {k!r}; the constants read when a task is built: {', '.join(TUNABLE)}; "
                             f"the model's: {', '.join('qm.' + m for m in MODEL)}; run settings: {', '.join(RUN)}; "
                             f"variants: {', '.join(VARIANT)}")
    n_starts, spread = var["starts"].split(":")
    window, weight = var["speed_window"].split(":")
    frictions = [float(x) for x in var.pop("frictions").split(",")]
    changed = var != {k: v for k, v in VARIANT.items() if k != "frictions"}
    if changed and frictions != [1.0]:
        raise SystemExit("frictions= does not combine with starts=, dist_cap= or speed_window=")
    for seed in map(int, run["seeds"].split(",")):
        t0 = time.time()
        if frictions != [1.0]:
            task = Frictions(sigma=float(run["sigma"]), scales=frictions)
        elif changed:
            M, dx = int(n_starts), float(spread)
            if M < 1 or M % 2 == 0:
                raise SystemExit(f"starts=M:DX needs an odd M (the nominal start in the middle), got {M}")
            task = Variant(sigma=float(run["sigma"]), offsets=dx * np.arange(-(M // 2), M // 2 + 1) / max(1, M // 2),
                           dist_cap=float(var["dist_cap"]), speed_window=int(window), speed_weight=float(weight))
        else:
            task = qg.QuadrupedGap(sigma=float(run["sigma"]))
        opt = make_optimizer("pi2", task, n_updates=int(run["U"]), n_rollouts=int(run["K"]),
                             n_reuse=int(run["reuse"]), seed=seed, noise_mode="rollout",
                             annealing=run["annealing"], decay=float(run["decay"]), h=float(run["h"]))
        curve = run_inprocess(task, opt)
        d = out / f"seed{seed}"
        d.mkdir(parents=True, exist_ok=True)
        keys = sorted(curve[0].metrics)
        with open(d / "curve.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["update", "rollouts", "cost", "sigma", "n_used", *keys])
            for r in curve:
                w.writerow([r.update, r.rollouts, r.cost, r.sigma, r.n_used, *(r.metrics[k] for k in keys)])
        np.save(d / "theta.npy", opt.theta)
        print(f"{d}: cost {curve[0].cost:.1f} → {curve[-1].cost:.1f} ({time.time() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
