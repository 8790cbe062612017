"""Status messages: what ``pi2 status`` reads from the learners and workers of a fleet.

Every worker and every learner declares a queryable under ``pi2/v1/status/`` (``keys.worker_status``,
``keys.run_status``) and answers a query with one msgpack map: ``{"v": 1, "type": "worker_status" |
"run_status", ...}``, fields as in :class:`WorkerStatus` and :class:`RunStatus`. A reader needs no
write rights: it only sends queries (``get`` on ``pi2/v1/status/run/*`` and on
``pi2/v1/status/worker/*``, target ALL, consolidation NONE). Replies come from peers, so they are decoded and checked like any message (types, ranges,
lengths, names); a reply that fails is refused with a :class:`~pi2_dist.protocol.codec.CodecError`
whose reason is ``status``. Status is advisory: nothing in a run depends on it.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

import msgspec
from msgspec import Meta, Struct

from .codec import CodecError
from .keys import KINDS, MAX_TASKS

STATUS_VERSION = 1
MAX_STATUS_BYTES = 256 << 10  # one reply; a fleet of 1,000 workers' ids in a run's status is ~70 KiB
MAX_LISTED = 1024  # workers named in one list of a run's status (the first that joined, when there are more)

Name = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.\-]{1,64}\Z")]  # the protocol's names, no trailing newline
Count = Annotated[int, Meta(ge=0, le=(1 << 63) - 1)]
Seconds = Annotated[float, Meta(ge=0.0, le=1e12)]  # NaN fails the bounds
Rate = Annotated[float, Meta(ge=0.0, le=1e9)]
Share = Annotated[float, Meta(ge=0.0, le=1.0)]
Value = Annotated[float, Meta(ge=-1e300, le=1e300)]  # a cost or metric: finite
Host = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.\-]{0,253}\Z")]  # a host name, nothing a terminal acts on
Names = Annotated[tuple[Name, ...], Meta(max_length=MAX_LISTED)]


class WorkerStatus(Struct, frozen=True, tag="worker_status", tag_field="type", forbid_unknown_fields=False):
    """One worker, now. ``rollouts_per_s`` and ``busy`` (share of wall time spent running
    assignments) are over the last :data:`~pi2_dist.worker.status.WINDOW` seconds."""

    v: Literal[1]
    worker: Name
    kind: Literal[KINDS]
    host: Host
    threads: Annotated[int, Meta(ge=1, le=4096)]
    concurrency: Annotated[int, Meta(ge=0, le=1 << 20)]
    tasks: Annotated[tuple[Name, ...], Meta(max_length=MAX_TASKS)]
    executed: Count  # rollouts since the worker started
    rollouts_per_s: Rate
    busy: Share
    queued: Count  # assignments waiting
    runs: Annotated[tuple[Name, ...], Meta(max_length=64)]  # runs served in the window
    uptime_s: Seconds


class RunStatus(Struct, frozen=True, tag="run_status", tag_field="type", forbid_unknown_fields=False):
    """One run, as its learner sees it. ``update`` is the number of updates applied, of ``updates``;
    ``cost``, ``sigma`` and ``via_error`` are those of the newest θ (``None`` before the first).
    ``missed`` counts missed deadlines per worker; ``probation`` and ``quarantined`` name the
    workers the verification has not yet trusted or has thrown out."""

    v: Literal[1]
    run: Name
    task: Name
    algo: Name
    state: Literal["waiting", "running", "done"]
    update: Count
    updates: Count
    rollouts: Count  # noisy rollouts learned from so far
    elapsed_s: Seconds
    eta_s: Seconds | None
    cost: Value | None
    sigma: Value | None
    via_error: Value | None
    workers: Names  # serving this run now
    missed: Annotated[dict[Name, Count], Meta(max_length=MAX_LISTED)]
    probation: Names
    quarantined: Names
    reassigned: Count
    rollouts_per_s: Rate


Status = Union[WorkerStatus, RunStatus]
_decoder = msgspec.msgpack.Decoder(Status)
_encoder = msgspec.msgpack.Encoder()


def encode(msg: Status) -> bytes:
    return _encoder.encode(msg)


def decode(data: bytes) -> Status:
    """A status reply from a peer, checked; :class:`CodecError` (reason ``status``) if it is not one."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("status", f"a status reply must be bytes, got {type(data).__name__}")
    if len(data) > MAX_STATUS_BYTES:
        raise CodecError("status", f"status reply of {len(data)} bytes exceeds {MAX_STATUS_BYTES}")
    try:
        return _decoder.decode(data)
    except msgspec.DecodeError as e:  # ValidationError is a DecodeError
        raise CodecError("status", str(e)[:200]) from None


def fit(msg: Status) -> bytes:
    """``msg`` encoded so that a reader accepts it: the lists of workers are halved until the reply
    fits :data:`MAX_STATUS_BYTES` (a huge fleet's run status names the first ones), and the bytes are
    decoded once as a reader would; what fails is :class:`CodecError` for the caller to log."""
    data = encode(msg)
    while len(data) > MAX_STATUS_BYTES and isinstance(msg, RunStatus):
        cut = {k: getattr(msg, k) for k in ("workers", "probation", "quarantined")}
        if not any(cut.values()) and not msg.missed:
            break  # nothing left to cut: decode() says what is too big
        cut = {k: v[: len(v) // 2] for k, v in cut.items()}
        missed = dict(list(msg.missed.items())[: len(msg.missed) // 2])
        msg = msgspec.structs.replace(msg, missed=missed, **cut)
        data = encode(msg)
    decode(data)
    return data


def finite_or_none(x) -> float | None:
    """A float for a status field that may be unknown: ``None`` for missing, NaN or ±inf."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) and abs(x) <= 1e300 else None
