"""The one wire codec of the protocol: msgpack maps with a version and a type, validated on receipt.

Every message is a msgpack map ``{"v": 1, "type": <str>, ...fields}``. numpy arrays travel as the
map ``{"dtype": "<f8", "shape": [...], "bytes": <bin>}`` (little-endian float64, C order). No pickle,
no msgpack extension types. :func:`decode` checks the size cap, the version, the type and every
field (types, ranges, shapes, consistency between fields, finiteness) and raises
:class:`CodecError` with a short ``reason`` code (for counting) and a readable detail; :class:`Rejects`
counts and logs those reasons (escaped with :func:`~pi2_dist.protocol.keys.printable`: a reason's detail
may quote a peer). Schemas are written up in ``docs/protocol.md``.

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
import threading
from collections import Counter
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import msgpack
import numpy as np

from pi2_dist.core.noise import EVAL_INDEX, NOISE_MODES
from pi2_dist.core.task import STATUSES

from pi2_dist.protocol.keys import NAME_RE, printable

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


# --- messages -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One update's work, broadcast once per update (and served by the learner's job queryable).

    theta ``(D,B)``, sigma ``(D,)``, cov_factor ``(D,B,B)`` or None, explicit ``(m,D,B)`` or None
    (parameters of rollout index ``i`` are ``explicit[i]``; ``m > max(indices)``).
    """

    TYPE: ClassVar[str] = "job"
    run: str
    epoch: str
    update: int
    task: str
    algo: str
    seed: int
    theta: np.ndarray
    sigma: np.ndarray
    noise_mode: str
    indices: tuple[int, ...]
    final: bool = False
    cov_factor: np.ndarray | None = None
    explicit: np.ndarray | None = None
    assign: tuple["Wave", ...] = ()  # the first wave of assignments (later ones travel as ``assign`` messages)


def wave_assignments(job: "Job", digest: str, workers) -> list["Assign"]:
    """The first-wave entries of ``job`` (whose bytes have ``digest``) for the ``workers`` (a
    container of ids), as the ``assign`` messages they stand for."""
    return [Assign(job.run, job.epoch, job.update, w.worker, w.ticket, w.indices, w.deadline, digest)
            for w in job.assign if w.worker in workers]


@dataclass(frozen=True)
class Wave:
    """One assignment carried inside a job (the update's first wave): as an ``assign`` message, its
    ``run, epoch, update`` and ``job`` digest being those of the job that carries it."""

    worker: str
    ticket: int
    indices: tuple[int, ...]
    deadline: float


@dataclass(frozen=True)
class Assign:
    """Rollout indices of an update given to one worker under a ticket; ``deadline`` in seconds."""

    TYPE: ClassVar[str] = "assign"
    run: str
    epoch: str
    update: int
    worker: str
    ticket: int
    indices: tuple[int, ...]
    deadline: float
    job: str  # digest (:func:`digest`) of the job message these rollouts belong to


@dataclass(frozen=True)
class Result:
    """What a worker observed for the rollouts of one ticket, rows in ``indices`` order.

    q ``(n,N)`` and phi ``(n,)`` finite with ``|x| <= MAX_COST`` and finite row totals ``q.sum(1) + phi``
    (rows of failed rollouts are zeros), metrics name → ``(n,)``
    (finite or NaN), start/end ``(n,)`` wall-clock Unix seconds of each rollout's execution.
    """

    TYPE: ClassVar[str] = "result"
    run: str
    epoch: str
    update: int
    worker: str
    ticket: int
    indices: tuple[int, ...]
    q: np.ndarray
    phi: np.ndarray
    status: tuple[str, ...]
    reason: tuple[str, ...]
    metrics: dict[str, np.ndarray]
    start: np.ndarray
    end: np.ndarray
    job: str = ""  # digest of the job copy the rollouts ran against (optional; empty: not said)


@dataclass(frozen=True)
class Decline:
    """A worker refusing a ticket (task not supported, job unavailable, ...)."""

    TYPE: ClassVar[str] = "decline"
    run: str
    epoch: str
    update: int
    worker: str
    ticket: int
    reason: str
    job: str = ""  # digest of the job copy the ticket was read from (optional; empty: not said)


@dataclass(frozen=True)
class ParamsRequest:
    """Query payload on the ``params`` key: the explicit θ+ε of some rollouts (foreign workers)."""

    TYPE: ClassVar[str] = "params_request"
    run: str
    epoch: str
    update: int
    worker: str
    indices: tuple[int, ...]


@dataclass(frozen=True)
class Params:
    """Reply to :class:`ParamsRequest`: params ``(n,N,D,B)``, θ + ε per rollout and step."""

    TYPE: ClassVar[str] = "params"
    run: str
    epoch: str
    update: int
    indices: tuple[int, ...]
    params: np.ndarray


MESSAGES = {m.TYPE: m for m in (Job, Assign, Result, Decline, ParamsRequest, Params)}
Message = Job | Assign | Result | Decline | ParamsRequest | Params


# --- encoding -------------------------------------------------------------------------------------
def _wire(v: Any) -> Any:
    if isinstance(v, Wave):
        return {"worker": v.worker, "ticket": int(v.ticket), "indices": [int(i) for i in v.indices],
                "deadline": float(v.deadline)}
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v, dtype=FLOAT)
        return {"dtype": FLOAT, "shape": list(a.shape), "bytes": a.tobytes()}
    if isinstance(v, tuple):
        return [_wire(x) for x in v]
    if isinstance(v, dict):
        return {k: _wire(x) for k, x in v.items()}
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message (version and type first)."""
    body: dict[str, Any] = {"v": PROTOCOL_VERSION, "type": msg.TYPE}
    for f in fields(msg):
        body[f.name] = _wire(getattr(msg, f.name))
    return msgpack.packb(body, use_bin_type=True)


def digest(data: bytes) -> str:
    """The id of a message's bytes: BLAKE2b-128, 32 lowercase hex characters. Assignments name their
    job by it, so a worker never runs rollouts against a corrupted or substituted copy of the job."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


# --- decoding -------------------------------------------------------------------------------------
def decode(data: bytes, expect: tuple[type, ...] | type | None = None) -> Message:
    """Parse and validate one message; raises :class:`CodecError` (never anything else)."""
    try:
        return _decode(data, expect)
    except CodecError:
        raise
    except Exception as e:  # a validator bug must not escape as a crash of a callback
        raise CodecError("invalid", f"{type(e).__name__}: {e}") from None


def _decode(data: bytes, expect) -> Message:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("invalid", f"payload is {type(data).__name__}, not bytes")
    if len(data) > MAX_MESSAGE_BYTES:
        raise CodecError("size", f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        d = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True,
                            max_bin_len=MAX_MESSAGE_BYTES, max_str_len=1 << 20, max_array_len=MAX_ROLLOUTS,
                            max_map_len=1024, max_ext_len=0)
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
    return _PARSERS[cls](_Fields(d, t))


class _Fields:
    """Typed accessors that raise CodecError naming the field."""

    def __init__(self, d: dict, t: str) -> None:
        self.d, self.t = d, t

    def _get(self, name: str):
        if name not in self.d:
            raise CodecError("field", f"{self.t}.{name} is missing")
        return self.d[name]

    def fail(self, reason: str, name: str, what: str):
        raise CodecError(reason, f"{self.t}.{name} {what}")

    def name(self, key: str) -> str:
        v = self._get(key)
        if not isinstance(v, str) or not NAME_RE.match(v):
            self.fail("field", key, f"must be 1-64 chars of [A-Za-z0-9_.-], got {v!r:.70}")
        return v

    def digest(self, key: str) -> str:
        v = self._get(key)
        if not isinstance(v, str) or len(v) != 32 or any(c not in "0123456789abcdef" for c in v):
            self.fail("field", key, f"must be 32 lowercase hex characters, got {v!r:.40}")
        return v

    def text(self, key: str, v=None) -> str:
        v = self._get(key) if v is None else v
        if not isinstance(v, str) or len(v) > MAX_TEXT:
            self.fail("field", key, f"must be a string of at most {MAX_TEXT} characters")
        return v

    def int(self, key: str, lo: int, hi: int) -> int:
        v = self._get(key)
        if type(v) is not int or not lo <= v <= hi:
            self.fail("field", key, f"must be an integer in [{lo}, {hi}], got {v!r:.40}")
        return v

    def bool(self, key: str) -> bool:
        v = self._get(key)
        if type(v) is not bool:
            self.fail("field", key, f"must be a boolean, got {v!r:.40}")
        return v

    def float(self, key: str, lo: float, hi: float) -> float:
        v = self._get(key)
        if type(v) not in (int, float) or not math.isfinite(v) or not lo <= v <= hi:
            self.fail("field", key, f"must be a finite number in [{lo}, {hi}], got {v!r:.40}")
        return float(v)

    def choice(self, key: str, options) -> str:
        v = self._get(key)
        if not isinstance(v, str) or v not in options:
            self.fail("field", key, f"must be one of {', '.join(options)}, got {v!r:.40}")
        return v

    def indices(self, key: str, *, allow_empty: bool = False) -> tuple[int, ...]:
        v = self._get(key)
        if not isinstance(v, list) or (not v and not allow_empty) or len(v) > MAX_ROLLOUTS:
            self.fail("field", key, f"must be a list of 1..{MAX_ROLLOUTS} rollout indices")
        for i in v:
            if type(i) is not int or not EVAL_INDEX <= i <= MAX_INDEX:
                self.fail("field", key, f"entries must be integers in [{EVAL_INDEX}, {MAX_INDEX}], got {i!r:.40}")
        if len(set(v)) != len(v):
            self.fail("field", key, "has repeated indices")
        return tuple(v)

    def strings(self, key: str, n: int, options=None) -> tuple[str, ...]:
        v = self._get(key)
        if not isinstance(v, list) or len(v) != n:
            self.fail("shape", key, f"must be a list of {n} strings")
        for s in v:
            if options is not None:
                if not isinstance(s, str) or s not in options:
                    self.fail("field", key, f"entries must be one of {', '.join(options)}, got {s!r:.40}")
            else:
                self.text(key, s)
        return tuple(v)

    def array(self, key: str, shape: tuple, *, nan_ok: bool = False, v=None, optional: bool = False,
              bound: float | None = None):
        """A float64 array; ``shape`` entries are ints (must match) or (lo, hi) ranges; ``bound``: every
        (non-NaN) entry has ``|x| <= bound``."""
        if v is None:
            if optional and self.d.get(key) is None:
                return None
            v = self._get(key)
        a = _array_fast(v, shape, nan_ok, bound)
        if a is not None:
            return a
        return self._array_checked(key, shape, nan_ok, v, bound)

    def _array_checked(self, key: str, shape: tuple, nan_ok: bool, v, bound: float | None = None):
        """The reference of :func:`_array_fast` (every check spelled out, each with its message):
        used for anything the fast path does not accept, so refusals keep their reasons."""
        if not isinstance(v, dict) or set(v) != {"dtype", "shape", "bytes"}:
            self.fail("field", key, "must be an array map {dtype, shape, bytes}")
        if v["dtype"] != FLOAT:
            self.fail("dtype", key, f"dtype must be {FLOAT!r}, got {v['dtype']!r:.20}")
        shp = v["shape"]
        if not isinstance(shp, list) or len(shp) != len(shape) or any(type(s) is not int or s < 0 for s in shp):
            self.fail("shape", key, f"must have {len(shape)} non-negative integer dimensions, got {shp!r:.60}")
        for s, want in zip(shp, shape):
            if isinstance(want, tuple):
                if not want[0] <= s <= want[1]:
                    self.fail("shape", key, f"dimension {s} outside [{want[0]}, {want[1]}] (shape {shp})")
            elif s != want:
                self.fail("shape", key, f"has shape {tuple(shp)}, expected {tuple(w if isinstance(w, int) else '?' for w in shape)}")
        n = math.prod(shp)
        if n > MAX_ELEMENTS:
            self.fail("size", key, f"has {n} elements, more than {MAX_ELEMENTS}")
        b = v["bytes"]
        if not isinstance(b, bytes) or len(b) != 8 * n:
            self.fail("shape", key, f"carries {len(b) if isinstance(b, bytes) else '?'} bytes for shape {tuple(shp)} (need {8 * n})")
        a = np.frombuffer(b, dtype=FLOAT).reshape(shp).astype(float)
        bad = np.isinf(a) if nan_ok else ~np.isfinite(a)
        if bad.any():
            self.fail("finite", key, "has non-finite values" if not nan_ok else "has infinite values")
        if bound is not None and (np.abs(a) > bound).any():
            self.fail("finite", key, f"has values beyond +-{bound:g}")
        return a


def _array_fast(v, shape: tuple, nan_ok: bool, bound: float | None = None) -> np.ndarray | None:
    """The well-formed array map as a read-only view of its bytes, or None (then the checked path
    decides and says why). Accepts exactly what :meth:`_Fields._array_checked` accepts; it only skips
    the copies and the per-check Python calls (a result's 4-5 arrays were most of its decoding time)."""
    if type(v) is not dict or len(v) != 3:
        return None
    shp, b = v.get("shape"), v.get("bytes")
    if v.get("dtype") != FLOAT or type(shp) is not list or type(b) is not bytes or len(shp) != len(shape):
        return None
    n = 1
    for s, want in zip(shp, shape):
        if type(s) is not int or s < 0:
            return None
        if type(want) is tuple:
            if not want[0] <= s <= want[1]:
                return None
        elif s != want:
            return None
        n *= s
    if n > MAX_ELEMENTS or len(b) != 8 * n:
        return None
    a = np.frombuffer(b, dtype=FLOAT)
    if bound is not None:  # |x| <= bound also refuses ±inf (and NaN, unless nan_ok lets NaN through)
        if n <= 8:
            ok = all(not x > bound and not x < -bound for x in a.tolist()) if nan_ok \
                else all(-bound <= x <= bound for x in a.tolist())
        else:
            ok = not bool((np.abs(a) > bound).any()) if nan_ok else bool((np.abs(a) <= bound).all())
    elif n <= 8:  # a Python loop beats two numpy calls on a handful of numbers
        ok = not any(map(math.isinf, a.tolist())) if nan_ok else all(map(math.isfinite, a.tolist()))
    else:
        ok = not np.isinf(a).any() if nan_ok else bool(np.isfinite(a).all())
    if not ok:
        return None
    return a if len(shp) == 1 else a.reshape(shp)


def _job(f: _Fields) -> Job:
    theta = f.array("theta", ((1, MAX_DIM), (1, MAX_DIM)))
    D, B = theta.shape
    sigma = f.array("sigma", (D,))
    if np.any(sigma < 0):
        f.fail("field", "sigma", "must be non-negative")
    indices = f.indices("indices")
    cov = f.array("cov_factor", (D, B, B), optional=True)
    m = max(indices) + 1
    explicit = f.array("explicit", ((max(m, 0), MAX_ROLLOUTS), D, B), optional=True)
    return Job(run=f.name("run"), epoch=f.name("epoch"), update=f.int("update", 0, MAX_UPDATE), task=f.name("task"),
               algo=f.name("algo"), seed=f.int("seed", 0, MAX_SEED), theta=theta, sigma=sigma,
               noise_mode=f.choice("noise_mode", NOISE_MODES), indices=indices, final=f.bool("final"),
               cov_factor=cov, explicit=explicit, assign=_waves(f, indices))


def _waves(f: _Fields, indices: tuple[int, ...]) -> tuple[Wave, ...]:
    """The job's first wave (optional field, default none): each entry a map {worker, ticket, indices,
    deadline}; tickets unique, indices a subset of the job's and no rollout in two entries."""
    v = f.d.get("assign")
    if v is None:
        return ()
    if not isinstance(v, list) or len(v) > MAX_ROLLOUTS:
        f.fail("field", "assign", f"must be a list of at most {MAX_ROLLOUTS} assignments")
    known, seen, tickets, out = set(indices), set(), set(), []
    fast = _waves_fast(v, known)
    if fast is not None:
        return fast
    for k, e in enumerate(v):
        if not isinstance(e, dict) or set(e) != {"worker", "ticket", "indices", "deadline"}:
            f.fail("field", "assign", f"entry {k} must be a map {{worker, ticket, indices, deadline}}")
        g = _Fields(e, f"{f.t}.assign[{k}]")
        w = Wave(worker=g.name("worker"), ticket=g.int("ticket", 0, MAX_TICKET), indices=g.indices("indices"),
                 deadline=g.float("deadline", 0.0, MAX_DEADLINE))
        if w.ticket in tickets:
            f.fail("field", "assign", f"repeats ticket {w.ticket}")
        if not known.issuperset(w.indices) or seen.intersection(w.indices):
            f.fail("field", "assign", f"entry {k}: indices must be rollouts of the job, each in one entry")
        tickets.add(w.ticket)
        seen.update(w.indices)
        out.append(w)
    return tuple(out)


def _waves_fast(v: list, known: set) -> tuple[Wave, ...] | None:
    """The well-formed first wave without per-field accessor calls, or None (then :func:`_waves`
    checks every entry and says what is wrong). Accepts exactly what the checked loop accepts."""
    out, seen, tickets = [], set(), set()
    match = NAME_RE.match
    for e in v:
        if type(e) is not dict or len(e) != 4:
            return None
        w, t, idx, dl = e.get("worker"), e.get("ticket"), e.get("indices"), e.get("deadline")
        if (type(w) is not str or not match(w) or type(t) is not int or not 0 <= t <= MAX_TICKET
                or type(idx) is not list or not idx or len(idx) > MAX_ROLLOUTS
                or type(dl) not in (int, float) or not math.isfinite(dl) or not 0.0 <= dl <= MAX_DEADLINE or t in tickets):
            return None
        if any(type(i) is not int for i in idx):
            return None
        ids = set(idx)
        if len(ids) != len(idx) or not ids <= known or not ids.isdisjoint(seen):
            return None  # (the job's own indices are checked: ints in range, unique)
        tickets.add(t)
        seen |= ids
        out.append(Wave(w, t, tuple(idx), float(dl)))
    return tuple(out)


def _assign(f: _Fields) -> Assign:
    return Assign(run=f.name("run"), epoch=f.name("epoch"), update=f.int("update", 0, MAX_UPDATE),
                  worker=f.name("worker"), ticket=f.int("ticket", 0, MAX_TICKET), indices=f.indices("indices"),
                  deadline=f.float("deadline", 0.0, MAX_DEADLINE), job=f.digest("job"))


def _result(f: _Fields) -> Result:
    indices = f.indices("indices")
    n = len(indices)
    q = f.array("q", (n, (1, MAX_STEPS)), bound=MAX_COST)
    phi = f.array("phi", (n,), bound=MAX_COST)
    with np.errstate(over="ignore", invalid="ignore"):
        total = q.sum(axis=1) + phi  # each rollout's cost as the learner adds it up (cannot overflow under MAX_COST)
    if not bool(np.isfinite(total).all()):
        f.fail("finite", "q", "has a rollout whose total cost (sum of its row plus phi) is not finite")
    mets = f._get("metrics")
    if not isinstance(mets, dict) or len(mets) > MAX_METRICS:
        f.fail("field", "metrics", f"must be a map of at most {MAX_METRICS} arrays")
    metrics = {}
    for k, v in mets.items():
        if not isinstance(k, str) or not NAME_RE.match(k):
            f.fail("field", "metrics", f"name {k!r:.40} must be 1-64 chars of [A-Za-z0-9_.-]")
        metrics[k] = f.array(f"metrics.{k}", (n,), nan_ok=True, v=v)
    start, end = f.array("start", (n,)), f.array("end", (n,))
    if any(e < s for s, e in zip(start.tolist(), end.tolist())):
        f.fail("field", "end", "is before start")
    return Result(run=f.name("run"), epoch=f.name("epoch"), update=f.int("update", 0, MAX_UPDATE),
                  worker=f.name("worker"), ticket=f.int("ticket", 0, MAX_TICKET), indices=indices, q=q,
                  phi=phi, status=f.strings("status", n, STATUSES), reason=f.strings("reason", n),
                  metrics=metrics, start=start, end=end, job=_optional_digest(f))


def _decline(f: _Fields) -> Decline:
    return Decline(run=f.name("run"), epoch=f.name("epoch"), update=f.int("update", 0, MAX_UPDATE),
                   worker=f.name("worker"), ticket=f.int("ticket", 0, MAX_TICKET), reason=f.text("reason"),
                   job=_optional_digest(f))


def _optional_digest(f: _Fields) -> str:
    """The optional ``job`` digest of a result or decline: absent, nil or "" mean not said."""
    v = f.d.get("job")
    return "" if v is None or v == "" else f.digest("job")


def _params_request(f: _Fields) -> ParamsRequest:
    return ParamsRequest(run=f.name("run"), epoch=f.name("epoch"), update=f.int("update", 0, MAX_UPDATE),
                         worker=f.name("worker"), indices=f.indices("indices"))


def _params(f: _Fields) -> Params:
    indices = f.indices("indices")
    p = f.array("params", (len(indices), (1, MAX_STEPS), (1, MAX_DIM), (1, MAX_DIM)))
    return Params(run=f.name("run"), epoch=f.name("epoch"), update=f.int("update", 0, MAX_UPDATE),
                  indices=indices, params=p)


_PARSERS = {Job: _job, Assign: _assign, Result: _result, Decline: _decline, ParamsRequest: _params_request,
            Params: _params}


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
