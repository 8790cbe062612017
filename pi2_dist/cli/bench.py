"""``pi2 bench``: raw limit, ``pi2 local``, Pool and Ray side by side; latency, bytes, learner capacity,
the cost of verification.

``pi2 bench-plot A.json B.json --out docs/img/scaling.png`` draws the scaling figure of saved reports.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .common import fail, task_or_fail


def _ints(text: str, flag: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        fail(f"{flag} must be a comma-separated list of integers, got {text!r}")
    if any(v < 1 for v in vals):
        fail(f"{flag} entries must be >= 1, got {text!r}")
    return vals


def bench_cmd(
    task: str = typer.Option(..., "--task", help="task to measure (pi2 tasks lists them)"),
    workers: int = typer.Option(2, "--workers", help="worker processes of pi2 local, Pool and Ray"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write the full report as JSON"),
    updates: int = typer.Option(30, "--updates", help="measured updates per mode"),
    warmup: int = typer.Option(3, "--warmup", help="updates run before measuring (model build, caches)"),
    rounds: int = typer.Option(3, "--rounds", help="interleaved repetitions of raw, local, Pool, Ray (load drift)"),
    rollouts: int = typer.Option(10, "--rollouts", help="K rollouts per update"),
    reuse: int = typer.Option(5, "--reuse", help="rollouts reused from the previous update"),
    seed: int = typer.Option(0, "--seed"),
    only: str = typer.Option("", "--only", help="comma list of sections: raw,local,pool,ray,latency,wire,"
                                                 "capacity,scaling,work,verify,fleet (default: all)"),
    skip: str = typer.Option("", "--skip", help="comma list of sections to leave out"),
    tiny_task: str = typer.Option("viapoint-kin-2", "--tiny-task", help="task of the update-latency measurement"),
    tiny_rollouts: int = typer.Option(4, "--tiny-rollouts", help="K of the update-latency measurement"),
    tiny_updates: int = typer.Option(60, "--tiny-updates", help="updates of the update-latency measurement"),
    fake_workers: str = typer.Option("1,10,50,100,250,500", "--fake-workers", help="fake worker counts (capacity; each point runs twice: its parts timed, then the learner thread's whole CPU)"),
    fake_processes: int = typer.Option(4, "--fake-processes", help="processes holding the fake workers"),
    fake_sessions: int = typer.Option(100, "--fake-sessions", help="Zenoh sessions for all fake workers"),
    fake_per_worker: str = typer.Option("1,10", "--fake-per-worker",
                                        help="rollouts per result message (values > 1: extra points at W=100)"),
    fake_rollout_ms: float = typer.Option(5.0, "--fake-rollout-ms", help="duration of a fake rollout"),
    fake_updates: int = typer.Option(8, "--fake-updates", help="measured updates per capacity point"),
    scaling: str = typer.Option("1,2,3,4", "--scaling", help="worker counts of the pi2 local scaling curve"),
    verify_updates: int = typer.Option(300, "--verify-updates",
                                       help="measured updates per run of the verify section (after probation)"),
    verify_lead: int = typer.Option(0, "--verify-lead",
                                    help="updates more per run of the verify section, before its window may start "
                                         "(room for a worker that joins in late)"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="write the scaling figure of this run (PNG)"),
    fleet_seeds: int = typer.Option(10, "--fleet-seeds", help="seeds the fleet section runs concurrently"),
    fleet_concurrent: int = typer.Option(10, "--fleet-concurrent", help="runs at once in the fleet section"),
    fleet_updates: int = typer.Option(100, "--fleet-updates", help="updates per run of the fleet section"),
) -> None:
    """Measure rollouts/s and update latency: raw limit, pi2 local, multiprocessing.Pool and Ray; the cost of
    verification (pi2 local with checks off, at the default rate, all checked)."""
    from pi2_dist.bench.common import BenchConfig
    from pi2_dist.bench.report import SECTIONS, run_bench, table

    task_or_fail(task)
    task_or_fail(tiny_task)
    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    if updates < 1 or warmup < 1 or rounds < 1:
        fail("--updates, --warmup and --rounds must be >= 1")
    if rollouts < 1 or not 0 <= reuse < rollouts:
        fail(f"need --rollouts >= 1 and 0 <= --reuse < --rollouts, got K={rollouts}, reuse={reuse}")
    if fleet_seeds < 1 or fleet_concurrent < 1 or fleet_updates < 1:
        fail("--fleet-seeds, --fleet-concurrent and --fleet-updates must be >= 1")
    if verify_updates < 1 or verify_lead < 0:
        fail(f"need --verify-updates >= 1 and --verify-lead >= 0, got {verify_updates} and {verify_lead}")
    if tiny_rollouts < 1 or tiny_updates < 2 or fake_processes < 1 or fake_sessions < 1 or fake_updates < 1 or fake_rollout_ms < 0:
        fail("--tiny-rollouts, --fake-processes, --fake-updates must be >= 1, --tiny-updates >= 2, "
             "--fake-rollout-ms >= 0")
    sections = [s.strip() for s in only.split(",") if s.strip()] or list(SECTIONS)
    dropped = {s.strip() for s in skip.split(",") if s.strip()}
    bad = [s for s in [*sections, *dropped] if s not in SECTIONS]
    if bad:
        fail(f"unknown section {bad[0]!r}; known: {', '.join(SECTIONS)}")
    sections = [s for s in sections if s not in dropped]
    cfg = BenchConfig(task=task, workers=workers, updates=updates, warmup=warmup, rounds=rounds, rollouts=rollouts,
                      reuse=reuse,
                      seed=seed, tiny_task=tiny_task, tiny_rollouts=tiny_rollouts, tiny_updates=tiny_updates,
                      fake_workers=_ints(fake_workers, "--fake-workers"), fake_processes=fake_processes,
                      fake_sessions=fake_sessions, fake_per_worker=_ints(fake_per_worker, "--fake-per-worker"),
                      fake_rollout_s=fake_rollout_ms / 1e3, fake_updates=fake_updates,
                      verify_updates=verify_updates, verify_lead=verify_lead, sections=tuple(sections),
                      fleet_seeds=fleet_seeds, fleet_concurrent=fleet_concurrent, fleet_updates=fleet_updates,
                      fleet_seeds_sequential=min(3, fleet_seeds))
    rep = run_bench(cfg, scaling=_ints(scaling, "--scaling"))
    print()
    print(table(rep))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(rep, indent=1, default=str))
        print(f"\nreport written to {json_out}")
    if plot is not None:
        from pi2_dist.bench.report import plot as draw

        plot.parent.mkdir(parents=True, exist_ok=True)
        draw([rep], plot)
        print(f"figure written to {plot}")


def bench_plot_cmd(
    reports: list[Path] = typer.Argument(..., help="JSON reports of pi2 bench --json"),
    out: Path = typer.Option(Path("docs/img/scaling.png"), "--out", help="PNG to write"),
    md: Optional[Path] = typer.Option(None, "--md", help="also write the reports' tables as markdown"),
) -> None:
    """Draw the scaling figure (rollouts/s and update latency vs workers) from saved bench reports."""
    from pi2_dist.bench.report import plot as draw

    reps = []
    for p in reports:
        try:
            reps.append(json.loads(p.read_text()))
        except (OSError, ValueError) as e:
            fail(f"cannot read report {p}: {e}")
    out.parent.mkdir(parents=True, exist_ok=True)
    draw(reps, out)
    print(f"figure written to {out}")
    if md is not None:
        from pi2_dist.bench.markdown import render

        md.write_text(render(reps))
        print(f"markdown written to {md}")


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_cmd)
    app.command("bench-plot")(bench_plot_cmd)
