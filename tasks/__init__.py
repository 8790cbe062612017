"""The built-in tasks, one module per family; each registers its tasks with
:mod:`pi2_dist.core.registry` on import, and is named by a ``pi2_dist.tasks`` entry point in
``pyproject.toml`` (the registry imports the modules through those entry points)."""
