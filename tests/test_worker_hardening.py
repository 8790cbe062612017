"""The worker against a hostile peer and against its own clock, and the Zenoh sessions everyone opens:

- the assignment queue is bounded: a flood is dropped and counted (``queue_full``), a Zenoh callback
  never blocks (over real Zenoh, with the worker's main loop held);
- payloads over the codec's cap are dropped from their length, before they are copied (``size``);
- result publishers are evicted least recently used;
- a result's ``end`` is never before its ``start``, even when the wall clock steps back mid-rollout;
- costs beyond the wire's bound are reported as ``diverged`` rows, not as a result nobody can take;
- ``make_config``: multicast scouting off unless a config file sets it (read from the loaded config),
  Zenoh's 1 GiB receive limit lowered to the codec's 64 MiB (plus headers) unless the file sets it,
  checked with real sessions; callback errors reach the log escaped.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest
import zenoh

from pi2_dist.core import registry
from pi2_dist.protocol import codec, keys
from pi2_dist.transport import session
from pi2_dist.transport.session import MAX_MESSAGE_SIZE, SessionConfigError, free_port, guarded, make_config
from pi2_dist.sim import execute
from pi2_dist.worker import service
from pi2_dist.worker.service import ASSIGN_QUEUE_MAX, Worker, WorkerConfig

KIN = "viapoint-kin-2"
ME = "me"


def _worker(**kw) -> Worker:
    return Worker(WorkerConfig(connect=["tcp/127.0.0.1:7447"], worker_id=ME, tasks=(KIN,), **kw))


class _Payload:
    """A stand-in for zenoh.ZBytes: its length, and its bytes (counting the copies)."""

    def __init__(self, data: bytes, size: int | None = None) -> None:
        self.data, self.size, self.copies = data, len(data) if size is None else size, 0

    def __len__(self) -> int:
        return self.size

    def to_bytes(self) -> bytes:
        self.copies += 1
        return self.data


class _Sample:
    def __init__(self, key: str, data: bytes, size: int | None = None) -> None:
        self.key_expr, self.payload = key, _Payload(data, size)


def _assign(ticket: int, update: int = 0, run: str = "r1", job: str = "0" * 32) -> codec.Assign:
    return codec.Assign(run, "e1", update, ME, ticket, (-1, 0), 5.0, job)


def _job(update: int = 0, **kw) -> codec.Job:
    task = registry.make(KIN)
    d = dict(run="r1", epoch="e1", update=update, task=KIN, algo="pi2", seed=7, theta=task.initial_theta(),
             sigma=np.full(task.layout.n_dof, 0.5), noise_mode="rollout", indices=(-1, 0, 1))
    d.update(kw)
    return codec.Job(**d)


class _Pub:
    def __init__(self, key: str, log: list) -> None:
        self.key, self.log, self.sent, self.undeclared = key, log, [], False

    def put(self, payload: bytes) -> None:
        assert not self.undeclared
        self.sent.append(payload)

    def undeclare(self) -> None:
        self.undeclared = True
        self.log.append(("undeclare", self.key))


class _Session:
    """Only what Worker._publish needs: declared publishers."""

    def __init__(self) -> None:
        self.log: list = []
        self.pubs: dict[str, _Pub] = {}

    def declare_publisher(self, key: str, **kw) -> _Pub:
        self.log.append(("declare", key))
        self.pubs[key] = _Pub(key, self.log)
        return self.pubs[key]

    def results(self) -> list:
        return [codec.decode(p) for pub in self.pubs.values() for p in pub.sent]


# --- the bounded queue ------------------------------------------------------------------------------
def test_a_full_assignment_queue_drops_and_counts_without_blocking_the_callback():
    w = _worker()
    extra = 7
    samples = [_Sample(keys.assign("r1", ME), codec.encode(_assign(t))) for t in range(ASSIGN_QUEUE_MAX + extra)]
    done = threading.Event()

    def flood():
        for s in samples:
            w._on_assign(s)
        done.set()

    threading.Thread(target=flood, daemon=True).start()
    assert done.wait(30), "the assign callback blocked on a full queue"
    assert w.assignments.qsize() == ASSIGN_QUEUE_MAX
    assert w.rejects.snapshot() == {"queue_full": extra}
    # the queue keeps the oldest ones, in order; once drained, assignments are taken again
    assert [w.assignments.get_nowait().ticket for _ in range(3)] == [0, 1, 2]
    w._on_assign(_Sample(keys.assign("r1", ME), codec.encode(_assign(99_999))))
    assert w.assignments.qsize() == ASSIGN_QUEUE_MAX - 2 and w.rejects.snapshot() == {"queue_full": extra}


def test_a_jobs_first_wave_cannot_overflow_the_queue_either():
    w = _worker()
    n = ASSIGN_QUEUE_MAX + 5
    waves = tuple(codec.WaveTicket(ME, t, (t,), 5.0) for t in range(n))
    data = codec.encode(_job(indices=tuple(range(-1, n)), assign=waves))
    w._on_job(_Sample(keys.job("r1"), data))
    assert w.assignments.qsize() == ASSIGN_QUEUE_MAX and w.rejects.snapshot() == {"queue_full": 5}


def _open(conf: zenoh.Config, tries: int = 50) -> zenoh.Session:
    for _ in range(tries):
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            time.sleep(0.1)
    raise RuntimeError("no router")


def test_a_flood_of_assignments_over_zenoh_is_counted_while_the_worker_is_busy():
    """Real Zenoh: a peer puts more assignments than the queue holds while the worker's main loop is held
    in an assignment; every one is either running, queued or counted as ``queue_full``, and the worker
    goes on afterwards."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[ep]))
    w = Worker(WorkerConfig(connect=[ep], worker_id=ME, tasks=(KIN,)))
    release, started, handled = threading.Event(), threading.Event(), []

    def handle(a):
        handled.append(a.ticket)
        started.set()
        release.wait(60)

    w.handle = handle
    t = threading.Thread(target=w.run, daemon=True)
    peer = None
    try:
        t.start()
        peer = _open(make_config("client", connect=[ep]))
        deadline = time.monotonic() + 30
        while not list(peer.liveliness().get(keys.worker_prefix(ME), timeout=1.0)):
            assert time.monotonic() < deadline, "worker did not come up"
            time.sleep(0.1)
        pub = peer.declare_publisher(keys.assign("r1", ME), congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(codec.encode(_assign(0)))
        assert started.wait(30)
        n = ASSIGN_QUEUE_MAX + 100
        for k in range(1, n + 1):
            pub.put(codec.encode(_assign(k)))
        deadline = time.monotonic() + 60
        while w.assignments.qsize() + w.rejects.snapshot().get("queue_full", 0) < n:
            assert time.monotonic() < deadline, (w.assignments.qsize(), w.rejects.snapshot())
            time.sleep(0.05)
        assert w.assignments.qsize() == ASSIGN_QUEUE_MAX
        assert w.rejects.snapshot() == {"queue_full": n - ASSIGN_QUEUE_MAX}
        assert handled == [0]
        release.set()  # the worker drains its queue: everything queued is handled, in order
        deadline = time.monotonic() + 60
        while len(handled) < 1 + ASSIGN_QUEUE_MAX:
            assert time.monotonic() < deadline, len(handled)
            time.sleep(0.05)
        assert handled == list(range(ASSIGN_QUEUE_MAX + 1))
        pub.undeclare()
    finally:
        release.set()
        w.stop.set()
        t.join(30)
        if peer is not None:
            peer.close()
        router.close()
    assert not t.is_alive()


# --- oversized payloads: refused from their length, never copied ------------------------------------
def test_oversized_jobs_and_assignments_are_dropped_before_being_copied():
    w = _worker()
    job = _Sample(keys.job("r1"), b"", size=codec.MAX_MESSAGE_BYTES + 1)
    assign = _Sample(keys.assign("r1", ME), b"", size=codec.MAX_MESSAGE_BYTES + 1)
    w._on_job(job)
    w._on_assign(assign)
    assert job.payload.copies == assign.payload.copies == 0
    assert w.rejects.snapshot() == {"size": 2}
    ok = _Sample(keys.assign("r1", ME), codec.encode(_assign(1)))
    w._on_assign(ok)  # at or under the cap: copied and decoded as usual
    assert ok.payload.copies == 1 and w.assignments.qsize() == 1


def test_a_zenoh_payload_tells_its_length_without_a_copy():
    assert len(zenoh.ZBytes(b"abc")) == 3  # the API the pre-check relies on


# --- result publishers: least recently used evicted ---------------------------------------------------
def test_result_publishers_are_evicted_least_recently_used():
    w = _worker()
    w.session = s = _Session()
    runs = [f"r{i}" for i in range(service.MAX_PUBLISHERS)]
    for r in runs:
        w._publish(r, b"x")
    w._publish("r0", b"y")  # r0 is now the most recently used: r1 goes first
    w._publish("new", b"z")
    undeclared = [k for what, k in s.log if what == "undeclare"]
    assert undeclared == [keys.result("r1", ME)]
    assert not s.pubs[keys.result("r0", ME)].undeclared
    w._publish("r0", b"again")  # still declared: no second declaration
    assert [k for what, k in s.log if what == "declare"].count(keys.result("r0", ME)) == 1
    assert len(w._pubs) == service.MAX_PUBLISHERS
    assert s.pubs[keys.result("r0", ME)].sent == [b"x", b"y", b"again"]


# --- start/end: one wall-clock reading plus a monotonic duration ------------------------------------------
class _SteppingClock:
    """time.time() that steps back a whole second at every reading (NTP correcting a clock that ran fast)."""

    def __init__(self, t0: float = 2_000_000_000.0) -> None:
        self.t, self.readings = t0, []

    def __call__(self) -> float:
        self.t -= 1.0
        self.readings.append(self.t)
        return self.t


def _handle_one(w: Worker, job: codec.Job, ticket: int = 1, indices=(-1, 0, 1)) -> codec.Result:
    data = codec.encode(job)
    w._remember(codec.digest(data), codec.decode(data, codec.Job))
    w.session = s = _Session()
    w.handle(codec.Assign(job.run, job.epoch, job.update, ME, ticket, indices, 5.0, codec.digest(data)))
    (res,) = s.results()  # decodes: the codec refuses end < start
    return res


def test_end_is_never_before_start_when_the_wall_clock_steps_back(monkeypatch):
    w = _worker()
    clock = _SteppingClock()
    monkeypatch.setattr(time, "time", clock)
    res = _handle_one(w, _job())
    monkeypatch.undo()
    assert np.all(res.end >= res.start) and res.start[0] in clock.readings  # start is a wall-clock reading
    assert np.all(res.status == np.array(["ok"] * 3)) and w.executed == 3
    assert res.end[0] - res.start[0] < 60  # a duration, not the clock's steps


def test_the_stopwatch_is_one_wall_clock_reading_plus_a_monotonic_duration(monkeypatch):
    walls, monos = iter([1000.0, 500.0, 100.0]), iter([10.0, 12.5, 13.0])
    monkeypatch.setattr(time, "time", lambda: next(walls))
    monkeypatch.setattr(time, "monotonic", lambda: next(monos))
    sw = execute.Stopwatch()
    assert sw.start == 1000.0 and sw.end() == 1002.5 and sw.end() == 1003.0


def test_robot_movements_get_their_interval_from_the_stopwatch_too():
    import inspect

    from pi2_dist.robot import runner

    src = inspect.getsource(runner.RobotRunner._one)
    assert "Stopwatch()" in src and "clock.end()" in src and "out.end[k] = time.time()" not in src


def test_stale_assignments_are_still_skipped():
    w = _worker()
    _handle_one(w, _job(update=3))
    w.session = s = _Session()
    w.handle(_assign(2, update=2, job=codec.digest(codec.encode(_job(update=2)))))  # the learner moved on
    assert s.results() == [] and w.executed == 3


# --- costs beyond the wire's bound ----------------------------------------------------------------------
def test_costs_beyond_the_bound_are_reported_as_diverged_rows(monkeypatch):
    from pi2_dist.sim import execute

    real = execute.run_rollouts

    def huge(task, **kw):
        res = real(task, **kw)
        res.q[1, 3] = 1e200  # finite, but the learner would refuse the whole result
        return res

    monkeypatch.setattr(execute, "run_rollouts", huge)
    w = _worker()
    res = _handle_one(w, _job())
    assert res.status == ("ok", "diverged", "ok") and "bound" in res.reason[1]
    assert not res.q[1].any() and res.phi[1] == 0.0 and np.all(np.abs(res.q) <= codec.MAX_COST)
    for v in res.metrics.values():
        assert np.isnan(v[1])
    monkeypatch.setattr(execute, "run_rollouts", real)
    again = _handle_one(_worker(), _job())
    assert again.status == ("ok",) * 3
    assert again.q[0].tobytes() == res.q[0].tobytes() and again.q[2].tobytes() == res.q[2].tobytes()


def test_costs_within_the_bound_pass_untouched():
    from pi2_dist.sim import execute

    q, phi = np.random.default_rng(0).random((3, 5)) * 1e7, np.zeros(3)
    status, reason, mets = ["ok"] * 3, [""] * 3, {"m": np.ones(3)}
    q2, phi2 = execute.within_wire_bounds(q, phi, status, reason, mets)
    assert q2 is q and phi2 is phi and status == ["ok"] * 3 and mets["m"].tolist() == [1.0, 1.0, 1.0]
    q[0, 0], phi[2] = np.inf, -1e151
    q3, phi3 = execute.within_wire_bounds(q, phi, status, reason, mets)
    assert status == ["diverged", "ok", "diverged"] and not q3[0].any() and phi3[2] == 0.0
    assert q3[1].tobytes() == q[1].tobytes()


# --- sessions: make_config with and without a config file ------------------------------------------------
def _value(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def _file(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_multicast_is_off_unless_the_config_file_sets_it(tmp_path):
    plain = _file(tmp_path, "plain.json5", '{\n  // a config that says nothing about scouting\n'
                                           '  transport: { link: { tx: { lease: 10000 } } },\n}\n')
    on = _file(tmp_path, "on.json5", "{ scouting: { multicast: { enabled: true } } }")
    off = _file(tmp_path, "off.json5", '{ "scouting": { "multicast": { "enabled": false, "ttl": 2 } } }')
    other = _file(tmp_path, "other.json5", "{ scouting: { multicast: { ttl: 3 } } }")  # mentions multicast only
    assert _value(make_config("client"), session.MULTICAST) is False
    assert _value(make_config("client", config_file=plain), session.MULTICAST) is False
    assert _value(make_config("client", config_file=other), session.MULTICAST) is False
    assert _value(make_config("router", config_file=on), session.MULTICAST) is True
    assert _value(make_config("client", config_file=off), session.MULTICAST) is False


def test_the_receive_limit_is_the_codecs_unless_the_config_file_sets_it(tmp_path):
    default = _value(zenoh.Config(), session.RX_MAX)
    assert default > MAX_MESSAGE_SIZE > codec.MAX_MESSAGE_BYTES  # Zenoh's 1 GiB, ours 64 MiB + headers
    plain = _file(tmp_path, "plain.json5", "{ mode: 'client' }")
    commented = _file(tmp_path, "c.json5", "{\n  // transport: { link: { rx: { max_message_size: 1073741824 } } },\n"
                                           "  /* max_message_size: 5 */ mode: 'peer',\n"
                                           "  metadata: { note: 'max_message_size: in a string' },\n}")
    small = _file(tmp_path, "small.json5", "{ transport: { link: { rx: { max_message_size: 2097152 } } } }")
    same = _file(tmp_path, "same.json5", '{"transport": {"link": {"rx": {"max_message_size": %d}}}}' % default)
    assert _value(make_config("client"), session.RX_MAX) == MAX_MESSAGE_SIZE
    assert _value(make_config("router", listen=["tcp/127.0.0.1:1"]), session.RX_MAX) == MAX_MESSAGE_SIZE
    assert _value(make_config("client", config_file=plain), session.RX_MAX) == MAX_MESSAGE_SIZE
    assert _value(make_config("client", config_file=commented), session.RX_MAX) == MAX_MESSAGE_SIZE
    assert _value(make_config("client", config_file=small), session.RX_MAX) == 2 << 20
    assert _value(make_config("client", config_file=same), session.RX_MAX) == default  # set, if to the default


def test_sessions_from_make_config_open_and_carry_a_codec_sized_message_but_not_a_bigger_one(tmp_path):
    """Real sessions: a router from a config file that sets neither multicast nor the receive limit, two
    clients from flags. A message of exactly the codec's cap (its key and Zenoh's headers on top) goes
    through; one 1 MiB bigger is dropped by the router (Zenoh's own default would take 1 GiB)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    rconf = make_config("router", listen=[ep], config_file=_file(tmp_path, "router.json5", "{ mode: 'router' }"))
    assert _value(rconf, session.MULTICAST) is False and _value(rconf, session.RX_MAX) == MAX_MESSAGE_SIZE
    router = zenoh.open(rconf)
    a = b = None
    try:
        a, b = _open(make_config("client", connect=[ep])), _open(make_config("client", connect=[ep]))
        key = keys.result("r-" + "x" * 60, "w-" + "y" * 60)
        got: list[int] = []
        arrived = threading.Event()
        sub = b.declare_subscriber(key, lambda s: (got.append(len(s.payload)), arrived.set()))
        deadline = time.monotonic() + 20
        while not got:  # the subscription reaches the router
            a.put(key, b"hello", congestion_control=zenoh.CongestionControl.BLOCK)
            arrived.wait(0.2)
            assert time.monotonic() < deadline
        time.sleep(0.3)
        got.clear()
        arrived.clear()
        a.put(key, bytes(codec.MAX_MESSAGE_BYTES), congestion_control=zenoh.CongestionControl.BLOCK)
        assert arrived.wait(30) and got == [codec.MAX_MESSAGE_BYTES]
        got.clear()
        arrived.clear()
        a.put(key, bytes(codec.MAX_MESSAGE_BYTES + (1 << 20)), congestion_control=zenoh.CongestionControl.BLOCK)
        a.put(key, b"after", congestion_control=zenoh.CongestionControl.BLOCK)  # the link is still up
        assert arrived.wait(30)
        time.sleep(0.5)
        assert got == [5], got
        sub.undeclare()
    finally:
        for s in (a, b):
            if s is not None:
                s.close()
        router.close()


def test_bad_ports_are_config_errors_not_crashes():
    for bad in ("tcp/127.0.0.1:²", "tcp/127.0.0.1:١٢", "tcp/127.0.0.1:99999", "tcp/127.0.0.1:", "tcp/h:+1"):
        with pytest.raises(SessionConfigError):
            session.check_endpoint(bad)
    assert session.check_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"


def test_callback_errors_are_logged_escaped_with_their_traceback(caplog):
    lg = logging.getLogger("pi2.test-guarded")

    @guarded("evil", lg)
    def cb(x):
        raise ValueError(f"peer said {x}")

    before = guarded.errors
    with caplog.at_level("ERROR", logger="pi2.test-guarded"):
        assert cb("hi\n2030-01-01 INFO forged\x1b[2J") is None
    (rec,) = caplog.records
    msg = rec.getMessage()
    first, _, rest = msg.partition("\n")
    assert first.startswith("error in evil callback: ValueError: peer said hi\\n2030-01-01 INFO forged\\x1b[2J")
    assert "\x1b" not in msg and "forged" not in rest and "Traceback" in rest and "raise ValueError" in rest
    assert guarded.errors == before + 1
