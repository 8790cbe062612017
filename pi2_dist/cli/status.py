"""``pi2 status --connect EP [--watch] [--json]``: the workers and runs of a fleet."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import List, Optional

import typer

from pi2_dist.protocol.keys import DEFAULT_ENDPOINT

from .common import fail


def status_cmd(
    connect: List[str] = typer.Option([], "--connect", help=f"router endpoint(s) (default {DEFAULT_ENDPOINT})"),
    config: Optional[Path] = typer.Option(None, "--config", help="Zenoh JSON5 file (e.g. a secured fleet's client config)"),
    watch: bool = typer.Option(False, "--watch", help="refresh in place until Ctrl-C"),
    as_json: bool = typer.Option(False, "--json", help="print one snapshot as JSON (for scripts)"),
    interval: float = typer.Option(1.0, "--interval", help="seconds between refreshes of --watch"),
    timeout: float = typer.Option(2.0, "--timeout", help="seconds to wait for the replies of one snapshot"),
) -> None:
    """The fleet at a glance: workers (rate, busy, deadlines, trust) and runs (update, cost, ETA)."""
    from pi2_dist.transport.session import SessionConfigError, check_endpoint, make_config, open_session

    if watch and as_json:
        fail("--watch and --json do not go together: --json prints one snapshot")
    if not interval > 0 or not timeout > 0:
        fail("--interval and --timeout must be > 0")
    if config is not None and not config.is_file():
        fail(f"cannot read config file {config}: no such file")
    try:
        eps = [check_endpoint(e) for e in connect] or ([] if config is not None else [DEFAULT_ENDPOINT])
        conf = make_config("client", connect=eps, config_file=config)
    except SessionConfigError as e:
        fail(str(e))
    from pi2_dist.supervisor.status import render, snapshot

    session = open_session(conf, what="pi2 status", endpoints=eps, retry=0.5, give_up=5.0)
    if session is None:
        fail(f"no router at {', '.join(eps) or config}")
    try:
        if as_json:
            typer.echo(json.dumps(snapshot(session, timeout), indent=1))
            return
        from rich.console import Console
        from rich.live import Live

        console = Console()
        if not watch:
            console.print(render(snapshot(session, timeout)))
            return
        with Live(render(snapshot(session, timeout)), console=console, screen=False, auto_refresh=False) as live:
            try:
                while True:
                    time.sleep(interval)
                    live.update(render(snapshot(session, timeout)), refresh=True)
            except KeyboardInterrupt:
                pass
    finally:
        session.close()


def register(app: typer.Typer) -> None:
    app.command("status")(status_cmd)
