"""``--robot sim``: the reference robot driver, a task's MuJoCo arm stepped in wall-clock time.

It drives the arm the task gives as its :meth:`~pi2_dist.core.task.Task.robot_model` (the MuJoCo
via-point arms give theirs: position servos at ``h = 2 ms``, ``substeps`` per policy step) the way
a robot is driven: the reference arrives as joint targets at the task's rate, the servo target is
interpolated linearly
between samples, each policy step is paced to the wall clock (``sleep`` until ``(t+1)·dt`` after the
start), the motors saturate at the torque limit, and the recorded signals carry sensor noise
(encoders ``qpos``/``qvel``, an end-effector tracker ``ee``; ``qacc`` is differentiated from the
noisy ``qvel`` as a robot would). It goes home with a minimum-jerk move in real time and waits
until the arm has settled. So the whole robot path (limits, pacing, aborts, homing, cost from
recorded signals) runs without hardware; costs are noisy, as on a robot, and runs are not
bit-reproducible.

Environment knobs (the worker builds drivers without arguments): ``PI2_SIM_NOISE`` scales the
sensor noise (default 1), ``PI2_SIM_SEED`` seeds it.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable

import numpy as np

from .driver import Aborted, Limits, Reference, RobotDriver, Signals

log = logging.getLogger("pi2.robot.sim")

#: sensor noise standard deviations: joint angle (rad), joint velocity (rad/s), end effector (m)
NOISE = {"qpos": 2e-4, "qvel": 2e-3, "ee": 2e-4}
POSITION_LIMIT = 2.6  # rad, every joint (±149°)
VELOCITY_LIMIT = 20.0  # rad/s
TORQUE_LIMIT = 150.0  # N m at joint 0; distal joints scaled by the square root of the inertia they drive
SAFETY_MARGIN = 0.1  # rad beyond the position limits at which a moving arm is stopped


class SimRobot(RobotDriver):
    """A task's simulated arm as a robot (see the module docstring)."""

    home_time = 0.3

    def __init__(self, *, noise_scale: float | None = None, seed: int | None = None, home_time: float | None = None,
                 realtime: bool = True) -> None:
        self.noise_scale = float(os.environ.get("PI2_SIM_NOISE", 1.0) if noise_scale is None else noise_scale)
        env_seed = os.environ.get("PI2_SIM_SEED")
        self.rng = np.random.default_rng(seed if seed is not None else (int(env_seed) if env_seed else None))
        if home_time is not None:
            self.home_time = float(home_time)
        self.realtime = realtime
        self.task_name = ""
        self.model = self.data = None
        self.inertia = None
        self.executed = 0  # movements tracked to completion or abort (not homing)
        self._tasks: tuple[str, ...] | None = None

    @property
    def tasks(self) -> tuple[str, ...]:
        """The registered tasks that give a :meth:`~pi2_dist.core.task.Task.robot_model` (advertised
        when the worker gets no ``--tasks``); a task that cannot be built is left out."""
        if self._tasks is None:
            from pi2_dist.core import registry

            names = []
            for name in registry.names():
                try:
                    if registry.make(name).robot_model() is not None:
                        names.append(name)
                except Exception as e:  # noqa: BLE001 - one broken task must not keep the robot from the others
                    log.warning("--robot sim: leaving out task %s (%s: %s)", name, type(e).__name__, e)
            self._tasks = tuple(names)
        return self._tasks

    # --- setup ----------------------------------------------------------------------------------
    def prepare(self, task) -> None:
        if self.model is not None and task.name == self.task_name:
            return
        spec = task.robot_model()
        if spec is None:
            raise ValueError(f"--robot sim cannot drive {task.name}: the task gives no robot_model() "
                             f"(tasks that do: {', '.join(self.tasks) or 'none'})")
        import mujoco

        self.task_name = ""  # set again once the new arm is complete
        self.mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(spec.xml)
        self.data = mujoco.MjData(self.model)
        self.substeps = int(spec.substeps)
        self.h = float(self.model.opt.timestep)
        self.D = int(self.model.nu)
        self.inertia = np.asarray(spec.inertia, float)
        if self.inertia.shape != (self.D,) or not np.all(self.inertia > 0):
            raise ValueError(f"task {task.name}: robot_model().inertia has shape {self.inertia.shape} (or values "
                             f"<= 0); the model has {self.D} actuators")
        self.ee_sensor = self.model.sensor(spec.end_effector).adr[0]
        # the motors saturate at the torque limit, as real ones do
        self.model.actuator_forcelimited[:] = 1
        tl = self.torque_limits()
        self.model.actuator_forcerange[:] = np.stack([-tl, tl], axis=1)
        self.data.qpos[:] = task.dmp().y0
        mujoco.mj_forward(self.model, self.data)
        self.task_name = task.name

    def torque_limits(self) -> np.ndarray:
        """``(D,)``: :data:`TORQUE_LIMIT` at joint 0, the others scaled by ``√(inertia they drive)``
        (the task's ``robot_model().inertia``; for the via-point arms about twice the servo torques
        of their exploration at σ₀)."""
        return TORQUE_LIMIT * np.sqrt(self.inertia / self.inertia[0])

    def limits(self) -> Limits:
        D = self.D
        return Limits(position=np.tile([-POSITION_LIMIT, POSITION_LIMIT], (D, 1)), velocity=np.full(D, VELOCITY_LIMIT),
                      torque=self.torque_limits())

    def torques(self, ref: Reference) -> np.ndarray:
        """Predicted motor torques ``(N,D)`` (the largest of each policy step's substeps): the servo
        tracking ``ref`` from rest at home, simulated ahead of time without saturation. (A robot
        without a model can use rigid-body inverse dynamics of ``q, q̇, q̈`` instead.)"""
        m, d, n = self.model, self.mj.MjData(self.model), self.substeps
        saved = m.actuator_forcelimited.copy()
        m.actuator_forcelimited[:] = 0
        try:
            d.qpos[:] = ref.home
            self.mj.mj_forward(m, d)
            out = np.zeros_like(ref.q)
            prev = np.asarray(ref.home, float)
            for t in range(ref.n_steps):
                for s in range(n):
                    w = (s + 1) / n
                    d.ctrl[:] = (1.0 - w) * prev + w * ref.q[t]
                    self.mj.mj_step(m, d)
                    out[t] = np.where(np.abs(d.actuator_force) > np.abs(out[t]), d.actuator_force, out[t])
                prev = ref.q[t]
        finally:
            m.actuator_forcelimited[:] = saved
        return out

    # --- moving ---------------------------------------------------------------------------------
    def _step(self, target: np.ndarray) -> None:
        self.data.ctrl[:] = target
        self.mj.mj_step(self.model, self.data)
        q = self.data.qpos
        if not np.all(np.isfinite(q)) or np.any(np.abs(q) > POSITION_LIMIT + SAFETY_MARGIN):
            raise Aborted(f"safety stop: joint position {np.round(q, 3).tolist()} beyond the limits")

    def _pace(self, t0: float, due: float) -> None:
        if self.realtime:
            wait = t0 + due - time.monotonic()
            if wait > 0:
                time.sleep(wait)

    def go_home(self, home: np.ndarray, should_stop: Callable[[], bool]) -> None:
        home = np.asarray(home, float)
        start = self.data.qpos.copy()
        dist = float(np.max(np.abs(home - start)))
        n = max(1, int(round(self.home_time * min(1.0, dist / 0.2 + 0.05) / self.h)))  # short hops for small moves
        t0 = time.monotonic()
        for k in range(n):
            if should_stop() and k % self.substeps == 0:
                break  # keep the arm where it is; the worker decides what next
            s = (k + 1) / n
            self._step(start + (home - start) * (10 * s**3 - 15 * s**4 + 6 * s**5))  # minimum jerk
            self._pace(t0, (k + 1) * self.h)
        for k in range(int(1.0 / self.h)):  # settle: at most 1 s
            if np.max(np.abs(self.data.qpos - home)) < 1e-3 and np.max(np.abs(self.data.qvel)) < 1e-2:
                break
            self._step(home)
            self._pace(t0, (n + k + 1) * self.h)

    def execute(self, ref: Reference, should_stop: Callable[[], bool]) -> Signals:
        N, D, n = ref.n_steps, self.D, self.substeps
        if abs(ref.dt - n * self.h) > 1e-12 or ref.q.shape != (N, D):
            raise ValueError(f"reference at dt={ref.dt} for {ref.q.shape[1]} joints; the arm runs {D} joints at "
                             f"{n} x {self.h} s")
        qpos, qvel, ee = np.empty((N, D)), np.empty((N, D)), np.empty((N, 2))
        prev = np.asarray(ref.home, float)
        self.executed += 1
        t0 = time.monotonic()
        late = 0.0
        for t in range(N):
            if should_stop():
                raise Aborted(f"stopped at t={t * ref.dt:.2f} s of {ref.duration:.2f} s")
            for s in range(n):
                w = (s + 1) / n
                self._step((1.0 - w) * prev + w * ref.q[t])
            prev = ref.q[t]
            qpos[t], qvel[t] = self.data.qpos, self.data.qvel
            ee[t] = self.data.sensordata[self.ee_sensor:self.ee_sensor + 2]
            late = max(late, time.monotonic() - t0 - (t + 1) * ref.dt)
            self._pace(t0, (t + 1) * ref.dt)
        if late > 0.02:
            log.warning("the sim robot fell %.0f ms behind real time (the machine is loaded)", 1e3 * late)
        g = self.noise_scale
        qpos += g * NOISE["qpos"] * self.rng.standard_normal(qpos.shape)
        qvel += g * NOISE["qvel"] * self.rng.standard_normal(qvel.shape)
        ee += g * NOISE["ee"] * self.rng.standard_normal(ee.shape)
        v0 = np.concatenate([np.zeros((1, D)), qvel[:-1]])  # it started at rest
        return {"qpos": qpos, "qvel": qvel, "qacc": (qvel - v0) / ref.dt, "ee": ee}

    def stop(self) -> None:
        if self.data is not None:
            self.data.ctrl[:] = self.data.qpos  # the servos hold where the arm is
