"""Checkpoints of a learner run: the optimizer's state (arrays + JSON meta, no pickle) plus the
learner's own bookkeeping, written atomically (temporary file, then rename) after every update."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np

CHECKPOINT = "checkpoint.npz"
_log = logging.getLogger("pi2.learner")
_OPT = "opt_"


class NonFiniteState(ValueError):
    """An optimizer state holding NaN or ±inf: never written, never resumed from."""


def nonfinite(opt_state: dict[str, np.ndarray]) -> str:
    """The names of the state's float arrays that hold a non-finite value, as text ('' if none)."""
    bad = [k for k, v in opt_state.items()
           if isinstance(v, np.ndarray) and v.dtype.kind == "f" and not np.all(np.isfinite(v))]
    return ", ".join(bad)


def save(run_dir: Path, opt_state: dict[str, np.ndarray], learner_meta: dict) -> Path:
    """Write ``run_dir/checkpoint.npz`` atomically; returns its path. A state with a non-finite
    array is refused (:class:`NonFiniteState`): the checkpoint on disk stays the last good one."""
    bad = nonfinite({k: np.asarray(v) for k, v in opt_state.items()})
    if bad:
        raise NonFiniteState(f"not saving a checkpoint whose {bad} is not finite")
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
    bad = nonfinite(opt_state)
    if bad:
        raise NonFiniteState(f"{path}: its {bad} is not finite (written before such states were refused); "
                             "it cannot be resumed — start the run again")
    return opt_state, meta


class BackgroundWriter:
    """Runs file writes on one background thread, so the next update's rollouts overlap them.

    Jobs run in order; a job superseded by a newer one before it started is skipped (each
    checkpoint supersedes the previous one). ``min_interval``: seconds between the starts of two
    jobs (a burst of fast updates is written as its newest one), except when flushing or closing.
    :meth:`flush` runs the pending job now, waits for it and re-raises its error, if any.
    """

    def __init__(self, min_interval: float = 0.0) -> None:
        import threading

        self.min_interval = float(min_interval)
        self._cv = threading.Condition()
        self._job = None
        self._last = float("-inf")  # monotonic start of the last job
        self._flushing = 0
        self._busy = False
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="pi2-writer", daemon=True)
        self._thread.start()

    def submit(self, job) -> None:
        with self._cv:
            self._job = job
            self._cv.notify_all()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._closed:
                    self._cv.wait()
                if self._job is None:
                    return
                while not self._closed and not self._flushing and time.monotonic() < self._last + self.min_interval:
                    self._cv.wait(self._last + self.min_interval - time.monotonic())
                job, self._job, self._busy = self._job, None, True
                self._last = time.monotonic()
            try:
                job()
                self._error = None  # a later job succeeded: the files are current again
            except BaseException as e:  # logged now; flush() re-raises it if no later job succeeds
                self._error = e
                _log.error("writing the run directory failed (retried with the next checkpoint): %s: %s",
                           type(e).__name__, e)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def flush(self) -> None:
        with self._cv:
            self._flushing += 1
            self._cv.notify_all()
            try:
                while self._job is not None or self._busy:
                    self._cv.wait()
            finally:
                self._flushing -= 1
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    def close(self) -> None:
        """Flush (re-raising the last job's error) and stop the thread in any case."""
        try:
            self.flush()
        finally:
            with self._cv:
                self._closed = True
                self._cv.notify_all()
            self._thread.join(5.0)
