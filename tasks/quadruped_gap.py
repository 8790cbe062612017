"""``quadruped-gap``: a 12-DOF quadruped learns to jump over a gap in the floor (paper Fig. 2).

Model: :mod:`tasks.quadruped_model` (MJCF generated in code; loads offline). Policy: one DMP per
joint (12 DOF), its output is the target of the joint's PD position servo; the servos' torque is
clamped to ±8 Nm. The DMP runs at ``dt = 10 ms`` for 1 s; MuJoCo steps at 2 ms (the target is held
for 5 steps), open loop, batched with :class:`pi2_dist.sim.mjsim.Simulator`. An optional settling
phase (``SETTLE`` s, none by default) simulates on after the movement with the servos holding the DMP's
last target; the signals then cover it too, its step terms are summed into the terminal term ``settle``,
and the terminal terms and the metrics are read at its end.

The hand-made start (:func:`hand_jump`): a crouch-then-extend profile as keyframes of the hip and knee
targets (front and hind legs separately), linearly interpolated at 10 ms; θ₀ is the least-squares fit
of the DMP (start = goal = the standing pose) to that target trajectory (:func:`fit_theta`, exact
because the DMP output is affine in θ; RMS error 0.09 rad, the 30 ms push corners are smoothed). The
keyframe values came from a short CMA-ES search over the keyframes for a long upright jump (0.58 m);
the push was then weakened by hand (extension at 94 % of the way from the crouch) until the jump
*barely* crosses: the front legs land beyond the gap, the hind feet stay on the near edge (trunk
travel 0.38 m, rearmost foot 7.5 cm short of the far edge, ``clears_gap = 0``).

Costs (:class:`GapJumpCost`, from recorded signals only — a robot recording the same signals reuses
it): per step, effort ``Σ τ²/(12 τ_max²)`` and a tilt term ``1 − z_trunk·ẑ``, and a heavy term
``W_PIT · depth`` for every 10 ms in which any tracked body point (feet, knees, trunk corners) is
below the floor's top, i.e. in the gap — touching the pit bottom or the edge's face; terminal:
``−W_DIST · jump distance`` (trunk x travel, m), ``W_LAND`` per m a foot rests short of the far
edge (+2 cm), and final tilt and crouch. Metrics: ``jump_distance`` (m), ``clears_gap`` (1 when no
body point ever entered the gap, all four feet are beyond it at the end and the trunk is upright and
at rest: below 0.3 m/s),
``hind_margin`` (m beyond the far edge of the rearmost foot at the end), ``in_gap`` (s spent with a
body point in the gap).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pi2_dist.core.dmp import DMP, Trajectory
from pi2_dist.core.registry import register
from pi2_dist.core.task import Layout, Marker, RenderSpec, RenderView, Signals, Task

from . import quadruped_model as qm

GAP = 0.10  # m
START_X = -0.20  # trunk x at rest: front feet 8 cm before the edge
STAND = np.tile([0.0, -0.6, 1.2], 4)  # (12,) abduction, hip, knee per leg (FL FR HL HR)
DURATION, DT = 1.0, 0.01
SETTLE = 0.0  # s simulated after the movement, the servos holding the DMP's last target (0: none)
SUBSTEPS = int(round(DT / qm.TIMESTEP))
N_BASIS = 15
POINTS = [f"{leg}_{p}_pos" for leg in qm.LEGS for p in ("knee", "foot")] + [f"corner{i}_pos" for i in range(4)]
FEET = [f"{leg}_foot_pos" for leg in qm.LEGS]

# cost weights (pinned; see docs/results.md)
W_EFFORT = 1.0
W_TILT = 5.0
W_PIT = 2000.0  # per m of depth below the floor, per 10 ms step
PIT_CAP = float("inf")  # m: depth beyond which the pit term stops growing (inf: linear in the depth)
W_DIST = 500.0  # per m of jump
W_LAND = 2000.0  # per m a foot stops short of the far edge (+2 cm)
W_FINAL_TILT = 1000.0
W_FINAL_SPEED = 200.0  # per m/s of trunk speed at the end (landed and settled)
SPEED_FREE = 0.0  # m/s of final trunk speed not penalized
ABD_SIGMA = 1.0  # exploration of the abduction joints relative to σ (hip and knee: 1)
W_FINAL_HEIGHT = 500.0  # per m the trunk ends below 0.18 m (fallen or crouched)
CONTROL_WEIGHT = 1e-9

# Hand-made jump keyframes: (time s, hip, knee) for the front (F) and the hind (H) legs.
HAND_JUMP = {
    "F": [(0.0, -0.6, 1.2), (0.25, -1.23, 2.10), (0.28, 0.28, 0.84), (0.40, -0.88, 1.37), (1.0, -0.6, 1.2)],
    "H": [(0.0, -0.6, 1.2), (0.25, -1.23, 2.10), (0.28, 0.79, 1.12), (0.42, -0.88, 1.37), (1.0, -0.6, 1.2)],
}


def hand_jump(keys: dict = HAND_JUMP, n_steps: int | None = None, dt: float = DT) -> np.ndarray:
    """Target joint trajectory ``(N,12)`` at times ``(t+1)·dt`` from hip/knee keyframes (``N`` steps of
    the task's duration unless given; the standing pose after the last keyframe)."""
    n_steps = int(round(DURATION / dt)) if n_steps is None else int(n_steps)
    t = (np.arange(n_steps) + 1) * dt
    out = np.tile(STAND, (n_steps, 1))
    for li, leg in enumerate(qm.LEGS):
        kf = np.array(keys[leg[0]], dtype=float)
        out[:, 3 * li + 1] = np.interp(t, kf[:, 0], kf[:, 1])
        out[:, 3 * li + 2] = np.interp(t, kf[:, 0], kf[:, 2])
    return out


def fit_theta(dmp: DMP, target: np.ndarray, ridge: float = 1e-9) -> np.ndarray:
    """θ ``(D,B)`` whose DMP output is the least-squares fit of ``target (N,D)``.

    The output is affine in θ and the unit responses are the same for every DOF, so this is one
    ``(N,B)`` least-squares problem with ``D`` right-hand sides.
    """
    D, B, N = dmp.n_dof, dmp.n_basis, dmp.n_steps
    free = dmp.run(np.zeros((D, B))).y[0]  # (N,D)
    unit = DMP(np.zeros(B), np.zeros(B), n_basis=B, duration=dmp.duration, dt=dmp.dt,
               alpha_z=dmp.alpha_z, beta_z=dmp.beta_z, alpha_x=dmp.alpha_x, tau=dmp.tau)
    # response of y to θ = e_b, for all b at once (B "DOFs", each driven by one kernel)
    A = unit.integrate((unit.g[None] * 1.0)).y[0]  # (N,B): column b = response to kernel b
    lhs = A.T @ A + ridge * np.trace(A.T @ A) * np.eye(B)
    return np.linalg.solve(lhs, A.T @ (target - free)).T


class GapJumpCost:
    """Cost terms of the gap jump from recorded signals (see the module docstring).

    Signals: ``trunk_pos (K,N,3)``, ``trunk_z (K,N,3)`` (trunk z axis in the world), ``low_z (K,N)``
    (lowest tracked body point over the step's substeps, m), ``feet_x (K,N,4)``, ``torque (K,N,12)``.
    """

    def __init__(self, *, gap: float = GAP, start_x: float = START_X, dt: float = DT,
                 n_move: int | None = None) -> None:
        self.gap, self.start_x, self.dt = float(gap), float(start_x), float(dt)
        self.n_move = int(round(DURATION / self.dt)) if n_move is None else int(n_move)

    def distance(self, s: Signals) -> np.ndarray:
        return s["trunk_pos"][:, -1, 0] - self.start_x

    def terms(self, s: Signals) -> dict[str, np.ndarray]:
        """The cost's terms: step terms ``effort``, ``tilt``, ``pit`` ``(K,N)`` of the movement's ``N``
        steps, terminal terms ``settle`` (the step terms of the settling steps after the movement,
        summed), ``distance`` (negative: the reward), ``land``, ``final_tilt``, ``final_height``,
        ``final_speed`` ``(K,)``, the terminal ones read at the end of the recording."""
        tau = s["torque"]
        short = np.maximum(0.0, self.gap + 0.02 - s["feet_x"][:, -1]).sum(axis=-1)
        speed = np.linalg.norm(s["trunk_vel"][:, -1], axis=-1)
        effort = W_EFFORT * np.sum(tau**2, axis=-1) / (tau.shape[-1] * qm.TORQUE**2)
        tilt = W_TILT * (1.0 - s["trunk_z"][..., 2])
        pit = W_PIT * np.minimum(PIT_CAP, np.maximum(0.0, -s["low_z"]))
        n = self.n_move
        return {"effort": effort[:, :n], "tilt": tilt[:, :n], "pit": pit[:, :n],
                "settle": np.sum(effort[:, n:] + tilt[:, n:] + pit[:, n:], axis=1),
                "distance": -W_DIST * self.distance(s),
                "land": W_LAND * short,
                "final_tilt": W_FINAL_TILT * (1.0 - s["trunk_z"][:, -1, 2]),
                "final_height": W_FINAL_HEIGHT * np.maximum(0.0, 0.18 - s["trunk_pos"][:, -1, 2]),
                "final_speed": W_FINAL_SPEED * np.maximum(0.0, speed - SPEED_FREE)}

    def __call__(self, s: Signals) -> tuple[np.ndarray, np.ndarray]:
        t = self.terms(s)
        q = t["effort"] + t["tilt"] + t["pit"]
        phi = t["settle"] + t["distance"] + t["land"] + t["final_tilt"] + t["final_height"] + t["final_speed"]
        return q, phi

    def metrics(self, s: Signals) -> dict[str, np.ndarray]:
        in_gap = np.sum(s["low_z"] < -0.005, axis=1) * self.dt
        hind = np.min(s["feet_x"][:, -1], axis=-1) - self.gap
        upright = s["trunk_z"][:, -1, 2] > 0.9
        speed = np.linalg.norm(s["trunk_vel"][:, -1], axis=-1)
        clears = (in_gap == 0) & (hind > 0) & upright & (speed < 0.3)
        return {"jump_distance": self.distance(s), "clears_gap": clears.astype(float),
                "hind_margin": hind, "in_gap": in_gap, "final_speed": speed}


class QuadrupedGap(Task):
    name = "quadruped-gap"
    description = "12-DOF quadruped jumps a gap (paper Fig. 2), MuJoCo"
    tags = ("robot", "paper", "mujoco", "quadruped")
    open_loop = True

    def __init__(self, *, gap: float = GAP, sigma: float = 90.0) -> None:
        self.gap = float(gap)
        self.layout = Layout(n_dof=12, n_basis=N_BASIS, duration=DURATION, dt=DT)
        self._dmp = DMP(STAND, STAND, n_basis=N_BASIS, duration=DURATION, dt=DT)
        self._theta0 = fit_theta(self._dmp, hand_jump())
        self._cost = GapJumpCost(gap=self.gap)
        self.settle_steps = int(round(SETTLE / DT))
        self._sigma = float(sigma)
        self._sim = None

    # --- model ------------------------------------------------------------------------------
    def xml(self) -> str:
        return qm.model_xml(gap=self.gap, start_x=START_X)

    def model(self):
        import mujoco

        return mujoco.MjModel.from_xml_string(self.xml())

    def simulator(self):
        if self._sim is None:
            from pi2_dist.sim.mjsim import Simulator

            self._sim = Simulator(self.model())
        return self._sim

    def initial_qpos(self) -> np.ndarray:
        m = self.simulator().model
        qpos = m.qpos0.copy()
        qpos[7:] = STAND
        return qpos

    # --- policy -----------------------------------------------------------------------------
    def dmp(self) -> DMP:
        return self._dmp

    def initial_theta(self) -> np.ndarray:
        return self._theta0.copy()

    def sigma0(self) -> np.ndarray:
        sig = np.full(12, self._sigma)
        sig[0::3] *= ABD_SIGMA
        return sig

    def control_cost_matrix(self) -> np.ndarray:
        return CONTROL_WEIGHT * np.eye(N_BASIS)

    def card(self) -> dict:
        """Task card (docs/protocol.md, "quadruped-gap"): the MJCF, the start pose, the settling steps
        after the movement and the cost weights.
        The cost's formula is described in words only (tasks/quadruped_gap.py GapJumpCost), so the
        docs' example workers decline this task."""
        return {"execution": {"kind": "mujoco-quadruped", "mjcf": [self.xml()], "substeps": SUBSTEPS,
                              "initial_qpos": self.initial_qpos(),
                              "params": {"points": POINTS, "feet": FEET, "joints": list(qm.joint_names()),
                                         "settle_steps": self.settle_steps}},
                "cost": {"kind": "quadruped-gap", "params": {
                    "gap": self.gap, "start_x": START_X, "torque_max": qm.TORQUE, "w_effort": W_EFFORT,
                    "w_tilt": W_TILT, "w_pit": W_PIT, "w_dist": W_DIST, "w_land": W_LAND,
                    "w_final_tilt": W_FINAL_TILT, "w_final_speed": W_FINAL_SPEED, "w_final_height": W_FINAL_HEIGHT,
                    "pit_cap": PIT_CAP if np.isfinite(PIT_CAP) else None,  # None: the pit term is uncapped
                    "speed_free": SPEED_FREE}},
                "metrics": ["jump_distance", "clears_gap", "hind_margin", "in_gap", "final_speed"],
                "curve": {m: m for m in ("jump_distance", "clears_gap", "hind_margin", "in_gap", "final_speed")}}

    # --- execution ----------------------------------------------------------------------------
    def controls(self, traj: Trajectory) -> np.ndarray:
        """Servo targets per simulation step ``(K, (N+H)·SUBSTEPS, 12)``: the DMP output held 10 ms,
        then its last target held for the ``H`` settling steps."""
        y = np.nan_to_num(traj.y, nan=0.0, posinf=0.0, neginf=0.0)
        y = np.concatenate([y, np.repeat(y[:, -1:], self.settle_steps, axis=1)], axis=1)
        return np.repeat(y, SUBSTEPS, axis=1)

    def execute(self, traj: Trajectory, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        """Signals of the movement's ``N`` steps and the ``H`` settling steps after it, ``(K, N+H, ...)``."""
        s0 = self.simulator().initial_state(qpos=self.initial_qpos())
        signals, ok = self.record(self.controls(traj), s0, threads=threads)
        return signals, ok & np.all(np.isfinite(traj.y), axis=(1, 2))

    def record(self, ctrl: np.ndarray, state0: np.ndarray, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        """Simulate servo targets ``ctrl (K,S,12)`` from ``state0`` (one state, or one per row) and
        record the cost's signals at the end of each 10 ms step; ``(K,)`` False where it diverged."""
        res = self.simulator().run(ctrl, state0=state0, threads=threads, record_every=1)
        K, N = ctrl.shape[0], ctrl.shape[1] // SUBSTEPS
        last = np.arange(SUBSTEPS - 1, N * SUBSTEPS, SUBSTEPS)  # state at the end of each 10 ms step
        pts = np.stack([res.sensor(p) for p in POINTS], axis=2)  # (K,S,P,3)
        low_z = np.min(pts[..., 2], axis=2).reshape(K, N, SUBSTEPS).min(axis=2)
        signals = {
            "trunk_pos": res.sensor("trunk_pos")[:, last],
            "trunk_z": res.sensor("trunk_z")[:, last],
            "trunk_vel": res.sensor("trunk_vel")[:, last],
            "low_z": low_z,
            "feet_x": np.stack([res.sensor(f)[:, last, 0] for f in FEET], axis=2),
            "torque": np.concatenate([res.sensor(f"{j}_frc")[:, last] for j in qm.joint_names()], axis=2),
            "qpos": res.qpos[:, last],
        }
        return signals, res.ok

    def render_spec(self, theta: np.ndarray) -> RenderSpec:
        """The noiseless rollout of ``theta (D,B)`` seen from the side."""
        sim = self.simulator()
        traj = self._dmp.run(np.asarray(theta, float)[None])
        return RenderSpec(sim.model, sim.initial_state(qpos=self.initial_qpos()), self.controls(traj)[0], "side")

    def render_view(self) -> RenderView:
        """The gap's edges striped on the floor, the trunk's path, a camera following the trunk along x."""
        edge = (0.006, 0.6, 0.002)
        marks = tuple(Marker((x, 0.0, 0.0), edge, (1.0, 0.8, 0.0, 1.0), "box") for x in (-0.006, self.gap + 0.006))
        return RenderView(markers=marks, trace="trunk", trace_rgba=(0.1, 0.3, 0.9, 1.0), trace_width=0.006,
                          track="trunk", track_axes="x", lookat=(0.0, 0.0, 0.1), distance=1.6, azimuth=60.0,
                          elevation=-38.0)

    def render_caption(self, metrics: dict[str, float]) -> str:
        d, c = metrics.get("jump_distance"), metrics.get("clears_gap")
        if d is None or c is None:
            return ""
        return f"jump {100 * d:.0f} cm, {'clears' if c > 0.5 else 'does not clear'} the {100 * self.gap:.0f} cm gap"

    # --- cost -------------------------------------------------------------------------------
    def cost(self, signals: Signals) -> tuple[np.ndarray, np.ndarray]:
        return self._cost(signals)

    def metrics(self, signals: Signals) -> dict[str, np.ndarray]:
        return self._cost.metrics(signals)

    # --- figures ------------------------------------------------------------------------------
    def plot_run(self, run_dir: Path, out_dir: Path) -> list[Path]:
        """The learning curve with the jump distance, and the trunk paths of θ₀ and the learned θ."""
        from .robot_plots import plot_curve

        run_dir, out_dir = Path(run_dir), Path(out_dir)
        written = [plot_curve(self, run_dir, out_dir / "quadruped-curve.png", metric="jump_distance",
                              label="jump distance (m)")]
        if (run_dir / "theta.npy").is_file():
            written.append(self.plot_paths({"initial (hand-made)": self.initial_theta(),
                                            "learned": np.load(run_dir / "theta.npy")}, out_dir / "quadruped-path.png"))
        return written

    def plot_paths(self, thetas: dict, out: Path) -> Path:
        """Side view: trunk path and final feet of each θ (label → ``(D,B)``; the first dashed), the gap drawn."""
        from .robot_plots import noiseless_signals, pyplot

        plt = pyplot()
        fig, ax = plt.subplots(figsize=(6, 3))
        gap, depth = self.gap, qm.PIT_DEPTH
        ax.fill_between([-0.6, 0.0], -depth - 0.03, 0.0, color="0.6")
        ax.fill_between([gap, 1.2], -depth - 0.03, 0.0, color="0.6")
        ax.fill_between([0.0, gap], -depth - 0.03, -depth, color="C3", alpha=0.6)
        for (label, theta), style in zip(thetas.items(), ("--", "-")):
            _, sig = noiseless_signals(self, theta)
            m = self.metrics(sig)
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


register("quadruped-gap", QuadrupedGap, description=QuadrupedGap.description, tags=QuadrupedGap.tags)
