"""The ``pi2`` command line: thin, it parses flags, builds a typed config and calls a ``run``.

Errors a user can fix (unknown task, bad flag value, unreadable file) print one line and exit 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

import typer

#: command groups, each a module with ``register(app)``, registered in this order
COMMAND_MODULES = (
    "pi2_dist.cli.core",  # tasks, run
    "pi2_dist.cli.service",  # router, worker, learner, local
    "pi2_dist.cli.compare",  # compare, table, sweep, plot
    "pi2_dist.cli.render",  # render
    "pi2_dist.cli.bench",  # bench, bench-plot
    "pi2_dist.cli.conformance",  # conformance
)

app = typer.Typer(
    name="pi2",
    help="PI² (Policy Improvement with Path Integrals) as a distributed rollout service over Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _mod in COMMAND_MODULES:
    importlib.import_module(_mod).register(app)


class UserError(Exception):
    """An error the user can fix; printed as one line (no traceback)."""


def _click_exceptions():
    """The click exception classes typer uses (typer >= 0.24 vendors click as ``typer._click``)."""
    try:
        from typer._click import exceptions as cx  # type: ignore[attr-defined]
    except ImportError:  # older typer on the real click
        from click import exceptions as cx
    return cx


def main() -> None:  # pragma: no cover - console entry point
    """Console entry point: usage errors (unknown flag, bad value) become one line, exit 2."""
    cx = _click_exceptions()
    try:
        rv = app(standalone_mode=False)
    except UserError as e:
        print(f"pi2: error: {e}", file=sys.stderr)
        sys.exit(2)
    except cx.NoArgsIsHelpError as e:  # `pi2 CMD` without its required arguments: the help text
        print(e.ctx.get_help() if getattr(e, "ctx", None) else str(e))
        sys.exit(0)
    except cx.UsageError as e:
        ctx = getattr(e, "ctx", None)
        cmd = ctx.command_path if ctx is not None else "pi2"
        print(f"pi2: error: {e.format_message()} (see `{cmd} --help`)", file=sys.stderr)
        sys.exit(2)
    except cx.ClickException as e:
        print(f"pi2: error: {e.format_message()}", file=sys.stderr)
        sys.exit(e.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        print("pi2: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
