"""Test-only helpers: tasks registered through ``PI2_PLUGINS`` and the fault scenarios shared by the
fault tests and ``tests/support/faults_table.py``. Nothing here is imported by the package itself."""
