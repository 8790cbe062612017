"""The ``pi2`` command line: thin, it parses flags, builds a typed config and calls a ``run``.

Errors a user can fix (unknown task, bad flag value, unreadable file) print one line and exit 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

import typer

from pi2_dist.commands import COMMAND_MODULES  # noqa: E402

app = typer.Typer(
    name="pi2",
    help="PI² (Policy Improvement with Path Integrals) as a distributed rollout service over Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _mod in COMMAND_MODULES:
    if importlib.util.find_spec(_mod) is not None:
        importlib.import_module(_mod).register(app)


class UserError(Exception):
    """An error the user can fix; printed as one line (no traceback)."""


def main() -> None:  # pragma: no cover - console entry point
    try:
        app()
    except UserError as e:
        print(f"pi2: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":  # pragma: no cover
    main()
