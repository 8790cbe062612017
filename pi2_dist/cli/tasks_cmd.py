"""``pi2 new-task`` (the skeleton of a task package of one's own) and ``pi2 check-task`` (a task's
conformance before a long run); docs/tasks.md walks through both."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from pi2_dist.core import registry

from .common import fail


def new_task(
    name: str = typer.Argument(..., help="task name: lowercase letters, digits and hyphens (e.g. my-reach)"),
    mjcf: Optional[Path] = typer.Option(None, "--mjcf", help="MJCF model to copy into the package (default: a 2-link arm)"),
    out: Optional[Path] = typer.Option(None, "--out", help="directory to write (default: ./NAME); must not exist or be empty"),
) -> None:
    """Write the skeleton of a task package: pyproject.toml with its entry point, the Task, MJCF, cost, tests."""
    from pi2_dist.experiments.new_task import ScaffoldError, package_name
    from pi2_dist.experiments.new_task import new_task as scaffold

    try:
        where = scaffold(name, mjcf=mjcf, out=out)
    except ScaffoldError as e:
        fail(str(e))
    typer.echo(f"wrote {where}/ ({package_name(name)}/task.py, cost.py, model.xml; pyproject.toml; tests/)")
    typer.echo(f"next: pip install -e {where} && pi2 check-task {name} && pi2 run --task {name} --updates 20")


def check_task(
    names: List[str] = typer.Argument(..., help="registered task names (see `pi2 tasks`)"),
    rollouts: int = typer.Option(6, "--rollouts", "-K", help="rollouts per checked batch"),
    seed: int = typer.Option(0, "--seed", help="run seed of the checked rollouts"),
    noise: str = typer.Option("rollout", "--noise", help="noise mode of the checked rollouts"),
    threads: int = typer.Option(2, "--threads", help="thread count compared with 1"),
    updates: int = typer.Option(100, "--updates", help="updates of the run whose duration is estimated"),
    run_rollouts: int = typer.Option(10, "--run-rollouts", help="K of the run whose duration is estimated"),
    workers: int = typer.Option(2, "--workers", help="pi2 local workers of the estimate"),
    as_json: bool = typer.Option(False, "--json", help="print the results as JSON"),
) -> int:
    """Check a task before a long run: finite costs, shapes, determinism, the same bits across batch sizes and
    threads, time per rollout; one line per check, exit status 1 if one fails."""
    from pi2_dist.experiments import check_task as ct

    settings = ct.Settings(rollouts=rollouts, seed=seed, noise=noise, threads=threads, run_updates=updates,
                           run_rollouts=run_rollouts, run_reuse=max(0, min(5, run_rollouts - 1)), workers=workers)
    try:
        settings.validate()
        registry.load()
    except (ValueError, registry.TaskLoadError) as e:
        fail(str(e))
    unknown = [n for n in names if n not in registry.names()]
    if unknown:
        fail(f"unknown task {unknown[0]!r}; known tasks: {', '.join(registry.names())}")
    reports, ok = [], True
    for name in names:
        if len(names) > 1 and not as_json:
            typer.echo(f"{name}:")
        checks = []
        for c in ct.Checker(name, settings).run():
            checks.append(c)
            if not as_json:
                typer.echo(("  " if len(names) > 1 else "") + c.line())
        reports.append(ct.as_json(name, checks))
        ok &= reports[-1]["ok"]
    if as_json:
        typer.echo(json.dumps(reports[0] if len(reports) == 1 else reports, indent=1))
    return 0 if ok else 1


def register(app: typer.Typer) -> None:
    app.command("new-task")(new_task)
    app.command("check-task")(check_task)
