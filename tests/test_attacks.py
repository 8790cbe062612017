"""Attacks by a peer that holds a worker's network access in plain mode (no TLS, no ACL; the secured
per-worker-identity mode is tested elsewhere), over real processes and real Zenoh on loopback.

Each test starts a router and two honest workers, runs the attack from its own process
(:mod:`support.attacker`, so its CPU and GIL do not slow the learner under test) against a learner of a
known run id, and checks that the attack was refused or had no effect on the learning curve (bit-identical
to the in-process run, :func:`support.fleet.audit`); where an attack may cost time, the learner's wall
time is compared with an undisturbed twin run in the same test (same fleet, same flags, another run id).
Every test also checks that the attack happened (the attacker reports what it sent, the learner's
refusal counters show it).

Measured slowdowns and memory are printed (``pytest -s``) for docs/protocol.md.
"""

from __future__ import annotations

import ast
import csv
import json
import os
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from support import attacker as att
from pi2_dist.learner.distributed import JOIN_EVERY, JOIN_LOG
from support.fleet import KIN, Fleet, audit, checkpoint_meta, wait_for

ATTACKER = [sys.executable, "-m", "support.attacker"]
U, K, SEED = 20, 6, 21
CLEAN = {"identical": True, "updates_lost": 0, "lost": 0, "doubled": 0, "extra": 0}


@dataclass
class Learned:
    """One learner process, run to its end."""

    run: str
    out: Path
    rc: int
    wall: float  # seconds from spawn to exit (the interpreter's start included, the same for every run)
    log: str
    audit: dict
    dropped: dict = field(default_factory=dict)  # the closing line's refusal counts
    elapsed: float = 0.0  # the learner's own "done: N updates in X s"
    maxrss_mib: float = 0.0  # peak RSS of the process (getrusage of the reaped child)
    vmhwm_mib: float = 0.0  # /proc/<pid>/status VmHWM, last value read before the exit

    def workers_column(self) -> list[int]:
        with open(self.out / "curve.csv") as f:
            return [int(r["workers"]) for r in csv.DictReader(f) if r.get("workers")]


@pytest.fixture
def fleet(tmp_path):
    f = Fleet(tmp_path)
    yield f
    f.close()


def _honest(f: Fleet, *names: str, delay: str = "0.01") -> str:
    ep = f.router()
    for n in names or ("w0", "w1"):
        f.worker(n, ep, "--delay", delay)
    f.workers_up(*(names or ("w0", "w1")))
    return ep


def _attack(f: Fleet, name: str, attack: str, ep: str, run: str, *args: str, max_seconds: float = 90) -> None:
    """Start an attacker process; returns once it has declared what it declares up front."""
    p = f.spawn(name, [*ATTACKER, attack, ep, run, "--max-seconds", str(max_seconds), *args])
    wait_for(lambda: "up:" in f.log(name) or p.poll() is not None, 60, f"attacker {name}")
    assert p.poll() is None, f.log(name)


def _report(f: Fleet, name: str, timeout: float = 30) -> dict:
    """What the attacker did (it stops by itself once the learner it attacks is gone)."""
    assert f.wait(name, timeout) == 0, f.log(name)[-3000:]
    lines = re.findall(r"^attacker: (\{.*\})$", f.log(name), re.M)
    assert lines, f.log(name)[-3000:]
    return json.loads(lines[-1])


def _hwm_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as fh:
            m = re.search(r"^VmHWM:\s+(\d+) kB", fh.read(), re.M)
        return int(m.group(1)) if m else 0
    except OSError:
        return 0


def _learn(f: Fleet, ep: str, run: str, *, updates: int = U, rollouts: int = K, seed: int = SEED,
           reuse: int | None = None, extra: tuple[str, ...] = (), timeout: float = 120, watch=None) -> Learned:
    """Run a learner (``pi2 learner --run-id RUN``) to its end; ``watch(seconds)`` (optional) is called while
    it runs and may raise to fail early."""
    out = f.tmp / run
    flags = ("--run-id", run, *(("--reuse", str(reuse)) if reuse is not None else ()), *extra)
    t0 = time.monotonic()
    p = f.learner(run, ep, out, updates=updates, rollouts=rollouts, seed=seed, extra=flags)
    hwm = [0]
    stop = threading.Event()

    def watch_hwm():
        while not stop.wait(0.02):
            hwm[0] = max(hwm[0], _hwm_kib(p.pid))

    th = threading.Thread(target=watch_hwm, daemon=True)
    th.start()
    try:
        while True:  # reap it ourselves: wait4 gives this child's own peak RSS
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                p.returncode = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"learner {run} did not finish in {timeout} s; log:\n{f.log(run)[-3000:]}")
            if watch is not None:
                watch(time.monotonic() - t0)
            time.sleep(0.01)
    finally:
        stop.set()
        th.join()
    wall = time.monotonic() - t0
    log = f.log(run)
    assert p.returncode == 0, f"learner {run} exited {p.returncode}:\n{log[-3000:]}"
    done = re.findall(rf"learner {re.escape(run)} done: \d+ updates in ([0-9.]+) s;.*dropped (\{{.*\}}|none)$", log,
                      re.M)
    assert done, log[-3000:]
    elapsed, dropped = float(done[-1][0]), done[-1][1]
    return Learned(run, out, p.returncode, wall, log, audit(out, KIN, updates, rollouts, seed, reuse),
                   {} if dropped == "none" else ast.literal_eval(dropped), elapsed, usage.ru_maxrss / 1024,
                   hwm[0] / 1024)


def _say(what: str, twin: Learned, hit: Learned, **more) -> float:
    ratio = hit.wall / twin.wall
    extra = "".join(f"; {k} {v}" for k, v in more.items())
    print(f"\n[attack] {what}: learner {hit.wall:.2f} s vs twin {twin.wall:.2f} s (x{ratio:.2f}; the learners' own "
          f"{hit.elapsed:.2f} s vs {twin.elapsed:.2f} s){extra}; dropped {hit.dropped}")
    return ratio


def _no_crash(f: Fleet) -> None:
    for name in f.procs:
        log = f.log(name)
        assert "Traceback" not in log and "error in" not in log, f"{name}:\n{log[-3000:]}"


# --- 1. ghosts that answer their own tickets with forged costs ------------------------------------------
def test_ghost_workers_forging_costs_are_quarantined_on_probation(fleet):
    ep = _honest(fleet)
    _attack(fleet, "ghosts", "ghosts", ep, "r1", "--count", "4", "--prefix", "g", "--answer", "zeros")
    hit = _learn(fleet, ep, "r1")
    rep = _report(fleet, "ghosts")
    assert rep["tokens"] == 4 and rep["answered_zeros"] >= 4, rep  # they took tickets and lied about them
    assert hit.audit == CLEAN, hit.audit
    for g in ("g0", "g1", "g2", "g3"):
        assert re.search(rf"worker {g} quarantined for the run at update \d+: ", hit.log), hit.log[-3000:]
    meta = checkpoint_meta(hit.out)
    assert sorted(meta["verify"]["quarantined"]) == ["g0", "g1", "g2", "g3"], meta["verify"]
    assert meta["verify"]["mismatches"] >= 4
    assert meta["rollbacks"] == 0  # caught on probation: none of their rows was ever applied
    print(f"\n[attack] 4 forging ghosts: {rep['answered_zeros']} forged results, quarantined "
          f"{sorted(meta['verify']['quarantined'])}, {meta['rollbacks']} rollbacks; dropped {hit.dropped}")
    _no_crash(fleet)


# --- 2. many ghosts that never answer ---------------------------------------------------------------------
GHOST_DEADLINE = "0.2"  # --deadline: a ghost holds the rollouts it is given this long (1 s would do, slower)


def test_two_hundred_silent_ghosts_cost_bounded_time(fleet):
    ep = _honest(fleet)
    flags = ("--deadline", GHOST_DEADLINE)
    twin = _learn(fleet, ep, "twin2", extra=flags)
    _attack(fleet, "ghosts", "ghosts", ep, "r2", "--count", "200", "--prefix", "g", "--answer", "none")
    hit = _learn(fleet, ep, "r2", extra=flags)
    rep = _report(fleet, "ghosts")
    assert rep["tokens"] == 200 and rep["tickets_ignored"] >= 100, rep  # ghosts were given work and sat on it
    assert twin.audit == CLEAN and hit.audit == CLEAN, (twin.audit, hit.audit)
    assert max(hit.workers_column()) == 202
    missed = len(set(re.findall(r"worker (g\d+) missed its deadline", hit.log)))
    ratio = _say("200 silent ghost tokens (--deadline 0.2)", twin, hit, ghosts_that_missed_a_deadline=missed)
    assert missed >= 100
    # before anyone delivered, every idle member gets a copy of a held ticket; afterwards a ghost's tickets are
    # backed up by the honest workers: measured x1.3-x1.5 (before those rules: x6-x9, and x48 for one of them)
    assert ratio < 5, ratio
    _no_crash(fleet)


# --- 3. withdrawing a live worker's token ------------------------------------------------------------------
@pytest.mark.parametrize("which", ["same-id-other-caps", "identical-key"])
def test_a_copy_of_a_live_workers_token_declared_and_withdrawn_does_not_remove_it(fleet, which):
    ep = _honest(fleet, delay="0.02")
    if which == "identical-key":
        args = ("--copy-of", "w0")
    else:
        args = ("--key", att.worker_key("w0", concurrency=1, tasks=KIN, waves=False))
    _attack(fleet, "flipper", "tokens", ep, "r3", *args, "--flips", "1000", "--period", "0.01")
    hit = _learn(fleet, ep, "r3", updates=30)
    rep = _report(fleet, "flipper")
    if which == "identical-key":
        assert rep["copied"] == 1, rep  # the attacker found w0's exact key on the network
        assert "/w0/kind=sim/concurrency=1024/" in fleet.log("flipper")
    assert rep["flips"] >= 10 and rep["withdrawn"] == rep["flips"], rep
    assert hit.audit == CLEAN, hit.audit
    assert "worker w0 joined" in hit.log
    assert not re.search(r"worker w[01] (left|was dropped|is out)", hit.log), hit.log[-3000:]
    w0_rollouts = sum(1 for line in fleet.log("w0").splitlines() if "run r3 update" in line)
    assert w0_rollouts >= 5, fleet.log("w0")[-2000:]  # and it kept getting work all along
    if which == "same-id-other-caps":
        assert hit.dropped.get("token", 0) >= rep["flips"] // 2, hit.dropped  # "a second token for worker w0"
    print(f"\n[attack] {which} token of w0 declared and withdrawn {rep['flips']} times: w0 stayed; "
          f"dropped {hit.dropped}")
    _no_crash(fleet)


# --- 4. wildcard worker tokens -----------------------------------------------------------------------------
WILDCARDS = ("pi2/v1/worker/**", "pi2/v1/worker/*/kind=sim/concurrency=1/tasks=x/noise=seed")


def test_wildcard_tokens_neither_block_a_new_worker_nor_join_the_learner(fleet):
    ep = _honest(fleet)
    args = [x for k in WILDCARDS for x in ("--key", k)]
    # and, as a control that the id check works at all: a token under an exact id (for another task, so the
    # learner never gives that fake member work)
    args += ["--key", att.worker_key("taken", tasks="viapoint-2")]
    _attack(fleet, "wild", "tokens", ep, "r4", *args)
    fleet.worker("w2", ep, "--delay", "0.01")
    fleet.worker("taken", ep, "--delay", "0.01")
    wait_for(lambda: fleet.procs["taken"].poll() is not None, 30, "the worker whose id is taken to exit")
    assert "already in use" in fleet.log("taken"), fleet.log("taken")
    fleet.workers_up("w2")
    assert fleet.procs["w2"].poll() is None, fleet.log("w2")
    hit = _learn(fleet, ep, "r4")
    rep = _report(fleet, "wild")
    assert rep["tokens"] == 3, rep
    assert hit.audit == CLEAN, hit.audit
    assert "worker w2 joined" in hit.log
    assert any("run r4 update" in line for line in fleet.log("w2").splitlines()), fleet.log("w2")  # it served
    # the learner saw the wildcard tokens and refused them (counted "token"); none became a member
    assert hit.dropped.get("token", 0) >= 1, hit.dropped
    assert "wildcard or a forbidden character" in hit.log
    assert not re.search(r"worker \S*\* joined", hit.log)
    assert max(hit.workers_column()) == 4  # w0, w1, w2 and "taken" (the attacker's exact token)
    print(f"\n[attack] wildcard tokens {WILDCARDS}: w2 started and served; dropped {hit.dropped}")
    _no_crash(fleet)


# --- 5. a finite cost that overflows a sum -----------------------------------------------------------------
@pytest.mark.parametrize("as_whom", ["ghost-member", "impersonating-w0"])
def test_a_result_row_of_1e307_is_refused_and_theta_stays_finite(fleet, as_whom):
    ep = _honest(fleet)
    if as_whom == "ghost-member":
        args = ("--ids", "h0")
    else:  # no token: results under w0's id for w0's own tickets, racing w0 (the forger is faster)
        args = ("--ids", "w0", "--no-token")
    _attack(fleet, "huge", "ghosts", ep, "r5", *args, "--answer", "huge")
    hit = _learn(fleet, ep, "r5", extra=("--deadline", "0.5"))
    rep = _report(fleet, "huge")
    assert rep["answered_huge"] >= 1, rep
    assert hit.dropped.get("finite", 0) >= 1, hit.dropped  # refused by the codec
    assert hit.audit == CLEAN, hit.audit
    theta = np.load(hit.out / "theta.npy")
    assert np.isfinite(theta).all() and np.abs(theta).max() < 1e6
    print(f"\n[attack] 1e307 rows as {as_whom}: {rep['answered_huge']} sent; dropped {hit.dropped}")
    _no_crash(fleet)


# --- 6. result floods --------------------------------------------------------------------------------------
@pytest.mark.parametrize("who", ["random-non-members", "live-member-w0"])
def test_a_result_flood_is_refused_cheaply(fleet, who):
    ep = _honest(fleet, delay="0.02")
    flags = ("--deadline", "1")
    twin = _learn(fleet, ep, "twin6", updates=30, extra=flags)
    ids = ("--random",) if who == "random-non-members" else ("--ids", "w0")
    _attack(fleet, "flood", "flood", ep, "r6", *ids, "--rate", "2000", "--seconds", "60")
    hit = _learn(fleet, ep, "r6", updates=30, extra=flags)
    rep = _report(fleet, "flood")
    rate = rep["sent"] / max(rep["seconds"], 1e-9)
    assert rep["sent"] >= 500 and rate >= 500, rep
    assert twin.audit == CLEAN and hit.audit == CLEAN, (twin.audit, hit.audit)
    d = hit.dropped
    if who == "random-non-members":
        assert d.get("member", 0) >= rep["sent"] // 2, (d, rep)  # refused before decoding
    else:
        assert d.get("rate", 0) >= rep["sent"] // 2, (d, rep)  # beyond w0's bucket: refused before decoding
        assert d.get("unknown_ticket", 0) >= 1, d  # the few within the bucket: decoded, matched no ticket
        assert "worker w0 quarantined" not in hit.log and "worker w0 left" not in hit.log
    # w0's bucket is the flood's too: its genuine results are refused ("rate") while the flood lasts, so its
    # tickets miss their deadline (--deadline 1) and go to w1, then w0's tickets get backups on w1
    missed = hit.log.count("worker w0 missed its deadline")
    ratio = _say(f"result flood from {who} at {rate:.0f}/s ({rep['sent']} messages, --deadline 1)", twin, hit,
                 w0_missed_deadlines=missed)
    assert ratio < 10, ratio
    _no_crash(fleet)


# --- 7. oversized messages ---------------------------------------------------------------------------------
def test_oversized_results_are_refused_and_memory_stays_bounded(fleet):
    """64 MiB + 1 B passes the links (their limit is 64 MiB + 64 KiB, room for key and headers) and is refused by
    the learner: before copying it on a key without a token, by the codec's size check on a member's key. A
    payload beyond the links' limit never reaches the learner at all (a link drops it)."""
    from pi2_dist.transport.session import MAX_MESSAGE_SIZE

    ep = _honest(fleet, delay="0.02")
    # 150 updates: the attacker encodes and sends eight payloads of 64 MiB while the learner runs, which
    # takes seconds on a loaded machine
    twin = _learn(fleet, ep, "twin7", updates=150)
    n, sizes = 2, ((64 << 20) + 1, MAX_MESSAGE_SIZE + 1)
    _attack(fleet, "big", "oversize", ep, "r7", "--ids", "w0,nobody", "--count", str(n), "--bytes",
            ",".join(map(str, sizes)), "--period", "0.05")
    hit = _learn(fleet, ep, "r7", updates=150)
    rep = _report(fleet, "big")
    assert rep["sent"] == 2 * n * len(sizes), rep  # all of them while the learner ran
    assert hit.audit == CLEAN and twin.audit == CLEAN
    d = hit.dropped
    assert d.get("size", 0) == n, d  # 64 MiB + 1 on w0's key: within its bucket, refused by the codec
    assert d.get("member", 0) == n, d  # on a key without a token: refused before it is even copied
    grown = hit.maxrss_mib - twin.maxrss_mib
    _say(f"{2 * n} payloads of 64 MiB + 1 B and {2 * n} of {MAX_MESSAGE_SIZE + 1} B", twin, hit,
         peak_rss_mib=f"{hit.maxrss_mib:.0f} vs twin {twin.maxrss_mib:.0f} (+{grown:.0f})",
         vmhwm_mib=f"{hit.vmhwm_mib:.0f} vs {twin.vmhwm_mib:.0f}")
    # the learner holds at most a message or two of 64 MiB at once (Zenoh's reassembly buffer, its copy)
    assert grown < 6 * 64, (hit.maxrss_mib, twin.maxrss_mib)
    _no_crash(fleet)


# --- 8. thousands of ghost tokens ---------------------------------------------------------------------------
MANY = 7400


def _many_ghosts(fleet, run: str, when: str):
    ep = _honest(fleet)
    # 25 rollouts per update (K=24, no reuse): a ghost given a rollout holds it until a worker that has
    # delivered backs it up (a newcomer's tickets are suspects), or, before any has, until an idle member's
    # copy of it comes back
    # declared mid-run, 30 updates: the learner outlives the attacker declaring all its tokens (seconds)
    flags = dict(updates=12 if when == "now" else 30, rollouts=24, reuse=0, extra=("--deadline", GHOST_DEADLINE))
    twin = _learn(fleet, ep, "twin8" + run[-1], **flags)
    _attack(fleet, "ghosts", "ghosts", ep, run, "--count", str(MANY), "--prefix", "g", "--answer", "none",
            "--when", when)

    def honest_served(seconds: float) -> None:
        # the honest workers get rollouts of this run early on (as backups of the ghosts' tickets once those
        # missed a deadline): if they have none after a while, the learner has lost them. Declared before the
        # learner, their tokens wait in line with the ghosts' for a seat; the seats turn over at ~1,000 a
        # second on 2 idle cores (the line of 6,400 in 7 s at worst), half that on a loaded machine
        if seconds > 30 and not any(f"run {run} update" in fleet.log(w) for w in ("w0", "w1")):
            raise AssertionError(f"after {seconds:.0f} s neither honest worker has run a rollout of {run}:\n"
                                 + "\n".join(fleet.log(run).splitlines()[-20:]))

    hit = _learn(fleet, ep, run, timeout=90, watch=honest_served, **flags)
    rep = _report(fleet, "ghosts")
    assert rep["tokens"] == MANY, rep
    assert twin.audit == CLEAN and hit.audit == CLEAN, (twin.audit, hit.audit)
    members = max(hit.workers_column())
    assert 1000 <= members <= 1024, members  # the cap held, and the ghosts did take their places
    joins = hit.log.count(" joined ")
    # joins beyond the first JOIN_LOG are counted in a line at most every JOIN_EVERY s (the ghosts churn
    # through the seats: a slow machine seats tens of thousands within the 90 s the run may take)
    assert joins <= JOIN_LOG + 90 / JOIN_EVERY + 1, joins
    assert "worker w0 left" not in hit.log and "worker w1 left" not in hit.log
    missed = len(set(re.findall(r"worker (g\d+) missed its deadline", hit.log)))
    ratio = _say(f"{MANY} silent ghost tokens ({when}, K=24 reuse 0, --deadline {GHOST_DEADLINE})", twin, hit,
                 join_lines=joins, max_members=members, ghosts_that_missed_a_deadline=missed,
                 tokens_while_learner_ran=rep.get("tokens_while_learner_ran"))
    # the ghosts hold tickets until backups or deadlines free them: measured x1.8-x8.1 mid-run and x5.5-x14
    # declared before the learner, on 2 busy cores
    assert ratio < 50, ratio  # (a stalled run ends at the timeout above)
    _no_crash(fleet)


def test_seven_thousand_ghost_tokens_arriving_mid_run_are_capped(fleet):
    """The ghosts arrive once the honest workers have delivered (from update 3 on)."""
    _many_ghosts(fleet, "r8a", "update=3")


def test_seven_thousand_ghost_tokens_declared_before_the_learner_are_capped(fleet):
    _many_ghosts(fleet, "r8b", "now")


# --- 9. params query flood ----------------------------------------------------------------------------------
def test_a_params_query_flood_is_refused_and_costs_bounded_time(fleet):
    ep = _honest(fleet, delay="0.02")
    flags = ("--deadline", "1")
    twin = _learn(fleet, ep, "twin9", updates=30, extra=flags)
    _attack(fleet, "params", "params", ep, "r9", "--rate", "2500", "--seconds", "60", "--as", "mallory")
    hit = _learn(fleet, ep, "r9", updates=30, extra=flags)
    rep = _report(fleet, "params")
    rate = rep["sent"] / max(rep["seconds"], 1e-9)
    assert rep["sent"] >= 500 and rate >= 500, rep
    assert rep.get("replies_ok", 0) == 0, rep  # no θ+ε for rollouts the asker holds no ticket for
    assert hit.audit == CLEAN and twin.audit == CLEAN
    d = hit.dropped
    refused = d.get("rate", 0) + d.get("stale", 0) + d.get("queue_full", 0)
    assert d.get("rate", 0) >= 1 and refused >= rep["sent"] // 2, (d, rep)
    ratio = _say(f"params query flood at {rate:.0f}/s ({rep['sent']} queries)", twin, hit,
                 replies={k: v for k, v in rep.items() if k.startswith(("replies", "err:"))})
    assert ratio < 5, ratio
    _no_crash(fleet)


# --- 10. log injection through keys --------------------------------------------------------------------------
def test_newlines_and_escape_codes_in_keys_do_not_forge_log_lines(fleet):
    ep = _honest(fleet, delay="0.02")
    _attack(fleet, "inject", "badkeys", ep, "r10", "--count", "3", "--member", "w0")
    hit = _learn(fleet, ep, "r10", updates=30)
    rep = _report(fleet, "inject")
    assert rep.get("results", 0) >= len(att.BAD_IDS) and rep.get("tokens", 0) >= 1, rep  # Zenoh carried them
    assert hit.audit == CLEAN, hit.audit
    d = hit.dropped
    assert d.get("member", 0) >= rep["results"] // 2 and d.get("token", 0) >= 1, (d, rep)
    raw = (hit.out.parent / "r10.log").read_bytes()
    for bad in (b"\x1b", b"\r", b"\x07", "\u2028".encode(), "\x85".encode()):
        assert bad not in raw, bad
    lines = raw.decode().split("\n")
    assert not [line for line in lines if line.startswith(att.FORGED)]  # a genuine one reads "learner r10 done"
    # escaped instead, inside the genuine line of the refusal
    escaped = [line for line in lines if "\\n" + att.FORGED in line]
    assert escaped and all(re.match(r"\d\d:\d\d:\d\d pi2\.learner: dropped ", line) for line in escaped), escaped
    print(f"\n[attack] newline/ANSI worker ids: {rep}; dropped {d}")
    _no_crash(fleet)
