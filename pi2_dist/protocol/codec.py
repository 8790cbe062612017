"""The one wire codec of the protocol: msgpack maps with a version and a type, validated on receipt.

Every message is a msgpack map ``{"v": 1, "type": <str>, ...fields}``. numpy arrays travel as the
map ``{"dtype": "<f8", "shape": [...], "bytes": <bin>}`` (little-endian float64, C order). No pickle,
no msgpack extension types. :func:`decode` checks the size cap, the version, the type and every
field (types, ranges, shapes, consistency between fields, finiteness) and raises
:class:`CodecError` with a short ``reason`` code (for counting) and a readable detail; :class:`Rejects`
counts and logs those reasons (escaped with :func:`~pi2_dist.protocol.keys.printable`: a reason's detail
may quote a peer). Schemas are written up in ``docs/protocol.md``.

The schema is stated once, on msgspec Structs. Each message class (:class:`Job`, :class:`Result`, ...)
is a frozen Struct with the fields programs build and read; its wire form is a subclass (``_JobWire``
...) tagged by ``type``, with the version field ``v``, the wire types of the arrays and optional
fields, and ``msgspec.Meta`` constraints for ranges, lengths and names. A message is decoded in one
msgspec pass into its wire form; the wire form's ``__post_init__`` runs the checks a type cannot
state (array contents and shapes against other fields, repeated indices, start before end ...) and
turns each array map into a read-only numpy view of the message's own bytes (no copy). A result
under :data:`_SMALL_BYTES` is read with its arrays typed too and checked in one function, which
halves its decoding. A message the program builds is never validated: only what arrives is.

Refusal reasons are those of protocol v1's reference decoder, and so is the order in which faults are
found: the whole message parses as msgpack within fixed limits (``msgpack``: also extension types,
strings over 1 MiB, lists over :data:`MAX_ROLLOUTS` entries, maps over 1024 entries, keys that are
neither str nor bin, invalid UTF-8 — anywhere in the message, unknown fields included), it is a map
(``invalid``), its version is the integer 1 (``version``), its type is known and expected (``type``),
then the fields are checked in the order of :data:`_ORDER` (``field``, ``shape``, ``dtype``, ``size``,
``finite``). A message the one pass does not accept — a fault; an unknown field (the wire forms forbid
them, so that the limits are still checked in fields v1 ignored); a repeated key whose first value is
wrong; more than 1024 entries — is read again as v1 read it (msgpack-python with those limits, the
last of repeated keys winning, unknown fields dropped) and its fields are put through the same types
and checks one at a time in that order, so the fault named is the one v1 named first.

Costs are bounded: every entry of a result's ``q`` and ``phi`` has ``|x| <=`` :data:`MAX_COST`
(``1e150``) and each rollout's total ``sum(q row) + phi`` (float64, as the learner sums it) is finite,
else the result is refused with reason ``finite``. Finite values near ``1.8e308`` would overflow in
the learner's sums (``q`` rows of ``1e307``) and differences between rollouts; with the bound, sums and
differences of up to :data:`MAX_STEPS` + 1 such values stay below ``1e157``.

Shapes: ``D`` DOFs, ``B`` kernels, ``N`` time steps, ``n`` rollouts of the message.
"""

from __future__ import annotations

import hashlib
import logging
import math
import operator
import struct
import sys
import threading
from collections import Counter
from operator import itemgetter
from typing import Annotated, Any, ClassVar, Literal, Union

import msgpack
import msgspec
import numpy as np
from msgspec import Meta, Raw, Struct
from msgspec.structs import astuple, force_setattr

from pi2_dist.core.noise import EVAL_INDEX, NOISE_MODES
from pi2_dist.core.task import STATUSES

from .keys import NAME_RE, printable

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 << 20  # 64 MiB
MAX_ELEMENTS = 8 << 20  # elements of one array (64 MiB of float64)
MAX_ROLLOUTS = 100_000  # indices in one message
MAX_INDEX = (1 << 31) - 1
MAX_UPDATE = (1 << 31) - 1
MAX_SEED = (1 << 63) - 1
MAX_TICKET = (1 << 63) - 1
MAX_DIM = 4096  # D, B
MAX_STEPS = 1_000_000  # N
MAX_METRICS = 64
MAX_TEXT = 1000  # characters of a reason
MAX_DEADLINE = 1e7  # seconds of a ticket's deadline (≈ 116 days)
MAX_COST = 1e150  # |q|, |phi| of a result: (MAX_STEPS + 1) * 2 * MAX_COST is far from float64's 1.8e308
FLOAT = "<f8"

log = logging.getLogger("pi2.codec")


class CodecError(ValueError):
    """A message refused at the boundary; ``reason`` is a short code, ``detail`` says what was wrong."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --- field types ----------------------------------------------------------------------------------
Name = Annotated[str, Meta(pattern=NAME_RE.pattern)]  # 1-64 chars of [A-Za-z0-9_.-]
Digest = Annotated[str, Meta(pattern=r"^[0-9a-f]{32}\Z")]  # 32 lowercase hex characters
OptionalDigest = Annotated[str, Meta(pattern=r"^(?:[0-9a-f]{32})?\Z")]  # a digest, or "" (not said)
Text = Annotated[str, Meta(max_length=MAX_TEXT)]
Update = Annotated[int, Meta(ge=0, le=MAX_UPDATE)]
Ticket = Annotated[int, Meta(ge=0, le=MAX_TICKET)]
Seed = Annotated[int, Meta(ge=0, le=MAX_SEED)]
Deadline = Annotated[float, Meta(ge=0.0, le=MAX_DEADLINE)]  # (NaN fails both bounds, ±inf one)
Indices = Annotated[tuple[Annotated[int, Meta(ge=EVAL_INDEX, le=MAX_INDEX)], ...],
                    Meta(min_length=1, max_length=MAX_ROLLOUTS)]  # unique: checked after decoding
Status = Literal[STATUSES]
NoiseMode = Literal[NOISE_MODES]


class _Message(Struct, frozen=True):
    """Base of the messages: frozen Structs, positional construction in field order."""

    @property
    def __dict__(self) -> dict[str, Any]:
        """The fields by name (``Job(**{**job.__dict__, "theta": t})`` builds a changed copy, as
        :func:`msgspec.structs.replace` does)."""
        return dict(zip(self.__struct_fields__, astuple(self)))


# --- messages -------------------------------------------------------------------------------------
class Job(_Message):
    """One update's work, broadcast once per update (and served by the learner's job queryable).

    theta ``(D,B)``, sigma ``(D,)``, cov_factor ``(D,B,B)`` or None, explicit ``(m,D,B)`` or None
    (parameters of rollout index ``i`` are ``explicit[i]``; ``m > max(indices)``).
    """

    TYPE: ClassVar[str] = "job"
    run: Name
    epoch: Name
    update: Update
    task: Name
    algo: Name
    seed: Seed
    theta: np.ndarray
    sigma: np.ndarray
    noise_mode: NoiseMode
    indices: Indices
    final: bool = False
    cov_factor: np.ndarray | None = None
    explicit: np.ndarray | None = None
    assign: tuple[WaveTicket, ...] = ()  # the first wave of assignments (later ones travel as ``assign`` messages)


def wave_assignments(job: Job, digest: str, workers) -> list[Assign]:
    """The first-wave entries of ``job`` (whose bytes have ``digest``) for the ``workers`` (a
    container of ids), as the ``assign`` messages they stand for."""
    return [Assign(job.run, job.epoch, job.update, w.worker, w.ticket, w.indices, w.deadline, digest)
            for w in job.assign if w.worker in workers]


class WaveTicket(Struct, frozen=True):
    """One assignment carried inside a job (the update's first wave): as an ``assign`` message, its
    ``run, epoch, update`` and ``job`` digest being those of the job that carries it."""

    worker: Name
    ticket: Ticket
    indices: Indices
    deadline: Deadline


class Assign(_Message):
    """Rollout indices of an update given to one worker under a ticket; ``deadline`` in seconds."""

    TYPE: ClassVar[str] = "assign"
    run: Name
    epoch: Name
    update: Update
    worker: Name
    ticket: Ticket
    indices: Indices
    deadline: Deadline
    job: Digest  # digest (:func:`digest`) of the job message these rollouts belong to


class Result(_Message):
    """What a worker observed for the rollouts of one ticket, rows in ``indices`` order.

    q ``(n,N)`` and phi ``(n,)`` finite with ``|x| <= MAX_COST`` and finite row totals ``q.sum(1) + phi``
    (rows of failed rollouts are zeros), metrics name → ``(n,)``
    (finite or NaN), start/end ``(n,)`` wall-clock Unix seconds of each rollout's execution.
    """

    TYPE: ClassVar[str] = "result"
    run: Name
    epoch: Name
    update: Update
    worker: Name
    ticket: Ticket
    indices: Indices
    q: np.ndarray
    phi: np.ndarray
    status: Annotated[tuple[Status, ...], Meta(max_length=MAX_ROLLOUTS)]
    reason: Annotated[tuple[Text, ...], Meta(max_length=MAX_ROLLOUTS)]
    metrics: dict[str, np.ndarray]
    start: np.ndarray
    end: np.ndarray
    job: OptionalDigest = ""  # digest of the job copy the rollouts ran against (optional; empty: not said)


class Decline(_Message):
    """A worker refusing a ticket (task not supported, job unavailable, ...)."""

    TYPE: ClassVar[str] = "decline"
    run: Name
    epoch: Name
    update: Update
    worker: Name
    ticket: Ticket
    reason: Text
    job: OptionalDigest = ""  # digest of the job copy the ticket was read from (optional; empty: not said)


class ParamsRequest(_Message):
    """Query payload on the ``params`` key: the explicit θ+ε of some rollouts (foreign workers)."""

    TYPE: ClassVar[str] = "params_request"
    run: Name
    epoch: Name
    update: Update
    worker: Name
    indices: Indices


class Params(_Message):
    """Reply to :class:`ParamsRequest`: params ``(n,N,D,B)``, θ + ε per rollout and step."""

    TYPE: ClassVar[str] = "params"
    run: Name
    epoch: Name
    update: Update
    indices: Indices
    params: np.ndarray


MESSAGES = {m.TYPE: m for m in (Job, Assign, Result, Decline, ParamsRequest, Params)}
Message = Job | Assign | Result | Decline | ParamsRequest | Params


# --- encoding -------------------------------------------------------------------------------------
def _enc_hook(v: Any) -> Any:
    """What msgpack cannot carry as is: arrays as array maps, numpy scalars as Python numbers."""
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v, dtype=FLOAT)
        return {"dtype": FLOAT, "shape": list(a.shape), "bytes": a.tobytes()}
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, str):  # numpy's str_
        return str(v)
    raise TypeError(f"{type(v).__name__} has no wire form")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def _wave_map(w: WaveTicket) -> dict[str, Any]:
    return {"worker": w.worker, "ticket": int(w.ticket), "indices": [int(i) for i in w.indices],
            "deadline": float(w.deadline)}


# Each message but the job as a Struct of its wire map's entries in order (version, type, fields): a
# Struct encodes to the same map as the dict of those entries, without building the dict.
_OUT = {m: msgspec.defstruct(f"_{m.__name__}Out", [("v", int), ("type", str),
                                                   *((f, Any) for f in m.__struct_fields__)])
        for m in (Assign, Result, Decline, ParamsRequest, Params)}


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message (version and type first, then the fields in order)."""
    out = _OUT.get(type(msg))
    if out is not None:
        return _ENCODER.encode(out(PROTOCOL_VERSION, msg.TYPE, *astuple(msg)))
    body: dict[str, Any] = {"v": PROTOCOL_VERSION, "type": msg.TYPE}
    body.update(zip(msg.__struct_fields__, astuple(msg)))
    if msg.TYPE == "job":
        body["assign"] = [_wave_map(w) for w in msg.assign]
    return _ENCODER.encode(body)


def digest(data: bytes) -> str:
    """The id of a message's bytes: BLAKE2b-128, 32 lowercase hex characters. Assignments name their
    job by it, so a worker never runs rollouts against a corrupted or substituted copy of the job."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


# --- the wire forms -------------------------------------------------------------------------------
# A map inside a message as it arrives: its values unread (zero-copy slices of the message), its keys
# known and at most as many as it has fields — so repeated keys, which a Struct would read as the last
# of them, cannot carry it past the 1024 entries msgpack-python refused.
_Array = Annotated[dict[Literal["dtype", "shape", "bytes"], Raw], Meta(max_length=3)]  # read by _array
_WaveMap = Annotated[dict[Literal["worker", "ticket", "indices", "deadline"], Raw], Meta(max_length=4)]  # by _waves


_WIRE = dict(frozen=True, tag_field="type", forbid_unknown_fields=True, kw_only=True)


def _check_decoded(self) -> None:
    """``__post_init__`` of the wire forms: the checks of :data:`_STEPS` in order, each array map
    replaced by its numpy view."""
    seen: dict[str, Any] = {}
    for name, pre, post, each in _CHECKED[self.TYPE]:
        v = getattr(self, name)
        if pre is not None:
            pre(v, seen)
        if each is not None:
            v = {k: each(k, x, seen) for k, x in v.items()}
            force_setattr(self, name, v)
        if post is not None:
            v = post(v, seen)
            force_setattr(self, name, v)
        seen[name] = v


class _JobWire(Job, tag="job", **_WIRE):
    theta: _Array
    sigma: _Array
    final: bool  # required on the wire
    cov_factor: _Array | None = None
    explicit: _Array | None = None
    assign: Annotated[tuple[_WaveMap, ...], Meta(max_length=MAX_ROLLOUTS)] | None = None
    v: Literal[1]
    __post_init__ = _check_decoded


class _AssignWire(Assign, tag="assign", **_WIRE):
    v: Literal[1]
    __post_init__ = _check_decoded


class _ResultWire(Result, tag="result", **_WIRE):
    q: _Array
    phi: _Array
    metrics: Annotated[dict[Name, _Array], Meta(max_length=MAX_METRICS)]
    start: _Array
    end: _Array
    job: OptionalDigest | None = None  # absent, nil or "": not said
    v: Literal[1]
    __post_init__ = _check_decoded


# A result of under _SMALL_BYTES bytes — one or a few rollouts, the commonest message — is read in one
# pass with its arrays typed too: below that size no map can hold more than 1024 entries (each entry
# takes at least 2 bytes), no list more than MAX_ROLLOUTS and no string 1 MiB: msgpack-python's
# limits, to which the general reading holds the array maps by keeping their values unread, cannot
# be reached, so the arrays' entries may be read as typed Struct fields. Its checks are
# spelled out in one function (_check_small_result); like every check of the one pass, a refusal
# there only sends the message to the v1 reading, which names the reason.
_SMALL_BYTES = 2048


class _ArrayWire(Struct, frozen=True, forbid_unknown_fields=True):
    """An array map of a small message: a float64 dtype, non-negative dimensions and a bin."""

    dtype: Literal["<f8"]
    shape: tuple[Annotated[int, Meta(ge=0)], ...]
    bytes: memoryview


class _DeclineWire(Decline, tag="decline", **_WIRE):
    job: OptionalDigest | None = None
    v: Literal[1]
    __post_init__ = _check_decoded


class _ParamsRequestWire(ParamsRequest, tag="params_request", **_WIRE):
    v: Literal[1]
    __post_init__ = _check_decoded


class _ParamsWire(Params, tag="params", **_WIRE):
    params: _Array
    v: Literal[1]
    __post_init__ = _check_decoded


_WIRES = {Job: _JobWire, Assign: _AssignWire, Result: _ResultWire, Decline: _DeclineWire,
          ParamsRequest: _ParamsRequestWire, Params: _ParamsWire}
_PUBLIC = {w: (m, itemgetter(*(w.__struct_fields__.index(f) for f in m.__struct_fields__)))
           for m, w in _WIRES.items()}  # wire form -> (message class, its fields out of the wire form's)


# --- checks a type cannot state -------------------------------------------------------------------
def _fail(reason: str, where: str, what: str):
    raise CodecError(reason, f"{where} {what}")


_BIN = msgspec.msgpack.Decoder(memoryview)  # a bin, as a view of the buffer it lies in
_ANY = msgspec.msgpack.Decoder()
_F64 = np.dtype(FLOAT)
_SMALL = 256  # arrays up to this many entries are checked without numpy (see _finite)
_HUGE = sys.float_info.max


def _array(a: dict, where: str, shape: tuple, nan_ok: bool = False, bound: float | None = None) -> np.ndarray:
    """The float64 array of an array map, a read-only view of the message; ``shape`` entries are ints
    (must match) or (lo, hi) ranges; ``bound``: every entry has ``|x| <= bound``. Checked in protocol
    v1's order: key set, dtype, shape, size, byte count, contents."""
    if len(a) != 3:
        _fail("field", where, "must be an array map {dtype, shape, bytes}")
    dtype = _ANY.decode(a["dtype"])
    if dtype != FLOAT:
        _fail("dtype", where, f"dtype must be {FLOAT!r}, got {dtype!r:.20}")
    shp = _ANY.decode(a["shape"])
    if type(shp) is not list or len(shp) != len(shape):
        _fail("shape", where, f"must have {len(shape)} non-negative integer dimensions, got {shp!r:.60}")
    n = 1
    for s, want in zip(shp, shape):
        if type(s) is not int or s < 0:
            _fail("shape", where, f"must have {len(shape)} non-negative integer dimensions, got {shp!r:.60}")
        if type(want) is tuple:
            if not want[0] <= s <= want[1]:
                _fail("shape", where, f"dimension {s} outside [{want[0]}, {want[1]}] (shape {shp})")
        elif s != want:
            _fail("shape", where, f"has shape {tuple(shp)}, expected {tuple(w if isinstance(w, int) else '?' for w in shape)}")
        n *= s
    if n > MAX_ELEMENTS:
        _fail("size", where, f"has {n} elements, more than {MAX_ELEMENTS}")
    try:
        b = _BIN.decode(a["bytes"])
    except msgspec.DecodeError:
        b = None
    if b is None or len(b) != 8 * n:
        _fail("shape", where, f"carries {len(b) if b is not None else '?'} bytes for shape {tuple(shp)} (need {8 * n})")
    if not _finite(b, n, nan_ok, bound):
        if nan_ok:
            _fail("finite", where, "has infinite values")
        if bound is not None and bool(np.isfinite(np.frombuffer(b, _F64)).all()):
            _fail("finite", where, f"has values beyond +-{bound:g}")
        _fail("finite", where, "has non-finite values")
    return np.ndarray(shp, _F64, b)  # (positional: numpy parses keywords slowly)


def _finite(b: memoryview, n: int, nan_ok: bool, bound: float | None) -> bool:
    """Every entry of the float64 bytes ``b`` finite (``nan_ok``: or NaN) and, with a ``bound``,
    ``|x| <= bound``. Up to :data:`_SMALL` entries are checked with Python's builtins: fewer calls than
    numpy's, and much cheaper when the caches are cold, as they are when a message arrives."""
    if n > _SMALL:
        x = np.frombuffer(b, _F64)
        if nan_ok:
            return not np.isinf(x).any()
        if bound is None:
            return bool(np.isfinite(x).all())
        m = float(np.abs(x).max())  # (NaN propagates)
        return math.isfinite(m) and m <= bound
    vals = struct.unpack_from(f"<{n}d", b)
    if nan_ok:
        return not any(map(math.isinf, vals))
    if not all(map(math.isfinite, vals)):
        return False
    return bound is None or not vals or (-bound <= min(vals) and max(vals) <= bound)  # (no NaN left to skip)


def _unique(where: str):
    def check(v: tuple, seen) -> tuple:
        if len(set(v)) != len(v):
            _fail("field", where, "has repeated indices")
        return v
    return check


def _rows(where: str):
    """A list of one entry per rollout (refused as ``shape`` before its entries are looked at)."""
    def check(v, seen) -> None:
        n = len(seen["indices"])
        if not isinstance(v, (list, tuple)) or len(v) != n:
            _fail("shape", where, f"must be a list of {n} strings")
    return check


def _not_said(v, seen) -> str:
    return "" if v is None else v


# job
def _sigma(a, seen):
    sigma = _array(a, "job.sigma", (seen["theta"].shape[0],))
    if np.any(sigma < 0):
        _fail("field", "job.sigma", "must be non-negative")
    return sigma


def _cov_factor(a, seen):
    D, B = seen["theta"].shape
    return None if a is None else _array(a, "job.cov_factor", (D, B, B))


def _explicit(a, seen):
    D, B = seen["theta"].shape
    m = max(seen["indices"]) + 1
    return None if a is None else _array(a, "job.explicit", ((max(m, 0), MAX_ROLLOUTS), D, B))


_WAVE_FIELDS = tuple((f.name, msgspec.msgpack.Decoder(f.type)) for f in msgspec.structs.fields(WaveTicket))


def _waves(v, seen) -> tuple[WaveTicket, ...]:
    """The job's first wave (optional, default none): each entry a map {worker, ticket, indices,
    deadline} of :class:`WaveTicket`'s types; tickets unique, indices a subset of the job's and no rollout
    in two entries."""
    if v is None:
        return ()
    known, got, tickets, out = set(seen["indices"]), set(), set(), []
    for k, e in enumerate(v):
        where = f"job.assign[{k}]"
        if len(e) != 4:
            _fail("field", "job.assign", f"entry {k} must be a map {{worker, ticket, indices, deadline}}")
        try:
            w = WaveTicket(*(dec.decode(e[name]) for name, dec in _WAVE_FIELDS))
        except msgspec.DecodeError as err:
            raise CodecError("field", f"{where}: {err}") from None
        ids = set(w.indices)
        if len(ids) != len(w.indices):
            _fail("field", f"{where}.indices", "has repeated indices")
        if w.ticket in tickets:
            _fail("field", "job.assign", f"repeats ticket {w.ticket}")
        if not ids <= known or not ids.isdisjoint(got):
            _fail("field", "job.assign", f"entry {k}: indices must be rollouts of the job, each in one entry")
        tickets.add(w.ticket)
        got |= ids
        out.append(w)
    return tuple(out)


# result
def _q(a, seen):
    return _array(a, "result.q", (len(seen["indices"]), (1, MAX_STEPS)), False, MAX_COST)


def _phi(a, seen):
    phi = _array(a, "result.phi", (len(seen["indices"]),), False, MAX_COST)
    q = seen["q"]
    if (q.shape[1] + 1) * MAX_COST >= _HUGE:  # the bound alone does not keep the totals finite
        with np.errstate(over="ignore", invalid="ignore"):
            total = q.sum(axis=1) + phi  # each rollout's cost as the learner adds it up
        if not bool(np.isfinite(total).all()):
            _fail("finite", "result.q", "has a rollout whose total cost (sum of its row plus phi) is not finite")
    return phi


def _metrics(v, seen) -> None:
    if not isinstance(v, dict) or len(v) > MAX_METRICS:
        _fail("field", "result.metrics", f"must be a map of at most {MAX_METRICS} arrays")


def _metric(k, a, seen):
    return _array(a, f"result.metrics.{k}", (len(seen["indices"]),), True)


def _start(a, seen):
    return _array(a, "result.start", (len(seen["indices"]),))


def _end(a, seen):
    end = _array(a, "result.end", (len(seen["indices"]),))
    if any(map(operator.lt, end.tolist(), seen["start"].tolist())):
        _fail("field", "result.end", "is before start")
    return end


def _params(a, seen):
    return _array(a, "params.params", (len(seen["indices"]), (1, MAX_STEPS), (1, MAX_DIM), (1, MAX_DIM)))


# Each message's fields in the order protocol v1 checks them (so a message with several faults is
# refused for the first of them), and per field: ``pre`` (looks at the field as it arrived, before its
# type is checked: a wrong-length list is a ``shape`` fault whatever its entries), ``each`` (a map field:
# the check of each value, after its key), ``post`` (the value as decoded → the message's value).
_ORDER = {
    "job": ("theta", "sigma", "indices", "cov_factor", "explicit", "run", "epoch", "update", "task", "algo", "seed",
            "noise_mode", "final", "assign"),
    "assign": ("run", "epoch", "update", "worker", "ticket", "indices", "deadline", "job"),
    "result": ("indices", "q", "phi", "metrics", "start", "end", "run", "epoch", "update", "worker", "ticket",
               "status", "reason", "job"),
    "decline": ("run", "epoch", "update", "worker", "ticket", "reason", "job"),
    "params_request": ("run", "epoch", "update", "worker", "indices"),
    "params": ("indices", "params", "run", "epoch", "update"),
}
_STEPS: dict[str, dict[str, tuple]] = {  # field -> (pre, post, each)
    "job": {"theta": (None, lambda a, seen: _array(a, "job.theta", ((1, MAX_DIM), (1, MAX_DIM))), None),
            "sigma": (None, _sigma, None), "indices": (None, _unique("job.indices"), None),
            "cov_factor": (None, _cov_factor, None), "explicit": (None, _explicit, None),
            "assign": (None, _waves, None)},
    "assign": {"indices": (None, _unique("assign.indices"), None)},
    "result": {"indices": (None, _unique("result.indices"), None), "q": (None, _q, None), "phi": (None, _phi, None),
               "metrics": (_metrics, None, _metric), "start": (None, _start, None), "end": (None, _end, None),
               "status": (_rows("result.status"), None, None), "reason": (_rows("result.reason"), None, None),
               "job": (None, _not_said, None)},
    "decline": {"job": (None, _not_said, None)},
    "params_request": {"indices": (None, _unique("params_request.indices"), None)},
    "params": {"indices": (None, _unique("params.indices"), None), "params": (None, _params, None)},
}
_CHECKED = {t: tuple((name, *_STEPS[t][name]) for name in order if name in _STEPS[t]) for t, order in _ORDER.items()}


class _Slow(Exception):
    """A small result the fast checks do not accept: it is read again the v1 way, which says why."""


_UNPACK = [struct.Struct(f"<{k}d").unpack for k in range(_SMALL_BYTES // 8 + 1)]
_isfinite, _isinf, _lt = math.isfinite, math.isinf, operator.lt


def _floats(a: _ArrayWire, n: int) -> tuple:
    """The ``n`` float64 values of a small message's array (``n * 8`` bytes, or :class:`_Slow`)."""
    b = a.bytes
    if len(b) != 8 * n:
        raise _Slow
    return _UNPACK[n](b)


def _check_small_result(self) -> None:
    """``__post_init__`` of :class:`_ResultSmallWire`: the result checks of :data:`_STEPS` in one
    function (which refusal comes first does not matter here: any goes to the v1 reading)."""
    idx = self.indices
    n = len(idx)
    q, phi, start, end = self.q, self.phi, self.start, self.end
    one = (n,)
    if (len(set(idx)) != n or len(self.status) != n or len(self.reason) != n or len(q.shape) != 2
            or q.shape[0] != n or not 1 <= q.shape[1] <= MAX_STEPS or phi.shape != one or start.shape != one
            or end.shape != one):
        raise _Slow
    cost = _floats(q, n * q.shape[1]) + _floats(phi, n)
    # Their sum is finite exactly when no entry is NaN or infinite and the entries do not overflow,
    # which a small message's few hundred entries within the bound cannot: with no NaN left, min and
    # max decide the bound, and each rollout's total (_phi's check) is finite with the whole sum.
    if not _isfinite(sum(cost)) or not (-MAX_COST <= min(cost) and max(cost) <= MAX_COST):
        raise _Slow
    s, e = _floats(start, n), _floats(end, n)
    if not all(map(_isfinite, s + e)) or any(map(_lt, e, s)):
        raise _Slow
    metrics = {}
    for k, a in self.metrics.items():
        if a.shape != one or any(map(_isinf, _floats(a, n))):
            raise _Slow
        metrics[k] = np.ndarray(one, _F64, a.bytes)
    force_setattr(self, "q", np.ndarray(q.shape, _F64, q.bytes))
    force_setattr(self, "phi", np.ndarray(one, _F64, phi.bytes))
    force_setattr(self, "metrics", metrics)
    force_setattr(self, "start", np.ndarray(one, _F64, start.bytes))
    force_setattr(self, "end", np.ndarray(one, _F64, end.bytes))
    if self.job is None:
        force_setattr(self, "job", "")


class _ResultSmallWire(Result, tag="result", **_WIRE):
    q: _ArrayWire
    phi: _ArrayWire
    metrics: Annotated[dict[Name, _ArrayWire], Meta(max_length=MAX_METRICS)]
    start: _ArrayWire
    end: _ArrayWire
    job: OptionalDigest | None = None
    v: Literal[1]
    __post_init__ = _check_small_result

# --- decoding -------------------------------------------------------------------------------------
# One pass: the tagged union of every wire form (a union, so that the tag ``type`` is required); for
# messages under _SMALL_BYTES, with the result's arrays typed.
_DECODER = msgspec.msgpack.Decoder(Union[tuple(_WIRES.values())])  # noqa: UP007 (a union built at runtime)
_PUBLIC[_ResultSmallWire] = _PUBLIC[_ResultWire]  # (the same fields in the same order)
_SMALL_DECODER = msgspec.msgpack.Decoder(Union[tuple(_ResultSmallWire if w is _ResultWire else w  # noqa: UP007
                                                      for w in _WIRES.values())])


def _one_pass(data: bytes):
    """The message's wire form, read in one msgspec pass (the small-message reading under
    :data:`_SMALL_BYTES`); raises on anything it does not accept."""
    return (_SMALL_DECODER if len(data) < _SMALL_BYTES else _DECODER).decode(data)


def decode(data: bytes, expect: tuple[type, ...] | type | None = None) -> Message:
    """Parse and validate one message; raises :class:`CodecError` (never anything else)."""
    try:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise CodecError("invalid", f"payload is {type(data).__name__}, not bytes")
        if len(data) > MAX_MESSAGE_BYTES:
            raise CodecError("size", f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
        if type(data) is not bytes:
            data = bytes(data)  # the arrays are views of it: it must not change under them
        if _map_entries(data) <= 1024:  # (more only by repeated keys, which the one pass reads as the last)
            try:
                w = _one_pass(data)
            except Exception:  # (the reason is found below, in protocol v1's order)
                pass
            else:
                cls, fields_of = _PUBLIC[type(w)]
                if expect is None or cls is expect or (type(expect) is tuple and cls in expect):
                    return cls(*fields_of(astuple(w)))
        return _decode_v1(data, expect)
    except CodecError:
        raise
    except Exception as e:  # a validator bug must not escape as a crash of a callback
        raise CodecError("invalid", f"{type(e).__name__}: {e}") from None


def _map_entries(data: bytes) -> int:
    """The entry count in the header of a message that starts as a map16 or map32 (0 otherwise)."""
    if data[:1] == b"\xde":
        return int.from_bytes(data[1:3], "big")
    if data[:1] == b"\xdf":
        return int.from_bytes(data[1:5], "big")
    return 0


_FIELD_DECODERS: dict[tuple[type, str], msgspec.msgpack.Decoder] = {}


def _field(wire: type, name: str, v: Any, where: str) -> Any:
    """One field's value through the wire form's type of that field."""
    dec = _FIELD_DECODERS.get((wire, name))
    if dec is None:
        info = {f.name: f for f in msgspec.structs.fields(wire)}[name]
        dec = _FIELD_DECODERS[wire, name] = msgspec.msgpack.Decoder(info.type)
    return _as(dec, v, where)


def _as(dec: msgspec.msgpack.Decoder, v: Any, where: str) -> Any:
    """``v`` (as msgpack-python read it) through a decoder's type, ``field`` if it does not fit."""
    try:
        return dec.decode(_ENCODER.encode(v))
    except (msgspec.DecodeError, msgspec.EncodeError, TypeError) as e:  # (ValidationError is a DecodeError)
        raise CodecError("field", f"{where}: {e}") from None


_METRIC_NAME = msgspec.msgpack.Decoder(Name)
_ARRAY_MAP = msgspec.msgpack.Decoder(_Array)
_MISSING = object()


def _decode_v1(data: bytes, expect) -> Message:
    """A message the one pass refused, read as protocol v1 reads it, its fields checked one at a time
    in :data:`_ORDER`: the reason is that of the first fault v1 finds (or, as for a map whose repeated
    keys end with valid values, the message)."""
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, max_bin_len=MAX_MESSAGE_BYTES,
                            max_str_len=1 << 20, max_array_len=MAX_ROLLOUTS, max_map_len=1024, max_ext_len=0)
    except Exception as e:
        raise CodecError("msgpack", f"not a msgpack message ({type(e).__name__}: {str(e)[:80]})") from None
    if not isinstance(d, dict):
        raise CodecError("invalid", f"message is a msgpack {type(d).__name__}, not a map")
    v = d.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise CodecError("version", f"protocol version {v!r:.20}, expected {PROTOCOL_VERSION}")
    t = d.get("type")
    cls = MESSAGES.get(t) if isinstance(t, str) else None
    if cls is None:
        raise CodecError("type", f"unknown message type {t!r:.40}")
    if expect is not None:
        exp = expect if isinstance(expect, tuple) else (expect,)
        if cls not in exp:
            raise CodecError("type", f"{t} message where {'/'.join(c.TYPE for c in exp)} was expected")
    wire = _WIRES[cls]
    required = {f.name for f in msgspec.structs.fields(wire) if f.required}
    steps = _STEPS[t]
    seen: dict[str, Any] = {}
    for name in _ORDER[t]:
        where = f"{t}.{name}"
        v = d.get(name, _MISSING)
        if v is _MISSING:
            if name in required:
                raise CodecError("field", f"{where} is missing")
            v = None
        pre, post, each = steps.get(name, (None, None, None))
        if pre is not None:
            pre(v, seen)
        if each is not None:  # a map: each key, then its value
            out = {}
            for k, x in v.items():
                key = _as(_METRIC_NAME, k, f"{where} name {k!r:.40}")
                out[key] = each(key, _as(_ARRAY_MAP, x, f"{where}.{key}"), seen)
            v = out
        else:
            v = _field(wire, name, v, where)
        if post is not None:
            v = post(v, seen)
        seen[name] = v
    return cls(*(seen[name] for name in cls.__struct_fields__))


# --- counting refusals ----------------------------------------------------------------------------
class Rejects:
    """Thread-safe counts of refused messages by reason; logs the first few of each reason, then every
    100th (a hostile peer must not flood the log)."""

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._log = logger or log

    def add(self, reason: str, detail: str, source: str = "") -> None:
        """Count one refusal; ``detail`` and ``source`` may quote a peer (keys, names): logged escaped
        and capped (:func:`~pi2_dist.protocol.keys.printable`)."""
        with self._lock:
            self.counts[reason] += 1
            n = self.counts[reason]
        if n <= 5 or n % 100 == 0:
            self._log.warning("dropped %s message (%s #%d): %s", printable(source, 120) if source else "a",
                              printable(reason, 40), n, printable(detail, 300))

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
