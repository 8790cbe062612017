"""``pi2 conformance --connect EP --worker ID [--task T] [--json]``: probe a worker's protocol behaviour.

A kit for integrators (:mod:`pi2_dist.bench.conformance`, docs/robots.md "Check your worker"): it plays the
learner of a short run against the named worker and prints a pass/fail table; the exit status is 1 if a
check failed.
"""

from __future__ import annotations

import logging
from typing import Optional

import typer

from pi2_dist.protocol import keys
from pi2_dist.protocol.keys import DEFAULT_ENDPOINT
from pi2_dist.transport.session import SessionConfigError, check_endpoint

from .common import fail, task_or_fail


def conformance(
    worker: str = typer.Option(..., "--worker", help="id of the worker to check"),
    connect: list[str] = typer.Option([], "--connect", help=f"router endpoint(s) (default {DEFAULT_ENDPOINT})"),
    task: str = typer.Option("viapoint-kin-2", "--task", help="task of the short run (one the worker serves)"),
    start: Optional[str] = typer.Option(None, "--start", help="command line that starts the worker ({id} and "
                                        "{connect} replaced): the kit starts it, and checks a duplicate id is "
                                        "refused and SIGTERM withdraws its token"),
    pid: Optional[int] = typer.Option(None, "--pid", help="pid of the (local) worker: checks SIGTERM withdraws "
                                      "its token (the worker is stopped)"),
    timeout: float = typer.Option(10.0, "--timeout", help="seconds a ticket's answer may take (its deadline)"),
    as_json: bool = typer.Option(False, "--json", help="print the table as JSON"),
) -> None:
    """Check a worker against docs/protocol.md: a pass/fail table, exit 1 on any failure."""
    from pi2_dist.bench import conformance as kit

    try:
        keys.check_name("worker id", worker)
        eps = [check_endpoint(e) for e in (connect or [DEFAULT_ENDPOINT])]
    except (keys.InvalidName, SessionConfigError) as e:
        fail(str(e))
    task_or_fail(task)
    if not 0 < timeout <= 3600:
        fail(f"--timeout must be in (0, 3600] s, got {timeout:g}")
    if start is not None and pid is not None:
        fail("--start and --pid exclude each other (--start starts the worker itself)")
    if start is not None and not start.strip():
        fail("--start needs a command line")
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    try:
        rep = kit.run(eps, worker, task, start=start, pid=pid, timeout=timeout)
    except RuntimeError as e:
        fail(str(e))
    typer.echo(rep.to_json() if as_json else rep.table())
    raise typer.Exit(0 if rep.ok else 1)


def register(app: typer.Typer) -> None:
    app.command("conformance")(conformance)
