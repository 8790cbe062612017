"""Zenoh sessions for the service: one config builder for the transport flags, opening with retries,
and callbacks that never swallow an exception silently.

Config precedence: a JSON5 file (``--config``) first, then the flags (``--connect``/``--listen``)
override it. Unless the file says otherwise, multicast scouting is off (several local runs must not
auto-connect to each other) and clients connect to the endpoints they are given.
"""

from __future__ import annotations

import functools
import json
import logging
import socket
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

log = logging.getLogger("pi2.session")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class SessionConfigError(ValueError):
    """A Zenoh configuration the user must fix (bad file, bad endpoint)."""


def check_endpoint(ep: str) -> str:
    """``proto/host:port`` with a known protocol and a numeric port."""
    proto, sep, addr = ep.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream"):
        raise SessionConfigError(f"bad endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
    if proto != "unixsock-stream":
        host, colon, port = addr.split("#", 1)[0].rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise SessionConfigError(f"bad endpoint {ep!r}: expected {proto}/HOST:PORT")
    return ep


def make_config(mode: str, *, connect: Sequence[str] = (), listen: Sequence[str] = (),
                config_file: Path | None = None) -> zenoh.Config:
    """A zenoh Config: the JSON5 file (if any), then ``mode``, endpoints and our defaults on top."""
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as e:  # zenoh raises ZError with a long message
            raise SessionConfigError(f"cannot read Zenoh config {config_file}: {str(e).splitlines()[0]}") from None
        text = str(conf)
    else:
        conf, text = zenoh.Config(), ""
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    if config_file is None or "multicast" not in text:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_session(conf: zenoh.Config, *, what: str, endpoints: Sequence[str], retry: float = 1.0,
                 give_up: float | None = None, should_stop: Callable[[], bool] = lambda: False) -> zenoh.Session | None:
    """Open a session, retrying (with a log line) until the router appears.

    Returns None if ``should_stop()`` becomes true or ``give_up`` seconds pass first.
    """
    t0 = time.monotonic()
    warned = False
    while True:
        try:
            s = zenoh.open(conf)
            if warned:
                log.info("%s: connected to %s", what, ", ".join(endpoints))
            return s
        except zenoh.ZError as e:
            if not warned:
                log.warning("%s: no router at %s (%s); retrying every %.0f s", what, ", ".join(endpoints) or "?",
                            str(e).split(" at ")[0], retry)
                warned = True
        if give_up is not None and time.monotonic() - t0 > give_up:
            return None
        end = time.monotonic() + retry
        while time.monotonic() < end:
            if should_stop():
                return None
            time.sleep(0.05)


def guarded(what: str, logger: logging.Logger | None = None):
    """Decorator for Zenoh callbacks: exceptions are logged with their traceback, never swallowed
    silently (Zenoh would drop them) and never propagated into Zenoh's thread."""
    lg = logger or log

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*a, **kw):
            try:
                return fn(*a, **kw)
            except Exception:
                lg.exception("error in %s callback", what)
                guarded.errors += 1
            return None

        return wrapper

    return deco


guarded.errors = 0  # type: ignore[attr-defined]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for local routers and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


BLOCK = zenoh.CongestionControl.BLOCK


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Reliable put for jobs, assignments and results (BLOCK: never silently dropped on congestion)."""
    session.put(key, payload, congestion_control=BLOCK)
