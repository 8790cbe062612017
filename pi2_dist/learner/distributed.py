"""The learner over Zenoh (``pi2 learner``): an optimizer whose rollouts run on remote workers.

Per update: ``opt.ask()`` → one job broadcast (θ, σ, seeds) → rollout indices assigned to the live
workers (:mod:`pi2_dist.learner.scheduler`) → results gathered, reassigning the share of any worker
that dies or misses its deadline, and checked by recomputation (:mod:`pi2_dist.learner.verify`)
→ ``opt.tell()`` with rows in batch order → curve, rollouts and a checkpoint written. Zenoh callbacks
only decode, validate and queue events (bounded queues; results of non-members and floods are refused
before decoding); this thread does the work. The learner is generic over any optimizer with
ask/tell/done/curve/state/load_state.

Trust: a worker found lying is quarantined for the run. What it delivered in earlier updates without
being checked is void: the learner restores the optimizer's state from before the first such update
(replaying the recorded, applied updates before it from the run's starting state — exact, since
``tell`` is deterministic) and runs the rest again; so the curve is the one an honest fleet gives.
A θ that is not finite after an update is never applied nor checkpointed: the run stops naming it.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import logging
import os
import queue
import random
import secrets
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from pi2_dist.core.noise import EVAL_INDEX
from pi2_dist.core.task import Task
from pi2_dist.learner import card as task_card
from pi2_dist.learner import checkpoint
from pi2_dist.optim.rundir import write_curve
from pi2_dist.learner.verify import PROBATION, RATE, Check, Verifier, same_rows
from pi2_dist.protocol import codec, keys
from pi2_dist.protocol.keys import printable
from pi2_dist.learner.scheduler import AcceptedRollout, Scheduler
from pi2_dist.learner.status import AFTER_UPDATE_EVERY, RunReport
from pi2_dist.transport.session import BLOCK, guarded, make_config, open_session
from pi2_dist.sim.execute import report_rollouts, rollout_params

log = logging.getLogger("pi2.learner")

ROLLOUT_COLUMNS = ["update", "index", "worker", "start", "end", "status"]
WAVE_MAX = 16  # at most this many first-wave tickets travel inside the job (else one assign message each)
CHECKPOINT_EVERY = 0.5  # seconds between checkpoint writes (each holds the newest update; at most this much
# learning is redone after a crash; a Ctrl-C or the end of the run writes the newest one at once)
EVENTS_MAX = 8192  # queued results and declines (Zenoh callbacks never block: beyond it they are refused)
QUEUED_BYTES_MAX = 512 << 20  # and their payload bytes
CONTROL_MAX = 65536  # queued liveliness events
PARAMS_MAX = 64  # queued params queries (beyond it a query is answered "busy" at once)
MAX_WORKERS = 1024  # members the learner keeps; beyond, tokens wait (PARKED_MAX) for a seat
PARKED_MAX = 16384  # tokens waiting for a member's seat (beyond: refused, counted "members")
CONCURRENCY_CAP = 1024  # advertised concurrency is read as at most this
RESULT_RATE = 50.0  # results per second a member may send beyond one per ticket it was given
RESULT_BURST = 64.0
JOIN_LOG = 32  # joins logged one by one; after that, a count at most every JOIN_EVERY seconds
JOIN_EVERY = 10.0
RESTART_AFTER = 0.005  # s: a ticket sent later than this after it was issued has its clock started again


class PoisonedUpdate(RuntimeError):
    """An update produced a θ or σ that is not finite: the run stops without applying or saving it."""


@dataclass
class LearnerConfig:
    """A resolved run (what ``config.toml`` holds)."""

    task: str
    updates: int
    rollouts: int
    seed: int
    out: Path
    connect: list[str] = field(default_factory=lambda: [keys.DEFAULT_ENDPOINT])
    algo: str = "pi2"
    reuse: int = 5
    noise: str = "rollout"
    annealing: str = "linear"
    sigma_scale: float | None = None  # None: the tuned scale (prepare() records the one used)
    run_id: str = ""  # empty: generated
    deadline: float = 5.0  # smallest per-ticket deadline, seconds
    zenoh_config: Path | None = None
    progress: bool = True
    verify: float = RATE  # chance that a trusted worker's rollout is recomputed and compared (1: all)
    probation: int = PROBATION  # rollouts of a new worker all checked before it is trusted
    verify_seed: int | None = None  # seed of the check sampling (None: secret, drawn per learner)
    max_share: float = 0.5  # of an update's rollouts one worker may hold while another could take them
    max_workers: int = MAX_WORKERS

    def optimizer_kw(self) -> dict:
        kw = dict(n_updates=self.updates, n_rollouts=self.rollouts, n_reuse=self.reuse, seed=self.seed,
                  noise_mode=self.noise, annealing=self.annealing)
        if self.sigma_scale is not None:
            kw["sigma_scale"] = self.sigma_scale
        return kw

    def to_toml(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if v is not None}
        d["out"] = str(self.out)
        if self.zenoh_config is not None:
            d["zenoh_config"] = str(self.zenoh_config)
        d.pop("progress", None)
        d.pop("verify_seed", None)  # the sampling stays secret; a resumed learner draws a new one
        return {"run": d}

    @classmethod
    def from_toml(cls, data: dict) -> "LearnerConfig":
        d = dict(data.get("run", data))
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown run settings: {', '.join(sorted(unknown))}")
        if "out" in d:
            d["out"] = Path(d["out"])
        if d.get("zenoh_config"):
            d["zenoh_config"] = Path(d["zenoh_config"])
        if isinstance(d.get("connect"), str):
            d["connect"] = [d["connect"]]
        return cls(**d)


class Interrupted(Exception):
    """The run was stopped (Ctrl-C or :meth:`DistributedLearner.stop`); the checkpoint is kept."""


class DistributedLearner:
    """Runs ``opt`` on ``task`` with the rollouts executed by Zenoh workers; writes ``cfg.out``."""

    def __init__(self, cfg: LearnerConfig, task: Task, opt, *, resume_meta: dict | None = None) -> None:
        self.cfg = cfg
        self.task = task
        self.opt = opt
        self.run_id = keys.check_name("run id", cfg.run_id)
        self.epoch = secrets.token_hex(8)  # this learner incarnation; results of an older one are foreign
        self._result_at = keys.all_results(self.run_id)[:-1]  # a worker's result key is this + its id
        self._assign_at = keys.assign(self.run_id, "w")[:-1]  # and its assign key this + its id
        self.sched = Scheduler(task.name, task.layout.n_steps, deadline_min=cfg.deadline,
                               robot_time=2.0 * task.layout.duration + 1.0, max_share=cfg.max_share,
                               guard_newcomers=True)
        self.rejects = codec.Rejects(log)
        self.events = _ResultQueue(EVENTS_MAX, QUEUED_BYTES_MAX)  # results, declines
        self.control: queue.Queue = queue.Queue(maxsize=CONTROL_MAX)  # liveliness
        self.param_queries: queue.Queue = queue.Queue(maxsize=PARAMS_MAX)
        self.verifier = Verifier(cfg.verify, cfg.probation, cfg.verify_seed)
        self.checks: dict[int, Check] = {}  # checks given to a worker, by their ticket
        self.waiting: list[Check] = []  # checks not yet given to anyone
        self.verified: dict[int, bool] = {}  # accepted rollouts of the open update -> confirmed
        self.history: list[_Applied] = []  # the updates applied since this learner started
        self._record: dict[int, _Applied] = {}  # the same, by update
        self._applied = opt.update_index - 1  # the newest update applied
        self._base_state: dict | None = None  # the optimizer's state when this learner started
        self._good_state: dict | None = None  # its state before the newest tell (restored if that is poisoned)
        self._rollback_to: int | None = None
        self._known: _Applied | None = None  # the applied update to run again after a rollback
        self._tokens: dict[str, str] = {}  # member -> the liveliness key it joined with
        self._answered: set[str] = set()  # members that sent a result for a ticket of theirs, late or not
        self._parked: dict[str, tuple[keys.Capabilities, str]] = {}  # waiting for a seat, oldest first
        self._members: frozenset[str] = frozenset()  # read by the Zenoh result callback
        self._outcasts: frozenset[str] = frozenset()  # quarantined ids (the same)
        self._buckets: dict[str, _Bucket] = {}
        self._params_served: Counter[tuple[str, int]] = Counter()  # (worker, rollout) -> θ+ε served
        self._no_checks: set[str] = set()  # workers that let a check lapse or declined one: not asked again
        self._pick = random.Random(secrets.randbits(64))  # which idle worker checks (not predictable)
        self._joins = 0
        self._joins_logged = (0, 0.0)  # (joins, monotonic time) at the last count logged
        self._backups_logged = 0  # backup lines logged in the open update
        self._last_seat = 0.0
        self.session: zenoh.Session | None = None
        self._job_bytes: bytes | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._unsent = None  # the newest update's checkpoint snapshot, not yet given to the writer
        self._resent: set[int] = set()  # tickets sent again after a result against another job copy
        # when to regenerate the update's noise (opt.prefetch): right after the job broadcast — the learner
        # has a core of its own (workers elsewhere) — or once the first result is in, when the workers occupy
        # every core of this machine (pi2 local), so the learner does not slow them down
        self.prefetch_on_first_result = False  # True: PI²'s noise is prefetched once the first result is in (else at the broadcast)
        self._prefetch_due = False
        self._rows: deque[list] = deque()  # rollouts.csv rows not yet on disk (appended with the next checkpoint)
        self._job_digest = ""
        self._batch = None
        self._stop = False
        meta = resume_meta or {}
        # update → its curve.csv timing columns (wall, update_s, workers); "extra" in checkpoints
        self.timing: dict[int, dict] = {int(k): v for k, v in meta.get("extra", {}).items()}
        self.rollout_rows = int(meta.get("rollout_rows", 0))  # rows on disk (the checkpoint's count)
        self._rows_queued = self.rollout_rows
        self.elapsed0 = float(meta.get("elapsed", 0.0))
        self.rollouts_run = int(meta.get("rollouts_run", 0))
        self.rollbacks = int(meta.get("rollbacks", 0))
        self.verifier.load_meta(meta.get("verify", {}))
        self._outcasts = frozenset(self.verifier.quarantined_workers())
        self.t_start = time.monotonic()
        self.last_warn = 0.0
        self.first_update = max(len(opt.curve) - 1, 0)  # updates applied before this session (resume)
        self.report = RunReport(self)  # what pi2 status reads (learner/status.py)
        self._status_key = keys.run_status(self.run_id)

    # --- callbacks (Zenoh threads) -------------------------------------------------------------
    def _on_result(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        worker = key.rsplit("/", 1)[-1]
        if worker not in self._members:  # before decoding: a flood from ids without a token costs nothing
            if worker in self._outcasts:
                self.rejects.add("quarantined", f"result of quarantined worker {worker}", "result")
            else:
                self.rejects.add("member", f"result on {printable(key)} from a worker without a token", "result")
            return
        bucket = self._buckets.get(worker)
        if bucket is None or not bucket.take():
            self.rejects.add("rate", f"result of {worker} beyond its tickets and {RESULT_RATE:g}/s", "result")
            return
        payload = sample.payload
        if len(payload) > codec.MAX_MESSAGE_BYTES:  # told from its length, without copying it out
            self.rejects.add("size", f"result of {len(payload)} bytes exceeds {codec.MAX_MESSAGE_BYTES}", "result")
            return
        try:
            msg = codec.decode(payload.to_bytes(), (codec.Result, codec.Decline))
        except codec.CodecError as e:
            self.rejects.add(e.reason, e.detail, f"result on {printable(key)}")
            return
        if msg.run != self.run_id or key != self._result_at + msg.worker:  # (msg.worker: a name, checked)
            self.rejects.add("foreign", f"{msg.TYPE} of run {msg.run} from {msg.worker} on {printable(key)}", "result")
        elif msg.epoch != self.epoch:
            self.rejects.add("foreign", f"{msg.TYPE} for another learner incarnation ({msg.epoch})", "result")
        else:
            full = self.events.offer((msg.TYPE, msg, len(payload)))
            if full:
                self.rejects.add("queue_full", full, "result")

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            caps = keys.parse_worker_token(key)
        except keys.InvalidName as e:
            self.rejects.add("token", str(e), "liveliness")
            return
        self._enqueue(self.control, ("up" if sample.kind == zenoh.SampleKind.PUT else "down", (caps, key)),
                      "liveliness")

    def _enqueue(self, q: queue.Queue, item, what: str) -> None:
        """Queue an event from a Zenoh callback without blocking it; a full queue refuses (counted)."""
        try:
            q.put_nowait(item)
        except queue.Full:
            self.rejects.add("queue_full", f"{what} queue holds {q.maxsize} events", what)

    def _on_job_query(self, query: zenoh.Query) -> None:
        data = self._job_bytes
        if data is not None:
            query.reply(keys.job(self.run_id), data)

    def _on_params_query(self, query: zenoh.Query) -> None:
        try:
            self.param_queries.put_nowait(query)
        except queue.Full:
            self.rejects.add("queue_full", f"{PARAMS_MAX} params queries are waiting", "params query")
            query.reply_err(b"busy: too many params queries waiting")
            query.drop()

    # --- helpers ----------------------------------------------------------------------------
    def _answer_params(self, query: zenoh.Query) -> None:
        b = self._batch
        try:
            payload = query.payload
            req = codec.decode(payload.to_bytes() if payload is not None else b"", codec.ParamsRequest)
        except codec.CodecError as e:
            self.rejects.add(e.reason, e.detail, "params query")
            query.reply_err(f"{e.reason}: {e.detail}".encode())
            return
        if b is None or req.run != self.run_id or req.epoch != self.epoch or req.update != b.update \
                or not set(req.indices) <= set(b.indices):
            self.rejects.add("stale", f"params request for update {req.update} of {req.run}", "params query")
            query.reply_err(b"stale or foreign params request")
            return
        held, served = self._held_indices(req.worker), self._params_served
        if not set(req.indices) <= held or any(served[(req.worker, i)] >= 3 for i in req.indices):
            # θ+ε only of rollouts the asker holds a ticket for, each at most three times an update
            self.rejects.add("rate", f"params request of {req.worker} for rollouts it holds no ticket for, or "
                             "asked for too often", "params query")
            query.reply_err(b"params only for rollouts of your tickets")
            return
        served.update((req.worker, i) for i in req.indices)
        lay = self.task.layout
        if len(req.indices) * lay.n_steps * lay.n_dof * lay.n_basis > codec.MAX_ELEMENTS:
            self.rejects.add("size", f"params request for {len(req.indices)} rollouts from {req.worker}", "params query")
            query.reply_err(b"too many rollouts in one params request")
            return
        p = rollout_params(self.task, run_seed=b.run_seed, update=b.update, theta=b.theta, sigma=b.sigma,
                           noise_mode=b.noise_mode, indices=list(req.indices), cov_factor=b.cov_factor,
                           explicit=b.explicit)
        msg = codec.Params(self.run_id, self.epoch, b.update, req.indices, p)
        query.reply(keys.params(self.run_id), codec.encode(msg))

    def _job(self, b, wave, now: float) -> codec.Job:
        """The update's job, carrying its first wave of assignments (the tickets issued at its start)."""
        first = tuple(codec.WaveTicket(t.worker, t.ticket, t.indices, _seconds_left(t, now)) for t in wave)
        return codec.Job(self.run_id, self.epoch, b.update, self.task.name, self.cfg.algo, b.run_seed,
                         np.asarray(b.theta, float), np.asarray(b.sigma, float), b.noise_mode, tuple(b.indices),
                         bool(b.final), b.cov_factor, b.explicit, first)

    def _broadcast(self, b) -> None:
        """Put the update's job once, with the tickets of its first wave inside when there are at most
        WAVE_MAX of them (one message per update for a small fleet; every worker decodes the whole
        wave, so a large fleet gets one ``assign`` message per worker instead). Later tickets —
        reassignments, backups, late joiners — are always ``assign`` messages."""
        now = time.monotonic()
        tickets = self.sched.assign(now)
        wave = [t for t in tickets if self._takes_waves(t.worker)]
        if len(wave) > WAVE_MAX:
            wave = []
        self._job_bytes = codec.encode(self._job(b, wave, now))
        self._job_digest = codec.digest(self._job_bytes)
        self._put(keys.job(self.run_id), self._job_bytes)
        for t in wave:
            self._credit(t.worker)
        in_job = {t.ticket for t in wave}
        self._send_assignments([t for t in tickets if t.ticket not in in_job], now)

    def _takes_waves(self, worker: str) -> bool:
        w = self.sched.workers.get(worker)
        return w is not None and w.caps.waves

    def _send_assignments(self, tickets, now: float) -> None:
        """One ``assign`` message per ticket. A ticket's clock starts when its message leaves: sending
        a thousand of them (a large fleet, a flood of tokens) takes longer than a short deadline."""
        for t in tickets:
            at = time.monotonic()
            if at - now > RESTART_AFTER:
                self.sched.restart(t, at)
                now = at
            if t.backup_of is not None:
                self._backups_logged += 1
                if self._backups_logged <= 5:  # a few per update (a flood of tokens makes many copies)
                    log.info("backup of ticket %d (a suspect worker's) given to %s", t.backup_of, t.worker)
            self._credit(t.worker)
            a = codec.Assign(self.run_id, self.epoch, self.sched.update, t.worker, t.ticket, t.indices,
                             _seconds_left(t, now), self._job_digest)
            self._put(self._assign_at + t.worker, codec.encode(a))  # (t.worker: a member's checked name)

    def _credit(self, worker: str) -> None:
        """A ticket for ``worker``: room for its result (and one replay) in its rate bucket."""
        b = self._buckets.get(worker)
        if b is not None:
            b.credit(2.0)

    def _held_indices(self, worker: str) -> set[int]:
        """Rollouts of the open update in ``worker``'s active tickets and checks."""
        held = {i for t in self.sched.tickets.values() if t.worker == worker and t.state == "active" for i in t.indices}
        held.update(i for c in self.checks.values() if c.checker == worker and c.update == self.sched.update
                    for i in c.indices)
        return held

    def _prefetch(self) -> None:
        """The update's noise (and PI²'s cost-independent projections), computed while the rollouts run
        rather than in ``tell`` after the last result."""
        if self._prefetch_due:
            self._prefetch_due = False
            self.opt.prefetch()

    def _put(self, key: str, payload: bytes) -> None:
        self._publisher(key).put(payload)

    def _publisher(self, key: str):
        """A declared publisher per key (jobs, each worker's assignments): BLOCK, reliable."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key, congestion_control=BLOCK)
        return pub

    def _other_job(self, r) -> bool:
        """A result (or decline) about another copy of this update's job than the one the learner put (a
        peer broadcast an altered job and the worker took that copy's first wave): refused, and the
        ticket sent once more to its worker as an assign message naming the genuine job."""
        if not r.job or r.job == self._job_digest or r.update != self.sched.update:
            return False
        self.rejects.add("mismatch", f"{r.TYPE} of {r.worker} ticket {r.ticket} is about job copy {r.job}, not the "
                         f"learner's {self._job_digest}", r.TYPE)
        t = self.sched.tickets.get(r.ticket)
        if t is not None and t.state == "active" and t.worker == r.worker and r.ticket not in self._resent:
            self._resent.add(r.ticket)  # once: a forger must not make a worker loop
            self._send_assignments([t], time.monotonic())
        return True

    def _handle(self, kind: str, obj, now: float) -> None:
        if kind in ("result", "decline") and obj.ticket in self.checks:
            self._check_answer(kind, obj, now)
        elif kind in ("result", "decline") and self.verifier.quarantined(obj.worker):
            self.rejects.add("quarantined", f"{kind} of quarantined worker {obj.worker}", kind)
        elif kind == "result":
            if self._other_job(obj):
                return
            why = self.sched.accept(obj, now)
            if why in (None, "late") and obj.worker in self._tokens:
                self._answered.add(obj.worker)  # it computes: it keeps its seat at the member cap
            if why is not None:
                self.rejects.add(why, f"result of {obj.worker} for update {obj.update} ticket {obj.ticket}", "result")
            else:
                self._accepted(obj, now)
        elif kind == "decline":
            if self._other_job(obj):
                return
            if self.sched.decline(obj.worker, obj.ticket):
                log.warning("worker %s declined: %s", obj.worker, printable(obj.reason, 300))
        elif kind == "up":
            self._member_up(*obj)
        elif kind == "down":
            caps, key = obj
            if self._parked.get(caps.worker, (None, None))[1] == key:
                del self._parked[caps.worker]
                return
            if self._tokens.get(caps.worker) != key:
                return  # not the token it joined with (someone else's token naming it): it stays
            if self._still_alive(key):
                self.rejects.add("token", f"{caps.worker}'s token was withdrawn by another holder", "liveliness")
                return  # a copy of its token declared and withdrawn by someone else: it stays
            self._member_down(caps.worker, "left")
        elif kind == "params":
            try:
                self._answer_params(obj)
            finally:
                obj.drop()  # finalize the query now (the asker waits for it), not when GC gets to it

    # --- membership ------------------------------------------------------------------------------
    def _member_up(self, caps: keys.Capabilities, key: str, *, publish: bool = True) -> None:
        name = caps.worker
        if self.verifier.quarantined(name):
            self.rejects.add("quarantined", f"token of quarantined worker {name}", "liveliness")
            return
        known = self._tokens.get(name)
        if known is not None:
            if known != key:  # one token per member: a second one must not change what it serves
                self.rejects.add("token", f"a second token for worker {name} ({printable(key)})", "liveliness")
            return
        if len(self._tokens) >= self.cfg.max_workers and (self._parked or not self._make_room()):
            if name not in self._parked and len(self._parked) < PARKED_MAX:
                self._parked[name] = (caps, key)  # it joins when a seat frees up
            else:
                self.rejects.add("members", f"{len(self._tokens)} members and {len(self._parked)} waiting; "
                                 f"token {printable(key)} ignored", "liveliness")
            return
        self._parked.pop(name, None)
        caps = dataclasses.replace(caps, concurrency=min(caps.concurrency, CONCURRENCY_CAP))
        self._tokens[name] = key
        self._buckets[name] = _Bucket(RESULT_RATE, RESULT_BURST)
        if publish:
            self._members = frozenset(self._tokens)
        self.sched.worker_up(caps)
        self._joins += 1
        now = time.monotonic()
        if self._joins <= JOIN_LOG or now - self._joins_logged[1] >= JOIN_EVERY:
            since = self._joins - self._joins_logged[0] - 1
            log.info("worker %s joined (%s, concurrency %d)%s%s", name, caps.kind, caps.concurrency,
                     "" if caps.supports(self.task.name) else f" but does not serve {self.task.name}",
                     f" [{self._joins} joins so far, {since} not logged]" if self._joins > JOIN_LOG else "")
            self._joins_logged = (self._joins, now)

    def _still_alive(self, key: str) -> bool:
        """Whether a liveliness token with exactly ``key`` is still declared on the network."""
        if self.session is None:
            return False
        try:
            return any(r.ok is not None and str(r.ok.key_expr) == key
                       for r in self.session.liveliness().get(key, timeout=1.0))
        except Exception:
            log.exception("liveliness query for %s failed", printable(key))
            return False

    def _make_room(self, n: int = 1) -> int:
        """At the member cap: forget up to ``n`` members that were given work and never answered any
        (each missed a deadline or lost to a backup, and sent no result even late) and hold none now, in
        one pass over the members; returns how many. A member that has not had work yet keeps its seat
        (an honest worker that has just joined must not lose it to a flood of tokens). Their tokens wait
        for a seat again."""
        checkers = {c.checker for c in self.checks.values()}
        out = []
        for name in self._tokens:
            w = self.sched.workers.get(name)
            if w is not None and w.rollouts == 0 and w.penalty > 0 and name not in checkers \
                    and name not in self._answered and not self.sched.inflight(name):
                out.append(name)
                if len(out) >= n:
                    break
        for name in out:
            key = self._tokens[name]
            self._member_down(name, "was dropped (never delivered; the member cap is reached)", quiet=True,
                              publish=False)
            if len(self._parked) < PARKED_MAX:
                self._parked[name] = (keys.parse_worker_token(key), key)
        if out:
            self._members = frozenset(self._tokens)
        return len(out)

    def _seat_parked(self) -> None:
        """Give free or freeable seats to the tokens waiting longest (every second while any wait); the
        members a seat is freed from go to the back of the line (each waiting token is seen once)."""
        line = list(self._parked)
        free = self.cfg.max_workers - len(self._tokens)
        if free < len(line):
            free += self._make_room(len(line) - max(free, 0))
        for name in line[:max(free, 0)]:
            caps, key = self._parked.pop(name)
            self._member_up(caps, key, publish=False)
        self._members = frozenset(self._tokens)

    def _member_down(self, name: str, what: str, *, quiet: bool = False, publish: bool = True) -> None:
        """``publish``: the callbacks' view of the members is rebuilt now (a batch rebuilds it once)."""
        self._tokens.pop(name, None)
        self._buckets.pop(name, None)
        self._answered.discard(name)
        if publish:
            self._members = frozenset(self._tokens)
        pub = self._pubs.pop(keys.assign(self.run_id, name), None)
        if pub is not None:
            try:
                pub.undeclare()
            except Exception:
                log.exception("undeclaring the assign publisher of %s failed", name)
        n = self.sched.worker_down(name)
        if not quiet or n:
            log.info("worker %s %s%s", name, what, f"; {n} rollouts reassigned" if n else "")

    # --- verification ----------------------------------------------------------------------------
    def _accepted(self, r, now: float) -> None:
        """A result counted for the open update: which of its rollouts are recomputed. A worker on
        probation's are checked before the update is applied; a trusted worker's sample is checked
        while the next updates run (a lie found then rolls the run back to the update it entered)."""
        w = self.sched.workers.get(r.worker)
        sync = not self.verifier.trusted(r.worker)
        pick = self.verifier.select(r.worker, w.caps.kind if w is not None else "sim", r.indices)
        for i in r.indices:
            self.verified[i] = w is not None and w.caps.kind == "robot"  # robots: trusted by identity
        if pick:
            self.waiting.append(Check(self.sched.update, pick, r.worker, now, [self.sched.done[i] for i in pick],
                                      self._batch, self._job_digest, sync))

    def _checked(self) -> bool:
        """No check the open update waits for is outstanding."""
        return not any(c.sync for c in self.waiting) and not any(c.sync for c in self.checks.values())

    def _serve_checks(self, now: float) -> None:
        """Give waiting checks to idle trusted workers, or recompute them here when no other trusted
        worker exists or one has waited longer than the deadline; void checks past theirs."""
        for tid, c in list(self.checks.items()):
            if now > c.deadline or c.checker not in self.sched.workers:
                del self.checks[tid]
                self._no_checks.add(c.checker)  # it is not asked to check again this run
                self._check_here(c, f"{c.checker} did not answer the check")
        if not self.waiting or self._rollback_to is not None:
            return
        able = [n for n, w in self.sched.workers.items() if self._checker_ok(n, w)]  # once per call: O(W)
        busy = {k.checker for k in self.checks.values()}
        idle = [n for n in able if n not in busy and not self.sched.inflight(n)]
        self._pick.shuffle(idle)  # a random one: no worker can count on checking a given other
        waiting, self.waiting = self.waiting, []
        for c in waiting:
            k = next((k for k, n in enumerate(idle) if n != c.original), None)
            if k is not None:
                self._give_check(c, self.sched.workers[idle.pop(k)], now)
            elif now - c.since > self.cfg.deadline or not any(n != c.original for n in able):
                self._check_here(c)
            else:
                self.waiting.append(c)

    def _checker_ok(self, name: str, w) -> bool:
        return (self.verifier.trusted(name) and w.caps.kind == "sim" and w.caps.supports(self.task.name)
                and not w.declined and not w.stalled and name not in self._no_checks)

    def _give_check(self, c: Check, w, now: float) -> None:
        sched = self.sched
        c.checker, c.ticket = w.caps.worker, sched.next_ticket
        sched.next_ticket += 1
        c.deadline = now + sched._deadline(w, len(c.indices))
        self.checks[c.ticket] = c
        self._credit(c.checker)
        a = codec.Assign(self.run_id, self.epoch, c.update, c.checker, c.ticket, c.indices,
                         min(c.deadline - now, codec.MAX_DEADLINE), c.job)
        self._put(keys.assign(self.run_id, c.checker), codec.encode(a))

    def _verified_of(self, update: int) -> dict[int, bool] | None:
        """Where the confirmations of ``update``'s rows are kept: the open update's, or the record of
        an applied one (None: it was rolled back)."""
        if update == self.sched.update and self._applied < update:
            return self.verified
        h = self._record.get(update)
        return h.verified if h is not None else None

    def _original(self, c: Check):
        """The rows under check as arrays, or None when they no longer count (revoked, rolled back)."""
        if c.update == self.sched.update and self._applied < c.update:
            live = [self.sched.done.get(i) for i in c.indices]
        else:
            h = self._record.get(c.update)
            live = [h.row(i) if h is not None else None for i in c.indices]
        if any(a is not b for a, b in zip(live, c.rows)):
            return None
        rows = c.rows
        names = sorted(rows[0].metrics)
        return (np.stack([r.q for r in rows]), np.array([r.phi for r in rows]), [r.status for r in rows],
                {m: np.array([r.metrics.get(m, np.nan) for r in rows]) for m in names})

    def _recompute(self, indices, b) -> tuple:
        """The rollouts of batch ``b`` computed here, through the function a worker reports them with."""
        q, phi, status, _, metrics = report_rollouts(
            self.task, run_seed=b.run_seed, update=b.update, theta=b.theta, sigma=b.sigma, noise_mode=b.noise_mode,
            indices=list(indices), cov_factor=b.cov_factor, explicit=b.explicit,
            on_error=lambda: log.exception("recomputing rollouts %s of update %d raised", list(indices), b.update))
        self.verifier.stats["on_learner"] += len(indices)
        return q, phi, status, metrics

    def _check_here(self, c: Check, why: str = "") -> None:
        orig = self._original(c)
        if orig is None:
            return
        if why:
            log.info("%s; the learner recomputes it", why)
        truth = self._recompute(c.indices, c.batch)
        self.verifier.stats["checked"] += len(c.indices)
        if same_rows(*orig, *truth):
            self._confirm(c)
        else:
            self.verifier.stats["mismatches"] += 1
            self._quarantine(c.original, f"its rollouts {list(c.indices)} of update {c.update} differ from the "
                                         "learner's recomputation")

    def _check_answer(self, kind: str, r, now: float) -> None:
        c = self.checks[r.ticket]
        if r.worker != c.checker or r.update != c.update or (kind == "result" and tuple(r.indices) != c.indices):
            self.rejects.add("mismatch", f"{kind} of {r.worker} for check ticket {r.ticket} does not match it", kind)
            return
        del self.checks[r.ticket]
        if kind == "decline":
            self._no_checks.add(r.worker)
            self._check_here(c, f"{r.worker} declined a check")
            return
        orig = self._original(c)
        if orig is None:
            return
        self.verifier.stats["checked"] += len(c.indices)
        theirs = (r.q, r.phi, list(r.status), r.metrics)
        if same_rows(*orig, *theirs):
            self._confirm(c)
            return
        # they disagree: the learner's own recomputation decides who computed the rollouts wrong
        self.verifier.stats["mismatches"] += 1
        truth = self._recompute(c.indices, c.batch)
        what = f"rollouts {list(c.indices)} of update {c.update}"
        if not same_rows(*theirs, *truth):
            self._quarantine(c.checker, f"its check of {what} differs from the learner's recomputation")
        if same_rows(*orig, *truth):
            self._confirm(c)
        else:
            self._quarantine(c.original, f"its {what} differ from their recomputation")

    def _confirm(self, c: Check) -> None:
        verified = self._verified_of(c.update)
        if verified is None:
            return
        for i in c.indices:
            verified[i] = True
        if self.verifier.confirm(c.original, len(c.indices)):
            log.info("worker %s is trusted: %d of its rollouts matched their recomputation", c.original,
                     self.verifier.standing[c.original].confirmed)

    def _quarantine(self, name: str, why: str) -> None:
        """Out for the run: its tickets and unconfirmed rows of the open update go back to the pool,
        checks it held go to others, and earlier updates it delivered unconfirmed rows to are replayed."""
        if not self.verifier.quarantine(name, why):
            return
        log.warning("worker %s quarantined for the run at update %d: %s", name, self.sched.update, why)
        self._outcasts = frozenset(self.verifier.quarantined_workers())
        is_open = self._applied < self.sched.update  # (after the last update: nothing open to revoke)
        bad = [i for i, r in self.sched.done.items()
               if is_open and r.worker == name and not self.verified.get(i, False)]
        if name in self._tokens:
            self._member_down(name, "is out (quarantined)")
        else:
            self.sched.worker_down(name)
        self.sched.revoke(bad)
        for i in bad:
            self.verified.pop(i, None)
        self.waiting = [c for c in self.waiting if c.original != name]
        for tid, c in list(self.checks.items()):
            if c.original == name or c.checker == name:
                del self.checks[tid]
                if c.checker == name:
                    c.checker, c.since = None, time.monotonic()
                    self.waiting.append(c)
        first = next((h.update for h in self.history if h.unconfirmed_from(name)), None)
        if first is not None and (self._rollback_to is None or first < self._rollback_to):
            self._rollback_to = first

    def _housekeeping(self, now: float) -> None:
        """Once a second while tokens wait for a member's seat: seat them; and the idle warning."""
        if self._parked and now - self._last_seat > 1.0:
            self._last_seat = now
            self._seat_parked()
        self._warn_idle(now)

    def _warn_idle(self, now: float) -> None:
        if now - self.last_warn > 15.0 and self.sched.pending and self.sched.eligible_count() == 0:  # O(W) last
            if self.last_warn == 0.0 and now - self.t_start < 1.0:
                return
            self.last_warn = now
            log.warning("no workers serving %s on %s; waiting (start one: pi2 worker --connect %s)",
                        self.task.name, ", ".join(self.cfg.connect), self.cfg.connect[0] if self.cfg.connect else "...")

    def _gather(self, on_tick) -> None:
        """Run the open update until every rollout has a result and every check is answered (or a
        rollback is due)."""
        while True:
            if self._rollback_to is not None:  # the open update is void: assign nothing more of it
                return
            self._drain_ready()  # what queued up behind the one event the last wait took counts before deadlines
            now = time.monotonic()
            for t in self.sched.expire(now):
                self.report.missed_deadline(t.worker)
                log.warning("worker %s missed its deadline for %d rollouts of update %d; reassigning",
                            t.worker, len(t.indices), self.sched.update)
            self._send_assignments(self.sched.assign(now), now)
            self._serve_checks(now)
            self._housekeeping(now)
            self.report.refresh(force=False)
            if on_tick is not None:
                on_tick()
            if self.sched.complete and self._checked():
                return
            if self._stop:
                raise Interrupted()
            self._drain(0.05)
            if self._prefetch_due and self.sched.done:  # a worker is done: its core is free
                self._prefetch()

    def _settled(self, on_tick, writer) -> bool:
        """After the last update: wait for the checks still out (a lie they find rolls the run back,
        and then it is not over: False)."""
        while self.waiting or self.checks:
            if self._rollback_to is not None:
                break
            if self._stop:
                raise Interrupted()
            self._serve_checks(time.monotonic())
            if on_tick is not None:
                on_tick()
            if self.waiting or self.checks:
                self._drain(0.05)
        if self._rollback_to is None:
            return True
        self._roll_back(self._rollback_to, writer)
        return False

    def _drain(self, timeout: float) -> None:
        """Handle what arrived: membership first (a result needs its worker known), then queries and
        results; wait up to ``timeout`` s for the first event when none is there."""
        if self._drain_ready():
            return
        try:
            kind, obj, _ = self.events.get(timeout=timeout)
        except queue.Empty:
            return
        self._handle(kind, obj, time.monotonic())

    def _drain_ready(self) -> bool:
        """Handle everything queued, without waiting; whether there was anything."""
        got = False
        for q in (self.control, self.param_queries):
            while True:
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                got = True
                if q is self.param_queries:
                    self._handle("params", item, time.monotonic())
                else:
                    self._handle(*item, time.monotonic())
        while True:  # the results: one lock for what is queued, not one get (and a raised Empty) per event
            items = self.events.take_all()
            if not items:
                break
            got = True
            try:
                for kind, obj, _ in items:
                    self._handle(kind, obj, time.monotonic())
            finally:
                self.events.handled(items)
        return got

    def _tell(self, b):
        rows = self.sched.rows()
        for i, r in rows:  # robots: say why a rollout is left out of the update (PI2.tell drops non-ok rows)
            if r.status in ("rejected", "aborted"):
                log.warning("update %d rollout %d %s by %s (left out of the update): %s", b.update, i, r.status,
                            r.worker, printable(r.reason, 300) or "no reason given")
        row = self._apply(b, rows)
        h = _Applied(b.update, _fingerprint(b), rows, dict(self.verified))
        self.history.append(h)
        self._record[b.update] = h
        self._applied = b.update
        self.verified = h.verified  # confirmations arriving later go to the record
        self.rollouts_run += sum(1 for i, _ in rows if i != EVAL_INDEX)
        return row, rows

    def _apply(self, b, rows):
        """``opt.tell`` with the rows in batch order; a θ or σ that is not finite afterwards is undone
        (the state before it restored) and stops the run."""
        q = np.stack([r.q for _, r in rows])
        phi = np.array([r.phi for _, r in rows])
        status = [r.status for _, r in rows]
        names = sorted({m for _, r in rows for m in r.metrics})
        metrics = {m: np.array([r.metrics.get(m, np.nan) for _, r in rows]) for m in names}
        row = self.opt.tell(b.update, q, phi, status, metrics)
        bad = checkpoint.nonfinite(self.opt.state())
        if bad:
            if self._good_state is not None:
                self.opt.load_state(_copy(self._good_state))
            raise PoisonedUpdate(f"update {b.update} made {bad} non-finite: not applied and not saved; the "
                                 f"checkpoint holds the run before it (pi2 ... --resume {self.cfg.out} continues)")
        return row

    def _roll_back(self, to: int, writer) -> None:
        """Void the applied updates from ``to`` on: restore the starting state, re-apply the recorded
        updates before ``to`` (the same rows, so the same bits) and run ``to`` again, keeping its rows
        from workers still in good standing."""
        while True:  # checks of the updates kept (and of the one run again) are settled here first: a lie
            # they find may move the rollback further back
            pending = [c for c in [*self.waiting, *self.checks.values()] if c.update <= to]
            self.waiting, self.checks = [], {}
            for c in pending:
                self._check_here(c)
            if self._rollback_to is not None and self._rollback_to < to:
                to = self._rollback_to
                continue
            break
        self._rollback_to = None
        # a new incarnation: workers skip assignments of updates older than the newest they ran in one,
        # and results still in flight for the voided updates now read as foreign
        self.epoch = secrets.token_hex(8)
        keep = [h for h in self.history if h.update < to]
        again = next((h for h in self.history if h.update == to), None)
        self.opt.load_state(_copy(self._base_state))
        for h in keep:
            b = self.opt.ask()
            if b.update != h.update or _fingerprint(b) != h.fingerprint:
                raise RuntimeError(f"replaying update {h.update} after a rollback gave another batch (update "
                                   f"{b.update}): the optimizer is not deterministic")
            self._apply(b, h.rows)
        self.history = keep
        self._record = {h.update: h for h in keep}
        self._applied = to - 1
        self._known = again
        for u in [u for u in self.timing if u >= to]:
            del self.timing[u]
        self.rollbacks += 1
        log.warning("rolled back to update %d: from there on the run used results of a worker now quarantined "
                    "that were never checked; updates %d-%d run again", to, to, self.sched.update)
        self._unsent = None
        writer.submit(self._snapshot())

    def _known_rows(self, b) -> dict[int, AcceptedRollout]:
        """After a rollback: the rows of the update run again that its first run got from workers in
        good standing (the batch is the same, so they are still its results)."""
        h, self._known = self._known, None
        if h is None or h.update != b.update or h.fingerprint != _fingerprint(b):
            return {}
        rows = {i: r for i, r in h.rows if not self.verifier.quarantined(r.worker)}
        self.verified = {i: h.verified.get(i, False) for i in rows}
        return rows

    def _queue_rollouts(self, update: int, rows) -> None:
        # (start and end as the Python floats Scheduler.accept makes of them: the csv writer, on the
        # writer thread, writes a float as repr does)
        self._rows.extend([update, i, r.worker, r.start, r.end, r.status] for i, r in rows)
        self._rows_queued += len(rows)

    def _write_rollouts(self, upto: int) -> None:
        """Append the queued rollouts.csv rows up to row ``upto`` (writer thread; one open per checkpoint)."""
        n = upto - self.rollout_rows
        if n <= 0:
            return
        path = self.cfg.out / "rollouts.csv"
        new = not path.exists() or path.stat().st_size == 0
        size = 0 if new else path.stat().st_size
        rows = [self._rows.popleft() for _ in range(n)]  # the learner thread appends meanwhile (deque ends)
        try:
            with open(path, "w" if new else "a", newline="") as f:
                w = csv.writer(f)
                if new:
                    w.writerow(ROLLOUT_COLUMNS)
                w.writerows(rows)
        except BaseException:
            if path.exists():  # no half-written rows: the next checkpoint writes them again
                if new:
                    path.unlink()
                else:
                    os.truncate(path, size)
            self._rows.extendleft(reversed(rows))
            raise
        self.rollout_rows = upto

    def _truncate_rollouts(self) -> None:
        """Keep the rows the checkpoint knows of (a crash may have appended more)."""
        path = self.cfg.out / "rollouts.csv"
        if not path.exists():
            return
        if not self.rollout_rows:
            path.unlink()
            return
        lines = path.read_text().splitlines(keepends=True)
        path.write_text("".join(lines[: 1 + self.rollout_rows]))

    def elapsed(self) -> float:
        return self.elapsed0 + time.monotonic() - self.t_start

    def _snapshot(self):
        """Everything the checkpoint, rollouts.csv and curve.csv need, copied now (cheaply: the writer
        thread does the O(updates) work, at most every CHECKPOINT_EVERY seconds)."""
        upto = self._rows_queued
        meta = {"run_id": self.run_id, "rollout_rows": upto, "elapsed": self.elapsed(),
                "rollouts_run": self.rollouts_run, "dropped": self.rejects.snapshot(),
                "reassigned": self.sched.stats.reassigned, "rollbacks": self.rollbacks,
                "verify": self.verifier.meta()}
        state = self._good_state = _copy(self.opt.state())
        curve, timing, out = list(self.opt.curve), dict(self.timing), self.cfg.out  # rows are never mutated

        def write() -> None:
            self._write_rollouts(upto)
            write_curve(out / "curve.csv", curve, timing)
            checkpoint.save(out, state, {**meta, "extra": {str(k): v for k, v in timing.items()}})

        return write

    def _after_update(self, writer, row, on_update) -> None:
        """What follows an update off its critical path (run once the next job is out): its checkpoint
        (:attr:`_unsent`) goes to the writer (the newest supersedes any unwritten one; it writes at most
        every CHECKPOINT_EVERY s, slow updates such as a robot's each at once) and ``on_update``
        (progress) runs. Should the run stop before, the ``finally`` of :meth:`run` submits the checkpoint."""
        self._submit(writer)
        self.report.refresh(force=False, every=AFTER_UPDATE_EVERY)
        if on_update is not None:
            on_update(row, self)

    def _submit(self, writer) -> None:
        snap, self._unsent = self._unsent, None
        if snap is not None:
            writer.submit(snap)

    def _save(self) -> None:
        self._snapshot()()

    # --- the run ---------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop = True

    @property
    def stopping(self) -> bool:
        """:meth:`stop` was called (SIGTERM, Ctrl-C): the run ends at the next tick."""
        return self._stop

    def _wait_workers(self, n: int, timeout: float, check=None) -> None:
        """Before the first update: wait (at most ``timeout`` s) until ``n`` workers have joined;
        ``check()`` (optional) may raise to abort the wait (e.g. a local worker process died)."""
        t0 = time.monotonic()
        while len(self.sched.workers) < n and time.monotonic() - t0 < timeout:
            if self._stop:
                raise Interrupted()
            if check is not None:
                check()
            self.report.refresh("waiting", force=False)
            self._drain(0.05)

    def run(self, *, on_update=None, on_tick=None, wait_workers: int = 0, wait_timeout: float = 30.0,
            wait_check=None) -> list:
        """Learn to completion; returns the curve. ``on_update(row, learner)`` after each update;
        ``wait_workers``: start only when that many workers have joined (or after ``wait_timeout``;
        ``wait_check()`` may raise meanwhile)."""
        cfg = self.cfg
        cfg.out.mkdir(parents=True, exist_ok=True)
        self._truncate_rollouts()
        if not (cfg.out / checkpoint.CHECKPOINT).exists():
            self._save()  # resumable even if stopped before the first update completes
        conf = make_config("client", connect=cfg.connect, config_file=cfg.zenoh_config)
        self.session = open_session(conf, what=f"learner {self.run_id}", endpoints=cfg.connect,
                                    should_stop=lambda: self._stop)
        if self.session is None:
            raise Interrupted()
        s = self.session
        decl = []
        writer = checkpoint.BackgroundWriter(min_interval=CHECKPOINT_EVERY)
        try:
            mine = keys.learner_token(self.run_id)  # exactly: a wildcard token of a peer does not count
            if any(r.ok is not None and str(r.ok.key_expr) == mine for r in s.liveliness().get(mine, timeout=2.0)):
                raise RuntimeError(f"run id {self.run_id!r} already has a live learner on this network")
            decl.append(s.declare_subscriber(keys.all_results(self.run_id), guarded("result", log)(self._on_result)))
            decl.append(s.declare_queryable(keys.job(self.run_id), guarded("job query", log)(self._on_job_query)))
            decl.append(s.declare_queryable(keys.params(self.run_id), guarded("params query", log)(self._on_params_query)))
            self.report.refresh("waiting")
            decl.append(s.declare_queryable(self._status_key, guarded("status query", log)(self.report.reply)))
            decl.append(task_card.serve(s, self.run_id, self.task, log))  # what foreign workers need of the task
            decl.append(s.liveliness().declare_subscriber(keys.WORKERS, guarded("liveliness", log)(self._on_liveliness),
                                                          history=True))
            decl.append(s.liveliness().declare_token(keys.learner_token(self.run_id)))
            log.info("learner %s: %s, %s, U=%d K=%d seed=%d on %s", self.run_id, self.task.name, cfg.algo, cfg.updates,
                     cfg.rollouts, cfg.seed, ", ".join(cfg.connect))
            self._wait_workers(wait_workers, wait_timeout, wait_check)
            t_known = time.monotonic() + 0.5  # the tokens already on the network, before the first job
            while not self.sched.workers and time.monotonic() < t_known and not self._stop:
                self._drain(0.02)
            self._base_state = _copy(self.opt.state())
            last_row = None  # the previous update's row: its bookkeeping waits until the next job is out
            while True:
                if self.opt.done:  # the last update is applied: the checks still out, then its bookkeeping
                    # (its checkpoint says the run is complete: not written before the checks are settled —
                    # a run stopped meanwhile resumes from the update before and settles them again)
                    final, self._unsent = self._unsent, None
                    if self._settled(on_tick, writer):
                        self._unsent = final
                        if last_row is not None:
                            self._after_update(writer, last_row, on_update)
                        break
                    last_row = None
                    continue  # a lie found: rolled back, the run goes on
                t0 = time.monotonic()
                b = self.opt.ask()
                _check_batch(b)
                self._batch = b
                self.verified = {}
                self.sched.begin(b.update, b.indices, self._known_rows(b))
                self._params_served.clear()
                self._resent.clear()
                self._backups_logged = 0
                self._broadcast(b)
                self._prefetch_due = hasattr(self.opt, "prefetch")
                if not self.prefetch_on_first_result:
                    self._prefetch()
                if last_row is not None:
                    self._after_update(writer, last_row, on_update)
                    last_row = None
                self._gather(on_tick)
                if self._rollback_to is not None:
                    self._roll_back(self._rollback_to, writer)
                    continue
                row, rows = self._tell(b)
                dt = time.monotonic() - t0
                self.timing[row.update] = {"wall": round(self.elapsed(), 6), "update_s": round(dt, 6),
                                          "workers": len(self.sched.workers)}
                self._queue_rollouts(b.update, rows)
                self._unsent = self._snapshot()  # the state before the next ask
                last_row = row
            writer.flush()
            self.report.refresh("done")
            final = self._batch.theta if self._batch is not None else getattr(self.opt, "theta", None)
            if final is not None:
                np.save(cfg.out / "theta.npy", np.asarray(final, float))
            st, vs = self.sched.stats, self.verifier.stats
            out = self.verifier.quarantined_workers()
            log.info("learner %s done: %d updates in %.2f s; %d rollouts reassigned, %d backups; %d rollouts checked "
                     "(%d recomputed here), %d mismatches, quarantined %s, %d rollbacks; dropped %s",
                     self.run_id, cfg.updates, self.elapsed(), st.reassigned, st.backups, vs["checked"],
                     vs["on_learner"], vs["mismatches"], ", ".join(sorted(out)) or "none", self.rollbacks,
                     self.rejects.snapshot() or "none")
            return self.opt.curve
        finally:
            self._job_bytes = None
            try:
                self._submit(writer)  # stopped between an update and its bookkeeping: keep that update
                writer.close()  # the last completed update's checkpoint is on disk before we return
            except Exception:
                log.exception("writing the run directory failed")
            for d in [*self._pubs.values(), *reversed(decl)]:
                try:
                    d.undeclare()
                except Exception:
                    log.exception("undeclare failed")
            self._pubs.clear()
            s.close()


@dataclass
class _Applied:
    """One update as applied: its batch's fingerprint, the rows told (batch order) and which of them
    were confirmed by a recomputation."""

    update: int
    fingerprint: str
    rows: list[tuple[int, AcceptedRollout]]
    verified: dict[int, bool]
    _by_index: dict[int, AcceptedRollout] | None = None

    def unconfirmed_from(self, worker: str) -> bool:
        return any(r.worker == worker and not self.verified.get(i, False) for i, r in self.rows)

    def row(self, index: int) -> AcceptedRollout | None:
        if self._by_index is None:
            self._by_index = dict(self.rows)
        return self._by_index.get(index)


class _ResultQueue(queue.Queue):
    """The results and declines waiting for the learner thread, ``(kind, message, payload bytes)``:
    at most ``maxsize`` of them holding at most ``max_bytes``, both counted under the queue's own lock
    (Zenoh may run the callbacks that offer on several threads while the learner thread takes). A
    batch taken with :meth:`take_all` counts against both bounds until :meth:`handled`."""

    def __init__(self, maxsize: int, max_bytes: int) -> None:
        super().__init__(maxsize)
        self.max_bytes = max_bytes
        self.bytes = 0  # payload bytes of the events waiting or in hand
        self.in_hand = 0  # events taken by take_all and not yet handled

    def offer(self, item: tuple) -> str | None:
        """Queue ``item`` without blocking; what is full when it is refused, None when queued."""
        with self.mutex:
            if self._qsize() + self.in_hand >= self.maxsize:
                return f"result queue holds {self.maxsize} events"
            if self.bytes + item[2] > self.max_bytes:
                return f"results waiting hold {self.bytes} bytes"
            self._put(item)
            self.unfinished_tasks += 1
            self.not_empty.notify()
        return None

    def _put(self, item: tuple) -> None:  # (under self.mutex, as queue.Queue calls it)
        self.bytes += item[2]
        self.queue.append(item)

    def _get(self) -> tuple:  # (under self.mutex)
        item = self.queue.popleft()
        self.bytes -= item[2]
        return item

    def take_all(self) -> list[tuple]:
        """Every event waiting, oldest first, under one acquisition of the lock; they stay counted
        against the bounds until :meth:`handled` (nobody waits for room: :meth:`offer` refuses)."""
        with self.mutex:
            items = list(self.queue)
            self.queue.clear()
            self.in_hand += len(items)
        return items

    def handled(self, items: list[tuple]) -> None:
        """The events of a :meth:`take_all` batch are done with: their room is free again."""
        with self.mutex:
            self.in_hand -= len(items)
            self.bytes -= sum(item[2] for item in items)


class _Bucket:
    """A token bucket: ``rate`` tokens per second up to ``burst``, plus credits (thread-safe: the
    Zenoh callback takes, the learner thread credits)."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.t = burst, time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = time.monotonic()
            if self.tokens < self.burst:  # time refills up to the burst; credits may stand above it
                self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return True
            return False

    def credit(self, n: float) -> None:
        with self._lock:
            self.tokens = min(self.tokens + n, 4.0 * self.burst)  # saved-up credit stays bounded


def _copy(state: dict) -> dict:
    return {k: np.array(v, copy=True) for k, v in state.items()}


def _fingerprint(b) -> str:
    """What makes two batches the same work: seed, update, indices, noise mode, θ, σ and the optional arrays."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((b.run_seed, b.update, tuple(b.indices), b.noise_mode, bool(b.final))).encode())
    for a in (b.theta, b.sigma, b.cov_factor, b.explicit):
        h.update(b"-" if a is None else np.ascontiguousarray(a, float).tobytes())
    return h.hexdigest()


def _check_batch(b) -> None:
    """A batch whose θ or σ is not finite is never sent (an optimizer must not get there; say so)."""
    for name, a in (("θ", b.theta), ("σ", b.sigma), ("the covariance factor", b.cov_factor),
                    ("the explicit parameters", b.explicit)):
        if a is not None and not np.all(np.isfinite(a)):
            raise PoisonedUpdate(f"update {b.update}: {name} is not finite; the run stops without sending it")


def _seconds_left(t, now: float) -> float:
    """A ticket's deadline as the seconds an assignment carries (within the codec's range)."""
    return min(max(t.deadline - now, 0.0), codec.MAX_DEADLINE)


# --- the whole run: config, resume, files ---------------------------------------------------------
def write_config(cfg: LearnerConfig) -> None:
    import tomli_w

    cfg.out.mkdir(parents=True, exist_ok=True)
    tmp = cfg.out / "config.toml.tmp"
    tmp.write_bytes(tomli_w.dumps(cfg.to_toml()).encode())
    tmp.replace(cfg.out / "config.toml")


def read_config(run_dir: Path) -> LearnerConfig:
    import tomllib

    with open(Path(run_dir) / "config.toml", "rb") as f:
        data = tomllib.load(f)
    cfg = LearnerConfig.from_toml(data)
    if cfg.sigma_scale is None:  # a run from before the option ran the task's own σ₀
        cfg.sigma_scale = 1.0
    return cfg


def prepare(cfg: LearnerConfig, *, resume: bool = False) -> DistributedLearner:
    """Task, optimizer (restored from ``cfg.out``'s checkpoint when resuming) and learner."""
    from pi2_dist.core import registry
    from pi2_dist.optim.factory import make_optimizer

    task = registry.make(cfg.task)
    opt = make_optimizer(cfg.algo, task, **cfg.optimizer_kw())
    cfg.sigma_scale = opt.sigma_scale  # the scale used (a tuned one, when none was given) goes into config.toml
    meta = None
    if resume:
        state, meta = checkpoint.load(cfg.out)
        opt.load_state(state)
        cfg.run_id = meta.get("run_id", cfg.run_id)
    if not cfg.run_id:
        cfg.run_id = f"{cfg.task}-s{cfg.seed}-{secrets.token_hex(3)}"
    write_config(cfg)
    return DistributedLearner(cfg, task, opt, resume_meta=meta)
