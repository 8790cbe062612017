"""Test-only tasks, each broken in one way ``pi2 check-task`` must catch on its own line (and only
there); registered on import (``PI2_PLUGINS=support.broken_tasks`` with ``tests/`` on ``PYTHONPATH``).

All are the kinematic 2-DOF via-point arm (pure numpy, fast) with one fault:

- ``broken-random``: its end effector carries unseeded sensor noise (``numpy.random`` in ``execute``):
  the same job twice gives other costs (``determinism``);
- ``broken-batch``: its cost is normalized by the batch's mean, so a rollout's cost depends on the
  other rollouts of its batch (``batch``);
- ``broken-threads``: its result depends on the thread count, as if each thread's simulator started
  from a slightly different state (``threads``);
- ``broken-nan``: its cost takes the square root of a margin that turns negative when a joint
  accelerates beyond what θ₀ needs: NaN on noisy θ, finite on θ₀ (``noisy``);
- ``broken-metric``: a metric of shape ``(1,)`` instead of one value per rollout (``shapes``).
"""

from __future__ import annotations

import numpy as np

from pi2_dist.core.dmp import Trajectory
from pi2_dist.core.registry import register
from pi2_dist.core.task import Signals
from tasks.viapoint import KinematicViaPointArm

#: rad/s², just above the largest joint acceleration of θ₀ (245 rad/s²)
NAN_LIMIT = 250.0


class _Broken(KinematicViaPointArm):
    def __init__(self) -> None:
        super().__init__(2)
        self.name = type(self).name


class RandomArm(_Broken):
    name = "broken-random"

    def execute(self, traj: Trajectory, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        signals, ok = super().execute(traj, threads=threads)
        signals["ee"] = signals["ee"] + np.random.normal(scale=1e-3, size=signals["ee"].shape)
        return signals, ok


class BatchArm(_Broken):
    name = "broken-batch"

    def cost(self, signals: Signals) -> tuple[np.ndarray, np.ndarray]:
        q, phi = super().cost(signals)
        return q / (1.0 + q.sum(axis=1).mean()) * 1e7, phi


class ThreadsArm(_Broken):
    name = "broken-threads"

    def execute(self, traj: Trajectory, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        y = traj.y + 1e-9 * (threads - 1)
        return super().execute(Trajectory(y=y, yd=traj.yd, ydd=traj.ydd), threads=threads)


class NaNArm(_Broken):
    name = "broken-nan"

    def cost(self, signals: Signals) -> tuple[np.ndarray, np.ndarray]:
        q, phi = super().cost(signals)
        with np.errstate(invalid="ignore"):
            margin = np.sqrt(NAN_LIMIT**2 - np.square(signals["qacc"]).max(axis=-1))  # NaN beyond the limit
        return q + 1e-3 * margin, phi


class MetricArm(_Broken):
    name = "broken-metric"

    def metrics(self, signals: Signals) -> dict[str, np.ndarray]:
        m = super().metrics(signals)
        return {**m, "mean_via_error": np.array([m["via_error"].mean()])}


BROKEN = {cls.name: cls for cls in (RandomArm, BatchArm, ThreadsArm, NaNArm, MetricArm)}

for _name, _cls in BROKEN.items():
    try:
        register(_name, _cls, description=f"test-only: {_cls.__doc__ or _name}", tags=("test",))
    except ValueError:  # imported twice under different module names
        pass
