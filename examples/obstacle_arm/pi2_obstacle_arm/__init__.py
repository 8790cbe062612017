"""pi2-dist example task ``arm-obstacle`` (docs/tasks.md); registered by the entry point in
``pyproject.toml``."""
