"""Test-only helpers: tasks registered through ``PI2_PLUGINS``, the fault scenarios shared by the
fault tests and ``tests/support/faults_table.py``, and the oracles the fast paths are tested against
(``references.py``, ``scheduler_reference.py``). Nothing here is imported by the package itself."""
