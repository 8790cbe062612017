"""``pi2 report DIR [--out report.html]``: one self-contained HTML page of a run or compare directory
(:mod:`pi2_dist.experiments.report`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .common import fail


def report(
    run_dir: Path = typer.Argument(..., help="run directory (curve.csv) or compare directory (compare.json)"),
    out: Optional[Path] = typer.Option(None, "--out", help="the HTML file (default DIR/report.html)"),
) -> None:
    """Write one HTML page of a run or comparison: curves, paths, configuration, worker timeline, faults."""
    from pi2_dist.experiments.plots import is_compare_dir, is_run_dir

    if not run_dir.is_dir():
        fail(f"no such directory: {run_dir}")
    if not (is_compare_dir(run_dir) or is_run_dir(run_dir)):
        fail(f"{run_dir}: not a run or compare directory (no curve.csv or compare.json)")
    target = out if out is not None else run_dir / "report.html"
    if target.exists() and target.is_dir():
        fail(f"--out {target} is a directory")
    try:
        import matplotlib  # noqa: F401 - the figures are pi2 plot's
    except ImportError:
        fail("pi2 report draws its figures with matplotlib: pip install -e '.[plot]'")
    from pi2_dist.experiments.report import write_report

    try:
        path = write_report(run_dir, target)
    except (ValueError, OSError) as e:
        fail(str(e))
    typer.echo(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")


def register(app: typer.Typer) -> None:
    app.command("report")(report)
