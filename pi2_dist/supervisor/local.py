"""``pi2 local``: a router, W worker processes and the learner on this machine (loopback).

Children are started with the ``spawn`` context (never fork after a Zenoh session exists), stopped
with SIGTERM at the end (or on Ctrl-C) and killed if they do not exit in time.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
from collections.abc import Mapping
from pathlib import Path

from pi2_dist.learner.distributed import LearnerConfig, prepare
from pi2_dist.worker.service import WorkerConfig

from pi2_dist.worker import service as worker_service

from pi2_dist.transport import router

from . import progress
from pi2_dist.transport.secure import secure_local_configs
from pi2_dist.transport.session import free_port

log = logging.getLogger("pi2.local")


def _wait_listening(port: int, proc, timeout: float = 10.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if not proc.is_alive():
            return False
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def _start(proc) -> None:
    """Start a child that ignores SIGINT from its first instruction: a terminal's Ctrl-C reaches the
    whole process group, and the parent stops its children itself (SIGTERM). An ignored SIGINT is
    inherited through exec, and Python then never turns it into KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        proc.start()
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        proc.start()
    finally:
        signal.signal(signal.SIGINT, old)


def _orphan_guard() -> None:
    """In a child: SIGTERM ourselves (a clean stop) if the parent dies without stopping us."""
    ppid = os.getppid()

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="pi2-orphan-guard", daemon=True).start()


def _router_child(*args) -> None:
    _orphan_guard()
    router.process_main(*args)


def _worker_child(*args) -> None:
    _orphan_guard()
    worker_service.process_main(*args)


def start_router(ctx, log_dir: Path, *, attempts: int = 5, config_file: Path | None = None):
    """A router process on a free loopback port; returns ``(process, endpoint)``.
    With ``config_file`` (a secured router config) the endpoint is ``tls/``."""
    for _ in range(attempts):
        port = free_port()
        ep = f"{'tls' if config_file else 'tcp'}/127.0.0.1:{port}"
        p = ctx.Process(target=_router_child,
                        args=([ep], [], str(config_file) if config_file else None, str(log_dir / "router.log")),
                        name="pi2-router", daemon=True)
        _start(p)
        if _wait_listening(port, p):
            return p, ep
        stop_processes([p])
    raise RuntimeError("could not start a local router")


def _worker_process(ctx, worker_id: str, endpoint: str, log_file: Path, *, threads: int, run_id: str,
                    zenoh_config: Path | None):
    cfg = WorkerConfig(connect=[endpoint], worker_id=worker_id, threads=threads,
                       runs=(run_id,) if run_id else (), zenoh_config=zenoh_config)
    p = ctx.Process(target=_worker_child, args=(cfg, str(log_file)), name=f"pi2-worker-{worker_id}", daemon=True)
    _start(p)
    return p


def start_workers(ctx, n: int, endpoint: str, log_dir: Path, *, threads: int = 1, run_id: str = "",
                  prefix: str = "local", zenoh_config: Path | None = None):
    return [_worker_process(ctx, f"{prefix}-{i}", endpoint, log_dir / f"worker-{i}.log", threads=threads,
                            run_id=run_id, zenoh_config=zenoh_config) for i in range(n)]


RESTARTS = 5  # default worker restarts per `pi2 local` run: a worker that keeps dying is a bug to read about


def local_worker_id(i: int, generation: int = 0) -> str:
    """The worker id of ``pi2 local``'s worker ``i`` after ``generation`` restarts: ``local-0``,
    ``local-0-r1``, ..."""
    return f"local-{i}" if generation == 0 else f"local-{i}-r{generation}"


def local_worker_ids(n: int, restarts: int = RESTARTS) -> list[str]:
    """Every worker id ``n`` local workers may run under with ``restarts`` restarts in all (any one
    worker may take them all): ``pi2 local --secure`` issues an identity for each before the router
    starts, since a router reads its users and access rules only when it starts."""
    return [local_worker_id(i, g) for i in range(n) for g in range(max(restarts, 0) + 1)]


def _exit(code) -> str:
    if code is not None and code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class LocalWorkers:
    """The worker processes of ``pi2 local``. :meth:`watch` (called on every learner tick) restarts
    one that died mid-run, under a new id (``local-0`` → ``local-0-r1``), with its own log; the
    learner re-sends the dead one's tickets meanwhile, so the curve is the same as without the death.
    At most ``restarts`` restarts per run; past them a death is only reported and the run goes on
    with the workers left — unless none is left, which stops the run with the reason (checkpoint
    kept). ``restarts=0``: never restart, never stop (other workers may serve the run).

    ``zenoh_config`` is one Zenoh config file for every worker; ``zenoh_configs`` maps each worker id
    to its own (``pi2 local --secure``: one identity per worker id, see :func:`local_worker_ids`)."""

    def __init__(self, ctx, n: int, endpoint: str, log_dir: Path, *, threads: int = 1, run_id: str = "",
                 zenoh_config: Path | None = None, zenoh_configs: Mapping[str, Path] | None = None,
                 restarts: int = RESTARTS) -> None:
        def spawn(wid: str, log_file: Path):
            conf = zenoh_config
            if zenoh_configs is not None:
                if wid not in zenoh_configs:
                    raise RuntimeError(f"no Zenoh config (identity) for local worker {wid}")
                conf = zenoh_configs[wid]
            return _worker_process(ctx, wid, endpoint, log_file, threads=threads, run_id=run_id, zenoh_config=conf)

        self._spawn = spawn
        self.log_dir = log_dir
        self.restarts, self.restarts_left = restarts, restarts
        self.generation = [0] * n
        self.procs, self.logs, self.ids = [None] * n, [None] * n, [""] * n
        self._next_watch = 0.0
        self._reported: set[int] = set()  # pids whose death was reported without a restart
        try:
            for i in range(n):
                self._launch(i)
        except BaseException:
            stop_processes([p for p in self.procs if p is not None])
            raise

    def _launch(self, i: int) -> None:
        g = self.generation[i]
        self.ids[i] = local_worker_id(i, g)
        self.logs[i] = self.log_dir / (f"worker-{i}.log" if g == 0 else f"worker-{i}-r{g}.log")
        self.procs[i] = self._spawn(self.ids[i], self.logs[i])

    def _last_line(self, i: int) -> str:
        try:
            tail = self.logs[i].read_text(errors="replace").strip().splitlines()[-1:]
        except OSError:
            tail = []
        return f": {tail[0][:200]}" if tail else ""

    def check_starting(self) -> None:
        """Before the first update: a worker that dies while starting (bad plugin, import error) is
        an error at once, not a restart loop."""
        for i, p in enumerate(self.procs):
            if not p.is_alive():
                raise RuntimeError(f"worker process {i} {_exit(p.exitcode)} while starting{self._last_line(i)} "
                                   f"(log: {self.logs[i]})")

    def watch(self) -> None:
        now = time.monotonic()
        if now < self._next_watch:
            return
        self._next_watch = now + 0.2
        for i, p in enumerate(self.procs):
            if p.is_alive() or p.pid in self._reported:
                continue
            # its last log line says why, unless a signal stopped it mid-sentence
            why = self._last_line(i) if p.exitcode is not None and p.exitcode > 0 else ""
            what = f"local worker {self.ids[i]} (pid {p.pid}) {_exit(p.exitcode)}{why}"
            if self.restarts_left <= 0:
                self._reported.add(p.pid)
                alive = sum(q.is_alive() for q in self.procs)
                if alive == 0 and self.restarts > 0:
                    raise RuntimeError(f"{what}; every local worker is gone and the run's {self.restarts} worker "
                                       f"restarts are used up (log: {self.logs[i]})")
                log.warning("%s; not restarted (%s); %d of %d local workers left", what,
                            f"the run's {self.restarts} restarts are used up" if self.restarts else "--restarts 0",
                            alive, len(self.procs))
                continue
            self.restarts_left -= 1
            old_log = self.logs[i]
            self.generation[i] += 1
            self._launch(i)
            log.warning("%s; restarted as %s (pid %s, %d restarts left; logs %s, %s)", what, self.ids[i],
                        self.procs[i].pid, self.restarts_left, old_log.name, self.logs[i].name)


def stop_processes(procs, timeout: float = 5.0) -> None:
    for p in procs:
        if p.is_alive():
            p.terminate()
    t0 = time.monotonic()
    for p in procs:
        p.join(max(0.1, timeout - (time.monotonic() - t0)))
        if p.is_alive():
            p.kill()
            p.join(1.0)


def run_local(cfg: LearnerConfig, *, workers: int, threads: int = 1, on_learner=None, resume: bool = False,
              secure: bool = False, restarts: int = RESTARTS) -> list:
    """Run a whole learning job on this machine; returns the curve. ``cfg.connect`` is overwritten.
    ``resume``: continue the run in ``cfg.out`` from its checkpoint. ``secure``: TLS + user/password
    + ACL on loopback, with throwaway certificates in ``cfg.out/secure``: the learner and every worker
    id (restarts included) have their own identity. ``restarts``: worker
    processes that die mid-run are restarted up to that many times (:class:`LocalWorkers`)."""
    ctx = mp.get_context("spawn")
    log_dir = cfg.out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    procs, local = [], None
    try:
        sec = secure_local_configs(cfg.out / "secure", workers=local_worker_ids(workers, restarts)) if secure else None
        rproc, ep = start_router(ctx, log_dir, config_file=sec.files["router"] if sec else None)
        procs.append(rproc)
        cfg.connect = [ep]
        if sec is not None:
            cfg.zenoh_config = sec.files["learner"]
        learner = prepare(cfg, resume=resume)
        if workers * threads >= (os.cpu_count() or 1):  # the workers fill every core
            learner.prefetch_on_first_result = True
        if on_learner is not None:
            on_learner(learner)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: learner.stop())
        log.info("local router on %s; %d workers (threads=%d each); logs in %s", ep, workers, threads, log_dir)
        local = LocalWorkers(ctx, workers, ep, log_dir, threads=threads, run_id=cfg.run_id,
                             zenoh_configs=sec.worker_files if sec else None, restarts=restarts)
        log.info("worker processes: %s", ", ".join(f"{w} pid {p.pid}" for w, p in zip(local.ids, local.procs)))

        def tick() -> None:
            if not (learner.stopping or learner.sched.complete):  # a stop (SIGTERM to the group) is no death
                local.watch()
            ui.tick(learner)

        with progress.ProgressUI(cfg.updates, enabled=cfg.progress) as ui:
            return learner.run(on_update=ui.update, on_tick=tick, wait_workers=workers,
                               wait_check=local.check_starting)
    finally:
        if local is not None:
            stop_processes(local.procs)
        stop_processes(procs)
