"""The task interface: what a worker runs and what the learner needs to know about a skill.

A task names its model (an MJCF file under ``tasks/`` or a pure-numpy simulator), its policy layout
(DOFs, kernels, duration, dt), how the policy output becomes controls (:meth:`Task.execute`), and
its cost terms (:meth:`Task.cost`, :meth:`Task.control_cost_matrix`). Cost code is kept apart from
execution (as in dmpbbo), so a robot driver that records the same signals reuses it unchanged.

Rollout statuses: ``ok``; ``diverged`` (NaN/inf state or simulator warnings — the rollout is
reported, not raised, and the learner leaves it out of the update); ``rejected`` and ``aborted``
(robot workers).

Optional hooks, with defaults that mean "the task has none", are what the rest of the package
asks a task instead of naming it: :meth:`Task.robot_reference` (what a robot tracks),
:meth:`Task.robot_model` (what ``--robot sim`` simulates), :meth:`Task.card` (the task card
served to workers written without pi2_dist), :meth:`Task.forward_kinematics` (the
end effector, for robot drivers that measure joint angles only), :meth:`Task.render_spec`
(``pi2 render``, dressed by :meth:`Task.render_view` and :meth:`Task.render_caption`),
:meth:`Task.path_markers` and :meth:`Task.plot_run` (``pi2 plot``).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np

from .dmp import DMP, Trajectory

STATUSES = ("ok", "diverged", "rejected", "aborted")

Signals = dict[str, np.ndarray]  # name -> (K, N, ...) recorded per rollout and step


@dataclass(frozen=True)
class Layout:
    """Policy layout: ``n_dof`` DMPs of ``n_basis`` kernels over ``duration`` seconds at ``dt``."""

    n_dof: int
    n_basis: int
    duration: float
    dt: float

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))


@dataclass
class RolloutBatch:
    """What a batch of K rollouts produced: the cost terms the learner needs, per rollout."""

    q: np.ndarray  # (K,N) state cost per step
    phi: np.ndarray  # (K,) terminal cost
    status: list[str]  # (K,) one of STATUSES
    metrics: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (K,), e.g. via_error
    reason: list[str] = field(default_factory=list)  # (K,) empty for ok rollouts


class RenderSpec(NamedTuple):
    """What ``pi2 render`` replays: the open-loop controls a task's ``execute`` simulates."""

    model: Any  # mujoco.MjModel
    state0: np.ndarray  # (nstate,) full physics state to start from (mjSTATE_FULLPHYSICS)
    ctrl: np.ndarray  # (S, nu) controls per simulation step
    camera: str  # name of a camera of the model


class Marker(NamedTuple):
    """A shape ``pi2 render`` draws into the scene (not part of the model, so no effect on the
    simulation): a via-point, a target, the edge of a gap."""

    pos: tuple[float, float, float]  # world position, m
    size: tuple[float, float, float]  # sphere: (radius, 0, 0); box: half sizes; cylinder: (radius, half height, 0)
    rgba: tuple[float, float, float, float] = (0.9, 0.1, 0.1, 0.9)
    shape: str = "sphere"  # sphere, box or cylinder


@dataclass(frozen=True)
class RenderView:
    """How ``pi2 render`` dresses the scene of :meth:`Task.render_spec`; every field is optional.

    ``trace`` names a site (or a body) of the model whose path is drawn as a growing line.
    With ``free_camera`` (or ``track``) the scene is seen by MuJoCo's free camera looking at
    ``lookat`` from ``distance`` m at ``azimuth`` / ``elevation`` degrees, else by the render
    spec's camera. ``track`` names a body (or site) that camera follows, along the axes in
    ``track_axes`` (the other coordinates of the point looked at stay those of ``lookat``)."""

    markers: tuple[Marker, ...] = ()
    trace: str | None = None
    trace_rgba: tuple[float, float, float, float] = (1.0, 0.55, 0.0, 1.0)
    trace_width: float = 0.005  # m, radius of the trace's segments
    free_camera: bool = False
    track: str | None = None
    track_axes: str = "xyz"
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)
    distance: float = 1.5
    azimuth: float = 90.0
    elevation: float = -20.0


@dataclass(frozen=True)
class RobotModel:
    """What ``--robot sim`` drives as a robot: a MuJoCo arm with one position actuator per policy
    DOF (its control is the joint target), stepped ``substeps`` times per policy step."""

    xml: str  # MJCF text
    substeps: int  # simulation steps per policy step
    #: ``(D,)`` inertia (kg m²) each joint drives; the simulated motors' torque limits scale with its root
    inertia: np.ndarray
    #: sensor whose first two values are recorded as the signal ``ee``
    end_effector: str = "end_effector"


class Task(abc.ABC):
    """Base class of every registered task. Subclasses set ``layout`` and implement the rest."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    tags: ClassVar[tuple[str, ...]] = ()
    #: True when :meth:`execute` is open loop over the DMP output (batched ``mujoco.rollout`` ok).
    open_loop: ClassVar[bool] = True

    layout: Layout

    # --- policy -----------------------------------------------------------------------------
    @abc.abstractmethod
    def dmp(self) -> DMP:
        """The DMP whose output drives the task (built once; cache it)."""

    def initial_theta(self) -> np.ndarray:
        """θ₀ ``(D,B)``; zeros unless the task ships a hand-made start."""
        return np.zeros((self.layout.n_dof, self.layout.n_basis))

    @abc.abstractmethod
    def sigma0(self) -> np.ndarray:
        """Initial exploration standard deviation per DOF, ``(D,)``."""

    @abc.abstractmethod
    def control_cost_matrix(self) -> np.ndarray:
        """``R (B,B)`` of the control cost ``½ θᵀ R θ`` the learner adds per step."""

    # --- execution and cost (kept apart) -----------------------------------------------------
    @abc.abstractmethod
    def execute(self, traj: Trajectory, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        """Run K rollouts following the DMP output; returns the recorded signals and a ``(K,)``
        bool array that is False where the simulation diverged."""

    @abc.abstractmethod
    def cost(self, signals: Signals) -> tuple[np.ndarray, np.ndarray]:
        """State cost ``q (K,N)`` and terminal cost ``φ (K,)`` from recorded signals."""

    def metrics(self, signals: Signals) -> dict[str, np.ndarray]:
        """Task-specific diagnostics per rollout, name → ``(K,)`` (e.g. via-point error in m)."""
        return {}

    # --- composition ------------------------------------------------------------------------
    def rollout(self, params: np.ndarray, *, threads: int = 1) -> RolloutBatch:
        """Policy → execution → cost for parameters ``(K,N,D,B)`` (θ + ε per rollout and step)."""
        traj = self.dmp().run(params)
        return self.evaluate(traj, threads=threads)

    def evaluate(self, traj: Trajectory, *, threads: int = 1) -> RolloutBatch:
        K, N = traj.y.shape[:2]
        signals, ok = self.execute(traj, threads=threads)
        ok = np.asarray(ok, dtype=bool).copy()
        q, phi = self.cost(signals)
        q = np.asarray(q, dtype=float)
        phi = np.asarray(phi, dtype=float)
        if q.shape != (K, N) or phi.shape != (K,):
            raise RuntimeError(f"task {self.name}: cost returned q{q.shape}, phi{phi.shape}; expected ({K},{N}), ({K},)")
        ok &= np.all(np.isfinite(q), axis=1) & np.isfinite(phi)
        mets = {k: np.asarray(v, dtype=float) for k, v in self.metrics(signals).items()}
        q = np.where(ok[:, None], q, 0.0)
        phi = np.where(ok, phi, 0.0)
        for k in mets:
            mets[k] = np.where(ok & np.isfinite(mets[k]), mets[k], np.nan)
        status = ["ok" if o else "diverged" for o in ok]
        reason = ["" if o else "simulation diverged (non-finite state or cost)" for o in ok]
        return RolloutBatch(q=q, phi=phi, status=status, metrics=mets, reason=reason)

    # --- optional hooks (robots, rendering, figures) ------------------------------------------
    def robot_reference(self, traj: Trajectory, k: int) -> dict:
        """Rollout ``k`` of ``traj`` as a robot tracks it: ``home (D,)`` and joint targets ``q, qd,
        qdd (N,D)``, optionally ``gains``: name → ``(N,D)`` (a gain schedule the robot applies).
        Default: the DMP output as joint targets from ``home = y0``. A task whose DMP output is
        not joint targets (e.g. targets and log gains) maps it here."""
        return {"home": self.dmp().y0, "q": traj.y[k], "qd": traj.yd[k], "qdd": traj.ydd[k]}

    def card(self) -> dict:
        """The task-specific part of the run's task card (``docs/protocol.md``, "The task card";
        :func:`pi2_dist.protocol.card.build` adds the layout, the DMP and ``R``): ``{"execution":
        {"kind", "mjcf", "substeps", "initial_qpos", "params"}, "cost": {"kind", "params"}, "metrics":
        [...], "curve": {column: metric}}``, optionally ``"dmp": {"forcing_scale": (D,)}``. Default: the
        execution and cost are not described (kind ``unspecified``): a worker written from the docs
        cannot run the task and declines it."""
        return {"execution": {"kind": "unspecified"}, "cost": {"kind": "unspecified"}, "metrics": [], "curve": {}}

    def robot_model(self) -> RobotModel | None:
        """The arm ``--robot sim`` simulates for this task, or None (the default): the simulated
        robot cannot run it."""
        return None

    def forward_kinematics(self, qpos: np.ndarray) -> np.ndarray | None:
        """End-effector signal ``ee (..., k)`` from joint angles ``qpos (..., D)`` (what a robot
        driver that measures joint angles only records as ``ee``), or None (the default): the
        task has no kinematic model."""
        return None

    def render_spec(self, theta: np.ndarray) -> RenderSpec | None:
        """The scene of the noiseless rollout of ``theta (D,B)`` for ``pi2 render``, or None (the
        default): the task has no MuJoCo scene."""
        return None

    def render_view(self) -> RenderView:
        """Markers, trace and camera ``pi2 render`` adds to :meth:`render_spec`'s scene; default
        none (the scene as the model draws it, from the spec's camera)."""
        return RenderView()

    def render_caption(self, metrics: dict[str, float]) -> str:
        """The task's part of a video caption from the :meth:`metrics` of the rendered rollout
        (name → value), e.g. ``via-point error 0.04 cm`` (Latin-1 text: the caption's font has no
        Greek letters); default none."""
        return ""

    def path_markers(self) -> dict[str, np.ndarray]:
        """Points to mark on the figure of end-effector paths, label → ``(2,)`` (e.g. a via-point);
        default none."""
        return {}

    def plot_run(self, run_dir: Path, out_dir: Path) -> list[Path]:
        """The task's own figures of a run directory (``curve.csv``, ``theta.npy``) written into
        ``out_dir``; returns the files written. Default: none (``pi2 plot`` draws the learning
        curve and the end-effector paths of every task)."""
        return []

    def describe(self) -> str:
        lay = self.layout
        return (f"{lay.n_dof} DOF x {lay.n_basis} kernels, {lay.duration:g} s at dt={lay.dt:g} "
                f"(N={lay.n_steps})")
