"""A Zenoh router in a Python process (``pi2 router``; ``zenohd`` is not needed).

Workers and learners are clients of a router; routers can connect to each other (``--connect``) so
that a run spans several of them. Stopped by SIGINT/SIGTERM, closing its session.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from .session import make_config

log = logging.getLogger("pi2.router")


def open_router(listen: Sequence[str], *, connect: Sequence[str] = (), config_file: Path | None = None) -> zenoh.Session:
    """Open a router session listening on ``listen`` (raises zenoh.ZError if it cannot)."""
    conf = make_config("router", listen=listen, connect=connect, config_file=config_file)
    return zenoh.open(conf)


def serve(listen: Sequence[str], *, connect: Sequence[str] = (), config_file: Path | None = None,
          stop: threading.Event | None = None) -> None:
    """Run a router until SIGINT/SIGTERM (or ``stop`` is set)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_router(listen, connect=connect, config_file=config_file)
    log.info("router %s listening on %s%s", session.zid(), ", ".join(listen) or f"the endpoints of {config_file}",
             f", connected to {', '.join(connect)}" if connect else "")
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
        log.info("router stopped")


def process_main(listen: list[str], connect: list[str], config_file: str | None = None,
                 log_path: str | None = None) -> None:
    """Entry point of a spawned router process (``pi2 local`` and tests)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    handlers = [logging.FileHandler(log_path)] if log_path else None
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", handlers=handlers)
    serve(listen, connect=connect, config_file=Path(config_file) if config_file else None)
