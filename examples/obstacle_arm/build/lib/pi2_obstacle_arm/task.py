"""``arm-obstacle``: a planar 3-link arm learns to reach its target around a post (MuJoCo).

Model (``arm.xml``, next to this file): links of 0.5, 0.4 and 0.3 m on hinges about z, a position
servo per joint, contacts off. A post of radius 8 cm stands at (0.8, 0.8); seven sites along the
links (the last one the end effector) have ``framepos`` sensors.

Policy: one DMP per joint (3 DOF, 10 kernels, 1 s at ``dt = 10 ms``) from the outstretched arm
``q = 0`` to the goal angles :data:`GOAL` (end effector at :data:`TARGET`); its output is the servo
targets, linearly interpolated over the 5 MuJoCo steps (2 ms) of each policy step. θ₀ = 0 moves
the joints straight to the goal, which sweeps the outer links through the post; learning bends the
arm around it. Open loop: a batch runs in ``mujoco.rollout`` (:class:`pi2_dist.sim.mjsim.Simulator`),
the same bits in a batch of any size and any number of threads.

Cost (from the recorded signals only: a robot recording the same signals reuses it)::

    q_t = W_HIT · Σ_points max(0, r + MARGIN − |p − c|)  +  W_ACC · Σ_joints q̈²      every step (post: c, r)
    φ   = W_REACH · |ee_T − TARGET|²                                               at the end
    control = ½ θᵀ R θ per step with R = CONTROL_WEIGHT · I                        (added by the learner)

Metrics (curve columns): ``clearance`` (m between the post's edge and the nearest point of the arm
over the movement; negative: inside the post) and ``reach_error`` (m from the target at the end).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from pi2_dist.core.dmp import DMP, Trajectory
from pi2_dist.core.task import Layout, RenderSpec, Signals, Task

MJCF = Path(__file__).with_name("arm.xml")
LINKS = np.array([0.5, 0.4, 0.3])  # m, as in arm.xml
GOAL = np.array([2.0, -0.5, -0.5])  # rad: the end effector at TARGET
TARGET = np.array([-0.0177, 1.1061])  # m, forward kinematics of GOAL (the target site of arm.xml)
POST, RADIUS = np.array([0.8, 0.8]), 0.08  # m, as in arm.xml
POINTS = ("p1", "p2", "p3", "p4", "p5", "p6", "tip")  # sensors of arm.xml; the last is the end effector

DURATION, DT, SUBSTEPS, N_BASIS = 1.0, 0.01, 5, 10
# Weights: a point 1 cm inside the margin for one 10 ms step costs 1000, ending 1 cm off the target 10;
# the depth is linear (not squared) so that its pull does not fade at the margin. σ is large: the
# DMP's forcing (θ of some hundreds) must bend the arm by tenths of a radian to clear the post.
MARGIN = 0.02  # m kept clear of the post's edge
W_HIT = 1e5  # per m of depth, per point and step
W_ACC = 1e-3  # per (rad/s²)², per joint and step
W_REACH = 1e5  # per m² at the end
CONTROL_WEIGHT = 1e-8
SIGMA = 250.0  # exploration per kernel and joint


class ObstacleArm(Task):
    """Reach the target with the 3-link arm while keeping every point of it off the post."""

    name = "arm-obstacle"
    description = "example: planar 3-link arm reaches its target around a post, MuJoCo"
    tags = ("example", "mujoco")
    open_loop = True

    def __init__(self, *, sigma: float = SIGMA) -> None:
        self.layout = Layout(n_dof=3, n_basis=N_BASIS, duration=DURATION, dt=DT)
        self._dmp = DMP(np.zeros(3), GOAL, n_basis=N_BASIS, duration=DURATION, dt=DT)
        self._sigma = float(sigma)
        self._sim = None
        self._state0 = None
        self._lock = threading.Lock()

    # --- policy -----------------------------------------------------------------------------
    def dmp(self) -> DMP:
        return self._dmp

    def sigma0(self) -> np.ndarray:
        return np.full(3, self._sigma)

    def control_cost_matrix(self) -> np.ndarray:
        return CONTROL_WEIGHT * np.eye(N_BASIS)

    # --- execution --------------------------------------------------------------------------
    def simulator(self):
        """The MuJoCo model and its batched simulator, built once per task object."""
        with self._lock:
            if self._sim is None:
                import mujoco

                from pi2_dist.sim.mjsim import Simulator

                self._sim = Simulator(mujoco.MjModel.from_xml_path(str(MJCF)))
                self._state0 = self._sim.initial_state(qpos=self._dmp.y0)
            return self._sim

    def controls(self, traj: Trajectory) -> np.ndarray:
        """Servo targets ``(K, N·SUBSTEPS, 3)``: the DMP positions, linearly interpolated from the
        previous policy sample (``y0`` before the first) to the next."""
        y = np.asarray(traj.y, dtype=float)
        K, N, D = y.shape
        prev = np.concatenate([np.broadcast_to(self._dmp.y0, (K, 1, D)), y[:, :-1]], axis=1)
        w = (np.arange(1, SUBSTEPS + 1) / SUBSTEPS)[None, None, :, None]
        return ((1.0 - w) * prev[:, :, None] + w * y[:, :, None]).reshape(K, N * SUBSTEPS, D)

    def execute(self, traj: Trajectory, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        sim = self.simulator()
        res = sim.run(self.controls(traj), state0=self._state0, threads=threads, record_every=SUBSTEPS)
        points = np.stack([res.sensor(p)[..., :2] for p in POINTS], axis=2)  # (K,N,P,2)
        signals = {"qpos": res.qpos, "qacc": res.qacc, "points": points,
                   "ee": np.ascontiguousarray(points[:, :, -1])}  # (K,N,2): what `pi2 plot` draws
        return signals, res.ok

    # --- cost -------------------------------------------------------------------------------
    @staticmethod
    def depth(points: np.ndarray) -> np.ndarray:
        """``(K,N,P)`` how far each point is inside the post plus its margin (0 outside)."""
        return np.maximum(0.0, RADIUS + MARGIN - np.sqrt(np.square(points - POST).sum(-1)))

    def cost(self, signals: Signals) -> tuple[np.ndarray, np.ndarray]:
        q = W_HIT * self.depth(signals["points"]).sum(-1) + W_ACC * np.square(signals["qacc"]).sum(-1)
        phi = W_REACH * np.square(signals["ee"][:, -1] - TARGET).sum(-1)
        return q, phi

    def metrics(self, signals: Signals) -> dict[str, np.ndarray]:
        dist = np.sqrt(np.square(signals["points"] - POST).sum(-1))  # (K,N,P)
        return {"clearance": dist.min(axis=(1, 2)) - RADIUS,
                "reach_error": np.sqrt(np.square(signals["ee"][:, -1] - TARGET).sum(-1))}

    # --- hooks: pi2 render, pi2 plot -----------------------------------------------------------
    def render_spec(self, theta: np.ndarray) -> RenderSpec:
        """The noiseless rollout of ``theta (D,B)`` seen from above."""
        sim = self.simulator()
        traj = self._dmp.run(np.asarray(theta, float)[None])
        return RenderSpec(sim.model, self._state0.copy(), self.controls(traj)[0], "top")

    def path_markers(self) -> dict[str, np.ndarray]:
        return {"target": TARGET, "post": POST}

    def forward_kinematics(self, qpos: np.ndarray) -> np.ndarray:
        """End effector ``(..., 2)`` from joint angles ``(..., 3)`` (planar chain of :data:`LINKS`)."""
        a = np.cumsum(np.asarray(qpos, float), axis=-1)
        return np.stack([(LINKS * np.cos(a)).sum(-1), (LINKS * np.sin(a)).sum(-1)], axis=-1)
