"""The ``pi2`` command line: thin, it parses flags, builds a typed config and calls a ``run``.

Errors a user can fix (unknown task, bad flag value, unreadable file) print one line and exit 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import PurePath
from typing import get_args, get_origin

import typer
from typer.core import TyperCommand, TyperGroup

#: command groups, each a module with ``register(app)``, registered in this order
COMMAND_MODULES = (
    "pi2_dist.cli.core",  # tasks, run
    "pi2_dist.cli.service",  # router, worker, learner, local
    "pi2_dist.cli.compare",  # compare, table, sweep, plot
    "pi2_dist.cli.render",  # render
    "pi2_dist.cli.bench",  # bench, bench-plot
    "pi2_dist.cli.status",  # status
    "pi2_dist.cli.tasks_cmd",  # new-task, check-task
    "pi2_dist.cli.report",  # report
    "pi2_dist.cli.conformance",  # conformance
)

def _value_hint(param, ctx=None) -> str | None:
    """What the help shows after an option instead of typer's ``<int>``-style tag: nothing for a
    flag or an argument (its name says it), the option's ``metavar`` when it sets one, else ``N``
    (integer), ``X`` (number), ``PATH`` or ``TEXT``, with ``...`` when it may be repeated."""
    if getattr(param, "param_type_name", "option") != "option" or getattr(param, "is_flag", False) \
            or getattr(param, "count", False):
        return None
    if param.metavar is not None:
        return param.metavar
    ann = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    many = get_origin(ann) is list
    if many:
        ann = (get_args(ann) or (str,))[0]
    hint = {int: "N", float: "X"}.get(ann) or ("PATH" if isinstance(ann, type) and issubclass(ann, PurePath) else "TEXT")
    return hint + ("..." if many else "")


class _PlainHelp:
    """Help without the type column's tags: each parameter's ``display_type_rich`` (what typer
    prints there, for rich and plain help alike) gives :func:`_value_hint` instead."""

    def format_help(self, ctx, formatter):
        for p in self.get_params(ctx):
            p.display_type_rich = lambda ctx=None, p=p: _value_hint(p, ctx)
        return super().format_help(ctx, formatter)


class _PlainHelpCommand(_PlainHelp, TyperCommand):
    pass


class _PlainHelpGroup(_PlainHelp, TyperGroup):
    pass


class _App(typer.Typer):
    """The ``pi2`` app: every command registered on it (by any module) prints help without tags."""

    def command(self, name=None, *, cls=None, **kw):
        return super().command(name, cls=cls or _PlainHelpCommand, **kw)


app = _App(
    cls=_PlainHelpGroup,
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
