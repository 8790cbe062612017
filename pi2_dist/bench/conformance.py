"""``pi2 conformance``: probe one worker's protocol behaviour (docs/protocol.md) and print a pass/fail table.

The kit plays the learner of a short run of its own (a fresh run id and epoch, its learner token, the
job, params and card queryables) against the named worker, one probe at a time, each with its own update
number and tickets:

- ``token``: the worker's liveliness token is there, well formed, and advertises the task;
- ``first wave in the job`` (``waves=1`` workers) / ``assign message``: a ticket inside the job, and one
  as an ``assign`` message after it, are answered;
- ``assign before its job``: the ``assign`` message goes out before the job's broadcast;
- ``job query (mid-update join)``: the job is never broadcast, only served by the job queryable;
- ``unknown fields ignored``: a job and an assignment with fields the protocol does not know;
- ``unknown task declined``: a ticket of a run whose task the worker does not serve gets a ``decline``;
- ``other epoch ignored``: an assignment naming a job of another epoch is not run;
- ``new epoch served``: after a learner restart (a new epoch) an older update number is run again;
- ``malformed ignored``: garbage on the job and assign keys is ignored and the worker still answers;
- ``deadlines``: every answer came within its ticket's deadline;
- ``results equal reference``: every result equals the kit's own computation (``report_rollouts``, the
  code the learner's checks run) bit for bit — not for ``kind=robot`` workers, whose rollouts are not a
  function of the seed;
- ``duplicate id refused`` and ``token withdrawn on SIGTERM``: need a process the kit can start
  (``--start CMD``) or signal (``--pid``); without, the row says how to check it by hand.

Results compare exactly: run the kit with the integration the worker uses (a worker written from
docs/protocol.md integrates the DMP with the reference loop: ``PI2_DMP_REFERENCE=1`` for the kit too).
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

import msgpack
import numpy as np
import zenoh

from pi2_dist.core import registry
from pi2_dist.learner import card as task_card
from pi2_dist.protocol import codec, keys
from pi2_dist.sim.execute import report_rollouts, rollout_params
from pi2_dist.transport.session import BLOCK, guarded, make_config, open_session

SEED = 7
UNKNOWN_TASK = "no-such-task-0"


@dataclass
class Row:
    name: str
    status: str  # "pass", "fail" or "skip"
    detail: str = ""


@dataclass
class Report:
    worker: str
    task: str
    rows: list[Row] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(r.status != "fail" for r in self.rows)

    def table(self) -> str:
        w = max(len(r.name) for r in self.rows)
        lines = [f"conformance of worker {self.worker} on {self.task}", f"{'check':<{w}}  result  detail"]
        lines += [f"{r.name:<{w}}  {r.status:<6}  {r.detail}" for r in self.rows]
        fails = sum(r.status == "fail" for r in self.rows)
        lines.append(f"{'all checks passed' if not fails else f'{fails} check(s) failed'}"
                     f" ({sum(r.status == 'skip' for r in self.rows)} skipped)")
        return "\n".join(lines)

    def to_json(self) -> str:
        return json.dumps({"worker": self.worker, "task": self.task, "ok": self.ok,
                           "rows": [asdict(r) for r in self.rows]}, indent=1)


class Kit:
    """The prober: a learner of its own short run, speaking the protocol message by message."""

    def __init__(self, session: zenoh.Session, worker: str, task: str, *, timeout: float, log) -> None:
        self.s, self.worker, self.timeout, self.log = session, worker, timeout, log
        self.task = registry.make(task)
        self.run = f"conformance-{secrets.token_hex(4)}"
        self.other_run = f"{self.run}-x"
        self.epoch = secrets.token_hex(8)
        self.update = 0
        self.ticket = 1000
        self.jobs: dict[tuple, tuple[codec.Job, bytes]] = {}  # (run, epoch, update) -> job, bytes
        self.served: dict[str, bytes] = {}  # run -> the job its queryable answers
        self.answers: queue.Queue = queue.Queue()
        self.inbox: dict[int, tuple] = {}  # ticket -> (message, arrival)
        self.bad: list[str] = []  # results that did not decode
        self.sent: dict[int, tuple[float, float]] = {}  # ticket -> (sent at, deadline)
        self.checked: list[tuple] = []  # (job, result) pairs for the reference comparison
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.decl: list = []
        self.caps: keys.Capabilities | None = None

    # --- the learner's side ------------------------------------------------------------------
    def open(self) -> None:
        s = self.s
        for run in (self.run, self.other_run):
            self.decl.append(s.declare_subscriber(keys.all_results(run), guarded("result", self.log)(self._on_result)))
            self.decl.append(s.declare_queryable(keys.job(run), guarded("job query", self.log)(self._on_job_query)))
            self.decl.append(s.declare_queryable(keys.params(run), guarded("params", self.log)(self._on_params)))
            self.decl.append(s.liveliness().declare_token(keys.learner_token(run)))
        self.decl.append(task_card.serve(s, self.run, self.task, self.log))

    def close(self) -> None:
        for d in [*self.pubs.values(), *reversed(self.decl)]:
            try:
                d.undeclare()
            except Exception:
                self.log.exception("undeclare failed")

    def _on_result(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), (codec.Result, codec.Decline))
        except codec.CodecError as e:
            self.bad.append(f"{e.reason}: {e.detail}")
            return
        self.answers.put((msg, time.monotonic()))

    def _on_job_query(self, query: zenoh.Query) -> None:
        run = keys.run_of(str(query.key_expr))
        data = self.served.get(run)
        if data is not None:
            query.reply(keys.job(run), data)

    def _on_params(self, query: zenoh.Query) -> None:
        try:
            req = codec.decode(query.payload.to_bytes() if query.payload is not None else b"", codec.ParamsRequest)
        except codec.CodecError as e:
            query.reply_err(f"{e.reason}: {e.detail}".encode())
            return
        hit = self.jobs.get((req.run, req.epoch, req.update))
        if hit is None or not set(req.indices) <= set(hit[0].indices):
            query.reply_err(b"stale or foreign params request")
            return
        j = hit[0]
        p = rollout_params(self.task, run_seed=j.seed, update=j.update, theta=j.theta, sigma=j.sigma,
                           noise_mode=j.noise_mode, indices=list(req.indices))
        query.reply(keys.params(req.run), codec.encode(codec.Params(req.run, req.epoch, req.update, req.indices, p)))

    def ready(self, timeout: float = 30.0) -> bool:
        """Wait until the worker's subscriptions to jobs and to its assignments have reached this session
        (a publisher of a key nobody is known to subscribe to sends nothing): declaring them takes a
        moment after the token, longer on a loaded machine. Whether all were seen in ``timeout`` s."""
        pubs = []
        for run in (self.run, self.other_run):
            for key in (keys.job(run), keys.assign(run, self.worker)):
                if key not in self.pubs:
                    self.pubs[key] = self.s.declare_publisher(key, congestion_control=BLOCK)
                pubs.append(self.pubs[key])
        end = time.monotonic() + timeout
        while not all(p.matching_status.matching for p in pubs):
            if time.monotonic() > end:
                return False
            time.sleep(0.05)
        return True

    def put(self, key: str, payload: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.s.declare_publisher(key, congestion_control=BLOCK)
        pub.put(payload)

    # --- building blocks -----------------------------------------------------------------------
    def deadline(self, n: int) -> float:
        robot = self.caps is not None and self.caps.kind == "robot"
        return max(self.timeout, n * 4.0 * (2.0 * self.task.layout.duration + 1.0)) if robot else self.timeout

    def per_ticket(self) -> int:
        return 1 if self.caps is not None and self.caps.concurrency == 1 else 2

    def make_job(self, *, run: str | None = None, epoch: str | None = None, update: int | None = None,
                 task: str | None = None, wave=()) -> tuple[codec.Job, bytes, str]:
        run, epoch = run or self.run, epoch or self.epoch
        if update is None:
            self.update += 1
            update = self.update
        indices = tuple(range(-1, 2 * self.per_ticket() - 1))
        j = codec.Job(run, epoch, update, task or self.task.name, "pi2", SEED, self.task.initial_theta(),
                      self.task.sigma0(), "rollout", indices, False, None, None, tuple(wave))
        data = codec.encode(j)
        self.jobs[(run, epoch, update)] = (j, data)
        return j, data, codec.digest(data)

    def new_ticket(self) -> int:
        self.ticket += 1
        return self.ticket

    def assign_bytes(self, j: codec.Job, digest: str, ticket: int, indices, **extra) -> bytes:
        a = codec.Assign(j.run, j.epoch, j.update, self.worker, ticket, tuple(indices), self.deadline(len(indices)),
                         digest)
        data = codec.encode(a)
        if extra:
            data = msgpack.packb({**msgpack.unpackb(data), **extra})
        return data

    def send_assign(self, j: codec.Job, digest: str, indices, **extra) -> int:
        t = self.new_ticket()
        self.sent[t] = (time.monotonic(), self.deadline(len(indices)))
        self.put(keys.assign(j.run, self.worker), self.assign_bytes(j, digest, t, indices, **extra))
        return t

    def broadcast(self, j: codec.Job, data: bytes) -> None:
        self.served[j.run] = data
        self.put(keys.job(j.run), data)

    def wait(self, ticket: int, timeout: float):
        """The answer (result or decline) to ``ticket`` within ``timeout`` s, or None."""
        end = time.monotonic() + timeout
        while ticket not in self.inbox:
            left = end - time.monotonic()
            if left <= 0:
                return None
            try:
                msg, at = self.answers.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            self.inbox.setdefault(msg.ticket, (msg, at))
        return self.inbox[ticket]

    def expect_result(self, j: codec.Job, ticket: int) -> tuple[str, str]:
        limit = self.sent[ticket][1] + 2.0
        got = self.wait(ticket, limit)
        if got is None:
            return "fail", f"no answer to ticket {ticket} within {limit:g} s"
        msg, _ = got
        if msg.TYPE == "decline":
            return "fail", f"declined: {keys.printable(msg.reason)}"
        if (msg.run, msg.epoch, msg.update) != (j.run, j.epoch, j.update) or msg.worker != self.worker:
            return "fail", "the result names another run, epoch, update or worker"
        self.checked.append((j, msg))
        return "pass", f"result in {got[1] - self.sent[ticket][0]:.2f} s"

    def expect_nothing(self, tickets, quiet: float) -> tuple[str, str]:
        time.sleep(quiet)
        answered = [t for t in tickets if self.wait(t, 0.0) is not None]
        return ("fail", f"answered ticket(s) {answered}") if answered else ("pass", f"nothing in {quiet:g} s")

    # --- probes ----------------------------------------------------------------------------------
    def token(self, expect_task: str) -> Row:
        mine = f"{keys.PREFIX}/worker/{self.worker}/"
        found = [str(r.ok.key_expr) for r in self.s.liveliness().get(keys.worker_prefix(self.worker), timeout=3.0)
                 if r.ok is not None and str(r.ok.key_expr).startswith(mine)]
        if not found:
            return Row("token", "fail", f"no liveliness token of worker {self.worker}")
        try:
            self.caps = keys.parse_worker_token(found[0])
        except keys.InvalidName as e:
            return Row("token", "fail", str(e))
        c = self.caps
        if not c.supports(expect_task):
            return Row("token", "fail", f"the token does not advertise {expect_task} (tasks {','.join(c.tasks)})")
        return Row("token", "pass", f"kind={c.kind} concurrency={c.concurrency} noise={c.noise} "
                                    f"waves={int(c.waves)}")

    def first_wave(self) -> Row:
        if self.caps is None or not self.caps.waves:
            return Row("first wave in the job", "skip", "the token does not say waves=1")
        t = self.new_ticket()
        n = self.per_ticket()
        wave = [codec.WaveTicket(self.worker, t, tuple(range(-1, n - 1)), self.deadline(n))]
        j, data, d = self.make_job(wave=wave)
        self.sent[t] = (time.monotonic(), self.deadline(n))
        self.broadcast(j, data)
        return Row("first wave in the job", *self.expect_result(j, t))

    def assign_message(self) -> Row:
        j, data, d = self.make_job()
        self.broadcast(j, data)
        time.sleep(0.05)
        t = self.send_assign(j, d, range(-1, self.per_ticket() - 1))
        return Row("assign message", *self.expect_result(j, t))

    def assign_before_job(self) -> Row:
        j, data, d = self.make_job()
        self.served[j.run] = data  # the queryable answers it already; the broadcast follows
        t = self.send_assign(j, d, range(-1, self.per_ticket() - 1))
        time.sleep(0.3)
        self.broadcast(j, data)
        return Row("assign before its job", *self.expect_result(j, t))

    def job_query(self) -> Row:
        j, data, d = self.make_job()
        self.served[j.run] = data  # never broadcast
        t = self.send_assign(j, d, range(-1, self.per_ticket() - 1))
        return Row("job query (mid-update join)", *self.expect_result(j, t))

    def unknown_fields(self) -> Row:
        j, data, _ = self.make_job()
        data = msgpack.packb({**msgpack.unpackb(data), "x_future": [1, 2, 3]})
        d = codec.digest(data)
        self.jobs[(j.run, j.epoch, j.update)] = (j, data)
        self.broadcast(j, data)
        time.sleep(0.05)
        t = self.send_assign(j, d, range(-1, self.per_ticket() - 1), x_future={"k": 1})
        return Row("unknown fields ignored", *self.expect_result(j, t))

    def unknown_task(self) -> Row:
        j, data, d = self.make_job(run=self.other_run, task=UNKNOWN_TASK, update=0)
        self.broadcast(j, data)
        time.sleep(0.05)
        t = self.send_assign(j, d, [-1])
        got = self.wait(t, self.deadline(1) + 2.0)
        if got is None:
            return Row("unknown task declined", "fail", f"no decline within {self.deadline(1) + 2.0:g} s")
        if got[0].TYPE != "decline":
            return Row("unknown task declined", "fail", f"a result for task {UNKNOWN_TASK}, which it does not serve")
        return Row("unknown task declined", "pass", f"declined: {keys.printable(got[0].reason, 60)}")

    def other_epoch(self) -> Row:
        j, data, d = self.make_job()
        self.broadcast(j, data)
        time.sleep(0.05)
        t = self.new_ticket()
        a = codec.Assign(j.run, "another-epoch", j.update, self.worker, t, (-1,), self.deadline(1), d)
        self.put(keys.assign(j.run, self.worker), codec.encode(a))
        return Row("other epoch ignored", *self.expect_nothing([t], 2.0))

    def new_epoch(self) -> Row:
        old = self.epoch
        self.epoch = secrets.token_hex(8)
        try:
            j, data, d = self.make_job(update=0)
            self.broadcast(j, data)
            time.sleep(0.05)
            t = self.send_assign(j, d, range(-1, self.per_ticket() - 1))
            return Row("new epoch served", *self.expect_result(j, t))
        finally:
            self.epoch = old

    def malformed(self) -> Row:
        jk, ak = keys.job(self.run), keys.assign(self.run, self.worker)
        j, data, d = self.make_job()
        bogus = self.new_ticket()
        garbage = [b"\xc1", b"\x92\x01\x02", msgpack.packb({"v": 2, "type": "job"}),
                   msgpack.packb({**msgpack.unpackb(data), "theta": "not an array"}),
                   msgpack.packb({"v": 1, "type": "assign", "run": self.run, "ticket": "x"})]
        for g in garbage:
            self.put(jk, g)
            self.put(ak, g)
        wrong = msgpack.unpackb(self.assign_bytes(j, d, bogus, [-1]))
        wrong["indices"] = [-1, -1]  # repeated index: not a valid assignment
        self.served[j.run] = data
        self.put(ak, msgpack.packb(wrong))
        self.broadcast(j, data)
        time.sleep(0.05)
        t = self.send_assign(j, d, range(-1, self.per_ticket() - 1))
        st, detail = self.expect_result(j, t)
        if st == "pass":
            st, detail = self.expect_nothing([bogus], 0.5)
            detail = "ignored; it still answers" if st == "pass" else f"it ran a malformed assignment ({detail})"
        return Row("malformed ignored", st, detail)

    def deadlines(self) -> Row:
        late = [(t, at - self.sent[t][0]) for t, (m, at) in self.inbox.items()
                if t in self.sent and m.TYPE == "result" and at - self.sent[t][0] > self.sent[t][1]]
        if late:
            return Row("deadlines", "fail", f"late: {', '.join(f'ticket {t} after {s:.1f} s' for t, s in late)}")
        return Row("deadlines", "pass", f"{len(self.checked)} results within their deadlines")

    def equal(self) -> Row:
        robot = self.caps is not None and self.caps.kind == "robot"
        if self.bad:
            return Row("results equal reference", "fail", f"undecodable results: {self.bad[0]}")
        if not self.checked:
            return Row("results equal reference", "fail", "no result to compare")
        diffs = []
        for j, r in self.checked:
            q, phi, status, _, metrics = report_rollouts(
                self.task, run_seed=j.seed, update=j.update, theta=j.theta, sigma=j.sigma, noise_mode=j.noise_mode,
                indices=list(r.indices))
            what = _differs(r, q, phi, status, metrics)
            if what:
                diffs.append(f"update {j.update} ticket {r.ticket}: {what}")
        if diffs and robot:  # a robot's rollouts are not a function of the seed: not a failure
            return Row("results equal reference", "skip", f"kind=robot, not recomputed ({diffs[0]})")
        if diffs:
            return Row("results equal reference", "fail", "; ".join(diffs[:2]))
        return Row("results equal reference", "pass", f"{len(self.checked)} results equal bit for bit")


def _differs(r: codec.Result, q, phi, status, metrics) -> str:
    if tuple(r.status) != tuple(status):
        return f"status {list(r.status)} != {list(status)}"
    if r.q.tobytes() != np.ascontiguousarray(q, float).tobytes():
        rel = float(np.max(np.abs(r.q - q) / np.maximum(np.abs(q), 1e-300)))
        hint = "; the last bits: does the worker integrate the DMP as this kit does? (PI2_DMP_REFERENCE, " \
               "docs/protocol.md)" if rel < 1e-12 else ""
        return f"q differs (max relative {rel:.1e}{hint})"
    if r.phi.tobytes() != np.ascontiguousarray(phi, float).tobytes():
        return "phi differs"
    if set(r.metrics) != set(metrics):
        return f"metrics {sorted(r.metrics)} != {sorted(metrics)}"
    for k, v in metrics.items():
        if not np.array_equal(r.metrics[k], v, equal_nan=True):
            return f"metric {k} differs"
    return ""


def _token_present(s: zenoh.Session, worker: str) -> bool:
    mine = f"{keys.PREFIX}/worker/{worker}/"
    return any(r.ok is not None and str(r.ok.key_expr).startswith(mine)
               for r in s.liveliness().get(keys.worker_prefix(worker), timeout=2.0))


def _command(start: str, worker: str, connect: str) -> list[str]:
    return shlex.split(start.replace("{id}", worker).replace("{connect}", connect))


def run(connect: list[str], worker: str, task: str, *, start: str | None = None, pid: int | None = None,
        timeout: float = 10.0, log=None) -> Report:
    """Probe ``worker`` on the network of ``connect``; ``start``: the command line that starts it (``{id}``
    and ``{connect}`` replaced), so the kit can start it, start a second copy and send it SIGTERM."""
    import logging

    log = log or logging.getLogger("pi2.conformance")
    rep = Report(worker, task)
    proc = None
    s = open_session(make_config("client", connect=connect), what="conformance", endpoints=connect, give_up=30.0)
    if s is None:
        raise RuntimeError(f"no router answers on {', '.join(connect)}")
    kit = Kit(s, worker, task, timeout=timeout, log=log)
    try:
        if start:
            proc = subprocess.Popen(_command(start, worker, connect[0]), stdin=subprocess.DEVNULL,
                                    stdout=sys.stderr, start_new_session=True)  # stdout: the table only
            pid = proc.pid
            end = time.monotonic() + 60
            while not _token_present(s, worker) and time.monotonic() < end and proc.poll() is None:
                time.sleep(0.2)
        kit.open()
        rep.rows.append(kit.token(task))
        if kit.caps is None:
            return rep
        if not kit.ready():
            log.warning("worker %s: its subscriptions to jobs and assignments did not reach the kit in 30 s", worker)
        time.sleep(0.2)  # and the kit's queryables reach the worker
        for probe in (kit.first_wave, kit.assign_message, kit.assign_before_job, kit.job_query, kit.unknown_fields,
                      kit.unknown_task, kit.other_epoch, kit.new_epoch, kit.malformed):
            rep.rows.append(probe())
        rep.rows.append(kit.deadlines())
        rep.rows.append(kit.equal())
        rep.rows.append(_duplicate(s, worker, start, connect[0]))
        rep.rows.append(_sigterm(s, worker, pid, proc))
        return rep
    finally:
        kit.close()
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        s.close()


def _duplicate(s: zenoh.Session, worker: str, start: str | None, connect: str) -> Row:
    name = "duplicate id refused"
    if not start:
        return Row(name, "skip", f"by hand: start a second copy with --id {worker}; it must exit non-zero "
                                 "(or pass --start CMD)")
    p = subprocess.Popen(_command(start, worker, connect), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        rc = p.wait(30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)
        return Row(name, "fail", "a second copy with the same id was still running after 30 s")
    if rc == 0:
        return Row(name, "fail", "a second copy with the same id exited 0")
    if not _token_present(s, worker):
        return Row(name, "fail", "the first copy's token is gone")
    return Row(name, "pass", f"the second copy exited {rc}; the first one's token stays")


def _sigterm(s: zenoh.Session, worker: str, pid: int | None, proc) -> Row:
    name = "token withdrawn on SIGTERM"
    if pid is None:
        return Row(name, "skip", "by hand: stop the worker with SIGTERM; `pi2 conformance` run again must then fail "
                                 "its token row (or pass --start CMD / --pid PID)")
    seen, gone = threading.Event(), threading.Event()
    mine = f"{keys.PREFIX}/worker/{worker}/"

    def on_token(sample: zenoh.Sample) -> None:
        if str(sample.key_expr).startswith(mine):
            (gone if sample.kind == zenoh.SampleKind.DELETE else seen).set()

    # With its history the subscription first delivers the tokens present: once the worker's has come,
    # the router knows the subscription and forwards the withdrawal (a subscription still on its way
    # misses it, as it did on a loaded machine). The token is also looked up every 0.5 s, in case.
    sub = s.liveliness().declare_subscriber(keys.worker_prefix(worker), guarded("liveliness")(on_token),
                                            history=True)
    try:
        seen.wait(10.0)
        t0 = time.monotonic()
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            return Row(name, "fail", f"no process {pid}")
        while not gone.wait(0.5) and _token_present(s, worker):
            if time.monotonic() - t0 > 15.0:
                return Row(name, "fail", "the token was still there 15 s after SIGTERM")
        took = time.monotonic() - t0
        if proc is not None:
            try:
                rc = proc.wait(15)
            except subprocess.TimeoutExpired:
                return Row(name, "fail", f"token withdrawn after {took:.2f} s, but the process did not exit")
            if rc != 0:
                return Row(name, "fail", f"token withdrawn after {took:.2f} s, but the process exited {rc}")
        return Row(name, "pass", f"token withdrawn {took:.2f} s after SIGTERM")
    finally:
        sub.undeclare()
