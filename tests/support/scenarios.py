"""Fault scenarios over real processes and real Zenoh on loopback, each run once and measured.

Each function runs one scenario in ``tmp`` and returns a :class:`Outcome`: what happened, the audit of
the run directory against the calm in-process run (:func:`support.fleet.audit`) and the learner's wall
time. The fault tests assert on them; ``tests/support/faults_table.py`` runs each beside its undisturbed
twin and prints the results table.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .fleet import KIN, TESTS, Fleet, audit, checkpoint_meta, rollout_rows, updates_done, wait_for


@dataclass
class Outcome:
    name: str
    happened: str
    audit: dict
    wall: float  # seconds from the learner's start to its exit
    logs: dict[str, str] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        a = self.audit
        return a["identical"] and a["updates_lost"] == 0 and a["lost"] == a["doubled"] == a["extra"] == 0


def _finish(f: Fleet, name: str, out: Path, happened: str, t0: float, spec: tuple, learner: str = "learner",
            timeout: float = 120) -> Outcome:
    rc = f.wait(learner, timeout)
    wall = time.monotonic() - t0
    logs = {n: f.log(n) for n in f.procs}
    if rc != 0:
        raise AssertionError(f"{learner} exited {rc}:\n{logs[learner][-3000:]}")
    return Outcome(name, happened, audit(out, *spec), wall, logs, checkpoint_meta(out))


def _dropped(log: str) -> str:
    m = re.findall(r"dropped (\{.*\}|none)", log)
    return m[-1] if m else "?"


# --- the scenarios -----------------------------------------------------------------------------------
def calm(tmp: Path, *, updates: int = 20, rollouts: int = 6, seed: int = 21, delay: str = "0.03",
         workers: int = 2, extra: tuple[str, ...] = (), task: str = KIN) -> Outcome:
    """The undisturbed twin: ``workers`` workers, nothing happens."""
    f = Fleet(tmp)
    try:
        ep = f.router()
        names = [f"w{i}" for i in range(workers)]
        for n in names:
            f.worker(n, ep, "--delay", delay)
        f.workers_up(*names)
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, task=task, updates=updates, rollouts=rollouts, seed=seed, extra=extra)
        return _finish(f, "calm", out, "nothing", t0, (task, updates, rollouts, seed))
    finally:
        f.close()


def worker_sigkill(tmp: Path, *, updates: int = 20, rollouts: int = 6, seed: int = 21, fault: bool = True) -> Outcome:
    f = Fleet(tmp)
    try:
        ep = f.router()
        w0 = f.worker("w0", ep, "--delay", "0.03")
        f.worker("w1", ep, "--delay", "0.03")
        f.workers_up("w0", "w1")
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed)
        wait_for(lambda: updates_done(out) >= 4, 60, "4 updates")
        if fault:
            w0.send_signal(signal.SIGKILL)
        o = _finish(f, "worker SIGKILLed mid-run", out, "", t0, (KIN, updates, rollouts, seed))
        m = re.search(r"worker w0 left(; (\d+) rollouts reassigned)?", o.logs["learner"])
        o.happened = (f"token vanished at once, {m.group(2) or 0} rollouts reassigned to w1" if m else "?")
        return o
    finally:
        f.close()


def worker_sigstop(tmp: Path, *, updates: int = 50, rollouts: int = 6, seed: int = 21, fault: bool = True) -> Outcome:
    """w0 frozen past ``--deadline 1`` then resumed: its share goes to w1, its late result is dropped
    (the run is long enough to still be going when w0 wakes up)."""
    f = Fleet(tmp)
    try:
        ep = f.router()
        w0 = f.worker("w0", ep, "--delay", "0.1")
        f.worker("w1", ep, "--delay", "0.1")
        f.workers_up("w0", "w1")
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed, extra=("--deadline", "1"))
        wait_for(lambda: updates_done(out) >= 4, 60, "4 updates")
        # freeze it while it holds a ticket: right after an assignment reached it
        n0 = f.log("w0").count(" rollouts ")
        wait_for(lambda: f.log("w0").count(" rollouts ") > n0, 30, "w0 to finish a batch")
        if fault:
            w0.send_signal(signal.SIGSTOP)
            try:
                wait_for(lambda: "w0 missed its deadline" in f.log("learner"), 30, "the deadline to pass")
                time.sleep(1.0)
            finally:
                w0.send_signal(signal.SIGCONT)
        o = _finish(f, "worker frozen (SIGSTOP) past the deadline, then SIGCONT", out, "", t0,
                    (KIN, updates, rollouts, seed))
        d = o.meta.get("dropped", {})
        o.happened = (f"deadline missed, its share reassigned to w1; once resumed, its results for voided tickets "
                      f"were dropped ({d.get('late', 0)} late, {d.get('stale', 0)} stale), none counted twice")
        return o
    finally:
        f.close()


def worker_joins_mid_update(tmp: Path, *, updates: int = 12, rollouts: int = 8, seed: int = 22,
                            hostile: float | None = None, fault: bool = True) -> Outcome:
    """w0 takes one rollout at a time (9 per update: ``--reuse 0``), slowly; a worker started during an
    update gets rollouts of that very update, fetching its job from the learner's queryable (it missed
    the broadcast). When a joiner happens to arrive between two updates it simply gets the next job's
    broadcast; then another one joins (up to 3). ``hostile``: a :mod:`support.hostile` peer is on the
    network too, holding every query that many seconds."""
    f = Fleet(tmp)
    try:
        ep = f.router()
        if hostile is not None:
            f.spawn("hostile", [sys.executable, "-m", "support.hostile", ep, "--hold", str(hostile), "--copies", "1"])
            wait_for(lambda: "up:" in f.log("hostile"), 30, "the hostile peer")
        f.worker("w0", ep, "--delay", "0.08", "--concurrency", "1")
        f.workers_up("w0")
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed, extra=("--reuse", "0"))
        wait_for(lambda: updates_done(out) >= 2, 60, "2 updates")
        joined = []
        while fault and len(joined) < 3 and f.procs["learner"].poll() is None:
            name = f"w{len(joined) + 1}"
            # w0 holds still while the joiner starts (a loaded machine starts a process slower than the run
            # goes on): the open update then still has rollouts for it; a ticket of w0 whose deadline passes
            # meanwhile goes to the joiner, the curve is the same either way
            f.procs["w0"].send_signal(signal.SIGSTOP)
            try:
                f.worker(name, ep, "--delay", "0.08", "--concurrency", "1")
                joined.append(name)
                wait_for(lambda: " rollouts " in f.log(name) or f.procs["learner"].poll() is not None, 30,
                         f"{name} to run rollouts")
            except AssertionError:
                break
            finally:
                f.procs["w0"].send_signal(signal.SIGCONT)
            if "job fetched from the learner" in f.log(name):
                break
        o = _finish(f, "worker joining mid-update", out, "", t0, (KIN, updates, rollouts, seed, 0))
        fetched = [w for w in joined if "job fetched from the learner" in o.logs.get(w, "")]
        first = next((int(r["update"]) for r in rollout_rows(out) if fetched and r["worker"] == fetched[0]), None)
        o.happened = (f"{fetched[0]} joined during update {first}, fetched that open job from the learner and ran "
                      f"rollouts of it" if fetched else f"joiners {joined} arrived between updates")
        o.meta["fetched"] = bool(fetched)
        o.meta["joined"] = joined
        return o
    finally:
        f.close()


def learner_sigkill_resume(tmp: Path, *, updates: int = 16, rollouts: int = 6, seed: int = 23,
                           fault: bool = True) -> Outcome:
    """The learner SIGKILLed while its workers hold tickets of an update, then ``--resume``d."""
    f = Fleet(tmp)
    try:
        ep = f.router()
        f.worker("w0", ep, "--delay", "0.15")
        f.worker("w1", ep, "--delay", "0.15")
        f.workers_up("w0", "w1")
        out = tmp / "run"
        t0 = time.monotonic()
        lr = f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed)
        wait_for(lambda: updates_done(out) >= 5, 60, "5 updates")
        n = updates_done(out)
        wait_for(lambda: updates_done(out) > n, 30, "the next update")
        time.sleep(0.05)  # the workers are now simulating the next update (0.15 s each)
        if not fault:
            return _finish(f, "learner SIGKILLed mid-update, then --resume", out, "nothing", t0,
                           (KIN, updates, rollouts, seed))
        lr.send_signal(signal.SIGKILL)
        lr.wait(10)
        at = updates_done(out)
        f.start("resumed", "learner", "--resume", str(out), "--connect", ep, "--no-progress")
        o = _finish(f, "learner SIGKILLed mid-update, then --resume", out, "", t0, (KIN, updates, rollouts, seed),
                    learner="resumed")
        foreign = o.meta.get("dropped", {}).get("foreign", 0)
        o.happened = (f"killed with {at} updates on disk and the next in flight; the resumed learner (new epoch) "
                      f"redid that update from the checkpoint"
                      + (f", dropping {foreign} results addressed to the dead one" if foreign else ""))
        return o
    finally:
        f.close()


def router_restart(tmp: Path, *, updates: int = 20, rollouts: int = 6, seed: int = 24, fault: bool = True) -> Outcome:
    f = Fleet(tmp)
    try:
        from .fleet import free_port

        port = free_port()
        ep = f.router(port=port)
        f.worker("w0", ep, "--delay", "0.03")
        f.worker("w1", ep, "--delay", "0.03")
        f.workers_up("w0", "w1")
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed)
        wait_for(lambda: updates_done(out) >= 4, 60, "4 updates")
        if not fault:
            return _finish(f, "router SIGKILLed and restarted mid-run", out, "nothing", t0,
                           (KIN, updates, rollouts, seed))
        f.procs["router"].kill()
        f.procs["router"].wait(10)
        at = updates_done(out)
        t_down = time.monotonic()
        time.sleep(1.0)
        f.router("router2", port=port)
        o = _finish(f, "router SIGKILLed and restarted mid-run", out, "", t0, (KIN, updates, rollouts, seed))
        o.happened = (f"router down ~1 s at update {at}: all tokens vanished, learner waited, clients reconnected "
                      f"and re-declared; run finished ({time.monotonic() - t_down:.1f} s after the kill)")
        return o
    finally:
        f.close()


def diverging_rollouts(tmp: Path, *, updates: int = 12, rollouts: int = 8, seed: int = 1, fault: bool = True) -> Outcome:
    """``pi2 local`` on ``diverge-kin-2``: some rollouts' state turns NaN (``fault=False``: the same arm
    without the blow-up, ``viapoint-kin-2``)."""
    from .fleet import PI2, env

    task = "diverge-kin-2" if fault else KIN
    out = Path(tmp) / "run"
    Path(tmp).mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    p = subprocess.run([*PI2, "local", "--task", task, "--workers", "2", "--updates", str(updates),
                        "--rollouts", str(rollouts), "--seed", str(seed), "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=120, env=env(), cwd=tmp)
    wall = time.monotonic() - t0
    if p.returncode != 0:
        raise AssertionError(p.stderr[-3000:])
    rows = rollout_rows(out)
    div = sum(r["status"] == "diverged" for r in rows)
    o = Outcome("simulation diverges (NaN state) in some rollouts", "", audit(out, task, updates, rollouts, seed), wall,
                {"local": p.stderr}, checkpoint_meta(out))
    o.meta["diverged"] = div
    o.happened = f"{div} rollouts reported `diverged` and left out of their update; the run went on"
    return o


def hostile_peer(tmp: Path, *, updates: int = 20, rollouts: int = 6, seed: int = 21, hold: float = 2.0,
                 join: bool = True, fault: bool = True) -> Outcome:
    """:mod:`support.hostile` on the network from the start (corrupted copies of everything, garbage
    replies to every query held ``hold`` s, a fake worker that never delivers); with ``join`` a third
    worker joins mid-run and must fetch its job past the garbage replies."""
    f = Fleet(tmp)
    try:
        ep = f.router()
        if fault:
            f.spawn("hostile", [sys.executable, "-m", "support.hostile", ep, "--hold", str(hold)])
            wait_for(lambda: "up:" in f.log("hostile"), 30, "the hostile peer")
        f.worker("w0", ep, "--delay", "0.03")
        f.worker("w1", ep, "--delay", "0.03")
        f.workers_up("w0", "w1")
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed, extra=("--deadline", "1"))
        if join:
            wait_for(lambda: updates_done(out) >= 6, 60, "6 updates")
            f.worker("w2", ep, "--delay", "0.03")
        o = _finish(f, "hostile peer", out, "", t0, (KIN, updates, rollouts, seed))
        d = o.meta.get("dropped", {})
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(d.items(), key=lambda kv: -kv[1]))
        o.happened = (f"learner refused {sum(d.values())} messages ({reasons}); fake worker missed "
                      f"{o.logs['learner'].count('sink-0 missed its deadline')} deadlines" if d else "nothing")
        return o
    finally:
        f.close()


def never_delivers(tmp: Path, *, updates: int = 40, rollouts: int = 6, seed: int = 15, fault: bool = True) -> Outcome:
    """A real worker that accepts assignments and never answers (``--delay 100000``), ``--deadline 1``."""
    f = Fleet(tmp)
    try:
        ep = f.router()
        f.worker("honest", ep, "--delay", "0.05")
        if fault:
            f.worker("sink", ep, "--delay", "100000")
        f.workers_up("honest", *(("sink",) if fault else ()))
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, updates=updates, rollouts=rollouts, seed=seed, extra=("--deadline", "1"))
        o = _finish(f, "worker that accepts assignments and never answers", out, "", t0,
                    (KIN, updates, rollouts, seed))
        log = o.logs["learner"]
        o.happened = (f"{log.count('sink missed its deadline')} deadlines missed in the whole run, then its tickets "
                      f"got backups on the idle honest worker ({log.count('backup of ticket')} backups)")
        return o
    finally:
        f.close()


SCENARIOS = {
    "worker_sigkill": worker_sigkill,
    "worker_sigstop": worker_sigstop,
    "worker_joins_mid_update": worker_joins_mid_update,
    "learner_sigkill_resume": learner_sigkill_resume,
    "router_restart": router_restart,
    "diverging_rollouts": diverging_rollouts,
    "never_delivers": never_delivers,
    "hostile_peer": hostile_peer,
}

__all__ = ["Outcome", "SCENARIOS", "TESTS", "calm"] + list(SCENARIOS)
