"""The paper's via-point arms in MuJoCo: ``viapoint-2``, ``viapoint-10``, ``viapoint-50``.

Same arm, policy layout and cost as :mod:`tasks.viapoint` (the cost code is shared:
:class:`~tasks.viapoint.ViaPointCost` on the signals ``qpos``, ``qvel``, ``qacc`` ``(K,N,D)`` and
``ee`` ``(K,N,2)``), but the DMP output ``y`` is the *target* of a position servo per joint of a
dynamic arm (:mod:`tasks.planar_arm`: links with mass, hinges, rotor inertia, end-effector site).
``qacc`` is the realised joint acceleration, ``ee`` the simulated end-effector site.

Timing: MuJoCo steps at ``h = 2 ms``; the policy runs at ``dt = 10 ms`` (N = 50, as the kinematic
arm) with 5 simulation steps per policy step. Between policy samples the servo target is linearly
interpolated (``u`` at the end of each 2 ms step), so the target is continuous; signals are
recorded at the policy times ``(t+1)·dt``, the DMP's convention, so the 300 ms via-point is the
state after 150 simulation steps. ``substeps=1`` gives the 2 ms policy (N = 250) instead.

Execution is open loop: the whole control sequence is known from θ, so batches run in
``mujoco.rollout`` (:mod:`pi2_dist.sim.mjsim`); ``execute(..., reference=True)`` runs the plain
step loop, bitwise equal. Diverged rollouts (non-finite state, MuJoCo warnings) come back with
``ok = False`` and NaN signals.
"""

from __future__ import annotations

import threading

import numpy as np

from pi2_dist.core.dmp import Trajectory
from pi2_dist.core.registry import register
from pi2_dist.core.task import Marker, RenderSpec, RenderView, RobotModel, Signals

from . import planar_arm
from .viapoint import ViaPointArmBase

TIMESTEP = planar_arm.TIMESTEP
SUBSTEPS = 5

# Weights (docs/results.md): the kinematic arm's acc_weight (1e-3, here on the realised joint
# accelerations) and control_weight (1e-8); twice its exploration, σ = 140/√d: the servo low-passes
# the DMP target (16 Hz bandwidth), so the same σ moves the end effector less than in the
# kinematic arm, and 70/√d leaves the 50-DOF arm reaching 1 cm only after ~90 updates.
SIGMA_SCALE = 140.0
ARMS = (2, 10, 50)


class MuJoCoViaPointArm(ViaPointArmBase):
    """The via-point arm simulated in MuJoCo with position servos tracking the DMP."""

    open_loop = True

    def __init__(self, n_dof: int, *, timestep: float = TIMESTEP, substeps: int = SUBSTEPS,
                 mass: float = planar_arm.MASS, armature: float = planar_arm.ARMATURE,
                 omega: float = planar_arm.OMEGA, zeta: float = planar_arm.ZETA, **kw) -> None:
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        kw.setdefault("sigma", SIGMA_SCALE / np.sqrt(n_dof))
        super().__init__(n_dof, dt=timestep * substeps, **kw)
        self.name = f"viapoint-{n_dof}"
        self.substeps = substeps
        self._inertia = planar_arm.driven_inertia(n_dof, mass=mass, armature=armature)
        self.xml = planar_arm.make_model(n_dof, mass=mass, armature=armature, omega=omega, zeta=zeta,
                                         timestep=timestep)
        self.model = f"tasks/{planar_arm.TEMPLATE} ({n_dof} links, generated)"
        self._sim = None
        self._state0 = None
        self._lock = threading.Lock()

    # --- simulation -------------------------------------------------------------------------
    def simulator(self):
        """The task's :class:`~pi2_dist.sim.mjsim.Simulator` (built on first use)."""
        with self._lock:
            if self._sim is None:
                import mujoco

                from pi2_dist.sim.mjsim import Simulator

                self._sim = Simulator(mujoco.MjModel.from_xml_string(self.xml))
                self._state0 = self._sim.initial_state(qpos=self._dmp.y0)
            return self._sim

    def controls(self, traj: Trajectory) -> np.ndarray:
        """Servo targets ``(K, N·substeps, D)``: DMP positions, linearly interpolated between the
        policy samples (``y0`` before the first), evaluated at the end of each simulation step."""
        y = np.asarray(traj.y, dtype=float)
        K, N, D = y.shape
        n = self.substeps
        if n == 1:
            return np.ascontiguousarray(y)
        prev = np.concatenate([np.broadcast_to(self._dmp.y0, (K, 1, D)), y[:, :-1]], axis=1)
        w = (np.arange(1, n + 1) / n)[None, None, :, None]  # (1,1,n,1), last weight exactly 1
        u = (1.0 - w) * prev[:, :, None] + w * y[:, :, None]
        return u.reshape(K, N * n, D)

    def execute(self, traj: Trajectory, *, threads: int = 1, reference: bool = False) -> tuple[Signals, np.ndarray]:
        sim = self.simulator()
        ctrl = self.controls(traj)
        if reference:
            res = sim.run_reference(ctrl, state0=self._state0, record_every=self.substeps)
        else:
            res = sim.run(ctrl, state0=self._state0, threads=threads, record_every=self.substeps)
        signals = {"qpos": res.qpos, "qvel": res.qvel, "qacc": res.qacc,
                   "ee": np.ascontiguousarray(res.sensor("end_effector")[..., :2])}
        bad = ~res.ok
        if bad.any():  # no data from a diverged rollout: NaN, so nothing downstream mistakes it
            for v in signals.values():
                v[bad] = np.nan
        return signals, res.ok

    def render_spec(self, theta: np.ndarray) -> RenderSpec:
        """The noiseless rollout of ``theta (D,B)`` seen from above (for ``pi2 render``)."""
        sim = self.simulator()
        traj = self._dmp.run(np.asarray(theta, float)[None])
        return RenderSpec(sim.model, self._state0.copy(), self.controls(traj)[0], "top")

    def render_view(self) -> RenderView:
        """The via-point (of :meth:`path_markers`, in the arm's plane) and the end effector's path, seen from
        straight above."""
        marks = tuple(Marker((float(x), float(y), 0.0), (0.03, 0.0, 0.0), (0.9, 0.1, 0.1, 0.85))
                      for x, y in self.path_markers().values())
        return RenderView(markers=marks, trace="end_effector", trace_rgba=(0.1, 0.55, 0.1, 1.0), trace_width=0.006,
                          free_camera=True, lookat=(0.35, 0.32, 0.0), distance=1.5, azimuth=90.0, elevation=-90.0)

    def render_caption(self, metrics: dict[str, float]) -> str:
        v = metrics.get("via_error")
        return "" if v is None else f"via-point error {100 * v:.2f} cm"

    def card_execution(self) -> dict:
        """Task card: this arm in MuJoCo, its servo targets interpolated between policy samples."""
        return {"kind": "mujoco-position-servo", "mjcf": [self.xml], "substeps": self.substeps,
                "initial_qpos": self._dmp.y0, "params": {"end_effector_sensor": "end_effector"}}

    def robot_model(self) -> RobotModel:
        """This arm, its servos tracking the joint targets, for ``--robot sim``."""
        return RobotModel(xml=self.xml, substeps=self.substeps, inertia=self._inertia.copy())

    def describe(self) -> str:
        return (super().describe() + f"; MuJoCo h={self.layout.dt / self.substeps:g} s x {self.substeps} substeps")


def make(n_dof: int, **kw) -> MuJoCoViaPointArm:
    """The registered arm (``kw`` overrides the pinned defaults)."""
    return MuJoCoViaPointArm(n_dof, **kw)


for _d in ARMS:
    register(
        f"viapoint-{_d}",
        (lambda d=_d: make(d)),
        description=f"paper's via-point planar arm, {_d} DOF, MuJoCo (position servos track the DMP)",
        tags=("viapoint", "paper", "mujoco"),
    )
