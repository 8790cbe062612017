"""Real processes of one fault scenario (router, workers, learners, peers) on loopback, and the checks
every scenario shares: the curve against the in-process runner, rollouts lost or counted twice.

Every process started here gets ``tests/`` on ``PYTHONPATH`` and ``PI2_PLUGINS=support.tasks``, so the
test-only tasks (:mod:`support.tasks`) exist in workers and learners alike.
"""

from __future__ import annotations

import csv
import functools
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parents[1]
ROOT = TESTS.parent
PI2 = [sys.executable, "-m", "pi2_dist.cli"]
KIN = "viapoint-kin-2"
PLUGINS = "support.tasks"


def env() -> dict[str, str]:
    path = os.pathsep.join(p for p in (str(TESTS), str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path, "PI2_PLUGINS": PLUGINS}


@functools.lru_cache(maxsize=None)
def reference(task: str, updates: int, rollouts: int, seed: int, reuse: int | None = None) -> tuple[tuple[float, ...], dict]:
    """In-process curve costs and, per update, the rollout indices it ran (the calm run)."""
    from pi2_dist.core import registry
    from pi2_dist.optim.factory import make_optimizer
    from pi2_dist.sim.execute import run_batch

    import support.tasks  # noqa: F401  (registers the test-only tasks in this process)

    t = registry.make(task)
    reuse = min(5, rollouts - 1) if reuse is None else reuse
    opt = make_optimizer("pi2", t, n_updates=updates, n_rollouts=rollouts, n_reuse=reuse, seed=seed,
                         noise_mode="rollout", annealing="linear")
    batches = {}
    while not opt.done:
        b = opt.ask()
        batches[b.update] = tuple(b.indices)
        r = run_batch(t, b)
        opt.tell(b.update, r.q, r.phi, r.status, r.metrics)
    return tuple(row.cost for row in opt.curve), batches


def curve_rows(out: Path) -> list[dict]:
    with open(out / "curve.csv") as f:
        return list(csv.DictReader(f))


def costs(out: Path) -> tuple[float, ...]:
    return tuple(float(r["cost"]) for r in curve_rows(out))


def rollout_rows(out: Path) -> list[dict]:
    with open(out / "rollouts.csv") as f:
        return list(csv.DictReader(f))


def updates_done(out: Path) -> int:
    try:
        return max(0, len((out / "curve.csv").read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def audit(out: Path, task: str, updates: int, rollouts: int, seed: int, reuse: int | None = None) -> dict:
    """What a run directory says against the calm in-process run: ``identical`` (curve costs equal bit
    for bit, NaN == NaN, row for row), ``updates_lost`` (update numbers 0…U that no row of curve.csv
    carries: a row written twice does not stand in for a missing one), ``lost`` / ``doubled`` /
    ``extra`` rollouts (``(update, index)`` pairs of rollouts.csv against the batches run in-process)."""
    want, batches = reference(task, updates, rollouts, seed, reuse)
    rows = curve_rows(out)
    got = [float(r["cost"]) for r in rows]
    keys = [(int(r["update"]), int(r["index"])) for r in rollout_rows(out)]
    expected = {(u, i) for u, idx in batches.items() for i in idx}
    return {
        "identical": len(got) == len(want) and bool(np.array_equal(np.array(got), np.array(want), equal_nan=True)),
        "updates_lost": len(set(range(len(want))) - {int(r["update"]) for r in rows}),
        "lost": len(expected - set(keys)), "doubled": len(keys) - len(set(keys)), "extra": len(set(keys) - expected),
    }


def checkpoint_meta(out: Path) -> dict:
    from pi2_dist.learner import checkpoint

    return checkpoint.load(out)[1]


def listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout: float, what: str, poll: float = 0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Fleet:
    """The processes of one scenario; :meth:`close` kills whatever is still running."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env(),
                             cwd=self.tmp)
        log.close()
        self.procs[name] = p
        return p

    def start(self, name: str, *args: str) -> subprocess.Popen:
        return self.spawn(name, [*PI2, *args])

    def log(self, name: str) -> str:
        try:
            return (self.tmp / f"{name}.log").read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def router(self, name: str = "router", *, connect: str | None = None, port: int | None = None) -> str:
        """A router on a free loopback port (``connect``: another router to join); returns its endpoint."""
        port = port or free_port()
        ep = f"tcp/127.0.0.1:{port}"
        self.start(name, "router", "--listen", ep, *(["--connect", connect] if connect else []))
        wait_for(lambda: listening(port), 20, f"router {name} on {ep}")
        return ep

    def worker(self, name: str, ep: str, *extra: str) -> subprocess.Popen:
        return self.start(name, "worker", "--connect", ep, "--id", name, *extra)

    def workers_up(self, *names: str, timeout: float = 40) -> None:
        wait_for(lambda: all("up:" in self.log(n) for n in names), timeout, f"workers {names} up")

    def learner(self, name: str, ep: str, out: Path, *, task: str = KIN, updates: int = 6, rollouts: int = 6,
                seed: int = 1, extra: tuple[str, ...] = ()) -> subprocess.Popen:
        return self.start(name, "learner", "--connect", ep, "--task", task, "--updates", str(updates), "--rollouts",
                          str(rollouts), "--seed", str(seed), "--out", str(out), "--no-progress", *extra)

    def wait(self, name: str, timeout: float = 90) -> int:
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} did not finish in {timeout} s; log:\n{self.log(name)[-3000:]}") from None

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass
