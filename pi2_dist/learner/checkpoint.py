"""Checkpoints of a learner run: the optimizer's state (arrays + JSON meta, no pickle) plus the
learner's own bookkeeping, written atomically (temporary file, then rename) after every update."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

CHECKPOINT = "checkpoint.npz"
_OPT = "opt_"


def save(run_dir: Path, opt_state: dict[str, np.ndarray], learner_meta: dict) -> Path:
    """Write ``run_dir/checkpoint.npz`` atomically; returns its path."""
    path = Path(run_dir) / CHECKPOINT
    tmp = path.with_name(path.name + ".tmp")
    arrays = {_OPT + k: np.asarray(v) for k, v in opt_state.items()}
    arrays["learner_meta"] = np.array(json.dumps(learner_meta))
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)
    return path


def load(run_dir: Path) -> tuple[dict[str, np.ndarray], dict]:
    """``(optimizer state, learner meta)`` from ``run_dir/checkpoint.npz``."""
    path = Path(run_dir) / CHECKPOINT
    with np.load(path, allow_pickle=False) as z:
        opt_state = {k[len(_OPT):]: z[k] for k in z.files if k.startswith(_OPT)}
        meta = json.loads(str(z["learner_meta"])) if "learner_meta" in z.files else {}
    return opt_state, meta
