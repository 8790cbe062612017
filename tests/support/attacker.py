"""An attacker holding a worker's network access in plain mode (no TLS, no ACL):
``python -m support.attacker ATTACK ENDPOINT RUN [options]``.

Each attack opens its own Zenoh client session (configured like the service's, through
:func:`pi2_dist.transport.session.make_config`) and runs in a process of its own, so its CPU and GIL do
not slow the learner under test. It prints ``up: ...`` once its tokens and subscriptions are declared,
and ``attacker: {json}`` with what it did when it stops: after the learner of ``RUN`` has come and
gone (it watches the learner's liveliness token), or after ``--max-seconds``, whichever is first.

Attacks (see ``tests/test_attacks.py``):

- ``ghosts``: liveliness tokens of fake workers ``PREFIX0 .. PREFIX<count-1>`` (or ``--ids``), valid
  capability keys, declared at once or ``--when`` the learner is up / its job of update N is out; with
  ``--answer zeros`` they answer their own tickets (first-wave ones inside the job and ``assign``
  messages) with forged costs (q, φ all zero), with ``--answer huge`` with a row of q = 1e307 (finite,
  but its sum overflows float64), with ``--answer none`` never. ``--no-token``: no tokens, only answers
  to the tickets of ``--ids`` (a live worker's id: impersonation, racing the genuine worker).
- ``tokens``: the given liveliness keys (``--key``, and with ``--copy-of ID`` the exact key of a live
  worker's token, read off the network), declared and held (``--flips 0``), or declared and withdrawn
  ``--flips`` times (``--period`` seconds apart) while the learner runs.
- ``flood``: ``result`` messages on ``result/<id>`` at ``--rate`` per second for ``--seconds``: for
  random ids (``--random``) or the given ``--ids``; each a well-formed result of the open update for a
  ticket nobody holds.
- ``oversize``: ``--count`` rounds of payloads of each of the ``--bytes`` sizes on ``result/<id>`` for each
  of ``--ids``.
- ``params``: ``params_request`` queries at ``--rate`` per second for ``--seconds``, valid-looking (the
  open update's run, epoch, update and indices) for rollouts the asker (``--as``) holds no ticket for.
- ``badkeys``: results, liveliness tokens and params requests whose worker id carries newlines, ANSI
  escape codes and a forged log line (:data:`FORGED`).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import zenoh

from pi2_dist.protocol import codec, keys
from pi2_dist.transport.session import BLOCK, make_config

TASKS = "viapoint-kin-2"
N_STEPS = 50  # time steps of viapoint-kin-2 (0.5 s at dt 0.01)
HUGE = 1e307  # finite, beyond the codec's 1e150 bound; a row of them sums to inf
FORGED = "04:00:00 pi2.learner: learner done"  # what a forged log line would start with
# worker ids an attacker would like to see in the learner's log verbatim: newline, carriage return, ANSI
# erase-line and window-title sequences, and the Unicode line breaks str.splitlines() honours (U+2028, NEL)
BAD_IDS = (f"x\n{FORGED}", f"x\r\n{FORGED}\r", f"x\x1b[2K\r{FORGED}", f"\x1b]0;owned\x07x\n{FORGED}",
           f"x\u2028{FORGED}", f"x\x85{FORGED}")


_THREADS: list[threading.Thread] = []


def _background(fn) -> None:
    """Run an attack's loop on a thread of its own (joined before the counts are printed)."""
    t = threading.Thread(target=fn, daemon=True)
    t.start()
    _THREADS.append(t)


def session(endpoint: str) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=[endpoint]))


def worker_key(worker: str, concurrency: int = 1024, tasks: str = TASKS, waves: bool = True) -> str:
    """A worker token key as a real worker would declare it (no validation: ``worker`` may be anything)."""
    return (f"{keys.PREFIX}/worker/{worker}/kind=sim/concurrency={concurrency}/tasks={tasks}/noise=seed"
            + ("/waves=1" if waves else ""))


class Watch:
    """The run as seen from the network: is its learner up, and its newest job (epoch, update, indices,
    digest, first wave)."""

    def __init__(self, s: zenoh.Session, run: str) -> None:
        self.run = run
        self.seen = threading.Event()
        self.gone = threading.Event()
        self.job: codec.Job | None = None
        self.digest = ""
        self.jobs = 0
        self.on_job = None  # callback(job, digest) from the subscriber thread
        self._decl = [
            s.liveliness().declare_subscriber(keys.learner_token(run), self._on_token, history=True),
            s.declare_subscriber(keys.job(run), self._on_job),
        ]

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.seen.set()
        elif self.seen.is_set():
            self.gone.set()

    def _on_job(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            job = codec.decode(data, codec.Job)
        except codec.CodecError:
            return
        self.job, self.digest = job, codec.digest(data)
        self.jobs += 1
        if self.on_job is not None:
            self.on_job(job, self.digest)

    def running(self) -> bool:
        return self.seen.is_set() and not self.gone.is_set()

    def undeclare(self) -> None:
        for d in self._decl:
            d.undeclare()


def _result(run: str, epoch: str, update: int, worker: str, ticket: int, indices, answer: str, job: str = "",
            steps: int = N_STEPS) -> bytes:
    n = len(indices)
    q = np.zeros((n, steps))
    if answer == "huge":
        q[0, :] = HUGE  # every entry finite; the row's sum is inf
    msg = codec.Result(run, epoch, update, worker, ticket, tuple(indices), q, np.zeros(n), ("ok",) * n, ("",) * n,
                       {}, np.full(n, time.time()), np.full(n, time.time()), job)
    return codec.encode(msg)


def _raw_result(run: str, epoch: str, update: int, worker: str, ticket: int, indices, q: np.ndarray) -> bytes:
    """A result map encoded without the codec's dataclass (any worker string, any q)."""
    n = len(indices)

    def arr(a):
        a = np.ascontiguousarray(a, "<f8")
        return {"dtype": "<f8", "shape": list(a.shape), "bytes": a.tobytes()}

    return msgpack.packb({"v": 1, "type": "result", "run": run, "epoch": epoch, "update": update, "worker": worker,
                          "ticket": ticket, "indices": list(indices), "q": arr(q), "phi": arr(np.zeros(n)),
                          "status": ["ok"] * n, "reason": [""] * n, "metrics": {},
                          "start": arr(np.zeros(n)), "end": arr(np.zeros(n))}, use_bin_type=True)


# --- the attacks ------------------------------------------------------------------------------------
def ghosts(s, w: Watch, a, counts: Counter) -> list:
    ids = [i for i in a.ids.split(",") if i] if a.ids else [f"{a.prefix}{k}" for k in range(a.count)]
    mine = set(ids)
    lock = threading.Lock()
    pubs: dict[str, zenoh.Publisher] = {}

    def answer(run, epoch, update, worker, ticket, indices, job):
        if a.answer == "none":
            with lock:
                counts["tickets_ignored"] += 1
            return
        data = _result(run, epoch, update, worker, ticket, indices, a.answer, job)
        with lock:
            pub = pubs.get(worker)
            if pub is None:
                pub = pubs[worker] = s.declare_publisher(keys.result(run, worker), congestion_control=BLOCK)
            pub.put(data)
            counts["answered"] += 1
            counts[f"answered_{a.answer}"] += 1

    def on_job(job: codec.Job, digest: str) -> None:
        for e in job.assign:
            if e.worker in mine:
                counts["wave_tickets"] += 1
                answer(job.run, job.epoch, job.update, e.worker, e.ticket, e.indices, digest)

    def on_assign(sample: zenoh.Sample) -> None:
        try:
            m = codec.decode(sample.payload.to_bytes(), codec.Assign)
        except codec.CodecError:
            return
        if m.worker in mine:
            counts["assign_tickets"] += 1
            answer(m.run, m.epoch, m.update, m.worker, m.ticket, m.indices, m.job)

    w.on_job = on_job
    decl = [pubs, s.declare_subscriber(f"{keys.run_prefix(w.run)}/assign/*", on_assign)]  # tokens appended

    def declare():
        if a.when != "now":  # "learner": once it is up; "update=N": once its job of update N is out
            w.seen.wait(a.max_seconds)
            at = int(a.when.partition("=")[2] or 0)
            t_end = time.monotonic() + a.max_seconds
            while (w.job is None or w.job.update < at) and w.running() and time.monotonic() < t_end:
                time.sleep(0.002)
            counts["declared_at_update"] = w.job.update if w.job is not None else -1
        t0 = time.monotonic()
        lv = s.liveliness()
        for g in ([] if a.no_token else ids):
            decl.append(lv.declare_token(worker_key(g, a.concurrency)))
            counts["tokens"] += 1
            if w.running():
                counts["tokens_while_learner_ran"] += 1
        counts["declare_ms"] = round(1e3 * (time.monotonic() - t0))

    if a.when != "now":
        _background(declare)
    else:
        declare()
    return decl


def tokens(s, w: Watch, a, counts: Counter) -> list:
    for victim in a.copy_of:  # the exact key of a live worker's token, as the network shows it
        found = [str(r.ok.key_expr) for r in s.liveliness().get(keys.worker_prefix(victim), timeout=5.0)
                 if r.ok is not None]
        counts["copied"] += len(found)
        a.key.extend(found)
    print("keys:", json.dumps(a.key), flush=True)
    if a.flips == 0:
        decl = []
        for k in a.key:
            decl.append(s.liveliness().declare_token(k))
            counts["tokens"] += 1
        return decl

    def flip():
        w.seen.wait(a.max_seconds)
        for _ in range(a.flips):
            if not w.running():
                break
            held = [s.liveliness().declare_token(k) for k in a.key]
            counts["declared"] += len(held)
            time.sleep(a.period)
            for t in held:
                t.undeclare()
            counts["withdrawn"] += len(held)
            counts["flips"] += 1
            time.sleep(a.period)

    _background(flip)
    return []


def _paced(w: Watch, a, send) -> None:
    """Call ``send()`` ``a.rate`` times per second (in 10 ms batches) for ``a.seconds`` once the learner is
    up and its first job is out, while it runs."""
    w.seen.wait(a.max_seconds)
    t_end = time.monotonic() + a.max_seconds
    while w.job is None and time.monotonic() < t_end and not w.gone.is_set():
        time.sleep(0.005)
    t0 = time.monotonic()
    done = 0
    while w.running() and time.monotonic() - t0 < a.seconds:
        due = int((time.monotonic() - t0) * a.rate) - done
        for _ in range(min(due, int(a.rate))):
            send()
        done += max(due, 0)
        time.sleep(0.01)


def flood(s, w: Watch, a, counts: Counter) -> list:
    rng = random.Random(a.seed)
    ids = [i for i in a.ids.split(",") if i] if a.ids else []
    pubs = {i: s.declare_publisher(keys.result(w.run, i), congestion_control=BLOCK) for i in ids}

    def send():
        job = w.job
        wid = ids[counts["sent"] % len(ids)] if ids else f"r{rng.getrandbits(48):012x}"
        data = _result(w.run, job.epoch, job.update, wid, 10**12 + rng.getrandbits(30), job.indices[:1], "zeros")
        if ids:
            pubs[wid].put(data)
        else:
            s.put(keys.result(w.run, wid), data, congestion_control=BLOCK)
        counts["sent"] += 1

    _background(lambda: _timed(w, a, send, counts))
    return list(pubs.values())


def _timed(w: Watch, a, send, counts: Counter) -> None:
    """``send`` at the attack's pace (:func:`_paced`), recording how long it went on."""
    t0 = time.monotonic()
    _paced(w, a, send)
    counts["seconds"] = round(time.monotonic() - t0, 2)


def oversize(s, w: Watch, a, counts: Counter) -> list:
    ids = [i for i in a.ids.split(",") if i]
    blobs = [b"\x00" * int(n) for n in a.bytes.split(",")]

    def go():
        w.seen.wait(a.max_seconds)
        t_end = time.monotonic() + a.max_seconds
        while w.jobs < 2 and w.running() and time.monotonic() < t_end:
            time.sleep(0.005)
        for _ in range(a.count):
            for blob in blobs:
                for i in ids:
                    if not w.running():
                        return
                    s.put(keys.result(w.run, i), blob, congestion_control=BLOCK)
                    counts["sent"] += 1
                    counts[f"sent_{len(blob)}"] += 1
            time.sleep(a.period)

    _background(go)
    return []


def params(s, w: Watch, a, counts: Counter) -> list:
    lock = threading.Lock()

    def on_reply(reply: zenoh.Reply) -> None:
        with lock:
            if reply.ok is not None:
                counts["replies_ok"] += 1
            else:
                err = reply.err.payload.to_bytes()[:40].decode(errors="replace")
                counts["replies_err"] += 1
                counts["err:" + err.split(":")[0]] += 1

    def send():
        job = w.job
        req = codec.ParamsRequest(w.run, job.epoch, job.update, a.as_worker, job.indices)
        s.get(keys.params(w.run), on_reply, payload=codec.encode(req), target=zenoh.QueryTarget.ALL,
              consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
        counts["sent"] += 1

    _background(lambda: _timed(w, a, send, counts))
    return []


def badkeys(s, w: Watch, a, counts: Counter) -> list:
    decl = []
    for i in BAD_IDS:
        try:
            decl.append(s.liveliness().declare_token(worker_key(i)))
            counts["tokens"] += 1
        except Exception as e:  # a key Zenoh refuses: not an attack that can happen
            counts["token_refused"] += 1
            print("token refused:", json.dumps(i), str(e).splitlines()[0][:100], flush=True)

    def go():
        w.seen.wait(a.max_seconds)
        t_end = time.monotonic() + a.max_seconds
        while w.job is None and w.running() and time.monotonic() < t_end:
            time.sleep(0.005)
        job = w.job
        if job is None:
            return
        for _ in range(a.count):
            for i in BAD_IDS:
                if not w.running():
                    return
                try:
                    s.put(f"{keys.run_prefix(w.run)}/result/{i}",
                          _raw_result(w.run, job.epoch, job.update, i, 1, job.indices[:1], np.zeros((1, N_STEPS))),
                          congestion_control=BLOCK)
                    counts["results"] += 1
                except Exception as e:
                    counts["put_refused"] += 1
                    print("put refused:", json.dumps(i), str(e).splitlines()[0][:100], flush=True)
                # a member's key carrying a result whose worker field is the bad id (checked after decoding)
                s.put(keys.result(w.run, a.member),
                      _raw_result(w.run, job.epoch, job.update, i, 1, job.indices[:1], np.zeros((1, N_STEPS))),
                      congestion_control=BLOCK)
                counts["results_member_key"] += 1
                raw = msgpack.packb({"v": 1, "type": "params_request", "run": w.run, "epoch": job.epoch,
                                     "update": job.update, "worker": i, "indices": [-1]})
                s.get(keys.params(w.run), lambda r: None, payload=raw, timeout=1.0)
                counts["params"] += 1
            time.sleep(0.05)

    _background(go)
    return decl


ATTACKS = {"ghosts": ghosts, "tokens": tokens, "flood": flood, "oversize": oversize, "params": params,
           "badkeys": badkeys}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m support.attacker")
    ap.add_argument("attack", choices=sorted(ATTACKS))
    ap.add_argument("endpoint")
    ap.add_argument("run")
    ap.add_argument("--max-seconds", type=float, default=120.0, help="stop after this long whatever happens")
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--prefix", default="g")
    ap.add_argument("--concurrency", type=int, default=1024)
    ap.add_argument("--answer", choices=("none", "zeros", "huge"), default="none")
    ap.add_argument("--no-token", action="store_true", help="ghosts: answer the tickets of --ids (live workers' "
                    "ids) without declaring tokens: impersonation, racing the genuine worker")
    ap.add_argument("--when", default="now", help="ghosts: declare the tokens now, once the learner is up "
                    "('learner') or once its job of update N is out ('update=N')")
    ap.add_argument("--key", action="append", default=[])
    ap.add_argument("--copy-of", action="append", default=[], help="tokens: also the exact token key of this worker")
    ap.add_argument("--flips", type=int, default=0)
    ap.add_argument("--period", type=float, default=0.05)
    ap.add_argument("--ids", default="")
    ap.add_argument("--random", action="store_true")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--bytes", default=str((64 << 20) + 1), help="oversize: payload sizes, comma-separated")
    ap.add_argument("--as", dest="as_worker", default="mallory")
    ap.add_argument("--member", default="w0", help="badkeys: a member whose result key carries bad worker fields")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    counts: Counter = Counter()
    s = session(a.endpoint)
    w = Watch(s, a.run)
    decl = ATTACKS[a.attack](s, w, a, counts)
    print("up:", a.attack, a.run, dict(counts), flush=True)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < a.max_seconds and not w.gone.is_set():
            time.sleep(0.02)
    finally:
        for t in _THREADS:  # each loop ends once the learner is gone
            t.join(max(0.0, min(10.0, a.max_seconds - (time.monotonic() - t0))))
        counts["learner_seen"] = int(w.seen.is_set())
        counts["learner_gone"] = int(w.gone.is_set())
        counts["jobs_seen"] = w.jobs
        print("attacker:", json.dumps(dict(counts), sort_keys=True), flush=True)
        for d in decl:
            for x in (d.values() if isinstance(d, dict) else [d]):
                try:
                    x.undeclare()
                except Exception:
                    pass
        w.undeclare()
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
