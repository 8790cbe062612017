"""The wire codec: round trips are exact, anything malformed is refused with a reason code, and it
speaks protocol v1 exactly as the reference decoder ``tests/support/codec_v1.py`` does (the oracle):
the same bytes out, the same messages accepted with the same values, the same refusals with the same
reason codes."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pi2_dist.protocol import codec, keys
from pi2_dist.protocol.codec import CodecError, decode, encode
from support import codec_v1

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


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


# --- against protocol v1's decoder ----------------------------------------------------------------
def canon(v):
    """A message (or field value) as plain comparable data: arrays by shape and bits."""
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes())
    if hasattr(v, "__struct_fields__") or dataclasses.is_dataclass(v):
        names = getattr(v, "__struct_fields__", None) or tuple(f.name for f in dataclasses.fields(v))
        kind = {"Wave": "WaveTicket"}.get(type(v).__name__, type(v).__name__)  # (the v1 oracle's name)
        return (kind, tuple((k, canon(getattr(v, k))) for k in names))
    if isinstance(v, tuple):
        return ("tuple", tuple(canon(x) for x in v))
    if isinstance(v, dict):
        return ("dict", tuple((k, canon(x)) for k, x in v.items()))
    return (type(v).__name__, v)


def outcome(mod, data, expect=None):
    """What a codec module makes of ``data``: ``("refused", reason)`` or ``("ok", message)``;
    ``expect`` names the expected types (``None``, a type name or a tuple of them)."""
    if isinstance(expect, tuple):
        exp = tuple(mod.MESSAGES[t] for t in expect)
    else:
        exp = None if expect is None else mod.MESSAGES[expect]
    try:
        m = mod.decode(data, exp)
    except mod.CodecError as e:
        return ("refused", e.reason)
    return ("ok", canon(m))


def same_as_v1(data, expect=None):
    """The new codec's outcome on ``data``, asserted equal to v1's."""
    new, old = outcome(codec, data, expect), outcome(codec_v1, data, expect)
    assert new == old, (new, old)
    return new


NAMES = st.from_regex(r"[A-Za-z0-9_.\-]{1,64}", fullmatch=True)
DIGESTS = st.from_regex(r"[0-9a-f]{32}", fullmatch=True)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
COST = st.floats(-codec.MAX_COST, codec.MAX_COST)
TEXT = st.text(max_size=12)
INDICES = st.lists(st.integers(-1, 40), min_size=1, max_size=5, unique=True).map(tuple)


def arrays(shape, elements=FINITE):
    n = int(np.prod(shape))
    return st.lists(elements, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=float).reshape(shape))


@st.composite
def message_fields(draw, t: str) -> dict:
    """The fields of a valid message of type ``t`` (plain values; waves as tuples)."""
    head = dict(run=draw(NAMES), epoch=draw(NAMES), update=draw(st.integers(0, codec.MAX_UPDATE)))
    idx = draw(INDICES)
    n = len(idx)
    if t == "job":
        D, B = draw(st.integers(1, 3)), draw(st.integers(1, 4))
        m = max(idx) + 1
        waves, free = [], list(idx)
        for ticket in draw(st.lists(st.integers(0, codec.MAX_TICKET), unique=True, max_size=3)):
            k = draw(st.integers(0, len(free)))
            if k:
                waves.append((draw(NAMES), ticket, tuple(free[:k]), draw(st.floats(0, codec.MAX_DEADLINE))))
                free = free[k:]
        return dict(head, task=draw(NAMES), algo=draw(NAMES), seed=draw(st.integers(0, codec.MAX_SEED)),
                    theta=draw(arrays((D, B))), sigma=draw(arrays((D,), st.floats(0, 1e300))),
                    noise_mode=draw(st.sampled_from(codec.NOISE_MODES)), indices=idx, final=draw(st.booleans()),
                    cov_factor=draw(st.none() | arrays((D, B, B))),
                    explicit=draw(st.none() | st.integers(m, m + 2).flatmap(lambda k: arrays((k, D, B)))),
                    assign=tuple(waves))
    if t == "assign":
        return dict(head, worker=draw(NAMES), ticket=draw(st.integers(0, codec.MAX_TICKET)), indices=idx,
                    deadline=draw(st.floats(0, codec.MAX_DEADLINE) | st.integers(0, 10_000_000)), job=draw(DIGESTS))
    if t == "result":
        N = draw(st.integers(1, 6))
        start = draw(arrays((n,), st.floats(0, 2e9)))
        return dict(head, worker=draw(NAMES), ticket=draw(st.integers(0, codec.MAX_TICKET)), indices=idx,
                    q=draw(arrays((n, N), COST)), phi=draw(arrays((n,), COST)),
                    status=tuple(draw(st.lists(st.sampled_from(codec.STATUSES), min_size=n, max_size=n))),
                    reason=tuple(draw(st.lists(TEXT, min_size=n, max_size=n))),
                    metrics=draw(st.dictionaries(NAMES, arrays((n,), FINITE | st.just(np.nan)), max_size=3)),
                    start=start, end=start + draw(arrays((n,), st.floats(0, 1e6))), job=draw(st.just("") | DIGESTS))
    if t == "decline":
        return dict(head, worker=draw(NAMES), ticket=draw(st.integers(0, codec.MAX_TICKET)), reason=draw(TEXT),
                    job=draw(st.just("") | DIGESTS))
    if t == "params_request":
        return dict(head, worker=draw(NAMES), indices=idx)
    N, D, B = draw(st.integers(1, 4)), draw(st.integers(1, 3)), draw(st.integers(1, 3))
    return dict(head, indices=idx, params=draw(arrays((n, N, D, B))))


def build(mod, t: str, fields: dict):
    f = dict(fields)
    if t == "job":
        ticket = getattr(mod, "WaveTicket", None) or mod.Wave  # (the v1 oracle's name for it)
        f["assign"] = tuple(ticket(*w) for w in f["assign"])
    return mod.MESSAGES[t](**f)


TYPES = st.sampled_from(sorted(codec.MESSAGES))
VALID = TYPES.flatmap(lambda t: st.tuples(st.just(t), message_fields(t)))


@settings(max_examples=400, **SETTINGS)
@given(VALID)
def test_valid_messages_encode_to_v1s_bytes_and_decode_to_equal_values(tm):
    t, fields = tm
    new, old = build(codec, t, fields), build(codec_v1, t, fields)
    data = encode(new)
    assert data == codec_v1.encode(old)  # the same bytes, field for field
    got = same_as_v1(data)
    if t == "assign":
        fields = {**fields, "deadline": float(fields["deadline"])}  # (a number on the wire, a float once read)
    assert got == ("ok", canon(build(codec, t, fields)))  # (canon names classes, not their module)
    assert encode(decode(data)) == encode(build(codec, t, fields))


JUNK = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                 st.text(max_size=8), st.binary(max_size=16), st.lists(st.integers(-3, 3), max_size=4),
                 st.dictionaries(st.sampled_from(["dtype", "shape", "bytes", "worker", "x", ""]),
                                 st.integers(-3, 3) | st.text(max_size=3) | st.binary(max_size=8), max_size=3))
BAD_NAMES = st.sampled_from(["", "a/b", "x" * 65, "x" * 64 + "\n", "ok\n", "é", "a b", "*", "a\nb"])
BAD_INTS = st.sampled_from([-1, -2**63, 2**31, 2**63, 2**64 - 1, True, False, 1.0, 1.5, "3"])
BAD_FLOATS = st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e151, -1e151, 1e300, 1.7e308, -0.0,
                              float(np.nextafter(codec.MAX_COST, np.inf)), codec.MAX_COST, -1.0, 1e7, 1e7 + 1])


def _locations(d: dict) -> list[tuple]:
    """Paths of every value in a decoded message: keys inside array maps, metrics entries and
    first-wave entries, the fields, and last the version and type (hypothesis draws the first entries
    of a list most often)."""
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += [(k, j) for j in v]
            out += [(k, j, i) for j, x in v.items() if isinstance(x, dict) for i in x]
        if k == "assign" and isinstance(v, list):
            out += [(k, j, i) for j, e in enumerate(v) if isinstance(e, dict) for i in e]
    return out + [(k,) for k in d if k not in ("v", "type")] + [(k,) for k in ("v", "type") if k in d]


def _container(d, path):
    box = d
    for p in path[:-1]:
        box = box[p]
    return box


def _mutate(draw, d: dict) -> None:
    """One thing made wrong in a decoded message (or not quite: some mutations keep it valid)."""
    path = draw(st.sampled_from(_locations(d)))
    box, key = _container(d, path), path[-1]
    old = box[key]
    kind = draw(st.sampled_from(["junk", "drop", "extra", "range", "name", "list", "array"]))
    if kind == "junk":
        box[key] = draw(JUNK)
    elif kind == "drop":
        del box[key]
    elif kind == "extra":
        box.setdefault(draw(st.sampled_from(["x", "V", "types", "dtype", "shape", "run", "v"])), draw(JUNK))
    elif kind == "range":
        box[key] = draw(BAD_INTS | BAD_FLOATS)
    elif kind == "name":
        box[key] = draw(BAD_NAMES)
    elif kind == "list" and isinstance(old, list):
        op = draw(st.sampled_from(["dup", "empty", "append", "drop"]))
        box[key] = (old + old[:1] if op == "dup" else [] if op == "empty" else old[1:] if op == "drop"
                    else old + [draw(JUNK | BAD_INTS | st.integers(-2, 50) | st.sampled_from(codec.STATUSES))])
    else:
        arrs = [(d, k) for k in d if isinstance(d[k], dict) and "bytes" in d[k]]
        arrs += [(d["metrics"], k) for k in (d.get("metrics") if isinstance(d.get("metrics"), dict) else {})
                 if isinstance(d["metrics"][k], dict) and "bytes" in d["metrics"][k]]
        if not arrs:
            box[key] = draw(JUNK)
            return
        b, k = draw(st.sampled_from(arrs))
        a = dict(b[k])
        op = draw(st.sampled_from(["shape", "dtype", "nbytes", "value", "oversized", "negative"]))
        if op == "shape":
            a["shape"] = draw(st.lists(st.integers(-1, 7) | JUNK, max_size=4))
        elif op == "dtype":
            a["dtype"] = draw(st.sampled_from(["<f4", ">f8", "f8", "<i8", b"<f8"]) | JUNK)
        elif op == "nbytes" and isinstance(a.get("bytes"), bytes):
            a["bytes"] = a["bytes"][: draw(st.integers(0, max(len(a["bytes"]) - 1, 0)))] + draw(st.binary(max_size=9))
        elif op == "oversized" and isinstance(a.get("shape"), list):
            a["shape"] = [draw(st.integers(1 << 10, 1 << 22))] * max(1, len(a["shape"]))
        elif isinstance(a.get("bytes"), bytes) and len(a["bytes"]) >= 8 and len(a["bytes"]) % 8 == 0:
            v = np.frombuffer(a["bytes"], "<f8").copy()
            v[draw(st.integers(0, v.size - 1))] = -1.0 if op == "negative" else draw(BAD_FLOATS)
            a["bytes"] = v.tobytes()
        b[k] = a


@st.composite
def mutated(draw, tm, times=st.just(1)):
    """A valid message of type ``t`` with ``times`` things made wrong."""
    t, fields = tm
    d = msgpack.unpackb(encode(build(codec, t, fields)), raw=False)
    for _ in range(draw(times)):
        if not d:
            break
        _mutate(draw, d)
    return pack(d)


@settings(max_examples=1500, **SETTINGS)
@given(VALID.flatmap(mutated), st.sampled_from([None, None, "result", ("result", "decline"), "job", "assign"]))
def test_messages_with_one_thing_wrong_are_refused_as_v1_refused_them(data, expect):
    same_as_v1(data, expect)


def _keyed(t):
    return sorted(codec.MESSAGES[t].__struct_fields__)


@st.composite
def random_maps(draw):
    """msgpack maps of random keys and values: often with the version and a known type, fields from
    the type's own names (several of them wrong at once), values from junk, valid fields of other
    messages and array maps."""
    t = draw(TYPES)
    donor = msgpack.unpackb(encode(build(codec, t, draw(message_fields(t)))), raw=False)
    keys_ = st.sampled_from(_keyed(t) + ["v", "type"]) | st.text(max_size=4)
    values = JUNK | st.sampled_from(list(donor.values())) | st.sampled_from(list(codec.MESSAGES))
    d = draw(st.dictionaries(keys_, values, max_size=16))
    if draw(st.booleans()):
        d = {**{k: donor[k] for k in draw(st.lists(st.sampled_from(sorted(donor)), unique=True))}, **d}
    if draw(st.integers(0, 3)) < 3:
        d["v"] = 1
    if draw(st.integers(0, 3)) < 3:
        d["type"] = t
    order = draw(st.permutations(list(d)))
    return pack({k: d[k] for k in order})


@settings(max_examples=1500, **SETTINGS)
@given(random_maps() | VALID.flatmap(lambda tm: mutated(tm, st.integers(2, 6))),
       st.sampled_from([None, None, "result", ("result", "decline")]))
def test_random_maps_and_messages_with_several_faults_get_v1s_outcome(data, expect):
    same_as_v1(data, expect)


@st.composite
def results_near_the_small_size(draw):
    """Valid results padded by a reason to about :data:`codec._SMALL_BYTES`: below it the one pass
    reads the arrays typed, from it on as array maps of unread values."""
    fields = draw(message_fields("result"))
    n = len(fields["indices"])
    need = codec._SMALL_BYTES + draw(st.integers(-40, 40)) - len(encode(build(codec, "result", fields)))
    cols = max(0, need // (8 * n) - 1)  # q widened by ``cols`` steps, the rest in the first reason
    q = np.concatenate([fields["q"], draw(arrays((n, cols), COST))], axis=1)
    fields = {**fields, "q": q}
    pad = max(0, need - 8 * n * cols)
    reason = (fields["reason"][0] + "x" * pad)[:codec.MAX_TEXT]
    return "result", {**fields, "reason": (reason, *fields["reason"][1:])}


@settings(max_examples=600, **SETTINGS)
@given(results_near_the_small_size().flatmap(lambda tm: mutated(tm, st.integers(0, 3))),
       st.sampled_from([None, "result", ("result", "decline")]))
def test_results_either_side_of_the_small_size_get_v1s_outcome(data, expect):
    same_as_v1(data, expect)


def _padded(msg, size: int) -> bytes:
    """``msg`` with its first reason padded so that it encodes to exactly ``size`` bytes."""
    for pad in range(size):
        data = encode(codec.Result(**{**msg.__dict__, "reason": ("x" * pad, *msg.reason[1:])}))
        if len(data) == size:
            return data
    raise AssertionError(f"no padding gives {size} bytes")


@pytest.mark.parametrize("size", [codec._SMALL_BYTES - 1, codec._SMALL_BYTES])
def test_the_small_and_the_general_reading_agree_at_the_threshold(size):
    msg = result(n=2, N=60)
    data = _padded(msg, size)
    small = size < codec._SMALL_BYTES
    assert (type(codec._one_pass(data)) is codec._ResultSmallWire) == small
    assert same_as_v1(data)[0] == "ok"
    got = decode(data)
    assert np.array_equal(got.q, msg.q) and np.array_equal(got.metrics["via_error"], msg.metrics["via_error"],
                                                           equal_nan=True)
    bad = codec.Result(**{**msg.__dict__, "q": np.where(np.arange(120).reshape(2, 60) == 97, np.inf, msg.q)})
    bad_data = data.replace(msg.q.tobytes(), bad.q.tobytes())
    assert len(bad_data) == size and same_as_v1(bad_data) == ("refused", "finite")


@settings(max_examples=300, **SETTINGS)
@given(st.binary(max_size=400) | st.builds(lambda b: b"\x8f" + b, st.binary(max_size=64)))
def test_random_bytes_get_v1s_outcome(data):
    same_as_v1(data)


@settings(max_examples=300, **SETTINGS)
@given(VALID, st.integers(0, 1 << 20), st.integers(0, 7))
def test_bit_flips_and_truncations_get_v1s_outcome(tm, pos, bit):
    t, fields = tm
    data = bytearray(encode(build(codec, t, fields)))
    data[pos % len(data)] ^= 1 << bit
    for d in (bytes(data), bytes(data[: pos % len(data)])):
        same_as_v1(d)  # (a flip in a float payload can stay valid)


def test_v1s_quirks_are_kept():
    """Inputs where protocol v1's reading is not the obvious one: the last of repeated keys wins,
    unknown fields are ignored but still parsed within the limits, a wrong-length status list is a
    ``shape`` fault whatever its entries, and a message with several faults is refused for the one v1
    checked first."""
    d = wire(result())
    cases = [
        ({**d, "status": ["bad", "worse"]}, ("refused", "shape")),
        ({**d, "zz": msgpack.ExtType(1, b"x")}, ("refused", "msgpack")),
        ({**d, "zz": "x" * ((1 << 20) + 1)}, ("refused", "msgpack")),
        ({**d, "zz": list(range(codec.MAX_ROLLOUTS + 1))}, ("refused", "msgpack")),
        ({**d, "zz": {str(i): i for i in range(1025)}}, ("refused", "msgpack")),
        ({**d, "zz": {1: 2}}, ("refused", "msgpack")),
        ({**d, "zz": [1, 2]}, ("ok",)),
        ({**d, "run": "a/b", "q": {**d["q"], "dtype": "<f4"}}, ("refused", "dtype")),  # q is checked before run
        ({**d, "q": {**d["q"], "shape": [2, 50]}, "phi": {**d["phi"], "dtype": "<f4"}}, ("refused", "shape")),
        ({**d, "q": {"bytes": "x", "dtype": 1}}, ("refused", "field")),  # keys first, then dtype, then bytes
        ({**wire(job()), "theta": {"dtype": "<f8", "shape": [4096, 4096], "bytes": "x"}}, ("refused", "size")),
        ({**d, "v": 2, "type": "nope", "zz": msgpack.ExtType(1, b"x")}, ("refused", "msgpack")),
            ({**d, "zz": msgpack.ExtType(1, b"")}, ("ok",)),  # (an empty extension is within the limits)
        ({**d, "v": True}, ("refused", "version")),
        ({**d, "v": 2, "type": "nope"}, ("refused", "version")),
    ]
    for m, want in cases:
        got = same_as_v1(pack(m))
        assert got[: len(want)] == want, (m.keys(), got)
    # repeated keys: msgpack maps can carry them; the last value counts
    body = encode(result())
    dup = bytearray(body)
    dup[2] += 1  # one more entry (map16 count) ...
    dup += pack("run")[0:] + pack("a/b")  # ... "run" again, refused
    assert same_as_v1(bytes(dup)) == ("refused", "field")
    first_bad = b"\xde\x00\x11" + pack("run") + pack("a/b") + body[3:]  # a bad "run", then the good one
    assert same_as_v1(first_bad)[0] == "ok"
    # msgpack-python refused maps of more than 1024 entries, repeated keys or not: at the top, in an array
    # map, in a first-wave entry
    def map16(pairs):  # (a map16 keeps repeated keys: packing a dict would not)
        return b"\xde" + len(pairs).to_bytes(2, "big") + b"".join(k + v for k, v in pairs)

    def pairs(d):
        return [(pack(k), v if isinstance(v, bytes) and k in ("q", "assign") else pack(v)) for k, v in d.items()]

    for extra, want in ((1008, ("ok",)), (1009, ("refused", "msgpack"))):  # 16 fields + extra repeats of run
        got = same_as_v1(map16(pairs(wire(result())) + [(pack("run"), pack("r1"))] * extra))
        assert got[: len(want)] == want
    for dtypes, want in ((1022, ("ok",)), (1023, ("refused", "msgpack"))):  # + shape and bytes
        d = wire(result())
        q = d["q"]
        d["q"] = map16([(pack("dtype"), pack("<f8"))] * dtypes + [(pack("shape"), pack(q["shape"])),
                                                               (pack("bytes"), pack(q["bytes"]))])
        got = same_as_v1(map16(pairs(d)))
        assert got[: len(want)] == want
    for workers, want in ((1021, ("ok",)), (1022, ("refused", "msgpack"))):  # + ticket, indices, deadline
        d = wire(job(indices=(0,), assign=(codec.WaveTicket("w0", 1, (0,), 5.0),)))
        w = d["assign"][0]
        d["assign"] = b"\x91" + map16([(pack("worker"), pack("w0"))] * workers
                                      + [(pack(k), pack(w[k])) for k in ("ticket", "indices", "deadline")])
        got = same_as_v1(map16(pairs(d)))
        assert got[: len(want)] == want
    # an unknown field nested 1023 lists deep is parsed and ignored; one level deeper is past the parser's limit
    for depth, want in ((1023, ("ok",)), (1024, ("refused", "msgpack"))):
        got = same_as_v1(body[:2] + bytes([body[2] + 1]) + body[3:] + pack("zz") + b"\x91" * depth + b"\x01")
        assert got[: len(want)] == want


def test_decoded_arrays_are_read_only_views_of_the_message():
    data = encode(result())
    r = decode(data)
    assert not r.q.flags.writeable  # consumers copy what they keep (the scheduler's rows, np.stack)
    np.testing.assert_array_equal(r.q, result().q)
    lo = np.frombuffer(data, np.uint8).__array_interface__["data"][0]
    for a in (r.q, r.phi, r.start, r.end, *r.metrics.values()):
        p = a.__array_interface__["data"][0]
        assert lo <= p and p + a.nbytes <= lo + len(data)  # inside the message's bytes: not copied


def test_built_messages_are_not_validated_only_decoded_ones():
    """The program may build any message (tests send malformed ones on purpose); a decoded one has
    been checked."""
    bad = result(n=2, q=np.full((2, 5), np.inf), indices=(0, 0), end=np.zeros(2))
    assert bad.indices == (0, 0)
    assert same_as_v1(encode(bad)) == ("refused", "field")  # (its repeated indices, checked first)
    assert codec.Assign("r", "e", 0, "w", 1, (0, 0), 5.0, "x").indices == (0, 0)


# --- examples -------------------------------------------------------------------------------------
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
    (lambda d: d.pop("final"), "field"),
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


@pytest.mark.parametrize("kind, field", [("job", f) for f in ("run", "epoch", "task", "algo")]
                         + [("result", f) for f in ("run", "epoch", "worker")])
def test_a_name_with_a_trailing_newline_is_refused(kind, field):
    d = wire(job() if kind == "job" else result())
    d[field] += "\n"  # a name ends at the string's end, not before a final newline
    data = pack(d)
    assert reason(data, codec.Job if kind == "job" else codec.Result) == "field"
    assert same_as_v1(data)[:2] == ("refused", "field")  # the previous decoder refuses it alike


def test_a_metric_name_with_a_trailing_newline_is_refused():
    d = wire(result())
    d["metrics"] = {"via_error\n": d["metrics"]["via_error"]}
    assert reason(pack(d), codec.Result) == "field"


def test_assignments_name_their_job_by_digest():
    j = encode(job())
    assert codec.digest(j) == codec.digest(bytes(j)) and len(codec.digest(j)) == 32
    flipped = bytearray(j)
    flipped[-5] ^= 1
    assert codec.digest(bytes(flipped)) != codec.digest(j)
    d = wire(codec.Assign("r1", "e1", 0, "w0", 1, (-1, 0), 5.0, codec.digest(j)))
    for bad in ("XYZ", "0" * 31, "G" * 32, 5, "0" * 32 + "\n"):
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
    assert reason("not bytes") == "invalid"
    assert decode(bytearray(encode(job()))).update == 3 and decode(memoryview(encode(job()))).update == 3


def test_rejects_counts_by_reason():
    r = codec.Rejects()
    for _ in range(3):
        r.add("stale", "x")
    r.add("late", "y")
    assert r.snapshot() == {"stale": 3, "late": 1} and r.total() == 4


def test_worker_tokens_round_trip_and_validate():
    caps = keys.Capabilities("w-1", "robot", 1, ("viapoint-2", "viapoint-kin-2"))
    k = keys.worker_token(caps)
    assert keys.parse_worker_token(k) == caps
    assert keys.parse_worker_token(k + "/future=1") == caps  # newer workers may add fields
    for bad in ("pi2/v1/worker/w/kind=tank/concurrency=1/tasks=a", "pi2/v1/worker/w/kind=sim/concurrency=0/tasks=a",
                "pi2/v1/worker/w/kind=sim/concurrency=1", "pi2/v1/worker/w/kind=sim/concurrency=1/tasks=",
                "pi2/v1/other/w", "pi2/v1/worker/w/junk"):
        with pytest.raises(keys.InvalidName):
            keys.parse_worker_token(bad)
    assert keys.run_of(keys.result("run-1", "w0")) == "run-1"
    with pytest.raises(keys.InvalidName):
        keys.job("a/b")


def test_messages_are_frozen_and_copied_by_field():
    j = job()
    with pytest.raises(AttributeError):
        j.run = "other"
    changed = codec.Job(**{**j.__dict__, "update": 4})
    assert changed.update == 4 and changed.theta is j.theta and list(j.__dict__) == list(codec.Job.__struct_fields__)


# --- arrays and first waves against v1 ------------------------------------------------------------
_special = st.sampled_from([0.0, -1.5, 3e300, float("nan"), float("inf"), -float("inf"), 1e150, -1e150,
                            float(np.nextafter(1e150, np.inf)), -1e151, 0.5, 1.0, -1.0, 2.0])


@settings(max_examples=400, **SETTINGS)
@given(dims=st.lists(st.integers(0, 4), min_size=0, max_size=4), extra_bytes=st.sampled_from([0, 0, 0, -8, 8, 3]),
       dtype=st.sampled_from(["<f8", "<f8", "<f4", ">f8", 8]), vals=st.lists(_special, max_size=64),
       key_drop=st.sampled_from([None, None, "dtype", "shape", "bytes"]), extra_key=st.booleans(),
       where=st.sampled_from([("result", "q"), ("result", "phi"), ("result", "start"), ("result", "metrics"),
                              ("job", "theta"), ("job", "sigma"), ("job", "cov_factor"), ("job", "explicit"),
                              ("params", "params")]))
def test_array_maps_get_v1s_outcome(dims, extra_bytes, dtype, vals, key_drop, extra_key, where):
    n = int(np.prod(dims)) if dims else 1
    data = np.resize(np.array(vals or [1.0]), n).astype("<f8").tobytes()
    data = data[: len(data) + extra_bytes] if extra_bytes < 0 else data + b"\0" * extra_bytes
    v = {"dtype": dtype, "shape": list(dims), "bytes": data}
    if key_drop:
        del v[key_drop]
    if extra_key:
        v["x"] = 1
    t, field = where
    base = {"result": result(n=1, N=4), "job": job(indices=(-1, 0)),
            "params": codec.Params("r1", "e1", 0, (0,), np.zeros((1, 2, 2, 2)))}[t]
    d = wire(base)
    if field == "metrics":
        d["metrics"]["m"] = v
    else:
        d[field] = v
    same_as_v1(pack(d))


@settings(max_examples=300, **SETTINGS)
@given(st.lists(st.one_of(
    st.fixed_dictionaries({"worker": st.sampled_from(["w0", "w1", "w/2", ""]), "ticket": st.integers(-1, 3),
                           "indices": st.lists(st.one_of(st.integers(-2, 4), st.just(True), st.just([1])), max_size=4),
                           "deadline": st.one_of(st.floats(allow_nan=True), st.integers(-1, 5), st.just("5"))}),
    st.integers(-10, 10), st.just({"worker": "w0"})), max_size=4))
def test_first_waves_get_v1s_outcome(entries):
    d = wire(job())
    d["assign"] = entries
    got = same_as_v1(pack(d))
    assert got[0] == "ok" or got == ("refused", "field")  # refused with a field reason, never an "invalid" crash


def test_jobs_carry_their_first_wave_of_assignments():
    waves = (codec.WaveTicket("w0", 1, (-1, 0), 5.0), codec.WaveTicket("w1", 2, (1, 2), 5.0))
    j = decode(encode(job(assign=waves)))
    assert j.assign == waves and all(type(w) is codec.WaveTicket for w in j.assign)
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
    # one huge entry in an otherwise normal result is enough (numpy's check of a larger array, Python's of a small one)
    q = np.random.default_rng(1).random((3, 50))
    q[2, 7] = -2e150
    assert reason(_with_q(q), codec.Result) == "finite"
    q1 = np.ones((1, 3))
    q1[0, 1] = 1e200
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


@settings(max_examples=300, **SETTINGS)
@given(n=st.integers(1, 4), N=st.integers(1, 12), vals=st.lists(_special, min_size=1, max_size=48),
       phis=st.lists(_special, min_size=1, max_size=4))
def test_result_costs_around_the_bound_get_v1s_outcome(n, N, vals, phis):
    """A whole result with costs around the bound: accepted with the same bytes or refused for the same
    reason as by v1, and refused as ``finite`` exactly when an entry is beyond the bound."""
    q = np.resize(np.array(vals), n * N).reshape(n, N)
    phi = np.resize(np.array(phis), n)
    got = same_as_v1(encode(result(n=n, N=N, q=q, phi=phi)), "result")
    with np.errstate(over="ignore", invalid="ignore"):
        ok = bool((np.abs(q) <= codec.MAX_COST).all() and (np.abs(phi) <= codec.MAX_COST).all()
                  and np.isfinite(q.sum(axis=1) + phi).all())
    assert (got == ("refused", "finite")) != ok, (got, q, phi)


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
