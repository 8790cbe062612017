"""Open-loop MuJoCo simulation of a batch of rollouts: a fast path and its plain reference.

Any MuJoCo task whose controls are known before the rollout starts (``Task.open_loop``) runs here.

API (kept backward compatible; other tasks build on it)::

    sim = Simulator(model)                       # owns per-thread MjData and persistent thread pools
    s0 = sim.initial_state(qpos=..., qvel=...)   # (nstate,) full physics state (time, qpos, qvel, act, ...)
    res = sim.run(ctrl, state0=s0, threads=2, record_every=5)   # batched, mujoco.rollout
    ref = sim.run_reference(ctrl, state0=s0, record_every=5)    # plain Python mj_step loop
    # every array of ``res`` equals the one of ``ref`` bit for bit (np.array_equal)

- ``ctrl (K,S,nu)``: the control of every rollout and *simulation* step (``S`` steps of
  ``model.opt.timestep``); ``(S,nu)`` is one rollout. ``state0`` is ``(nstate,)`` for all rollouts or
  ``(K,nstate)`` (:func:`initial_state` / :meth:`Simulator.initial_state`; default: the model's
  reset state).
- Recorded steps: the state after simulation steps ``r−1, 2r−1, …, S−1`` with ``r = record_every``
  (``S`` must be a multiple of ``r``): ``T = S/r`` recorded steps at times ``t0 + (j+1)·r·h``.
- :class:`SimResult` holds, per rollout and recorded step: ``time (K,T)``, ``qpos (K,T,nq)``,
  ``qvel (K,T,nv)``, ``act (K,T,na)``, ``qacc (K,T,nv)`` (the realised acceleration over the
  recording interval, ``(qvel_j − qvel_{j−1}) / (r·h)`` with ``qvel_{−1}`` the initial velocity;
  for one step of the Euler integrator without joint damping this is MuJoCo's ``qacc`` up to
  rounding; implicit integrators realise a damping-corrected acceleration), and
  ``sensordata (K,T,nsensordata)`` evaluated *at the recorded state* (use :meth:`SimResult.sensor`
  with a sensor name, e.g. a ``framepos`` sensor on a site for its position). Sensors depending on
  accelerations or forces see the control of the following step (the last control repeated).
- ``ok (K,)`` is False and ``reason[k]`` says why when rollout ``k`` diverged: a non-finite state or
  sensor value, or any MuJoCo warning (bad qacc/qpos/qvel/ctrl, arena full...). MuJoCo's rollout
  stops a rollout at its first warning and repeats the last state; the step loop does the same, and
  both detect it from the recorded time (it must increase every step), so their ``ok`` agree too.
  Divergence never raises.

How the bitwise equality holds: every rollout starts from the same cleared inputs (``ctrl``,
applied forces, mocap, equality activations, zero ``qacc_warmstart``, zero warning counters) and
its full physics state, whichever MjData or thread runs it, in a batch of any size. Internally one
extra simulation step is taken (control repeated) so that the sensors of the last recorded state
exist and a warning raised in the last step is seen (a warning in that extra step counts too).

MuJoCo logs every warning to the console and to ``MUJOCO_LOG.TXT`` in the working directory;
a worker that expects diverging exploration can silence that with :func:`quiet_mujoco_log`.

A :class:`Simulator` is not meant to be shared by threads of the caller (it holds a lock so misuse
is serialised, not corrupted). Use it as a context manager or call :meth:`Simulator.close`.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

FULLPHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
CTRL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL)


@contextlib.contextmanager
def quiet_mujoco_log() -> Iterator[None]:
    """Inside the block MuJoCo writes its warnings neither to the console nor to ``MUJOCO_LOG.TXT``
    (divergence is reported through :attr:`SimResult.ok`). MuJoCo's log configuration is
    process-wide; the previous one is restored on exit."""
    old = mujoco.MjLogConfig.get()
    cfg = mujoco.MjLogConfig.get()
    cfg.logto_console = False
    cfg.logto_file = False
    cfg.set()
    try:
        yield
    finally:
        old.set()


def state_size(model: mujoco.MjModel) -> int:
    """``nstate``: length of the full physics state vector of ``model``."""
    return int(mujoco.mj_stateSize(model, FULLPHYSICS))


def initial_state(model: mujoco.MjModel, *, qpos=None, qvel=None, act=None, time: float = 0.0) -> np.ndarray:
    """Full physics state ``(nstate,)`` of ``model`` after reset, with optional ``qpos (nq,)``,
    ``qvel (nv,)``, ``act (na,)`` and ``time``."""
    d = mujoco.MjData(model)
    for name, v, n in (("qpos", qpos, model.nq), ("qvel", qvel, model.nv), ("act", act, model.na)):
        if v is not None:
            v = np.asarray(v, dtype=float)
            if v.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {v.shape}")
            getattr(d, name)[:] = v
    d.time = float(time)
    s = np.empty(state_size(model))
    mujoco.mj_getState(model, d, s, FULLPHYSICS)
    return s


@dataclass(frozen=True)
class SimResult:
    """Recorded signals of K rollouts over T recorded steps (shapes in the module docstring)."""

    time: np.ndarray  # (K,T)
    qpos: np.ndarray  # (K,T,nq)
    qvel: np.ndarray  # (K,T,nv)
    act: np.ndarray  # (K,T,na)
    qacc: np.ndarray  # (K,T,nv)
    sensordata: np.ndarray  # (K,T,nsensordata)
    ok: np.ndarray  # (K,) bool
    reason: list[str]  # (K,) "" for ok rollouts
    sensor_slices: dict[str, slice] = field(default_factory=dict)

    def sensor(self, name: str) -> np.ndarray:
        """Values ``(K,T,dim)`` of the sensor called ``name``."""
        if name not in self.sensor_slices:
            raise KeyError(f"no sensor named {name!r}; sensors: {', '.join(self.sensor_slices) or 'none'}")
        return self.sensordata[..., self.sensor_slices[name]]


def sensor_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """Named sensors of ``model`` → their columns in ``sensordata``."""
    out = {}
    for i in range(model.nsensor):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i)
        if name:
            a, n = int(model.sensor_adr[i]), int(model.sensor_dim[i])
            out[name] = slice(a, a + n)
    return out


class Simulator:
    """Batched open-loop simulation of one model (see the module docstring for the API)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.nstate = state_size(model)
        self._datas: list[mujoco.MjData] = []  # reused per thread, grown on demand
        self._pools: dict[int, mj_rollout.Rollout] = {}  # nthread -> persistent pool
        self._ref_data: mujoco.MjData | None = None
        self._lock = threading.Lock()
        self._slices = sensor_slices(model)
        self._time_idx = 0  # mjSTATE_TIME is the first component of the full physics state
        self._qpos = slice(1, 1 + model.nq)
        self._qvel = slice(1 + model.nq, 1 + model.nq + model.nv)
        self._act = slice(1 + model.nq + model.nv, 1 + model.nq + model.nv + model.na)

    # --- resources ----------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            for p in self._pools.values():
                p.close()
            self._pools.clear()
            self._datas.clear()
            self._ref_data = None

    def __enter__(self) -> "Simulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pools own threads; do not leave them to interpreter shutdown
        try:
            self.close()
        except Exception:  # noqa: BLE001 - best effort during garbage collection
            pass

    def initial_state(self, **kw) -> np.ndarray:
        """:func:`initial_state` of this model."""
        return initial_state(self.model, **kw)

    # --- input checks -------------------------------------------------------------------------
    def _inputs(self, ctrl, state0, record_every: int) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        c = np.asarray(ctrl, dtype=np.float64)
        if c.ndim == 2:
            c = c[None]
        if c.ndim != 3 or c.shape[2] != m.nu:
            raise ValueError(f"ctrl must be (K,S,nu) with nu={m.nu}, got shape {np.shape(ctrl)}")
        K, S, _ = c.shape
        if not isinstance(record_every, (int, np.integer)) or record_every < 1:
            raise ValueError(f"record_every must be a positive integer, got {record_every!r}")
        if S < 1 or S % record_every:
            raise ValueError(f"the number of steps S={S} must be a positive multiple of record_every={record_every}")
        if state0 is None:
            state0 = initial_state(m)
        s0 = np.asarray(state0, dtype=np.float64)
        if s0.ndim == 1:
            s0 = np.broadcast_to(s0, (K, s0.shape[0]))
        if s0.shape != (K, self.nstate):
            raise ValueError(f"state0 must be ({self.nstate},) or ({K},{self.nstate}), got {np.shape(state0)}")
        # one extra step (last control repeated): sensors at the last state, warnings in the last step
        ext = np.empty((K, S + 1, m.nu))
        ext[:, :S] = c
        ext[:, S] = c[:, S - 1] if S else 0.0
        return ext, np.ascontiguousarray(s0)

    # --- the fast path ------------------------------------------------------------------------
    def run(self, ctrl, *, state0=None, threads: int = 1, record_every: int = 1) -> SimResult:
        """Simulate with ``mujoco.rollout`` on ``threads`` threads (GIL released)."""
        if not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        ext, s0 = self._inputs(ctrl, state0, record_every)
        K, S1, _ = ext.shape
        threads = int(max(1, min(threads, K)))
        with self._lock:
            while len(self._datas) < threads:
                self._datas.append(mujoco.MjData(self.model))
            nthread = 0 if threads == 1 else threads  # 0: run on the calling thread, no pool
            pool = self._pools.get(nthread)
            if pool is None:
                pool = self._pools[nthread] = mj_rollout.Rollout(nthread=nthread)
            state = np.empty((K, S1, self.nstate))
            sens = np.empty((K, S1, self.model.nsensordata))
            if K == 0:  # mujoco.rollout with skip_checks would read model[0] of an empty list
                return self._result(state, sens, s0, record_every)
            pool.rollout([self.model] * K, self._datas[:threads], s0, ext, control_spec=CTRL_SPEC,
                         skip_checks=True, nstep=S1, state=state, sensordata=sens)
        return self._result(state, sens, s0, record_every)

    # --- the plain reference ------------------------------------------------------------------
    def run_reference(self, ctrl, *, state0=None, record_every: int = 1) -> SimResult:
        """Simulate with a Python ``mj_step`` loop that does what ``mujoco.rollout`` does.

        Part of the simulator's API, not only the tests' reference of :meth:`run`: a task can run
        through it (``tasks.viapoint_mujoco``'s ``execute(..., reference=True)``), and the author of a
        new model can check :meth:`run` against it (the module docstring says what their bitwise
        equality relies on).
        """
        ext, s0 = self._inputs(ctrl, state0, record_every)
        K, S1, _ = ext.shape
        m = self.model
        state = np.empty((K, S1, self.nstate))
        sens = np.empty((K, S1, m.nsensordata))
        with self._lock:
            if self._ref_data is None:
                self._ref_data = mujoco.MjData(m)
            d = self._ref_data
            warnings, d_ctrl, d_sens = d.warning.number, d.ctrl, d.sensordata  # views into d
            step, get_state = mujoco.mj_step, mujoco.mj_getState
            for k in range(K):
                _clear_inputs(m, d)
                mujoco.mj_setState(m, d, s0[k], FULLPHYSICS)
                d.qacc_warmstart[:] = 0.0
                warnings[:] = 0
                for t in range(S1):
                    if warnings.any():  # stop at the first warning, repeat the state
                        get_state(m, d, state[k, t], FULLPHYSICS)
                        state[k, t + 1:] = state[k, t]
                        sens[k, t:] = d_sens
                        break
                    d_ctrl[:] = ext[k, t]
                    step(m, d)
                    get_state(m, d, state[k, t], FULLPHYSICS)
                    sens[k, t] = d_sens
        return self._result(state, sens, s0, record_every)

    # --- outputs ------------------------------------------------------------------------------
    def _result(self, state: np.ndarray, sens: np.ndarray, s0: np.ndarray, r: int) -> SimResult:
        """Recorded signals from all ``S+1`` simulated states ``(K,S+1,nstate)`` and sensors."""
        K, S1, _ = state.shape
        S = S1 - 1
        time = state[:, :, self._time_idx]
        # divergence: any warning freezes (repeats) or resets the state, so time stops increasing
        prev = np.concatenate([s0[:, None, self._time_idx], time[:, :-1]], axis=1)
        advancing = np.all(time > prev, axis=1)
        finite = np.all(np.isfinite(state), axis=(1, 2)) & np.all(np.isfinite(sens), axis=(1, 2))
        ok = advancing & finite
        reason = []
        for k in range(K):
            if ok[k]:
                reason.append("")
            elif not finite[k]:
                reason.append("simulation diverged: non-finite state or sensor value")
            else:
                t = int(np.argmin(time[k] > prev[k]))
                reason.append(f"simulation diverged: MuJoCo warning at step {t} (state reset or frozen)")
        rec = np.arange(r - 1, S, r)  # recorded simulation steps
        qvel = state[:, rec, self._qvel]
        qvel_prev = np.concatenate([s0[:, None, self._qvel], qvel[:, :-1]], axis=1)
        dt = r * float(self.model.opt.timestep)
        with np.errstate(invalid="ignore", over="ignore"):
            qacc = (qvel - qvel_prev) / dt
        return SimResult(
            time=np.ascontiguousarray(time[:, rec]),
            qpos=np.ascontiguousarray(state[:, rec, self._qpos]),
            qvel=np.ascontiguousarray(qvel),
            act=np.ascontiguousarray(state[:, rec, self._act]),
            qacc=qacc,
            sensordata=np.ascontiguousarray(sens[:, rec + 1]),  # sensors of step j+1 = at state j
            ok=ok,
            reason=reason,
            sensor_slices=dict(self._slices),
        )


def _clear_inputs(m: mujoco.MjModel, d: mujoco.MjData) -> None:
    """Reset the inputs ``mujoco.rollout`` clears before a rollout (controls are set every step)."""
    d.ctrl[:] = 0.0
    d.qfrc_applied[:] = 0.0
    d.xfrc_applied[:] = 0.0
    for i in range(m.nbody):
        mid = int(m.body_mocapid[i])
        if mid >= 0:
            d.mocap_pos[mid] = m.body_pos[i]
            d.mocap_quat[mid] = m.body_quat[i]
    if m.neq:
        d.eq_active[:] = m.eq_active0
