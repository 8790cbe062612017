"""``phantom-gains``: a 3-DOF Phantom-like arm learns its trajectory *and* its gain schedule (Figs. 3–4).

Model: :mod:`tasks.phantom_model`. Policy: 6 DMP DOFs of 15 kernels — DOFs 0–2 the joint targets
``q_des`` (rad), DOFs 3–5 the proportional gains in log units, ``y = log10 K_p`` (so one
control-cost matrix ``R`` fits both: a unit of θ moves either a joint target or a gain by a similar
relative amount). The servo of joint j applies ``K_p (q_des − q) + K_d (q̇_des − q̇)`` with
``K_p = 10^clip(y, 1, 3)`` (10…1000 Nm/rad) and ``K_d = ξ √K_p`` (``ξ`` = :data:`XI`); open loop
through affine-gain actuators. The gain DOFs use a stiffer transformation system
(:class:`GainScheduleDMP`, ``α_z = 100``) so that a gain schedule can rise and fall within ~0.1 s;
the trajectory DOFs and the canonical system (the basis PI² uses) are the pinned ones of pi2_dist/core/dmp.py.

Movement: 1.0 s from ``Q_START`` to ``Q_GOAL`` (a yaw sweep); the tip must pass the via-point
``FK(Q_VIA)`` at ``t = 0.5 s``. Initial policy (hand-made): the trajectory DOFs are the
least-squares DMP fit of a joint path through ``Q_VIA`` at 0.5 s (:func:`via_target`: minimum jerk
start→goal plus a ``sin²`` bump), the gains constant at the floor, ``K_p = 10`` (θ = 0,
``y0 = goal = 1``). So compliant, the arm lags its reference and misses the via-point by ~4 cm.

Why gains matter here: every rollout is executed with the same controls under three values of the
joints' viscous friction (:data:`CONDITIONS`: 0.01/0.2/0.4 Nm s/rad — a cable drive's friction is
not well known), and the via-point and goal terms are averaged over them. In a deterministic
simulation one friction value could be compensated exactly by reshaping ``q_des``; with several,
only stiffness reduces the spread, so PI² has to trade compliance against accuracy where accuracy
is asked for (friction acts only while moving, so holding the goal needs little stiffness) — the
situation of Buchli et al. 2011.

Costs (:class:`GainScheduleCost`, from recorded signals)::

    q_t   = W_GAIN · Σ_j K_p,j(t) / K_max                         compliance: low gains
    q_via = W_VIA · |tip(t_via) − via|²                             (at the via-point step)
    φ     = W_GOAL · |tip(T) − FK(Q_GOAL)|² + W_GOAL_VEL · |q̇(T)|²
    control: ½ θᵀRθ per step, R = CONTROL_WEIGHT · I (the learner adds it)

Metrics: ``via_error`` (m), ``goal_error`` (m), ``gain_ratio`` (mean K_p over all joints within
±:data:`WINDOW` s of the via-point time, divided by the mean outside that window), ``mean_gain``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pi2_dist.core.dmp import DMP, Trajectory
from pi2_dist.core.registry import register
from pi2_dist.core.task import Layout, Marker, RenderSpec, RenderView, Signals, Task

from . import phantom_model as pm

DURATION, DT = 1.0, 0.01
SUBSTEPS = int(round(DT / pm.TIMESTEP))
N_BASIS = 15
Q_START = np.array([-0.6, 0.4, -1.0])
Q_GOAL = np.array([0.6, 0.4, -1.0])
Q_VIA = np.array([0.0, 0.8, -1.2])
VIA_TIME = 0.5
WINDOW = 0.1
LOG_K0 = 1.0
LOG_KMIN, LOG_KMAX = 1.0, 3.0
XI = 0.4  # K_d = XI·sqrt(K_p), in sqrt(kg m²)
GAIN_ALPHA_Z = 100.0

#: (payload kg, viscous joint friction Nm s/rad): every rollout runs once per condition (costs averaged)
CONDITIONS = ((0.0, 0.01), (0.0, 0.2), (0.0, 0.4))

W_GAIN = 10.0
W_VIA = 1e7
W_GOAL = 3e3
W_GOAL_VEL = 10.0
CONTROL_WEIGHT = 1e-7


class GainScheduleDMP(DMP):
    """The task's 6-DOF DMP: the pinned DMP for the trajectory DOFs; the gain DOFs use a
    stiffer transformation system (``α_z`` = :data:`GAIN_ALPHA_Z`, ``β_z = α_z/4``) so a gain
    schedule can rise and fall within ~0.1 s instead of ~0.4 s. Their forcing is scaled by
    ``α_z β_z / (α_z⁰ β_z⁰)`` so a unit of θ moves the output by the same amount at steady state
    in every DOF. The canonical system, and so the basis ``g`` PI² uses, is the shared one."""

    def __init__(self, y0, goal, *, n_gain: int, **kw) -> None:
        super().__init__(y0, goal, **kw)
        D = self.n_dof
        az = np.full(D, self.alpha_z)
        az[D - n_gain:] = GAIN_ALPHA_Z
        bz = az / 4.0
        self._scale = (az * bz) / (self.alpha_z * self.beta_z)
        self.alpha_z, self.beta_z = az, bz  # (D,): broadcast over (K,D) in integrate()

    def forcing(self, params: np.ndarray) -> np.ndarray:
        return super().forcing(params) * self._scale


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Tip position ``(...,3)`` for joint angles ``q (...,3)`` (yaw, shoulder, elbow)."""
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    r = pm.L1 * np.cos(q1) + pm.L2 * np.cos(q1 + q2)
    z = pm.L1 * np.sin(q1) + pm.L2 * np.sin(q1 + q2)
    return np.stack([r * np.cos(q0), r * np.sin(q0), z], axis=-1)


VIA_POINT = forward_kinematics(Q_VIA)
GOAL_POINT = forward_kinematics(Q_GOAL)


def gains(y_log: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K_p, K_d`` (same shape as ``y_log``) from the gain DMP output in log10 units."""
    kp = 10.0 ** np.clip(y_log, LOG_KMIN, LOG_KMAX)
    return kp, XI * np.sqrt(kp)


def _per_condition(a: np.ndarray) -> np.ndarray:
    """``(K,N,P,3)`` as recorded in simulation; a robot's single run ``(K,N,3)`` is one condition."""
    a = np.asarray(a)
    return a if a.ndim == 4 else a[:, :, None]


class GainScheduleCost:
    """Cost terms from the signals ``tip (K,N,P,3)`` (P conditions; ``(K,N,3)``: one, as a robot
    records it), ``kp (K,N,3)``, ``qvel (K,N,P,3)`` (or ``(K,N,3)``)."""

    def __init__(self, dt: float = DT) -> None:
        self.dt = float(dt)
        self.via_step = int(round(VIA_TIME / dt)) - 1  # outputs are at times (t+1)·dt
        t = (np.arange(int(round(DURATION / dt))) + 1) * dt
        self.window = np.abs(t - VIA_TIME) <= WINDOW + 1e-9

    def __call__(self, s: Signals) -> tuple[np.ndarray, np.ndarray]:
        q = W_GAIN * np.sum(s["kp"], axis=-1) / 10.0**LOG_KMAX
        q = q.copy()
        q[:, self.via_step] += W_VIA * self.via_sq_error(s)
        tip, qvel = _per_condition(s["tip"]), _per_condition(s["qvel"])
        goal = np.sum((tip[:, -1] - GOAL_POINT) ** 2, axis=-1).mean(axis=-1)
        phi = W_GOAL * goal + W_GOAL_VEL * np.sum(qvel[:, -1] ** 2, axis=-1).mean(axis=-1)
        return q, phi

    def via_sq_error(self, s: Signals) -> np.ndarray:
        """Squared via-point error ``(K,)``, averaged over the conditions."""
        return np.sum((_per_condition(s["tip"])[:, self.via_step] - VIA_POINT) ** 2, axis=-1).mean(axis=-1)

    def metrics(self, s: Signals) -> dict[str, np.ndarray]:
        kp, tip = s["kp"], _per_condition(s["tip"])
        inside = _row_means(kp[:, self.window])
        outside = _row_means(kp[:, ~self.window])
        via = np.linalg.norm(tip[:, self.via_step] - VIA_POINT, axis=-1)  # (K,P)
        return {"via_error": via.mean(axis=-1), "via_error_max": via.max(axis=-1),
                "goal_error": np.linalg.norm(tip[:, -1] - GOAL_POINT, axis=-1).mean(axis=-1),
                "gain_ratio": inside / outside, "mean_gain": _row_means(kp)}


def _row_means(a: np.ndarray) -> np.ndarray:
    """The mean of each rollout's entries, ``(K,)``, the same bits whatever K: one contiguous row at a
    time (numpy's ``mean(axis=(1, 2))`` sums a batch of K rows in another order than a batch of one,
    and a metric that depends on how rollouts were batched would make honest workers disagree)."""
    rows = np.ascontiguousarray(a).reshape(len(a), -1)
    return np.array([r.mean() for r in rows])


def via_target(n_steps: int = int(round(DURATION / DT)), dt: float = DT) -> np.ndarray:
    """Hand-designed joint path ``(N,3)`` through ``Q_VIA`` at ``VIA_TIME``: the minimum-jerk
    start→goal path plus a ``sin²`` bump that puts it on ``Q_VIA`` at mid-movement."""
    s = (np.arange(n_steps) + 1) * dt / DURATION
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    bump = np.sin(np.pi * s) ** 2
    return (Q_START + (Q_GOAL - Q_START) * mj[:, None]
            + (Q_VIA - 0.5 * (Q_START + Q_GOAL)) * bump[:, None])


class PhantomGains(Task):
    name = "phantom-gains"
    description = "3-DOF Phantom arm, via-point with learned gain schedule (paper Figs. 3-4), MuJoCo"
    tags = ("robot", "paper", "mujoco", "variable-impedance")
    open_loop = True

    def __init__(self, *, sigma_traj: float = 20.0, sigma_gain: float = 150.0) -> None:
        self.layout = Layout(n_dof=6, n_basis=N_BASIS, duration=DURATION, dt=DT)
        y0 = np.concatenate([Q_START, np.full(3, LOG_K0)])
        goal = np.concatenate([Q_GOAL, np.full(3, LOG_K0)])
        self._dmp = GainScheduleDMP(y0, goal, n_gain=3, n_basis=N_BASIS, duration=DURATION, dt=DT)
        self._cost = GainScheduleCost()
        self._sigma = np.array([sigma_traj] * 3 + [sigma_gain] * 3, dtype=float)
        from .quadruped_gap import fit_theta

        self._theta0 = np.zeros((6, N_BASIS))  # gain DOFs: θ = 0, constant gains
        traj_dmp = DMP(Q_START, Q_GOAL, n_basis=N_BASIS, duration=DURATION, dt=DT)  # = DOFs 0-2
        self._theta0[:3] = fit_theta(traj_dmp, via_target())
        self._sim = None

    def xml(self, condition: tuple[float, float] = CONDITIONS[0]) -> str:
        return pm.model_xml(via_point=tuple(VIA_POINT), payload=condition[0], friction=condition[1])

    def model(self, condition: tuple[float, float] = CONDITIONS[0]):
        import mujoco

        return mujoco.MjModel.from_xml_string(self.xml(condition))

    def simulators(self) -> list:
        """One :class:`~pi2_dist.sim.mjsim.Simulator` per condition."""
        if self._sim is None:
            from pi2_dist.sim.mjsim import Simulator

            self._sim = [Simulator(self.model(c)) for c in CONDITIONS]
        return self._sim

    def initial_qpos(self) -> np.ndarray:
        return Q_START.copy()

    # --- policy -----------------------------------------------------------------------------
    def dmp(self) -> DMP:
        return self._dmp

    def initial_theta(self) -> np.ndarray:
        return self._theta0.copy()

    def sigma0(self) -> np.ndarray:
        return self._sigma.copy()

    def control_cost_matrix(self) -> np.ndarray:
        return CONTROL_WEIGHT * np.eye(N_BASIS)

    def card(self) -> dict:
        """Task card (docs/protocol.md, "phantom-gains"): the three friction conditions' MJCF, the gain
        schedule's constants, the cost weights; DOFs 3-5 scale their forcing (GainScheduleDMP)."""
        c = self._cost
        return {"dmp": {"forcing_scale": self._dmp._scale},
                "execution": {"kind": "mujoco-gain-schedule", "mjcf": [self.xml(k) for k in CONDITIONS],
                              "substeps": SUBSTEPS, "initial_qpos": Q_START,
                              "params": {"log_kp_min": LOG_KMIN, "log_kp_max": LOG_KMAX, "xi": XI,
                                         "tip_sensor": "tip_pos"}},
                "cost": {"kind": "phantom-gains", "params": {
                    "w_gain": W_GAIN, "kp_max": 10.0**LOG_KMAX, "w_via": W_VIA, "via_point": VIA_POINT,
                    "via_step": c.via_step, "goal_point": GOAL_POINT, "w_goal": W_GOAL, "w_goal_vel": W_GOAL_VEL,
                    "window": c.window}},
                "metrics": ["via_error", "via_error_max", "goal_error", "gain_ratio", "mean_gain"],
                "curve": {m: m for m in ("via_error", "via_error_max", "goal_error", "gain_ratio", "mean_gain")}}

    # --- execution ----------------------------------------------------------------------------
    def controls(self, traj: Trajectory) -> np.ndarray:
        """Actuator controls per simulation step ``(K, N·SUBSTEPS, 9)``: for each joint
        ``(ff, K_p, K_d)`` with ``ff = K_p q_des + K_d q̇_des`` (DMP output held 10 ms)."""
        y = np.nan_to_num(traj.y, nan=0.0, posinf=0.0, neginf=0.0)
        yd = np.nan_to_num(traj.yd, nan=0.0, posinf=0.0, neginf=0.0)
        kp, kd = gains(y[..., 3:])
        ff = kp * y[..., :3] + kd * yd[..., :3]
        u = np.stack([ff, kp, kd], axis=-1).reshape(y.shape[0], y.shape[1], 9)
        return np.repeat(u, SUBSTEPS, axis=1)

    def execute(self, traj: Trajectory, *, threads: int = 1) -> tuple[Signals, np.ndarray]:
        u = self.controls(traj)
        runs = [sim.run(u, state0=sim.initial_state(qpos=self.initial_qpos()), threads=threads,
                        record_every=SUBSTEPS) for sim in self.simulators()]
        kp, _ = gains(traj.y[..., 3:])
        signals = {"tip": np.stack([r.sensor("tip_pos") for r in runs], axis=2),  # (K,N,P,3)
                   "qpos": np.stack([r.qpos for r in runs], axis=2),
                   "qvel": np.stack([r.qvel for r in runs], axis=2),
                   "q_des": traj.y[..., :3], "kp": kp}
        ok = np.all([r.ok for r in runs], axis=0)
        ok &= np.all(np.isfinite(traj.y), axis=(1, 2)) & np.all(np.isfinite(traj.yd), axis=(1, 2))
        return signals, ok

    def robot_reference(self, traj: Trajectory, k: int) -> dict:
        """Rollout ``k`` of ``traj`` for a robot (docs/robots.md §5): joint targets from DOFs 0–2 and the
        gain schedule from DOFs 3–5 as ``gains = {"kp", "kd"}`` ``(N,3)`` (Nm/rad, Nm s/rad), applied as
        ``K_p (q − q_meas) + K_d (q̇ − q̇_meas)``. A robot runs it once, under its own friction (one
        condition), and records ``tip (N,3)`` (m, in the model's base frame), ``qvel (N,3)`` and
        ``kp (N,3)`` (the gains it applied, after any clipping of its own)."""
        kp, kd = gains(traj.y[k, :, 3:])
        return {"home": Q_START.copy(), "q": traj.y[k, :, :3], "qd": traj.yd[k, :, :3], "qdd": traj.ydd[k, :, :3],
                "gains": {"kp": kp, "kd": kd}}

    def render_spec(self, theta: np.ndarray) -> RenderSpec:
        """The noiseless rollout of ``theta (D,B)`` under the largest friction, seen from the side."""
        sim = self.simulators()[-1]
        traj = self._dmp.run(np.asarray(theta, float)[None])
        return RenderSpec(sim.model, sim.initial_state(qpos=self.initial_qpos()), self.controls(traj)[0], "side")

    def render_view(self) -> RenderView:
        """Via-point (red) and goal (green) of the tip, the tip's path, seen from behind the base and above."""
        via, goal = (tuple(float(v) for v in forward_kinematics(q)) for q in (Q_VIA, Q_GOAL))
        return RenderView(markers=(Marker(via, (0.014, 0.0, 0.0), (0.9, 0.1, 0.1, 0.7)),
                                   Marker(goal, (0.012, 0.0, 0.0), (0.1, 0.65, 0.1, 0.7))),
                          trace="tip", trace_rgba=(0.95, 0.55, 0.05, 1.0), trace_width=0.003, free_camera=True,
                          lookat=(0.28, 0.0, -0.02), distance=0.8, azimuth=60.0, elevation=-50.0)

    def render_caption(self, metrics: dict[str, float]) -> str:
        v, r = metrics.get("via_error"), metrics.get("gain_ratio")
        if v is None or r is None:
            return ""
        return f"via-point error {1000 * v:.1f} mm (3 frictions), gains near/away from it x{r:.2f}"

    # --- cost -------------------------------------------------------------------------------
    def cost(self, signals: Signals) -> tuple[np.ndarray, np.ndarray]:
        return self._cost(signals)

    def metrics(self, signals: Signals) -> dict[str, np.ndarray]:
        return self._cost.metrics(signals)

    # --- figures ------------------------------------------------------------------------------
    def plot_run(self, run_dir: Path, out_dir: Path) -> list[Path]:
        """The learning curve with the gain ratio, and the gain schedules of θ₀ and the learned θ."""
        from .robot_plots import plot_curve

        run_dir, out_dir = Path(run_dir), Path(out_dir)
        written = [plot_curve(self, run_dir, out_dir / "phantom-curve.png", metric="gain_ratio",
                              label="gain ratio near/away via-point", log_cost=True)]
        if (run_dir / "theta.npy").is_file():
            written.append(self.plot_schedules(self.initial_theta(), np.load(run_dir / "theta.npy"),
                                               out_dir / "phantom-gains.png"))
        return written

    def plot_schedules(self, theta0, theta1, out: Path, extra: list | None = None) -> Path:
        """Fig. 4: per joint, the trajectory (top) and the gain schedule K_p (bottom), initial dashed,
        learned solid; the via-point time and window shaded. ``extra``: more learned θ (thin lines)."""
        from .robot_plots import noiseless_signals, pyplot

        plt = pyplot()
        fig, axes = plt.subplots(2, 3, figsize=(10, 5), sharex=True)
        t = (np.arange(self.layout.n_steps) + 1) * self.layout.dt
        for k, theta in enumerate([theta0, theta1] + list(extra or [])):
            traj, sig = noiseless_signals(self, theta)
            style = "--" if k == 0 else "-"
            lw = 1.5 if k <= 1 else 0.6
            alpha = 1.0 if k <= 1 else 0.5
            for j in range(3):
                axes[0, j].plot(t, sig["qpos"][0, :, 0, j], style, color="C0", lw=lw, alpha=alpha)
                axes[1, j].plot(t, sig["kp"][0, :, j], style, color="C3", lw=lw, alpha=alpha)
        for j, name in enumerate(("yaw", "shoulder", "elbow")):
            for i in range(2):
                axes[i, j].axvspan(VIA_TIME - WINDOW, VIA_TIME + WINDOW, color="0.9")
                axes[i, j].axvline(VIA_TIME, color="0.5", lw=0.8)
                axes[i, j].grid(alpha=0.3)
            axes[0, j].plot(VIA_TIME, Q_VIA[j], "o", color="k", ms=4)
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


register("phantom-gains", PhantomGains, description=PhantomGains.description, tags=PhantomGains.tags)
