"""Run-directory files shared by the in-process and distributed learners."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from pi2_dist.optim.optimizer import CurveRow


def write_curve(path: Path, curve: list[CurveRow], extra: dict[int, dict] | None = None) -> None:
    """``curve.csv``: ``update,rollouts,cost`` first, then σ, the task's metrics and any extras."""
    metric_names = sorted({k for r in curve for k in r.metrics})
    extra_names = sorted({k for e in (extra or {}).values() for k in e})
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["update", "rollouts", "cost", "sigma", "n_used", *metric_names, *extra_names])
        for r in curve:
            e = (extra or {}).get(r.update, {})
            w.writerow([r.update, r.rollouts, repr(float(r.cost)), repr(float(r.sigma)), r.n_used,
                        *[repr(float(r.metrics.get(k, math.nan))) for k in metric_names],
                        *[e.get(k, "") for k in extra_names]])
    tmp.replace(path)


def read_curve(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        return [{k: float(v) if v not in ("",) else math.nan for k, v in row.items()} for row in csv.DictReader(f)]
