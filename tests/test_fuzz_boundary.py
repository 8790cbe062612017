"""Property-based fuzzing of the wire boundary, offline and live.

Offline (the codec): structured mutations of every message type — fields of the wrong type, missing
fields, wrong shapes and dtypes, NaN/inf, oversized arrays, wrong versions and types — decode to a
valid message or raise :class:`CodecError` with a reason code, never anything else (test_codec.py
has random bytes, bit flips and truncations).

Live (a real learner and two real workers over Zenoh): hypothesis generates corrupted variants of
the genuine jobs, assignments and results it sees on the network — random bytes, bit flips,
truncations, wrong types, wrong shapes, NaN/inf, oversized arrays, wrong version, unknown run,
stale update, unknown ticket, duplicate rollouts (replays) — and publishes them on the run's keys,
plus garbage ``params`` queries. Every one of them must be refused and *counted exactly once* by its
receiver (the learner's and the workers' reject counters), no callback may raise, and θ must not
move: the curve equals the in-process run's bit for bit.
"""

from __future__ import annotations

import ast
import math
import re
import signal
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from pi2_dist.protocol import codec, keys
from pi2_dist.protocol.codec import CodecError, decode, encode
from support.fleet import KIN, Fleet, audit, checkpoint_meta, updates_done, wait_for

# --- offline: the codec -------------------------------------------------------------------------------

JUNK = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                 st.text(max_size=8), st.binary(max_size=8), st.lists(st.integers(-3, 3), max_size=4),
                 st.dictionaries(st.text(max_size=3), st.integers(-3, 3), max_size=2))
REASONS = {"msgpack", "version", "type", "field", "shape", "dtype", "finite", "size", "invalid"}


def _templates() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    n, N = 3, 50
    job = codec.Job("r1", "e1", 3, KIN, "pi2", 7, rng.random((2, 10)), np.array([1.0, 2.0]), "rollout",
                    (-1, 0, 1), cov_factor=np.eye(10)[None].repeat(2, 0), explicit=rng.random((2, 2, 10)))
    res = codec.Result("r1", "e1", 3, "w0", 9, (-1, 0, 1), rng.random((n, N)), np.zeros(n), ("ok", "diverged", "ok"),
                       ("", "nan", ""), {"via_error": np.array([0.1, np.nan, 0.2])}, np.full(n, 10.0), np.full(n, 11.0))
    msgs = [job, res, codec.Assign("r1", "e1", 3, "w0", 9, (-1, 0), 5.0, codec.digest(b"x")),
            codec.Decline("r1", "e1", 3, "w0", 9, "no"), codec.ParamsRequest("r1", "e1", 3, "w0", (0, 1)),
            codec.Params("r1", "e1", 3, (0,), rng.random((1, N, 2, 10)))]
    return {m.TYPE: encode(m) for m in msgs}


TEMPLATES = _templates()


def _arrays(d: dict) -> list[tuple[dict, str]]:
    """(container, key) of every array map in a decoded message (metrics included)."""
    out = [(d, k) for k, v in d.items() if isinstance(v, dict) and "bytes" in v]
    if isinstance(d.get("metrics"), dict):
        out += [(d["metrics"], k) for k, v in d["metrics"].items() if isinstance(v, dict) and "bytes" in v]
    return out


KINDS = ("junk_field", "drop_field", "extra_field", "shape", "dtype", "nbytes", "nan", "inf", "oversized", "version",
         "type", "flip", "truncate")

# A mutation plan is drawn without looking at the message (so the live test's templates, which change as
# the run goes on, never change what hypothesis draws); :func:`apply` carries it out on a template.
PLANS = st.fixed_dictionaries({
    "kind": st.sampled_from(KINDS), "sel": st.integers(0, 1 << 16), "junk": JUNK, "name": st.text(min_size=1, max_size=6),
    "pos": st.floats(0, 1, exclude_max=True), "bit": st.integers(0, 7),
    "shape": st.lists(st.one_of(st.integers(-2, 60), JUNK), max_size=5), "big": st.integers(1 << 10, 1 << 20),
    "dtype": st.one_of(st.sampled_from(["<f4", ">f8", "<i8", "f8", "<c16"]), JUNK), "neg": st.booleans(),
    "type": st.one_of(JUNK, st.sampled_from(sorted(codec.MESSAGES))),
})


def apply(template: bytes, plan: dict) -> tuple[str, bytes]:
    """Carry out a mutation plan on a message: ``(kind, bytes)``."""
    d = msgpack.unpackb(template, raw=False)
    kind, sel = plan["kind"], plan["sel"]
    arrays = _arrays(d)
    if kind in ("shape", "dtype", "nbytes", "nan", "inf", "oversized") and not arrays:
        kind = "junk_field"
    fields_ = sorted(d)
    if kind == "junk_field":
        d[fields_[sel % len(fields_)]] = plan["junk"]
    elif kind == "drop_field":
        d.pop(fields_[sel % len(fields_)])
    elif kind == "extra_field":
        d.setdefault(plan["name"], plan["junk"])  # unknown fields are ignored
    elif kind == "version":
        d["v"] = 2 if type(plan["junk"]) is int and plan["junk"] == 1 else plan["junk"]
    elif kind == "type":
        d["type"] = plan["type"]
    elif kind in ("flip", "truncate"):
        b = bytearray(template)
        pos = int(plan["pos"] * len(b))
        if kind == "truncate":
            return kind, bytes(b[:pos])
        b[pos] ^= 1 << plan["bit"]
        return kind, bytes(b)
    else:
        box, k = arrays[sel % len(arrays)]
        a = dict(box[k])
        if kind == "shape":
            a["shape"] = plan["shape"] if plan["shape"] != a["shape"] else a["shape"] + [1]
        elif kind == "dtype":
            a["dtype"] = plan["dtype"]
        elif kind == "nbytes":
            a["bytes"] = a["bytes"][: int(plan["pos"] * len(a["bytes"]))]
        elif kind == "oversized":
            a["shape"] = [plan["big"]] * max(1, len(a["shape"]))
        elif len(a["bytes"]) >= 8:
            v = np.frombuffer(a["bytes"], "<f8").copy()
            v[sel % v.size] = np.nan if kind == "nan" else (-np.inf if plan["neg"] else np.inf)
            a["bytes"] = v.tobytes()
        else:
            kind = "junk_field"
            d[fields_[sel % len(fields_)]] = plan["junk"]
        box[k] = a
    return kind, msgpack.packb(d, use_bin_type=True)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(TEMPLATES)), PLANS)
def test_structured_mutations_are_refused_with_a_reason_or_valid(t, plan):
    kind, data = apply(TEMPLATES[t], plan)
    try:
        m = decode(data)
    except CodecError as e:
        assert e.reason in REASONS, e
        if kind in ("version",):
            assert e.reason in ("version", "msgpack"), e
        if kind == "oversized":
            assert e.reason in ("size", "shape"), e
        if kind in ("dtype", "nbytes", "shape"):
            assert e.reason in ("dtype", "shape", "size", "field"), e
        return
    # what decodes is a well-formed message: it re-encodes and decodes to the same bytes
    assert encode(decode(encode(m))) == encode(m)
    assert kind not in ("version", "oversized", "dtype", "nbytes"), (kind, m)
    if kind == "inf" or (kind == "nan" and t != "result"):
        pytest.fail(f"{kind} accepted in {t}: {m}")


def test_nan_is_accepted_only_in_metrics():
    d = msgpack.unpackb(TEMPLATES["result"], raw=False)
    for box, k in _arrays(d):
        a = dict(box[k])
        v = np.frombuffer(a["bytes"], "<f8").copy()
        v[0] = np.nan
        saved, box[k] = box[k], {**a, "bytes": v.tobytes()}
        data = msgpack.packb(d, use_bin_type=True)
        box[k] = saved
        if box is d["metrics"]:
            assert np.isnan(decode(data).metrics[k][0])
        else:
            with pytest.raises(CodecError) as e:
                decode(data)
            assert e.value.reason == "finite", k


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(t for t in TEMPLATES if t in ("job", "result", "params"))), st.integers(0, 1 << 16),
       st.one_of(st.floats(1e150, 1.7e308, exclude_min=True), st.floats(-1.7e308, -1e150, exclude_max=True),
                 st.floats(-1e150, 1e150)))
def test_huge_finite_costs_are_refused_only_in_costs(t, sel, x):
    """One entry of one array set to a finite value, up to float64's largest: a result's ``q`` or ``phi``
    beyond ±MAX_COST is refused as ``finite``; anywhere else (θ, metrics, params ...) the codec's only
    rule is finiteness, and a cost within the bound is accepted."""
    d = msgpack.unpackb(TEMPLATES[t], raw=False)
    arrays = [(box, k) for box, k in _arrays(d) if len(box[k]["bytes"]) >= 8]
    box, k = arrays[sel % len(arrays)]
    v = np.frombuffer(box[k]["bytes"], "<f8").copy()
    v[sel % v.size] = x
    box[k] = {**box[k], "bytes": v.tobytes()}
    if t == "job" and k == "sigma" and x < 0:
        return  # a negative σ is refused as a field, not a cost
    if t == "result" and k in ("start", "end"):
        return  # start/end: their order is checked (a field)
    data = msgpack.packb(d, use_bin_type=True)
    costs = t == "result" and box is d and k in ("q", "phi")
    if costs and abs(x) > codec.MAX_COST:
        with pytest.raises(CodecError) as e:
            decode(data)
        assert e.value.reason == "finite"
    else:
        m = decode(data)
        assert encode(decode(encode(m))) == encode(m)


def test_a_real_oversized_message_is_refused_by_size():
    d = msgpack.unpackb(TEMPLATES["result"], raw=False)
    n = codec.MAX_MESSAGE_BYTES // 8 + 8
    d["q"] = {"dtype": "<f8", "shape": [1, n], "bytes": b"\0" * (8 * n)}
    with pytest.raises(CodecError) as e:
        decode(msgpack.packb(d, use_bin_type=True))
    assert e.value.reason == "size"


def test_rejects_are_counted_every_time_and_logged_rate_limited(caplog):
    r = codec.Rejects()
    with caplog.at_level("WARNING", logger="pi2.codec"):
        for i in range(1000):
            r.add("shape", f"#{i}")
    assert r.snapshot() == {"shape": 1000}
    assert 5 <= len(caplog.records) <= 5 + 10  # the first five, then every 100th


# --- live: a learner and two workers on loopback ---------------------------------------------------------

class Tap:
    """A Zenoh session of the test: records the run's genuine traffic and injects the fuzz."""

    def __init__(self, ep: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{ep}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.s = zenoh.open(conf)
        self.lock = threading.Lock()
        self.seen: dict[str, list[tuple[str, bytes]]] = {"job": [], "assign": [], "result": []}
        self.mine: set[bytes] = set()
        self.subs = [self.s.declare_subscriber(f"pi2/v1/run/*/{k}", self._on(k)) for k in ("job",)]
        self.subs += [self.s.declare_subscriber(f"pi2/v1/run/*/{k}/*", self._on(k)) for k in ("assign", "result")]

    def _on(self, kind: str):
        def cb(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with self.lock:
                if data in self.mine:
                    return
                try:
                    decode(data)
                except CodecError:
                    return  # not genuine
                self.seen[kind].append((str(sample.key_expr), data))
                del self.seen[kind][:-20]
        return cb

    def latest(self, kind: str) -> list[tuple[str, bytes]]:
        with self.lock:
            return list(self.seen[kind])

    def put(self, key: str, data: bytes) -> None:
        with self.lock:
            self.mine.add(data)
        self.s.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)

    def params(self, key: str, data: bytes) -> str:
        """A params query: ``"err"``, ``"ok"`` or ``"none"`` (no reply)."""
        got = "none"
        for r in self.s.get(key, payload=data, consolidation=zenoh.ConsolidationMode.NONE, timeout=10):
            got = "ok" if r.ok is not None else "err"
        return got

    def close(self) -> None:
        for d in self.subs:
            d.undeclare()
        self.s.close()


def _dropped(log: str, who: str) -> dict:
    m = re.findall(rf"worker {who} stopped after \d+ rollouts; dropped (\{{.*\}}|none)", log)
    assert m, log[-2000:]
    return {} if m[-1] == "none" else ast.literal_eval(m[-1])


def test_live_fuzz_is_refused_counted_once_and_does_not_move_theta(tmp_path):
    U, K, SEED = 450, 6, 31
    MARGIN = 50  # updates left at which the fuzz stops sending: its counts must be complete when the run ends
    f = Fleet(tmp_path)
    tap = None
    try:
        ep = f.router()
        f.worker("w0", ep, "--delay", "0.04")
        f.worker("w1", ep, "--delay", "0.04")
        f.workers_up("w0", "w1")
        tap = Tap(ep)
        time.sleep(0.5)  # the tap's subscriptions reach the router
        out = tmp_path / "run"
        f.learner("learner", ep, out, updates=U, rollouts=K, seed=SEED)
        wait_for(lambda: len(tap.latest("result")) >= 4 and tap.latest("assign") and updates_done(out) >= 3, 60,
                 "genuine traffic")
        job_key, job_bytes = tap.latest("job")[-1]
        job = decode(job_bytes)
        run, epoch = job.run, job.epoch
        sent = {"learner": 0, "params_err": 0, "w0": 0, "w1": 0, "skipped": 0, "late": 0}
        kinds: dict[str, int] = {}

        def counted_by_worker(key: str, data: bytes, who: str) -> bool | None:
            """Will ``who`` count this job/assign as a reject? None: it would act on it (not sent)."""
            try:
                m = decode(data)
            except CodecError:
                return True
            if isinstance(m, codec.Job):
                return keys.run_of(key) != m.run  # "key"; a valid job is only remembered, by its digest
            if isinstance(m, codec.Assign):
                if m.worker != who or keys.run_of(key) != m.run:
                    return True  # "foreign"
                return None  # a valid assignment is an instruction, not garbage: not fuzzed here
            return True  # another message type on a job/assign key: "type"

        targets = st.sampled_from(["result", "result", "result", "job", "assign", "params", "random"])

        @settings(max_examples=250, deadline=None, database=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def fuzz(data):
            send(data.draw(targets), data.draw(PLANS), data.draw(st.integers(0, 19)), data.draw(st.integers(0, 9)) == 0,
                 data.draw(st.sampled_from(["result", "job", "assign"])), data.draw(st.binary(max_size=300)))

        def send(target: str, plan: dict, pick: int, replay: bool, raw_target: str, raw: bytes) -> None:
            if updates_done(out) >= U - MARGIN:  # a loaded machine: the fuzz is slower than the run
                sent["late"] += 1
                return
            if target == "random":
                target = raw_target
                key = {"result": keys.result(run, "w0"), "job": keys.job(run), "assign": keys.assign(run, "w0")}[target]
                kind, payload = "random", raw
            elif target == "params":
                base = encode(codec.ParamsRequest(run, epoch, job.update, "w0", (0,)))
                key, (kind, payload) = keys.params(run), apply(base, plan)
            else:
                live = tap.latest(target)  # the newest genuine messages (the run goes on meanwhile)
                key, genuine = live[-1 - pick % len(live)]
                if replay:
                    kind, payload = "replay", genuine  # a duplicate (or stale) rollout, the exact genuine bytes
                else:
                    kind, payload = apply(genuine, plan)
            kinds[kind] = kinds.get(kind, 0) + 1
            if target == "params":
                got = tap.params(key, payload)
                assert got != "none", "the learner did not answer a params query"
                sent["params_err"] += got == "err"
                return
            if target == "result":
                tap.put(key, payload)
                sent["learner"] += 1
                return
            whom = ("w0", "w1") if target == "job" else (key.rsplit("/", 1)[1],)  # an assignment reaches its addressee
            verdicts = {w: counted_by_worker(key, payload, w) for w in whom}
            if None in verdicts.values():
                sent["skipped"] += 1
                return
            tap.put(key, payload)
            for w, c in verdicts.items():
                sent[w] += bool(c)

        # one of each kind on every target first (so every reason shows up), then hypothesis
        fixed = {"sel": 1, "junk": "x", "name": "zz", "pos": 0.5, "bit": 3, "shape": [7], "big": 1 << 20,
                 "dtype": "<f4", "neg": False, "type": "nope"}
        for target in ("result", "job", "assign", "params", "random"):
            for k in KINDS:
                send(target, {**fixed, "kind": k}, 0, False, "result", b"\x93\x01")
            send(target, {**fixed, "kind": "flip"}, 1, True, "job", b"")
        fuzz()
        assert updates_done(out) < U, "the run ended before the fuzz did: the counts below would be incomplete"
        assert f.wait("learner", 180) == 0, f.log("learner")[-3000:]
        for w in ("w0", "w1"):
            f.procs[w].send_signal(signal.SIGTERM)
            f.wait(w, 30)
        a = audit(out, KIN, U, K, SEED)
        assert a["identical"] and a["updates_lost"] == a["lost"] == a["doubled"] == a["extra"] == 0, a
        for name in ("learner", "w0", "w1"):
            log = f.log(name)
            assert "Traceback" not in log and "error in" not in log, f"{name}:\n{log[-3000:]}"
        learner = checkpoint_meta(out)["dropped"]
        w0, w1 = _dropped(f.log("w0"), "w0"), _dropped(f.log("w1"), "w1")
        print(f"\nfuzz: sent {sent}, kinds {kinds}\nlearner dropped {learner}\nw0 dropped {w0}\nw1 dropped {w1}")
        assert sum(learner.values()) == sent["learner"] + sent["params_err"], (learner, sent)
        assert sum(w0.values()) == sent["w0"] and sum(w1.values()) == sent["w1"], (w0, w1, sent)
        for reason in ("msgpack", "version", "field", "shape", "finite"):
            assert learner.get(reason, 0) >= 1, (reason, learner)
        assert learner.get("duplicate", 0) + learner.get("stale", 0) >= 1, learner
        assert sent["learner"] >= 60 and sent["w0"] >= 20 and math.isfinite(sum(sent.values()))
    finally:
        if tap is not None:
            tap.close()
        f.close()
