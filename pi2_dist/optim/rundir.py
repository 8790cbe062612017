"""Run-directory files shared by the in-process and distributed learners."""

from __future__ import annotations

import csv
import io
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from .base import CurveRow

_HEAD = ("update", "rollouts", "cost", "sigma", "n_used")


def _row_cells(r: CurveRow, metric_names, e: dict, extra_names) -> list:
    """One row of curve.csv: the row's fields, its metrics (NaN if absent) and its extras ('' if absent)."""
    return [r.update, r.rollouts, repr(float(r.cost)), repr(float(r.sigma)), r.n_used,
            *[repr(float(r.metrics.get(k, math.nan))) for k in metric_names],
            *[e.get(k, "") for k in extra_names]]


@dataclass
class _Written:
    """What :func:`write_curve` last left in one file: enough to append to it without reading it."""

    stat: tuple[int, int, int]  # (inode, size, mtime in ns) of the file right after the write
    n: int  # rows in the file
    last: CurveRow | None  # the last of them (compared by identity)
    last_extra: dict | None  # its extras as given (by identity)
    n_extra: int  # entries of ``extra`` at the write
    metric_names: tuple[str, ...]
    extra_names: tuple[str, ...]


_WRITTEN: dict[str, _Written] = {}  # absolute path -> the file as last written; the newest few paths
_WRITTEN_MAX = 16
_LOCK = threading.Lock()


def _stat(path: Path) -> tuple[int, int, int]:
    st = os.stat(path)
    return st.st_ino, st.st_size, st.st_mtime_ns


def write_curve(path: Path, curve: list[CurveRow], columns: dict[int, dict] | None = None) -> None:
    """``curve.csv``: ``update,rollouts,cost`` first, then σ, the task's metrics, and ``columns``:
    update → more named values of that row (the distributed learner's wall-clock timing; the columns
    are the union over all rows).

    Called again for the same file with the same curve grown by some rows, it appends those rows
    (O(1) per update over a run instead of rewriting all of them). Rows and their extras are taken as
    final once written, as the learners keep them: the file is appended to only if it is still the
    one this process wrote last (same inode, size and mtime), the curve still holds the last row
    written (the same object) with the same values object, ``columns`` grew only by entries of the new
    rows, and those bring no new column. Otherwise (a resumed or rolled-back run, a new column, a file
    written by someone else) the whole file is written anew, to a temporary file renamed over it.
    Either way the bytes are those of a whole rewrite. An append that fails is cut back off (the file
    as before, written anew next time).
    """
    extra = columns or {}
    key = os.path.abspath(path)
    with _LOCK:
        w = _WRITTEN.pop(key, None)
    new = _appendable(w, path, curve, extra) if w is not None else None
    if new is None:
        w = _write_all(path, curve, extra)
    else:
        _append(path, w, curve, extra, new)
    with _LOCK:
        _WRITTEN[key] = w
        while len(_WRITTEN) > _WRITTEN_MAX:
            del _WRITTEN[next(iter(_WRITTEN))]


def _appendable(w: _Written, path: Path, curve: list[CurveRow], extra: dict) -> list[dict] | None:
    """The extras of the rows after ``w.n`` (``{}`` for none) if appending them gives the bytes of a
    whole rewrite under :func:`write_curve`'s rules, else None."""
    if len(curve) < w.n or (w.n and (curve[w.n - 1] is not w.last or extra.get(w.last.update) is not w.last_extra)):
        return None
    try:
        if _stat(path) != w.stat:
            return None
    except OSError:
        return None
    got = [extra.get(r.update) for r in curve[w.n:]]
    if len(extra) != w.n_extra + sum(e is not None for e in got):
        return None
    metrics, extras = set(w.metric_names), set(w.extra_names)
    for r, e in zip(curve[w.n:], got):
        if not metrics.issuperset(r.metrics) or (e is not None and not extras.issuperset(e)):
            return None
    return [e or {} for e in got]


def _write_all(path: Path, curve: list[CurveRow], extra: dict) -> _Written:
    metric_names = tuple(sorted({k for r in curve for k in r.metrics}))
    extra_names = tuple(sorted({k for e in extra.values() for k in e}))
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*_HEAD, *metric_names, *extra_names])
        for r in curve:
            w.writerow(_row_cells(r, metric_names, extra.get(r.update, {}), extra_names))
    tmp.replace(path)
    last = curve[-1] if curve else None
    return _Written(_stat(path), len(curve), last, extra.get(last.update) if last else None, len(extra),
                    metric_names, extra_names)


def _append(path: Path, w: _Written, curve: list[CurveRow], extra: dict, new_extras: list[dict]) -> None:
    """Append ``curve[w.n:]`` to the file and bring ``w`` up to date (in place)."""
    buf = io.StringIO(newline="")
    cw = csv.writer(buf)
    for r, e in zip(curve[w.n:], new_extras):
        cw.writerow(_row_cells(r, w.metric_names, e, w.extra_names))
    size = w.stat[1]
    try:
        with open(path, "a", newline="") as f:
            f.write(buf.getvalue())
    except BaseException:
        try:
            os.truncate(path, size)  # no half-written row; the next call writes the file anew
        except OSError:
            pass
        raise
    w.stat, w.n, w.n_extra = _stat(path), len(curve), len(extra)
    if curve:
        w.last = curve[-1]
        w.last_extra = extra.get(w.last.update)


def read_curve(path: Path) -> list[dict[str, float]]:
    """The rows of ``curve.csv`` as floats ('' reads as NaN). A last line without its line end (a row
    being appended right now) is left out."""
    with open(path, newline="") as f:
        text = f.read()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return [{k: float(v) if v not in ("",) else math.nan for k, v in row.items()}
            for row in csv.DictReader(io.StringIO(text, newline=""))]
