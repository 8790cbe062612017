"""The worker process: serves rollouts to any learner on the Zenoh network (``pi2 worker``).

It advertises itself with a liveliness token carrying its capabilities, listens to the job broadcasts
(θ, σ and the seeds, once per update) and to its own assignments (rollout indices under a ticket),
regenerates the noise from the seeds, simulates its share as one batch and publishes the costs.
Zenoh callbacks only decode, validate and queue (a bounded queue: a flood is dropped and counted, a
callback never blocks; payloads over the codec's size cap are dropped before they are copied); the
simulation runs on the worker's main thread.
A worker can join at any time: an assignment for a job it has not seen makes it query the learner's
current job. It never exits because the router went away; Zenoh reconnects and re-declares it.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import signal
import socket
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from pi2_dist.core import registry
from pi2_dist.core.task import Task
from pi2_dist.protocol import codec, keys
from pi2_dist.transport.session import BLOCK, guarded, make_config, open_session
from pi2_dist.sim.execute import Stopwatch, report_rollouts

from pi2_dist.protocol import status as status_msg

from .fair import FairQueue
from .status import Meter

log = logging.getLogger("pi2.worker")

BROADCAST_GRACE = 0.1  # seconds an assignment waits for its job's broadcast before querying the learner
_MISMATCH = object()  # _job_for: the named job belongs to another run, epoch or update
ASSIGN_QUEUE_MAX = 1024  # assignments waiting for the main thread; beyond: dropped, counted "queue_full"
MAX_PUBLISHERS = 8  # result publishers kept declared (least recently used evicted)


def default_worker_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


@dataclass
class WorkerConfig:
    connect: list[str]
    worker_id: str = field(default_factory=default_worker_id)
    threads: int = 1
    kind: str = "sim"
    concurrency: int = 1024
    tasks: tuple[str, ...] = ()  # empty: every registered task
    zenoh_config: Path | None = None
    runs: tuple[str, ...] = ()  # empty: serve every run on the network
    job_timeout: float = 5.0  # seconds to wait for the learner's job queryable
    delay: float = 0.0  # extra seconds per assignment (a slow worker, for tests and demos)

    def validate(self) -> None:
        keys.check_name("worker id", self.worker_id)
        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        for r in self.runs:
            keys.check_name("run id", r)


class Worker:
    """One worker: a Zenoh session, a token, two subscribers and a loop running assignments."""

    def __init__(self, cfg: WorkerConfig, robot=None) -> None:
        cfg.validate()
        self.cfg = cfg
        self.robot = robot  # a pi2_dist.robot.runner.RobotRunner: rollouts run on a robot (pi2 worker --robot)
        self.tasks = cfg.tasks or tuple(registry.names())
        unknown = [t for t in self.tasks if t not in registry.names()]
        if unknown:
            raise registry.UnknownTaskError(f"unknown task {unknown[0]!r}; known tasks: {', '.join(registry.names())}")
        self.caps = keys.Capabilities(cfg.worker_id, cfg.kind, cfg.concurrency, self.tasks, waves=True)
        self.token_key = keys.worker_token(self.caps)
        self.rejects = codec.Rejects(log)
        self.assignments = FairQueue(ASSIGN_QUEUE_MAX)  # round robin over the runs served (worker/fair.py)
        self._jobs: OrderedDict[str, codec.Job] = OrderedDict()  # digest -> job (first copy wins)
        self._latest: dict[tuple[str, str], int] = {}  # (run, epoch) -> newest update run
        self._waves: OrderedDict[tuple[str, str, int], None] = OrderedDict()  # jobs whose first wave we took
        self._pubs: OrderedDict[str, zenoh.Publisher] = OrderedDict()  # result key -> publisher, LRU order
        self._lock = threading.Lock()
        self._job_arrived = threading.Condition(self._lock)
        self._built: dict[str, Task] = {}
        self.stop = threading.Event()
        self.session: zenoh.Session | None = None
        self.executed = 0
        self.meter = Meter()  # what pi2 status reads (worker/status.py)
        self._status_cache: tuple[float, bytes] | None = None

    # --- callbacks (Zenoh threads): decode, validate, queue ------------------------------------
    def _oversized(self, payload, source: str) -> bool:
        """Whether a payload exceeds the codec's size cap (counted as ``size``), told from its length
        without copying it out of Zenoh's buffers: a flood of huge jobs must not cost a copy each."""
        try:
            size = len(payload)
        except TypeError:  # no length (not a ZBytes): the codec checks the size of the bytes
            return False
        if size > codec.MAX_MESSAGE_BYTES:
            self.rejects.add("size", f"payload of {size} bytes exceeds {codec.MAX_MESSAGE_BYTES}", source)
            return True
        return False

    def _enqueue(self, a: codec.Assign, source: str) -> None:
        """Queue an assignment for the main thread; never blocks (a full queue drops and counts it)."""
        try:
            out = self.assignments.put_nowait(a.run, a)
        except queue.Full:
            out = a
        if out is not None:  # this one, or the newest of the run with most waiting (worker/fair.py)
            self.rejects.add("queue_full", f"run {out.run} update {out.update} ticket {out.ticket}: "
                             f"{ASSIGN_QUEUE_MAX} assignments already waiting", source)

    def _on_job(self, sample: zenoh.Sample) -> None:
        if self._oversized(sample.payload, "job"):
            return
        data = sample.payload.to_bytes()
        try:
            job = codec.decode(data, codec.Job)
        except codec.CodecError as e:
            self.rejects.add(e.reason, e.detail, "job")
            return
        if keys.run_of(str(sample.key_expr)) != job.run:
            self.rejects.add("key", f"job for run {job.run} published on {sample.key_expr}", "job")
            return
        if self.cfg.runs and job.run not in self.cfg.runs:
            return
        digest = codec.digest(data)
        self._remember(digest, job)
        if self._first_broadcast(job):  # the update's first wave: our tickets travel inside the job
            for a in codec.wave_assignments(job, digest, (self.cfg.worker_id,)):
                self._enqueue(a, "job")

    def _remember(self, digest: str, job: codec.Job) -> None:
        """Keep a job by digest (the first copy wins)."""
        with self._lock:
            if digest not in self._jobs:
                self._jobs[digest] = job
                while len(self._jobs) > 32:
                    self._jobs.popitem(last=False)
                self._job_arrived.notify_all()

    def _first_broadcast(self, job: codec.Job) -> bool:
        """Whether this broadcast is the first one received for its (run, epoch, update): only its
        first wave is ours to run — a republished, altered copy (another digest) must not make us run
        its tickets. Decided by broadcasts alone: the same job may already be known from the queryable
        (fetched for a reassigned ticket while this broadcast was still decoding), and its wave is
        still ours; a job that only ever came from the queryable never runs its wave (we missed the
        broadcast, so the learner has given those tickets to someone else by now)."""
        k = (job.run, job.epoch, job.update)
        with self._lock:
            if k in self._waves:
                return False
            self._waves[k] = None
            while len(self._waves) > 32:
                self._waves.popitem(last=False)
            return True

    def _on_assign(self, sample: zenoh.Sample) -> None:
        if self._oversized(sample.payload, "assign"):
            return
        try:
            a = codec.decode(sample.payload.to_bytes(), codec.Assign)
        except codec.CodecError as e:
            self.rejects.add(e.reason, e.detail, "assign")
            return
        if a.worker != self.cfg.worker_id or keys.run_of(str(sample.key_expr)) != a.run:
            self.rejects.add("foreign", f"assignment for {a.worker}/{a.run} on {sample.key_expr}", "assign")
            return
        if self.cfg.runs and a.run not in self.cfg.runs:
            return
        self._enqueue(a, "assign")

    def status(self) -> status_msg.WorkerStatus:
        rate, busy, runs = self.meter.window()
        c = self.cfg
        return status_msg.WorkerStatus(
            v=1, worker=c.worker_id, kind=c.kind, host=re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:253],
            threads=min(c.threads, 4096), concurrency=min(c.concurrency, keys.MAX_CONCURRENCY),
            tasks=tuple(self.tasks), executed=self.executed, rollouts_per_s=rate, busy=busy,
            queued=self.assignments.qsize(), runs=runs, uptime_s=time.monotonic() - self.meter.started)

    def _on_status_query(self, query: zenoh.Query) -> None:
        now = time.monotonic()
        cached = self._status_cache
        if cached is None or now - cached[0] > 0.5:  # a flood of queries costs one snapshot per 0.5 s
            cached = self._status_cache = (now, status_msg.fit(self.status()))
        query.reply(keys.worker_status(self.cfg.worker_id), cached[1])

    # --- main thread --------------------------------------------------------------------------
    def _job_for(self, a: codec.Assign):
        """The job an assignment names (by digest): cached from the broadcast, or asked for; ``None``
        if nobody has it, ``_MISMATCH`` if it belongs to another run, epoch or update (a reject)."""
        with self._lock:
            # Zenoh runs each subscriber's callback on its own thread: the job broadcast, sent before the
            # assignment, may still be decoding on the job thread. Give it a moment before asking.
            self._job_arrived.wait_for(lambda: a.job in self._jobs, timeout=BROADCAST_GRACE)
            job = self._jobs.get(a.job)
        if job is None:
            # joined mid-update (or missed the broadcast): ask the learner for its current job. Target ALL
            # queryables (a peer's "complete" queryable must not capture the query) and stop at the reply
            # with the right digest (a peer that holds the query open must not make us wait for it).
            replies = self.session.get(keys.job(a.run), consolidation=zenoh.ConsolidationMode.NONE,
                                       target=zenoh.QueryTarget.ALL, timeout=self.cfg.job_timeout)
            for reply in replies:
                if reply.ok is None or self._oversized(reply.ok.payload, "job reply"):
                    continue
                data = reply.ok.payload.to_bytes()
                if codec.digest(data) != a.job:  # another job (or a forged one): not what this assignment names
                    self.rejects.add("mismatch", f"job reply of {len(data)} bytes is not job {a.job}", "job reply")
                    continue
                try:
                    self._remember(a.job, codec.decode(data, codec.Job))
                    log.info("run %s update %d: job fetched from the learner (missed its broadcast)", a.run, a.update)
                    break
                except codec.CodecError as e:
                    self.rejects.add(e.reason, e.detail, "job reply")
            with self._lock:
                job = self._jobs.get(a.job)
        if job is not None and (job.run, job.epoch, job.update) != (a.run, a.epoch, a.update):
            self.rejects.add("mismatch", f"assignment for update {a.update} names a job of update {job.update}",
                             "assign")
            return _MISMATCH
        return job

    def _stale(self, a: codec.Assign) -> bool:
        """An assignment of an update older than the newest this worker ran in its ``(run, epoch)`` whose
        job is no longer cached: the learner has moved on. (One whose job is still cached is run: the
        learner may be checking a result of an update it has applied.)"""
        with self._lock:
            return self._latest.get((a.run, a.epoch), -1) > a.update and a.job not in self._jobs

    def _task(self, name: str) -> Task:
        if name not in self._built:
            self._built[name] = registry.make(name)
        return self._built[name]

    def _decline(self, a: codec.Assign, reason: str) -> None:
        log.warning("declining run %s update %d ticket %d: %s", a.run, a.update, a.ticket, reason)
        msg = codec.Decline(a.run, a.epoch, a.update, self.cfg.worker_id, a.ticket, reason[: codec.MAX_TEXT], a.job)
        self._publish(a.run, codec.encode(msg))

    def _publish(self, run: str, payload: bytes) -> None:
        """Results and declines of a run, through a declared publisher (BLOCK); the publishers of the
        :data:`MAX_PUBLISHERS` most recently used runs are kept, the least recently used undeclared."""
        key = keys.result(run, self.cfg.worker_id)
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key, congestion_control=BLOCK)
            while len(self._pubs) > MAX_PUBLISHERS:
                self._pubs.popitem(last=False)[1].undeclare()
        else:
            self._pubs.move_to_end(key)
        pub.put(payload)

    def handle(self, a: codec.Assign) -> None:
        if self._stale(a):
            log.info("skipping run %s update %d ticket %d: the learner has moved on", a.run, a.update, a.ticket)
            return
        job = self._job_for(a)
        if job is _MISMATCH:  # counted and logged as a reject: a forged or garbled assignment
            return
        if job is None:
            log.warning("run %s update %d: its job %s is neither cached nor served by the learner (it moved on to "
                        "another update, or is gone, or the assignment names a job that never existed); skipping "
                        "ticket %d", a.run, a.update, a.job[:8], a.ticket)
            return
        with self._lock:
            k = (a.run, a.epoch)
            self._latest[k] = max(self._latest.get(k, -1), a.update)
        if job.task not in self.tasks:
            return self._decline(a, f"task {job.task} is not served by this worker")
        try:
            task = self._task(job.task)
        except Exception as e:
            return self._decline(a, f"cannot build task {job.task}: {type(e).__name__}: {e}")
        lay = task.layout
        if job.theta.shape != (lay.n_dof, lay.n_basis):
            return self._decline(a, f"θ shape {job.theta.shape} does not fit task {job.task} ({lay.n_dof},{lay.n_basis})")
        if not set(a.indices) <= set(job.indices):
            return self._decline(a, "assignment indices are not rollouts of the job")
        if self.robot is not None:  # pi2 worker --robot: pi2_dist/robot runs and reports the rollouts
            return self.robot.handle(self, a, job, task)
        clock = Stopwatch()  # start: one wall-clock reading; end: start + monotonic duration
        if self.cfg.delay > 0:
            time.sleep(self.cfg.delay)
        q, phi, status, reason, metrics = report_rollouts(
            task, run_seed=job.seed, update=job.update, theta=job.theta, sigma=job.sigma, noise_mode=job.noise_mode,
            indices=list(a.indices), cov_factor=job.cov_factor, explicit=job.explicit, threads=self.cfg.threads,
            on_error=lambda: log.exception("run %s update %d: rollouts raised", a.run, a.update))
        start, end = clock.start, clock.end()
        n = len(a.indices)
        msg = codec.Result(a.run, a.epoch, a.update, self.cfg.worker_id, a.ticket, a.indices, q, phi, tuple(status),
                           tuple(r[: codec.MAX_TEXT] for r in reason), metrics, np.full(n, start), np.full(n, end),
                           a.job)
        self._publish(a.run, codec.encode(msg))
        self.executed += n
        log.info("run %s update %d: %d rollouts %s in %.1f ms", a.run, a.update, n, _span(a.indices),
                 1e3 * (end - start))

    def run(self) -> int:
        """Serve until :attr:`stop` is set; returns the number of rollouts executed."""
        cfg = self.cfg
        conf = make_config("client", connect=cfg.connect, config_file=cfg.zenoh_config)
        self.session = open_session(conf, what=f"worker {cfg.worker_id}", endpoints=cfg.connect,
                                    should_stop=self.stop.is_set)
        if self.session is None:
            return 0
        s = self.session
        decl = []
        try:
            taken = [r for r in s.liveliness().get(keys.worker_prefix(cfg.worker_id), timeout=2.0)
                     if r.ok is not None and _names(str(r.ok.key_expr), cfg.worker_id)]
            if taken:
                raise RuntimeError(f"worker id {cfg.worker_id!r} is already in use on this network")
            decl.append(s.declare_subscriber(keys.ALL_JOBS, guarded("job", log)(self._on_job)))
            decl.append(s.declare_subscriber(keys.all_assign(cfg.worker_id), guarded("assign", log)(self._on_assign)))
            if self.robot is not None:  # learners' liveliness (stop the robot if one leaves), operator keys
                decl.extend(self.robot.attach(s, cfg.worker_id))
            decl.append(s.declare_queryable(keys.worker_status(cfg.worker_id),
                                            guarded("status query", log)(self._on_status_query)))
            decl.append(s.liveliness().declare_token(self.token_key))
            log.info("worker %s up: %s, threads=%d, concurrency=%d, %d tasks", cfg.worker_id, cfg.kind, cfg.threads,
                     cfg.concurrency, len(self.tasks))
            while not self.stop.is_set():
                try:
                    a = self.assignments.get(timeout=0.2)
                except queue.Empty:
                    if self.robot is not None:
                        self.robot.idle()  # e.g. go home when the learner left
                    continue
                t0, before = time.monotonic(), self.executed
                self.meter.begin(t0)
                try:
                    self.handle(a)
                finally:
                    self.meter.record(t0, time.monotonic(), self.executed - before, a.run)
        finally:
            for d in [*self._pubs.values(), *reversed(decl)]:
                try:
                    d.undeclare()
                except Exception:
                    log.exception("undeclare failed")
            self._pubs.clear()
            s.close()
            log.info("worker %s stopped after %d rollouts; dropped %s", cfg.worker_id, self.executed,
                     self.rejects.snapshot() or "none")
        return self.executed


def _span(indices) -> str:
    ids = list(indices)
    if len(ids) > 2 and ids[1:] == list(range(ids[1], ids[1] + len(ids) - 1)):
        return f"[{ids[0]}, {ids[1]}..{ids[-1]}]" if ids[0] == -1 else f"[{ids[0]}..{ids[-1]}]"
    return str(ids)


def serve(cfg: WorkerConfig) -> int:
    """Run a worker in this process until SIGTERM/SIGINT (the ``pi2 worker`` entry point)."""
    w = Worker(cfg)

    def on_term(signum, frame):
        w.stop.set()

    signal.signal(signal.SIGTERM, on_term)
    try:
        return w.run()
    except KeyboardInterrupt:
        w.stop.set()
        return w.executed


def process_main(cfg: WorkerConfig, log_path: str | None = None, level: int = logging.INFO) -> None:
    """Entry point of a spawned worker process (``pi2 local``): logs to ``log_path``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us with SIGTERM
    from pi2_dist.core.plugins import load_plugins

    load_plugins()  # the task modules the parent loaded from $PI2_PLUGINS
    handlers = [logging.FileHandler(log_path)] if log_path else None
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s", handlers=handlers)
    try:
        serve(cfg)
    except Exception as e:  # into the log, whose last line `pi2 local` quotes when it restarts us
        log.exception("worker %s stopped by an error", cfg.worker_id)
        raise SystemExit(1) from e


def _names(key: str, worker: str) -> bool:
    """Whether a liveliness key is a well-formed token of exactly ``worker`` (a wildcard token or a
    malformed one that merely matches the query does not take the id)."""
    try:
        return keys.parse_worker_token(key).worker == worker
    except keys.InvalidName:
        return False
