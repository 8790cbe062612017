"""``--track mlflow[:URI]`` / ``--track tensorboard[:DIR]`` for ``pi2 run``, ``local``, ``learner`` and
``compare``: the option, its checks, and the tracker that follows the run directory while the
command runs (:mod:`pi2_dist.experiments.tracking`).

A command declares ``track: List[str] = track.option()`` and, once its settings are checked, calls
``track.follow(track, out, ...)``: that checks the targets (one line and exit 2 for a bad one or a
missing extra, before anything is written), starts the tracker, and closes it when the command
ends, with the run's status (FINISHED, FAILED, or KILLED after Ctrl-C), through the command's click
context. :func:`tracking` is the same as a ``with`` block.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator, Optional

import typer

from .common import fail

HELP = ("log the run to mlflow[:URI] (default: SQLite DIR/mlflow.db) or tensorboard[:DIR] (default: DIR/tb); "
        "repeatable; needs pip install -e '.[track]'")


def option():
    """The ``--track`` option (repeatable)."""
    return typer.Option([], "--track", help=HELP)


def _context():
    try:
        from typer._click import globals as g  # typer >= 0.24 vendors click
    except ImportError:  # older typer on the real click
        from click import globals as g
    return g.get_current_context(silent=True)


def make_tracker(specs: list[str], out: Optional[Path], *, compare: bool = False, experiment: Optional[str] = None,
                 params: Optional[dict] = None):
    """A started :class:`~pi2_dist.experiments.tracking.Tracker` for ``--track`` values ``specs``
    (None for none); a bad value, a missing extra or a store that does not open exits with one line."""
    from pi2_dist.experiments import tracking

    if not specs:
        return None
    if out is None:
        fail("--track needs --out DIR (the tracker follows the run directory)")
    try:
        targets = [tracking.parse_target(s) for s in specs]
    except ValueError as e:
        fail(str(e))
    for t in targets:
        gone = tracking.missing(t.kind)
        if gone is not None:
            fail(f"--track {t.kind} needs {gone}: pip install -e '.[track]'")
    tr = tracking.Tracker(Path(out), targets, compare=compare, experiment=experiment, params=params,
                          video=None if compare else render_video)
    try:
        return tr.start()
    except tracking.TrackingError as e:
        fail(str(e))


@contextlib.contextmanager
def tracking(specs: list[str], out: Optional[Path], **kw) -> Iterator[object]:
    """Track the run of the ``with`` block (see :func:`make_tracker`)."""
    from pi2_dist.experiments.tracking import status_of

    tr = make_tracker(specs, out, **kw)
    if tr is None:
        yield None
        return
    try:
        yield tr
    except BaseException as e:
        tr.finish(status_of(e))
        raise
    tr.finish("FINISHED")


def follow(specs: list[str], out: Optional[Path], **kw):
    """Track the rest of the running command: :func:`tracking` entered on its click context."""
    if not specs:
        return None
    ctx = _context()
    if ctx is None:
        raise RuntimeError("track.follow needs a running pi2 command; use track.tracking(...) as a with block")
    return ctx.with_resource(tracking(specs, out, **kw))


def render_video(run_dir: Path, out: Path) -> Optional[Path]:
    """A GIF of the run's final noiseless rollout (``pi2 render``'s), or None when the task has no
    MuJoCo scene."""
    import numpy as np

    from pi2_dist.core import registry

    from .render import render_frames, run_task, write_video

    name = run_task(run_dir)
    if name is None:
        return None
    task = registry.make(name)
    if task.render_spec(task.initial_theta()) is None:
        return None
    theta = np.load(run_dir / "theta.npy", allow_pickle=False)
    frames = render_frames(task, theta)
    write_video(frames, out, 25.0)
    return out
