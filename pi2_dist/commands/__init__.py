"""CLI command groups. Each module here defines ``register(app: typer.Typer)``; ``pi2_dist.cli``
calls them in the order of ``COMMAND_MODULES`` (modules that do not exist yet are skipped)."""

COMMAND_MODULES = (
    "pi2_dist.commands.core",  # tasks, run
    "pi2_dist.commands.service",  # router, worker, learner, local
    "pi2_dist.commands.compare",  # compare, plot
    "pi2_dist.commands.render",  # render
    "pi2_dist.commands.bench",  # bench
)
