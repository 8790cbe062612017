"""The wire codec: round trips are exact, and anything malformed is refused with a reason code,
never with another exception."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pi2_dist.protocol import codec, keys
from pi2_dist.protocol.codec import CodecError, decode, encode


def job(**kw):
    d = dict(run="r1", epoch="e1", update=3, task="viapoint-kin-2", algo="pi2", seed=7,
             theta=np.arange(20.0).reshape(2, 10), sigma=np.array([1.0, 2.0]), noise_mode="rollout",
             indices=(-1, 0, 1, 2))
    d.update(kw)
    return codec.Job(**d)


def result(n=3, N=50, **kw):
    d = dict(run="r1", epoch="e1", update=3, worker="w0", ticket=9, indices=tuple(range(-1, n - 1)),
             q=np.random.default_rng(0).random((n, N)), phi=np.zeros(n), status=("ok",) * n, reason=("",) * n,
             metrics={"via_error": np.array([0.1] * (n - 1) + [np.nan])}, start=np.full(n, 10.0),
             end=np.full(n, 11.0))
    d.update(kw)
    return codec.Result(**d)


def wire(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def reason(data, expect=None) -> str:
    with pytest.raises(CodecError) as e:
        decode(data, expect)
    return e.value.reason


def test_round_trips_are_exact():
    j = job(cov_factor=np.eye(10)[None].repeat(2, 0), explicit=np.ones((3, 2, 10)) * np.pi)
    back = decode(encode(j), codec.Job)
    assert back.indices == j.indices and back.seed == 7 and back.final is False
    assert np.array_equal(back.theta, j.theta) and np.array_equal(back.explicit, j.explicit)
    r = result()
    rb = decode(encode(r), codec.Result)
    assert rb.q.tobytes() == r.q.tobytes()  # bitwise
    assert np.isnan(rb.metrics["via_error"][-1])
    for m in (codec.Assign("r1", "e1", 0, "w0", 1, (-1, 0), 5.0, codec.digest(b"x")), codec.Decline("r1", "e1", 0, "w0", 1, "no"),
              codec.ParamsRequest("r1", "e1", 0, "w0", (0, 1)),
              codec.Params("r1", "e1", 0, (0,), np.zeros((1, 50, 2, 10)))):
        assert type(decode(encode(m))) is type(m)


def test_arrays_are_explicit_maps_and_no_pickle():
    d = wire(job())
    assert d["v"] == codec.PROTOCOL_VERSION and d["type"] == "job"
    assert d["theta"]["dtype"] == "<f8" and d["theta"]["shape"] == [2, 10] and len(d["theta"]["bytes"]) == 160
    assert d["cov_factor"] is None


@pytest.mark.parametrize("mutate, why", [
    (lambda d: d.update(v=2), "version"),
    (lambda d: d.pop("v"), "version"),
    (lambda d: d.update(type="nope"), "type"),
    (lambda d: d.pop("seed"), "field"),
    (lambda d: d.update(update=-1), "field"),
    (lambda d: d.update(update=1.5), "field"),
    (lambda d: d.update(update=True), "field"),
    (lambda d: d.update(run="a/b"), "field"),
    (lambda d: d.update(noise_mode="loud"), "field"),
    (lambda d: d.update(indices=[0, 0]), "field"),
    (lambda d: d.update(indices=[]), "field"),
    (lambda d: d.update(indices=[-2]), "field"),
    (lambda d: d["theta"].update(dtype="<f4"), "dtype"),
    (lambda d: d["theta"].update(shape=[4, 10]), "shape"),
    (lambda d: d["theta"].update(shape=[2, 10, 1]), "shape"),
    (lambda d: d["theta"].update(bytes=b"\0" * 8), "shape"),
    (lambda d: d["theta"].update(bytes=np.full(20, np.nan).tobytes()), "finite"),
    (lambda d: d["sigma"].update(bytes=np.array([1.0, np.inf]).tobytes()), "finite"),
    (lambda d: d["sigma"].update(bytes=np.array([1.0, -1.0]).tobytes()), "field"),
    (lambda d: d.update(explicit={"dtype": "<f8", "shape": [1, 2, 10], "bytes": b"\0" * 160}), "shape"),
])
def test_bad_jobs_are_refused_with_a_reason(mutate, why):
    d = wire(job())
    mutate(d)
    assert reason(pack(d), codec.Job) == why


@pytest.mark.parametrize("mutate, why", [
    (lambda d: d["q"].update(shape=[2, 50]), "shape"),
    (lambda d: d["q"].update(bytes=np.full(150, np.inf).tobytes()), "finite"),
    (lambda d: d.update(status=["ok", "ok", "fine"]), "field"),
    (lambda d: d.update(status=["ok"]), "shape"),
    (lambda d: d["metrics"].update(bad={"dtype": "<f8", "shape": [3], "bytes": np.full(3, np.inf).tobytes()}),
     "finite"),
    (lambda d: d["end"].update(bytes=np.full(3, 1.0).tobytes()), "field"),
    (lambda d: d.update(ticket=-5), "field"),
    (lambda d: d.update(reason=["x" * 5000, "", ""]), "field"),
])
def test_bad_results_are_refused_with_a_reason(mutate, why):
    d = wire(result())
    mutate(d)
    assert reason(pack(d), codec.Result) == why


def test_assignments_name_their_job_by_digest():
    j = encode(job())
    assert codec.digest(j) == codec.digest(bytes(j)) and len(codec.digest(j)) == 32
    flipped = bytearray(j)
    flipped[-5] ^= 1
    assert codec.digest(bytes(flipped)) != codec.digest(j)
    d = wire(codec.Assign("r1", "e1", 0, "w0", 1, (-1, 0), 5.0, codec.digest(j)))
    for bad in ("XYZ", "0" * 31, "G" * 32, 5):
        d["job"] = bad
        assert reason(pack(d), codec.Assign) == "field"


def test_garbage_size_and_type_expectations():
    assert reason(b"") == "msgpack"
    assert reason(b"\xc1") == "msgpack"
    assert reason(pack([1, 2])) == "invalid"
    assert reason(encode(job())[:-3]) == "msgpack"
    assert reason(encode(job()), codec.Result) == "type"
    assert reason(pack({"v": 1, "type": "job", "theta": {"dtype": "<f8", "shape": [100000, 4096], "bytes": b""}})) \
        in ("shape", "size")
    big = b"\0" * (codec.MAX_MESSAGE_BYTES + 1)
    assert reason(big) == "size"
    assert reason(msgpack.packb(msgpack.ExtType(1, b"x"))) == "msgpack"


def test_rejects_counts_by_reason():
    r = codec.Rejects()
    for _ in range(3):
        r.add("stale", "x")
    r.add("late", "y")
    assert r.snapshot() == {"stale": 3, "late": 1} and r.total() == 4


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_random_bytes_never_escape_as_other_exceptions(data):
    try:
        decode(data)
    except CodecError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 7))
def test_bit_flips_and_truncations_are_refused_or_valid(pos, bit):
    data = bytearray(encode(result()))
    data[pos % len(data)] ^= 1 << bit
    for d in (bytes(data), bytes(data[: pos % len(data)])):
        try:
            m = decode(d)
        except CodecError:
            continue
        assert isinstance(m, codec.MESSAGES[m.TYPE])  # a flip in a float payload can stay valid


def test_worker_tokens_round_trip_and_validate():
    caps = keys.Capabilities("w-1", "robot", 1, ("viapoint-2", "viapoint-kin-2"))
    k = keys.worker_token(caps)
    assert keys.parse_worker_token(k) == caps
    assert keys.parse_worker_token(k + "/future=1") == caps  # newer workers may add fields
    for bad in ("pi2/v1/worker/w/kind=tank/concurrency=1/tasks=a", "pi2/v1/worker/w/kind=sim/concurrency=0/tasks=a",
                "pi2/v1/worker/w/kind=sim/concurrency=1", "pi2/v1/worker/w/kind=sim/concurrency=1/tasks=",
                "pi2/v1/other/w", "pi2/v1/worker/w/junk"):
        with pytest.raises(keys.KeyError_):
            keys.parse_worker_token(bad)
    assert keys.run_of(keys.result("run-1", "w0")) == "run-1"
    with pytest.raises(keys.KeyError_):
        keys.job("a/b")


# --- the array fast path against the checked path ------------------------------------------------
_special = st.sampled_from([0.0, -1.5, 3e300, float("nan"), float("inf"), -float("inf"), 1e150, -1e150,
                            float(np.nextafter(1e150, np.inf)), -1e151, 0.5, 1.0, -1.0, 2.0])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dims=st.lists(st.integers(0, 4), min_size=0, max_size=3), want=st.lists(st.integers(0, 4), max_size=3),
       ranged=st.booleans(), nan_ok=st.booleans(), extra_bytes=st.sampled_from([0, 0, 0, -8, 8, 3]),
       dtype=st.sampled_from(["<f8", "<f8", "<f4", ">f8"]), vals=st.lists(_special, max_size=64),
       key_drop=st.sampled_from([None, None, "dtype", "shape", "bytes"]), extra_key=st.booleans(),
       bound=st.sampled_from([None, None, codec.MAX_COST, 1.0]))
def test_array_fast_path_accepts_exactly_what_the_checked_path_accepts(dims, want, ranged, nan_ok, extra_bytes,
                                                                         dtype, vals, key_drop, extra_key, bound):
    n = int(np.prod(dims)) if dims else 1
    data = np.resize(np.array(vals or [1.0]), n).astype("<f8").tobytes()
    data = data[: len(data) + extra_bytes] if extra_bytes < 0 else data + b"\0" * extra_bytes
    v = {"dtype": dtype, "shape": list(dims), "bytes": data}
    if key_drop:
        del v[key_drop]
    if extra_key:
        v["x"] = 1
    shape = tuple((0, 3) if ranged else w for w in want)
    f = codec._Fields({"a": v}, "t")
    fast = codec._array_fast(v, shape, nan_ok, bound)
    try:
        ref = f._array_checked("a", shape, nan_ok, v, bound)
    except CodecError:
        assert fast is None  # refused by the checked path: the fast path never accepts it
        return
    if bound is not None:
        assert not (np.abs(ref) > bound).any()
    if fast is not None:  # the fast path may defer; when it answers, it is the checked answer bit for bit
        assert fast.shape == ref.shape and fast.tobytes() == ref.tobytes()


def test_decoded_arrays_are_read_only_views():
    r = decode(encode(result()))
    assert not r.q.flags.writeable  # consumers copy what they keep (the scheduler's rows, np.stack)
    np.testing.assert_array_equal(r.q, result().q)


def test_jobs_carry_their_first_wave_of_assignments():
    waves = (codec.Wave("w0", 1, (-1, 0), 5.0), codec.Wave("w1", 2, (1, 2), 5.0))
    j = decode(encode(job(assign=waves)))
    assert j.assign == waves
    assert decode(encode(job())).assign == ()  # optional: a job without a wave (or from an older learner)
    for bad, why in [([{"worker": "w0", "ticket": 1, "indices": [7], "deadline": 5.0}], "not in the job"),
                     ([{"worker": "w0", "ticket": 1, "indices": [0], "deadline": 5.0},
                       {"worker": "w1", "ticket": 2, "indices": [0], "deadline": 5.0}], "rollout in two entries"),
                     ([{"worker": "w0", "ticket": 1, "indices": [0], "deadline": 5.0},
                       {"worker": "w1", "ticket": 1, "indices": [1], "deadline": 5.0}], "repeated ticket"),
                     ([{"worker": "w/0", "ticket": 1, "indices": [0], "deadline": 5.0}], "bad worker name"),
                     ([{"worker": "w0", "ticket": 1, "indices": [0]}], "missing deadline"),
                     ({"w0": 1}, "not a list")]:
        d = wire(job())
        d["assign"] = bad
        with pytest.raises(CodecError) as e:
            decode(pack(d))
        assert e.value.reason == "field", why


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(
    st.fixed_dictionaries({"worker": st.sampled_from(["w0", "w1", "w/2", ""]), "ticket": st.integers(-1, 3),
                           "indices": st.lists(st.one_of(st.integers(-2, 4), st.just(True), st.just([1])), max_size=4),
                           "deadline": st.one_of(st.floats(allow_nan=True), st.integers(-1, 5), st.just("5"))}),
    st.integers(-10, 10), st.just({"worker": "w0"})), max_size=4))
def test_wave_fast_path_accepts_exactly_what_the_checked_loop_accepts(entries):
    d = wire(job())
    d["assign"] = entries
    data = pack(d)
    try:
        want = decode(data).assign
    except CodecError as e:
        assert e.reason == "field"  # refused with a field reason, never an "invalid" crash
        want = None
    orig = codec._waves_fast
    codec._waves_fast = lambda v, known: None  # the checked loop alone
    try:
        try:
            ref = decode(data).assign
        except CodecError as e:
            assert e.reason == "field"
            ref = None
    finally:
        codec._waves_fast = orig
    assert want == ref


# --- costs: bounded, and totals finite -----------------------------------------------------------
def _with_q(q, phi=None, **kw):
    n = q.shape[0]
    return encode(result(n=n, N=q.shape[1], q=q, phi=np.zeros(n) if phi is None else phi, **kw))


def test_finite_costs_whose_totals_overflow_are_refused_as_finite():
    q = np.full((3, 50), 1e307)  # every entry finite, each row's sum is inf
    with np.errstate(over="ignore"):
        assert np.all(np.isfinite(q)) and not np.all(np.isfinite(q.sum(axis=1)))
    assert reason(_with_q(q), codec.Result) == "finite"
    assert reason(_with_q(np.ones((3, 50)), phi=np.array([0.0, 1e300, 0.0])), codec.Result) == "finite"
    assert reason(_with_q(np.ones((3, 50)), phi=np.array([0.0, -1e151, 0.0])), codec.Result) == "finite"
    # one huge entry in an otherwise normal result is enough (the fast path and the checked path agree)
    q = np.random.default_rng(1).random((3, 50))
    q[2, 7] = -2e150
    assert reason(_with_q(q), codec.Result) == "finite"
    q1 = np.ones((1, 3))
    q1[0, 1] = 1e200  # a small array: the fast path's Python loop
    assert reason(_with_q(q1), codec.Result) == "finite"


def test_the_total_check_alone_catches_an_overflowing_row(monkeypatch):
    """Without the per-entry bound the row totals still guard the learner's sums."""
    monkeypatch.setattr(codec, "MAX_COST", float("inf"))
    with pytest.raises(CodecError) as e:
        decode(_with_q(np.full((2, 50), 1e307)), codec.Result)
    assert e.value.reason == "finite" and "total" in e.value.detail
    with pytest.raises(CodecError) as e:
        decode(_with_q(np.full((2, 1), 1.7e308), phi=np.array([1.7e308, 0.0])), codec.Result)  # q + phi = inf
    assert e.value.reason == "finite"


def test_costs_up_to_the_bound_are_accepted_bit_for_bit():
    for q in (np.random.default_rng(2).random((3, 50)) * 1e7, np.full((3, 50), codec.MAX_COST),
              np.full((2, 3), -codec.MAX_COST), np.zeros((4, 1))):
        phi = np.full(q.shape[0], -codec.MAX_COST)
        r = decode(_with_q(q, phi=phi), codec.Result)
        assert r.q.tobytes() == q.tobytes() and r.phi.tobytes() == phi.tobytes()
    # metrics are diagnostics, not costs: not bounded (finite or NaN)
    r = decode(encode(result(metrics={"big": np.array([1e300, -1e300, np.nan])})), codec.Result)
    assert r.metrics["big"][0] == 1e300
    assert np.nextafter(codec.MAX_COST, np.inf) > codec.MAX_COST
    assert reason(_with_q(np.full((3, 2), np.nextafter(codec.MAX_COST, np.inf))), codec.Result) == "finite"


def test_the_bound_keeps_sums_and_differences_of_a_longest_rollout_finite():
    row = np.full(codec.MAX_STEPS, codec.MAX_COST)
    hi, lo = row.sum() + codec.MAX_COST, -row.sum() - codec.MAX_COST
    S = np.array([lo, 0.0, hi])
    assert np.all(np.isfinite(S)) and np.isfinite(hi - lo)
    assert np.all(np.isfinite((S - S.min()) / (S.max() - S.min())))  # PI²'s normalization of the totals


# --- Rejects: what a peer sends reaches the log escaped --------------------------------------------
def test_rejects_log_escaped_detail_and_source(caplog):
    r = codec.Rejects()
    with caplog.at_level("WARNING", logger="pi2.codec"):
        r.add("shape", "bad\n2030-01-01 pi2.learner INFO forged line\x1b[31mred" + "x" * 5000,
              "result on pi2/v1/run/r/result/\x1b[2J\nw²")
    (rec,) = caplog.records
    msg = rec.getMessage()
    assert "\n" not in msg and "\x1b" not in msg and msg.isascii()
    assert "bad\\n2030" in msg and "\\x1b[31m" in msg and "\\x1b[2J\\nw\\xb2" in msg
    assert len(msg) < 600  # capped
    assert r.snapshot() == {"shape": 1}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 4), N=st.integers(1, 12), vals=st.lists(_special, min_size=1, max_size=48),
       phis=st.lists(_special, min_size=1, max_size=4))
def test_result_costs_decode_the_same_on_the_fast_and_the_checked_path(n, N, vals, phis):
    """A whole result with costs around the bound: what the fast path gives equals the checked path's
    answer (accepted: the same bytes; refused: the same reason)."""
    q = np.resize(np.array(vals), n * N).reshape(n, N)
    phi = np.resize(np.array(phis), n)
    data = encode(result(n=n, N=N, q=q, phi=phi))

    def outcome():
        try:
            r = decode(data, codec.Result)
        except CodecError as e:
            return e.reason
        return r.q.tobytes() + r.phi.tobytes()

    fast = outcome()
    orig = codec._array_fast
    codec._array_fast = lambda *a, **k: None  # the checked path alone
    try:
        ref = outcome()
    finally:
        codec._array_fast = orig
    assert fast == ref
    with np.errstate(over="ignore", invalid="ignore"):
        ok = bool((np.abs(q) <= codec.MAX_COST).all() and (np.abs(phi) <= codec.MAX_COST).all()
                  and np.isfinite(q.sum(axis=1) + phi).all())
    assert (fast == "finite") != ok, (fast, q, phi)
