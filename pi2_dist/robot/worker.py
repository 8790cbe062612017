"""``pi2 worker --robot``: the ordinary worker with a :class:`~pi2_dist.robot.runner.RobotRunner`.

It advertises ``kind=robot, concurrency=1`` (the learner then gives it one rollout at a time, with a
deadline sized to the movement). Signals: SIGTERM stops the worker (a movement in progress is aborted
and the robot goes home first); Ctrl-C during a rollout aborts it (the robot goes home, the worker stays
up); Ctrl-C between rollouts stops the worker (after an idle homing move has arrived).
"""

from __future__ import annotations

import logging
import signal

from pi2_dist.worker.service import Worker, WorkerConfig

from .confirm import make_confirm
from .driver import RobotDriver
from .load import load_driver
from .runner import RobotRunner

log = logging.getLogger("pi2.robot")


def robot_config(cfg: WorkerConfig) -> WorkerConfig:
    """Robot semantics on a worker config: ``kind=robot``, ``concurrency=1``, one thread."""
    cfg.kind, cfg.concurrency, cfg.threads = "robot", 1, 1
    return cfg


def serve_robot(cfg: WorkerConfig, driver: RobotDriver | str, confirm: str | None = None) -> int:
    """Run a robot worker in this process until stopped; returns the rollouts executed.
    ``driver``: a driver, or its ``--robot`` spec (``sim``, ``MODULE:CLASS``)."""
    runner = RobotRunner(load_driver(driver) if isinstance(driver, str) else driver, confirm=make_confirm(confirm))
    w = Worker(robot_config(cfg), robot=runner)

    def on_term(signum, frame):
        w.stop.set()
        runner.request_stop("the worker is stopping")

    def on_int(signum, frame):
        if runner.in_rollout:
            log.warning("Ctrl-C: aborting the movement (Ctrl-C again while idle stops the worker)")
            runner.request_stop("the operator pressed Ctrl-C")
            return
        w.stop.set()
        if runner.busy:  # going home between rollouts: let it arrive, then stop
            log.warning("Ctrl-C: stopping the worker once the robot is home")
            return
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_int)
    try:
        return w.run()
    except KeyboardInterrupt:
        w.stop.set()
        return w.executed
    finally:
        runner.close()
        log.info("robot: %s", ", ".join(f"{v} {k}" for k, v in runner.counts.items()))
