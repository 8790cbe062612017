"""The robot path of a worker: references, limits, the operator, execution, cost, aborts, homing.

:class:`RobotRunner` is what ``pi2 worker --robot`` plugs into the ordinary worker
(:mod:`pi2_dist.worker.service`): the worker receives jobs and assignments as usual (noise from
seeds, the protocol, the learner are shared with simulation) and hands each assignment's rollouts
here instead of to the simulator. Per rollout, one at a time:

1. reference: ``θ + ε`` of the rollout (:func:`~pi2_dist.sim.execute.rollout_params`) through the
   task's DMP gives joint targets ``q, q̇, q̈ (N,D)`` at the task's rate (the task's
   :meth:`~pi2_dist.core.task.Task.robot_reference`; a task may map its DMP output differently,
   e.g. to targets and gains);
2. limits: :func:`~pi2_dist.robot.driver.check_reference` against the driver's position, velocity
   and torque limits; a violation is **not executed** and returns ``rejected`` with the reason;
3. the operator (``--confirm``): ``skip`` → ``rejected`` ("operator skipped it"), never executed;
4. ``driver.go_home`` then ``driver.execute`` (timed: the rollout's ``start``/``end`` are the
   movement's wall-clock interval, recorded in ``rollouts.csv``);
5. cost: ``q`` and ``φ`` from the recorded signals with the task's own ``Task.cost``/``Task.metrics``.

Anything the driver raises, an operator ``stop``, Ctrl-C during a movement, the worker stopping,
or the run's learner leaving (its liveliness token vanishes) ends the rollout as ``aborted``: the
driver is told to ``stop``, goes home, and the worker stays up. The learner leaves non-``ok``
rollouts out of its update (``PI2.tell``), like diverged simulations.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from pi2_dist.protocol import codec, keys
from pi2_dist.transport.session import guarded, put
from pi2_dist.sim.execute import Stopwatch, rollout_params

from .driver import Aborted, Reference, RobotDriver, check_reference

log = logging.getLogger("pi2.robot")

LEARNERS = f"{keys.PREFIX}/run/*/learner"


@dataclass
class RobotBatch:
    """Results of an assignment's rollouts in order: q ``(n,N)``, phi ``(n,)``, metrics name →
    ``(n,)``, start/end ``(n,)`` wall-clock seconds of each movement."""

    q: np.ndarray
    phi: np.ndarray
    status: list[str]
    reason: list[str]
    metrics: dict[str, np.ndarray]
    start: np.ndarray
    end: np.ndarray


def reference_dict(task, traj, k: int) -> dict:
    """Rollout ``k`` of ``traj`` for a robot: the task's
    :meth:`~pi2_dist.core.task.Task.robot_reference` (by default the DMP output as joint targets,
    ``home = y0``)."""
    return dict(task.robot_reference(traj, k))


def initial_reference(task) -> dict:
    """:func:`reference_dict` of the task's initial policy (joint count, gains: what a driver will get)."""
    return reference_dict(task, task.dmp().run(task.initial_theta()[None]), 0)


def references(task, job, indices) -> list[Reference]:
    """The :class:`Reference` of each rollout of ``job`` in ``indices`` (see the module docstring)."""
    params = rollout_params(task, run_seed=job.seed, update=job.update, theta=job.theta, sigma=job.sigma,
                            noise_mode=job.noise_mode, indices=list(indices), cov_factor=job.cov_factor,
                            explicit=job.explicit)
    traj = task.dmp().run(params)
    out = []
    for k, i in enumerate(indices):
        d = reference_dict(task, traj, k)
        out.append(Reference(dt=task.layout.dt, home=np.asarray(d["home"], float), q=np.asarray(d["q"], float),
                             qd=np.asarray(d["qd"], float), qdd=np.asarray(d["qdd"], float),
                             gains={g: np.asarray(v, float) for g, v in d.get("gains", {}).items()},
                             run=job.run, update=job.update, index=int(i)))
    return out


def cost_of(task, signals, n_steps: int) -> tuple[np.ndarray, float, dict[str, float]]:
    """``q (N,)``, ``φ`` and metrics of one rollout from its recorded signals ``name → (N, ...)``,
    with the task's own cost code. Raises ValueError on malformed signals or a non-finite cost."""
    if not isinstance(signals, dict) or not signals:
        raise ValueError(f"the driver returned {type(signals).__name__}, not a dict of recorded signals")
    sig = {}
    for k, v in signals.items():
        a = np.asarray(v, dtype=float)
        if a.ndim < 1 or a.shape[0] != n_steps:
            raise ValueError(f"recorded signal {k!r} has shape {a.shape}; expected ({n_steps}, ...)")
        sig[k] = a[None]
    try:
        q, phi = task.cost(sig)
    except KeyError as e:
        raise ValueError(f"the task's cost needs the signal {e.args[0]!r}; the driver recorded "
                         f"{', '.join(sorted(signals))}") from None
    q, phi = np.asarray(q, float), np.asarray(phi, float)
    if q.shape != (1, n_steps) or phi.shape != (1,):
        raise ValueError(f"task cost returned q{q.shape}, phi{phi.shape}")
    if not (np.all(np.isfinite(q)) and np.isfinite(phi[0])):
        raise ValueError("non-finite cost from the recorded signals")
    mets = {m: float(np.asarray(v, float).reshape(-1)[0]) for m, v in task.metrics(sig).items()}
    return q[0], float(phi[0]), mets


class RobotRunner:
    """Runs assignments on a :class:`RobotDriver`, one rollout at a time (module docstring)."""

    def __init__(self, driver: RobotDriver, *, confirm=None) -> None:
        self.driver = driver
        self.confirm = confirm
        self._abort = threading.Event()
        self._abort_reason = ""
        self._lock = threading.Lock()
        self._current: str | None = None  # run of the rollout in progress
        self._gone: set[str] = set()  # runs whose learner token vanished (and has not come back)
        self._home_pending: np.ndarray | None = None  # an idle robot to send home (its learner left)
        self._last_home: np.ndarray | None = None
        self._prepared: str | None = None
        self.busy = False  # homing or moving (Ctrl-C then aborts the movement instead of the worker)
        self.counts = {"ok": 0, "rejected": 0, "aborted": 0}
        # rollouts already measured for the open update: a ticket the learner re-issues (its deadline passed
        # while the robot was busy or waiting for the operator) is answered from here, never moved twice
        self._measured: dict[tuple[str, str, int], dict[int, tuple]] = {}
        self.reused = 0

    # --- events (Zenoh threads, signal handlers) --------------------------------------------------
    def request_stop(self, reason: str) -> None:
        """End the rollout in progress now (no-op when idle)."""
        with self._lock:
            if self._current is not None and not self._abort.is_set():
                self._abort_reason = reason
                self._abort.set()

    def _on_learner(self, sample: zenoh.Sample) -> None:
        run = keys.run_of(str(sample.key_expr))
        if run is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._gone.discard(run)
                return
            self._gone.add(run)
            current = self._current
        if current == run:
            log.warning("the learner of run %s left: stopping the robot", run)
            self.request_stop(f"the learner of run {run} left")
        elif current is None and self._last_home is not None:
            with self._lock:
                self._home_pending = self._last_home

    def attach(self, session: zenoh.Session, worker: str) -> list:
        """Declare the robot's subscriptions (learners' liveliness, the confirm key); returns them."""
        decl = [session.liveliness().declare_subscriber(LEARNERS, guarded("learner liveliness", log)(self._on_learner),
                                                        history=True)]
        if self.confirm is not None:
            decl += self.confirm.attach(session, worker, self.request_stop)
        return decl

    @property
    def in_rollout(self) -> bool:
        """A rollout is in progress (homing before it, or moving)."""
        with self._lock:
            return self._current is not None

    def learner_gone(self, run: str) -> bool:
        with self._lock:
            return run in self._gone

    # --- main thread ------------------------------------------------------------------------
    def prepare(self, task) -> None:
        """``driver.prepare(task)`` once per task; raises if the driver refuses the task."""
        if self._prepared != task.name:
            self.driver.prepare(task)
            lim = self.driver.limits()
            n = np.shape(initial_reference(task)["q"])[-1]  # a task may map its DMP to fewer joints
            if lim.n_joints != n:
                raise ValueError(f"the robot has {lim.n_joints} joints, task {task.name} has {n} joints to move")
            self._prepared = task.name

    def idle(self) -> None:
        """Called by the worker between assignments: an idle robot whose learner left goes home."""
        with self._lock:
            home, self._home_pending = self._home_pending, None
        if home is not None:
            log.info("the learner left while the robot was idle: going home")
            self._safe_home(home)

    def _safe_home(self, home: np.ndarray) -> bool:
        self.busy = True
        try:
            self.driver.go_home(home, lambda: False)
            log.info("robot home")
            return True
        except Exception:
            log.exception("the robot could not go home; check it before the next rollout")
            return False
        finally:
            self.busy = False

    def run(self, task, job, indices, *, stopping=lambda: False) -> RobotBatch:
        """Execute the rollouts ``indices`` of ``job`` on the robot, one after the other."""
        refs = references(task, job, indices)
        n, N = len(refs), task.layout.n_steps
        out = RobotBatch(np.zeros((n, N)), np.zeros(n), ["ok"] * n, [""] * n, {}, np.zeros(n), np.zeros(n))
        rows: list[dict[str, float]] = [{} for _ in range(n)]
        for k, ref in enumerate(refs):
            now = time.time()
            out.start[k] = out.end[k] = now
            status, reason = self._one(task, ref, out, k, rows, stopping)
            out.status[k], out.reason[k] = status, reason[:1000]
            self.counts[status] += 1
            if status != "ok":
                log.warning("run %s update %d rollout %d %s: %s", ref.run, ref.update, ref.index, status, reason)
        names = sorted({m for r in rows for m in r})
        out.metrics = {m: np.array([r.get(m, np.nan) for r in rows]) for m in names}
        return out

    def _one(self, task, ref: Reference, out: RobotBatch, k: int, rows, stopping) -> tuple[str, str]:
        drv = self.driver
        try:
            lim = drv.limits()
            torques = drv.torques(ref) if lim.torque is not None else None
            why = check_reference(ref, lim, torques)
        except Exception as e:
            log.exception("limits check failed")
            return "rejected", f"limits check failed: {type(e).__name__}: {e}"
        if why:
            return "rejected", f"outside the robot's limits: {why}"
        if self.learner_gone(ref.run) or stopping():
            return "aborted", "the learner left (or the worker is stopping) before the rollout"
        if self.confirm is not None:
            answer = self.confirm.ask(ref, lambda: self.learner_gone(ref.run) or stopping())
            if answer != "go":
                return "rejected", "operator skipped it" if answer == "skip" else "operator stopped it"
        with self._lock:
            self._current = ref.run
            self._abort.clear()
            self._abort_reason = ""
        should_stop = lambda: self._abort.is_set() or stopping()  # noqa: E731
        self.busy = True
        clock = None  # the movement's interval: one wall-clock start, a monotonic duration (end >= start)
        try:
            drv.go_home(ref.home, should_stop)
            self._last_home = ref.home
            if should_stop():
                raise Aborted("stopped while going home")
            log.info("run %s update %d: executing rollout %d (%.2f s)", ref.run, ref.update, ref.index, ref.duration)
            clock = Stopwatch()
            out.start[k] = clock.start
            signals = drv.execute(ref, should_stop)
            out.end[k] = clock.end()
            if should_stop():
                raise Aborted("stopped during the movement")
            out.q[k], out.phi[k], rows[k] = cost_of(task, signals, ref.n_steps)
            return "ok", ""
        except Exception as e:
            out.end[k] = clock.end() if clock is not None else max(time.time(), out.start[k])
            why = self._abort_reason or ("worker stopping" if stopping() else "")
            detail = f"{type(e).__name__}: {e}" if not isinstance(e, Aborted) else str(e)
            if not isinstance(e, Aborted):
                log.error("run %s update %d rollout %d: the driver raised %s", ref.run, ref.update, ref.index, detail)
            out.q[k], out.phi[k] = 0.0, 0.0
            try:
                drv.stop()
            except Exception:
                log.exception("driver.stop() raised")
            log.warning("rollout aborted (%s); going home", why or detail)
            self.busy = False
            self._safe_home(ref.home)
            return "aborted", f"{why}: {detail}" if why else detail
        finally:
            self.busy = False
            with self._lock:
                self._current = None

    def _run_once(self, task, job, a: codec.Assign, *, stopping) -> RobotBatch:
        """:meth:`run` for the rollouts of ``a`` not measured yet in this update; the others come from
        the cache (``ok`` and ``rejected`` ones only: an aborted rollout is tried again)."""
        key = (a.run, a.epoch, a.update)
        if key not in self._measured:
            self._measured = {key: {}}  # a new update: forget the old one
        seen = self._measured[key]
        todo = [i for i in a.indices if i not in seen]
        fresh: dict[int, tuple] = {}
        if todo:
            rb = self.run(task, job, todo, stopping=stopping)
            for k, i in enumerate(todo):
                fresh[i] = (rb.q[k], rb.phi[k], rb.status[k], rb.reason[k],
                            {m: v[k] for m, v in rb.metrics.items()}, rb.start[k], rb.end[k])
                if rb.status[k] != "aborted":
                    seen[i] = fresh[i]
        again = [i for i in a.indices if i not in fresh]
        if again:
            self.reused += len(again)
            log.info("run %s update %d: rollouts %s were already measured; answering ticket %d without moving",
                     a.run, a.update, again, a.ticket)
        rows = [fresh[i] if i in fresh else seen[i] for i in a.indices]
        names = sorted({m for r in rows for m in r[4]})
        return RobotBatch(np.stack([r[0] for r in rows]), np.array([r[1] for r in rows]), [r[2] for r in rows],
                          [r[3] for r in rows], {m: np.array([r[4].get(m, np.nan) for r in rows]) for m in names},
                          np.array([r[5] for r in rows]), np.array([r[6] for r in rows]))

    def handle(self, worker, a: codec.Assign, job: codec.Job, task) -> None:
        """The worker's hook (:meth:`pi2_dist.worker.service.Worker.handle` for a robot worker): run
        the assignment's rollouts on the robot and publish one ``result`` (or a ``decline``)."""
        try:
            self.prepare(task)
        except Exception as e:
            return worker._decline(a, f"the robot cannot run {job.task}: {type(e).__name__}: {e}")
        rb = self._run_once(task, job, a, stopping=worker.stop.is_set)
        msg = codec.Result(a.run, a.epoch, a.update, worker.cfg.worker_id, a.ticket, a.indices, rb.q, rb.phi,
                           tuple(rb.status), tuple(r[: codec.MAX_TEXT] for r in rb.reason), rb.metrics, rb.start, rb.end,
                           a.job)
        put(worker.session, keys.result(a.run, worker.cfg.worker_id), codec.encode(msg))
        worker.executed += sum(1 for st in rb.status if st != "rejected")
        log.info("run %s update %d: rollouts %s %s in %.2f s of movement", a.run, a.update, list(a.indices),
                 "/".join(rb.status), float(np.sum(rb.end - rb.start)))

    def close(self) -> None:
        try:
            self.driver.close()
        except Exception:
            log.exception("driver.close() raised")
