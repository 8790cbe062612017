"""Pure numpy, the floor everything stands on: the PI² update of Table I (:mod:`.pi2`), noise from seeds
(:mod:`.noise`), DMP policies (:mod:`.dmp`), the task interface (:mod:`.task`) and the task registry
(:mod:`.registry`, fed by ``pi2_dist.tasks`` entry points and ``PI2_PLUGINS``).

Nothing under ``pi2_dist.core`` imports Zenoh or MuJoCo (an import-linter contract in pyproject.toml).
"""
