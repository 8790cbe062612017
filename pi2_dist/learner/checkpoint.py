"""Checkpoints of a learner run: the optimizer's state (arrays + JSON meta, no pickle) plus the
learner's own bookkeeping, written atomically (temporary file, then rename) after every update."""

from __future__ import annotations

import json
import logging
import os
import threading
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
    arrays["learner_meta"] = np.array(_meta_json(path, learner_meta))
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)
    return path


# checkpoint path -> (entries, last key, last value, JSON text so far without its closing brace) of the
# "extra" mapping of the last learner meta written there; the newest few paths
_EXTRA: dict[str, tuple[int, str, object, str]] = {}
_EXTRA_MAX = 16
_EXTRA_LOCK = threading.Lock()


def _entry_json(key: str, value) -> str:
    """One ``"key": value`` entry of a JSON object, as ``json.dumps`` writes it inside the object."""
    return json.dumps(key) + ": " + json.dumps(value)


def _meta_json(path: Path, meta: dict) -> str:
    """``json.dumps(meta)``, the same text. When ``meta`` ends with ``"extra"`` (the learner's per-update
    extras, one entry more per update), that mapping is encoded incrementally: its entries are final
    once written (the learner only appends them, or drops the newest on a rollback), so only the entries
    after the one encoded last for this ``path`` are encoded, onto the cached text of the ones before,
    provided that entry is still in its place (same key, same value object). Otherwise, or for a key
    that is not a string, the mapping is encoded anew."""
    extra = meta.get("extra")
    if not isinstance(extra, dict) or next(reversed(meta)) != "extra":
        return json.dumps(meta)
    key = os.path.abspath(path)
    with _EXTRA_LOCK:
        n, last_key, last_value, text = _EXTRA.pop(key, (0, "", None, "{"))
    new = []
    if n and len(extra) >= n:
        items = reversed(extra.items())
        new = [next(items) for _ in range(len(extra) - n)]
        k, v = next(items)
        if k != last_key or v is not last_value:
            n = 0
    else:
        n = 0
    if n == 0:
        new, text = list(reversed(extra.items())), "{"
    new.reverse()
    if not all(isinstance(k, str) for k, _ in new):
        return json.dumps(meta)
    if new:
        text += (", " if n else "") + ", ".join(_entry_json(k, v) for k, v in new)
        last_key, last_value = new[-1]
    with _EXTRA_LOCK:
        _EXTRA[key] = (len(extra), last_key, last_value, text)
        while len(_EXTRA) > _EXTRA_MAX:
            del _EXTRA[next(iter(_EXTRA))]
    rest = json.dumps({k: v for k, v in meta.items() if k != "extra"})
    return (rest[:-1] + ", " if len(meta) > 1 else "{") + '"extra": ' + text + "}}"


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
