"""Bytes on the wire: what the run's keys actually carry, beside what a design shipping ε would send.

:class:`WireMonitor` is one extra Zenoh session subscribed to ``pi2/v1/run/<run>/**``: it sees every
job broadcast, assignment and result once and adds up the payload bytes by message kind (Zenoh's own
framing, a few tens of bytes per message, is not included). The job reaches each of the W workers, so
on the router's links it counts W times.

:func:`eps_design` encodes, with the same codec, the message a worker of an ε-shipping design would
have to receive for one rollout: the full θ+ε ``(N,D,B)`` of that rollout (the ``params`` reply of
the protocol, used by foreign workers that cannot regenerate the noise).
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from pi2_dist.protocol import codec, keys


class WireMonitor:
    """Counts payload bytes on a run's keys: ``job``, ``assign``, ``result`` (and others)."""

    def __init__(self, connect: list[str], run_id: str) -> None:
        from pi2_dist.transport.session import make_config, open_session

        self.bytes: Counter[str] = Counter()
        self.count: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.session = open_session(make_config("client", connect=connect), what="wire monitor", endpoints=connect,
                                    give_up=10.0)
        self.prefix = keys.run_prefix(run_id) + "/"
        self.sub = self.session.declare_subscriber(self.prefix + "**", self._on) if self.session else None

    def _on(self, sample) -> None:
        kind = str(sample.key_expr)[len(self.prefix):].split("/", 1)[0]
        n = len(sample.payload)
        with self._lock:
            self.bytes[kind] += n
            self.count[kind] += 1

    def close(self) -> dict:
        if self.sub is not None:
            self.sub.undeclare()
        if self.session is not None:
            self.session.close()
        with self._lock:
            return {"bytes": dict(self.bytes), "messages": dict(self.count)}


def per_rollout(wire: dict) -> dict:
    """Bytes per rollout from a monitor's counts: results, assignments, and the job fanned out to W workers."""
    b, n, W = wire.get("bytes", {}), max(int(wire.get("rollouts", 0)), 1), int(wire.get("workers", 1))
    res = b.get("result", 0) / n
    asg = b.get("assign", 0) / n
    job = W * b.get("job", 0) / n
    return {"result_B": round(res, 1), "assign_B": round(asg, 1), "job_fanout_B": round(job, 1),
            "total_B": round(res + asg + job, 1),
            "job_B_per_update": round(b.get("job", 0) / max(wire.get("messages", {}).get("job", 1), 1), 1)}


def eps_design(task, *, rollouts: int = 1) -> dict:
    """Bytes per rollout if ε (here θ+ε, ``(N,D,B)`` per rollout) were shipped to the worker."""
    lay = task.layout
    p = np.zeros((rollouts, lay.n_steps, lay.n_dof, lay.n_basis))
    msg = codec.Params("r" * 24, "e" * 16, 0, tuple(range(rollouts)), p)
    return {"eps_B": round(len(codec.encode(msg)) / rollouts, 1), "params": lay.n_dof * lay.n_basis,
            "n_steps": lay.n_steps}


def _result(task, rollouts: int, metrics: int, job: str = "") -> codec.Result:
    """A result of ``rollouts`` rollouts shaped as a worker of ``task`` sends it (q is ``(n,N)``)."""
    lay = task.layout
    n = rollouts
    return codec.Result("r" * 24, "e" * 16, 0, "w" * 12, 1, tuple(range(n)), np.zeros((n, lay.n_steps)), np.zeros(n),
                        ("ok",) * n, ("",) * n, {f"m{i}": np.zeros(n) for i in range(metrics)}, np.zeros(n),
                        np.zeros(n), job)


def result_bytes(task, *, rollouts: int = 1, metrics: int = 1) -> float:
    """Encoded size per rollout of a Result of ``rollouts`` rollouts (q is ``(n,N)``: no D, no B)."""
    return len(codec.encode(_result(task, rollouts, metrics))) / rollouts


def decode_us(task, *, rollouts: int = 1, metrics: int = 1, decoder=None, number: int = 2000,
              repeat: int = 7) -> dict:
    """Microseconds of CPU (this thread's: a shared machine's other load is not counted) to decode and
    validate one result message of ``rollouts`` rollouts carrying the job's digest (what the learner's
    result callback pays before the scheduler): the best of ``repeat`` loops of ``number`` decodes, and
    their median. ``decoder`` is a codec module with the same ``decode`` and ``Result`` (default: the
    package's), to compare two codecs on the same bytes."""
    dec = decoder or codec
    data = codec.encode(_result(task, rollouts, metrics, codec.digest(b"job")))
    kind = (dec.Result, dec.Decline)
    dec.decode(data, kind)
    loops = []
    for _ in range(repeat):
        t = time.thread_time()
        for _ in range(number):
            dec.decode(data, kind)
        loops.append((time.thread_time() - t) / number * 1e6)
    loops.sort()
    return {"bytes": len(data), "best_us": round(loops[0], 2), "median_us": round(loops[len(loops) // 2], 2)}
