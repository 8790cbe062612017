"""Run-directory files shared by the in-process and distributed learners."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from .base import CurveRow


def write_curve(path: Path, curve: list[CurveRow], columns: dict[int, dict] | None = None) -> None:
    """``curve.csv``: ``update,rollouts,cost`` first, then σ, the task's metrics, and ``columns``:
    update → more named values of that row (the distributed learner's wall-clock timing)."""
    metric_names = sorted({k for r in curve for k in r.metrics})
    column_names = sorted({k for values in (columns or {}).values() for k in values})
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["update", "rollouts", "cost", "sigma", "n_used", *metric_names, *column_names])
        for r in curve:
            values = (columns or {}).get(r.update, {})
            w.writerow([r.update, r.rollouts, repr(float(r.cost)), repr(float(r.sigma)), r.n_used,
                        *[repr(float(r.metrics.get(k, math.nan))) for k in metric_names],
                        *[values.get(k, "") for k in column_names]])
    tmp.replace(path)


def read_curve(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        return [{k: float(v) if v not in ("",) else math.nan for k, v in row.items()} for row in csv.DictReader(f)]
