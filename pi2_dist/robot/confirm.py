"""``pi2 worker --robot ... --confirm``: an operator approves each rollout before the robot moves.

Two ways to answer:

- ``--confirm tty``: a prompt on the worker's terminal (``y``/Enter: go, ``n``: skip the rollout);
- ``--confirm key``: messages on Zenoh keys, for a remote operator console. Before each rollout the
  worker puts a ``confirm_request`` on ``pi2/v1/robot/<worker>/pending`` and waits for a
  ``confirm`` on ``pi2/v1/robot/<worker>/confirm`` that echoes its ``request`` number; a ``stop``
  answer on that key also aborts a rollout in progress. Both are msgpack maps::

      {"v": 1, "type": "confirm_request", "worker": W, "request": n, "run": R, "update": u, "index": i,
       "duration": s}
      {"v": 1, "type": "confirm", "worker": W, "request": n, "answer": "go" | "skip" | "stop"}

A skipped rollout comes back as ``rejected`` ("operator skipped it"); it is never executed.
"""

from __future__ import annotations

import logging
import sys
import threading

import msgpack

from pi2_dist.protocol import keys
from pi2_dist.transport.session import guarded, put

from .driver import Reference

log = logging.getLogger("pi2.robot")

ANSWERS = ("go", "skip", "stop")
MODES = ("tty", "key")


def pending_key(worker: str) -> str:
    return f"{keys.PREFIX}/robot/{keys.check_name('worker id', worker)}/pending"


def confirm_key(worker: str) -> str:
    return f"{keys.PREFIX}/robot/{keys.check_name('worker id', worker)}/confirm"


def parse_confirm(data: bytes, worker: str) -> tuple[int, str] | None:
    """``(request, answer)`` of a valid ``confirm`` message for ``worker``, else None (dropped)."""
    try:
        d = msgpack.unpackb(data, raw=False, max_bin_len=1024, max_str_len=1024, max_array_len=16, max_map_len=16,
                            max_ext_len=0)
    except Exception:
        return None
    if not isinstance(d, dict) or d.get("v") != 1 or d.get("type") != "confirm" or d.get("worker") != worker:
        return None
    req, ans = d.get("request"), d.get("answer")
    if type(req) is not int or req < 0 or ans not in ANSWERS:
        return None
    return req, ans


class TerminalConfirm:
    """Ask on the terminal (stdin) before each rollout."""

    def attach(self, session, worker: str, on_stop) -> list:
        return []

    def ask(self, ref: Reference, should_stop) -> str:
        prompt = (f"robot: run rollout {ref.index} of update {ref.update} (run {ref.run}, {ref.duration:.2f} s)? "
                  "[Y/n] ")
        try:
            sys.stderr.write(prompt)
            sys.stderr.flush()
            line = sys.stdin.readline()
        except (OSError, ValueError):
            return "skip"
        if not line:  # no terminal (EOF): never move without an answer
            log.warning("--confirm tty: stdin is closed; skipping the rollout")
            return "skip"
        return "skip" if line.strip().lower() in ("n", "no", "s", "skip") else "go"


class KeyConfirm:
    """Ask on ``pending_key(worker)``, answered on ``confirm_key(worker)`` (see the module docstring)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._answers: dict[int, str] = {}
        self._next = 0
        self.session = None
        self.worker = ""

    def attach(self, session, worker: str, on_stop) -> list:
        self.session, self.worker = session, worker

        @guarded("confirm", log)
        def on_confirm(sample) -> None:
            got = parse_confirm(sample.payload.to_bytes(), worker)
            if got is None:
                log.warning("dropped a malformed or foreign confirm message on %s", sample.key_expr)
                return
            req, ans = got
            if ans == "stop":
                on_stop("the operator sent stop")
            with self._cond:
                self._answers[req] = ans
                self._cond.notify_all()

        return [session.declare_subscriber(confirm_key(worker), on_confirm)]

    def ask(self, ref: Reference, should_stop) -> str:
        with self._cond:
            self._next += 1
            req = self._next
            self._answers.clear()
        msg = {"v": 1, "type": "confirm_request", "worker": self.worker, "request": req, "run": ref.run,
               "update": ref.update, "index": ref.index, "duration": ref.duration}
        log.info("waiting for the operator: confirm request %d (rollout %d of update %d) on %s", req, ref.index,
                 ref.update, confirm_key(self.worker))
        while True:
            put(self.session, pending_key(self.worker), msgpack.packb(msg))  # re-announced every second
            with self._cond:
                if self._cond.wait_for(lambda: req in self._answers, timeout=1.0):
                    return self._answers[req]
            if should_stop():
                return "stop"


def make_confirm(mode: str | None):
    if mode is None:
        return None
    if mode == "tty":
        return TerminalConfirm()
    if mode == "key":
        return KeyConfirm()
    raise ValueError(f"--confirm must be one of {', '.join(MODES)}, got {mode!r}")
