"""Zenoh sessions for the service: one config builder for the transport flags, opening with retries,
and callbacks that never swallow an exception silently.

Config precedence: a JSON5 file (``--config``) first, then the flags (``--connect``/``--listen``)
override it. Unless the file says otherwise, multicast scouting is off (several local runs must not
auto-connect to each other), a link accepts messages up to :data:`MAX_MESSAGE_SIZE` (the codec's
64 MiB cap plus room for Zenoh's headers, instead of Zenoh's 1 GiB default: a peer must not make a
session reassemble a gigabyte it will refuse anyway) and clients connect to the endpoints they are given.
"""

from __future__ import annotations

import functools
import json
import logging
import re
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from pi2_dist.protocol.codec import MAX_MESSAGE_BYTES
from pi2_dist.protocol.keys import DEFAULT_ENDPOINT, printable

log = logging.getLogger("pi2.session")

MULTICAST = "scouting/multicast/enabled"
RX_MAX = "transport/link/rx/max_message_size"  # Zenoh's defragmentation limit per message (default 1 GiB)
MAX_MESSAGE_SIZE = MAX_MESSAGE_BYTES + (64 << 10)  # a codec-sized payload plus its key and Zenoh headers


class SessionConfigError(ValueError):
    """A Zenoh configuration the user must fix (bad file, bad endpoint)."""


def check_endpoint(ep: str) -> str:
    """``proto/host:port`` with a known protocol and a numeric port."""
    proto, sep, addr = ep.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream"):
        raise SessionConfigError(f"bad endpoint {ep!r}: expected e.g. {DEFAULT_ENDPOINT}")
    if proto != "unixsock-stream":
        host, colon, port = addr.split("#", 1)[0].rpartition(":")
        if not colon or not host or not re.fullmatch(r"[0-9]{1,5}", port) or not 0 <= int(port) <= 65535:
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
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    if config_file is None or _get(conf, MULTICAST) is None:  # null: the file does not set it
        conf.insert_json5(MULTICAST, "false")
    if config_file is None or not _sets_rx_max(conf, config_file):
        conf.insert_json5(RX_MAX, str(MAX_MESSAGE_SIZE))
    return conf


def _get(conf: zenoh.Config, key: str):
    """The value of ``key`` in ``conf`` (None for null, i.e. left to Zenoh's default, or unknown)."""
    try:
        return json.loads(conf.get_json(key))
    except Exception:
        return None


def _sets_rx_max(conf: zenoh.Config, path: Path) -> bool:
    """Whether the config file sets :data:`RX_MAX`. Zenoh fills it with its default (1 GiB) when a file
    leaves it out, so: a value other than the default was set; the default itself counts as set only if
    the file has a ``max_message_size`` key (comments and string values do not count)."""
    value = _get(conf, RX_MAX)
    if value is not None and value != _get(zenoh.Config(), RX_MAX):
        return True
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return False
    return "max_message_size" in _json5_keys(text)


def _json5_keys(text: str) -> set[str]:
    """The object keys of a JSON5 (or JSON) text, at any depth: identifiers and strings followed by
    ``:``, comments skipped. Tolerant: it only tokenizes, it does not validate (Zenoh parsed the file)."""
    found: set[str] = set()
    i, n, last = 0, len(text), None  # last: the token just read (a key if ``:`` comes next)
    while i < n:
        ch = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            i = n if j < 0 else j + 2
        elif ch.isspace():
            i += 1
        elif ch in "\"'":
            j, buf = i + 1, []
            while j < n and text[j] != ch:
                if text[j] == "\\" and j + 1 < n:
                    j += 1
                buf.append(text[j])
                j += 1
            last, i = "".join(buf), j + 1
        elif ch.isalnum() or ch in "_$":
            j = i
            while j < n and (text[j].isalnum() or text[j] in "_$"):
                j += 1
            last, i = text[i:j], j
        else:
            if ch == ":" and last is not None:
                found.add(last)
            last, i = None, i + 1
    return found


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
            except Exception as e:  # the message may quote a peer: escaped; the frames are our own code
                frames = "".join(traceback.format_tb(e.__traceback__)).rstrip()
                lg.error("error in %s callback: %s\nTraceback (most recent call last):\n%s", what,
                         printable(f"{type(e).__name__}: {e}", 500), frames)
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
