"""Experiment tracking that follows a run directory: MLflow and TensorBoard (the ``track`` extra).

A :class:`Tracker` never touches a learner: a thread reads what the run writes anyway and logs it.

- ``curve.csv``: every row, as it appears, becomes one step (the row's ``update``) of one metric per
  column (cost, sigma, n_used, the task's metrics such as via_error, the distributed learner's
  wall-clock columns), each value parsed from the file's text with ``float`` (the file holds
  ``repr`` of the float64, so the logged value is the learner's bit for bit); where the row has
  ``update_s``, also ``rollouts_per_s`` (the rollouts the row adds to the one before / ``update_s``).
  A file rewritten with other rows (a rollback replayed) is logged again from the first row that
  differs. A resumed run (``--resume`` with ``--track``) is a new tracked run that logs every row.
- ``config.toml`` ([run]: ``pi2 run``, ``pi2 learner``, ``pi2 local``) or ``run.json`` (a compare
  seed) becomes the run's parameters, with the optimizer's settings as ``opt.<name>``.
- At the end: the totals the learner's checkpoint keeps (rollouts reassigned, rollbacks, results
  dropped, workers quarantined) as ``run/...`` metrics, ``pi2 plot``'s figures and, given a
  ``video`` function, the rollout's video, as artifacts (TensorBoard: as images).

A compare directory (``compare=True``) becomes one parent run with one nested child per
``<algo>/seed<k>`` directory, found as they appear (MLflow: ``mlflow.parentRunId``; TensorBoard:
a subdirectory ``<algo>/seed<k>`` of the log directory per child).

MLflow stores what it is given as float64 except ±inf, which its SQL store keeps as ±1.797…e308;
NaN stays NaN. TensorBoard scalars are written as float64 tensors (its ``simple_value`` is float32):
read them with ``EventAccumulator(..., size_guidance={"tensors": 0}).Tensors(tag)``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("pi2.track")

KINDS = ("mlflow", "tensorboard")
#: the module each kind imports, and what the ``track`` extra installs for it
NEEDS = {"mlflow": ("mlflow", "sqlalchemy", "alembic"), "tensorboard": ("tensorboard",)}
STATUSES = ("FINISHED", "FAILED", "KILLED")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


class TrackingError(RuntimeError):
    """A tracking target that cannot be used (bad URI, store that does not open)."""


@dataclass(frozen=True)
class Target:
    """One ``--track`` value: ``kind`` (mlflow or tensorboard) and where (None: the default)."""

    kind: str
    where: str | None = None


def parse_target(text: str) -> Target:
    """``mlflow``, ``mlflow:URI``, ``tensorboard`` or ``tensorboard:DIR`` (ValueError otherwise)."""
    kind, sep, where = text.partition(":")
    if kind not in KINDS:
        raise ValueError(f"--track {text!r}: want mlflow[:URI] or tensorboard[:DIR]")
    if sep and not where.strip():
        raise ValueError(f"--track {text!r}: nothing after the colon (give a URI or directory, or drop the colon)")
    return Target(kind, where.strip() if sep else None)


def missing(kind: str) -> str | None:
    """The first module ``kind`` needs that does not import (None: all do)."""
    import importlib

    for mod in NEEDS[kind]:
        try:
            importlib.import_module(mod)
        except ImportError:
            return mod
    return None


def mlflow_uri(where: str | None, run_dir: Path) -> str:
    """The tracking URI of a target: the default is a SQLite store ``DIR/mlflow.db``; a URI with a
    scheme (``sqlite:``, ``http:``, ``file:`` …) is MLflow's; a bare path names a SQLite file."""
    if where is None:
        return f"sqlite:///{(Path(run_dir) / 'mlflow.db').resolve()}"
    if _SCHEME.match(where) and not re.match(r"^[A-Za-z]:[\\/]", where):
        return where
    return f"sqlite:///{Path(where).expanduser().resolve()}"


def tensorboard_dir(where: str | None, run_dir: Path) -> Path:
    return Path(where).expanduser() if where is not None else Path(run_dir) / "tb"


# --- reading the run directory --------------------------------------------------------------------
def read_rows(path: Path) -> tuple[list[str], list[tuple[str, ...]]]:
    """Header and rows of a ``curve.csv`` as text; a last line without its line end (a row being
    written now) is left out."""
    try:
        with open(path, newline="") as f:
            text = f.read()
    except FileNotFoundError:
        return [], []
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(text, newline="")))
    if not rows:
        return [], []
    return rows[0], [tuple(r) for r in rows[1:] if r]


def row_metrics(header: list[str], row: tuple[str, ...], prev: tuple[str, ...] | None) -> tuple[int, dict[str, float]]:
    """``(step, metrics)`` of one curve row: every column but ``update`` that holds a number (an empty
    cell, an extra the row lacks, is left out), and ``rollouts_per_s`` where ``update_s`` is given."""
    cells = dict(zip(header, row))
    step = int(cells["update"])
    out: dict[str, float] = {}
    for k, v in cells.items():
        if k == "update" or v == "":
            continue
        try:
            out[k] = float(v)
        except ValueError:
            continue
    dt = out.get("update_s")
    if dt is not None and dt > 0 and "rollouts" in out and prev is not None:
        out["rollouts_per_s"] = (out["rollouts"] - float(dict(zip(header, prev))["rollouts"])) / dt
    return step, out


def _scalar(v) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v)


def flat_params(params) -> dict[str, str]:
    """Parameters as text: a dataclass (a compare's config) as its fields, nested mappings as
    ``key.sub``; the output directory is left out (it is the run's place, not a setting)."""
    import dataclasses

    if params is None:
        return {}
    if dataclasses.is_dataclass(params) and not isinstance(params, type):
        params = dataclasses.asdict(params)
    out: dict[str, str] = {}

    def put(prefix: str, v) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                put(f"{prefix}.{k}" if prefix else str(k), x)
        elif prefix != "out":
            out[prefix] = _scalar(v)

    put("", dict(params))
    return out


def run_params(run_dir: Path) -> dict[str, str] | None:
    """Parameters of a run directory (None while it names no task yet): ``config.toml``'s [run] table
    (and its other tables as ``<table>.<key>``) or a compare seed's ``run.json``; the optimizer's
    settings as ``opt.<name>``."""
    d = Path(run_dir)
    params: dict[str, str] = {}
    settings: dict | None = None
    toml = d / "config.toml"
    meta = d / "run.json"
    if toml.is_file():
        import tomllib

        try:
            doc = tomllib.loads(toml.read_text())
        except (OSError, ValueError):
            return None
        run = doc.get("run", {})
        if not isinstance(run, dict) or "task" not in run:
            return None
        params.update({k: _scalar(v) for k, v in run.items() if not isinstance(v, dict)})
        for table, body in doc.items():
            if table != "run" and isinstance(body, dict):
                params.update({f"{table}.{k}": _scalar(v) for k, v in body.items() if not isinstance(v, dict)})
        settings = _settings_of(run)
    elif meta.is_file():
        try:
            doc = json.loads(meta.read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(doc, dict) or "task" not in doc:
            return None
        params.update({k: _scalar(doc[k]) for k in ("task", "algo", "seed") if k in doc})
        settings = doc.get("settings") if isinstance(doc.get("settings"), dict) else None
    else:
        return None
    for k, v in (settings or {}).items():
        params[f"opt.{k}"] = _scalar(v)
    return params


def _settings_of(run: dict) -> dict | None:
    """The settings the run's optimizer runs with (what :func:`make_optimizer` makes of the [run] table)."""
    from pi2_dist.core import registry
    from pi2_dist.optim.factory import make_optimizer

    try:
        task = registry.make(run["task"])
        opt = make_optimizer(run.get("algo", "pi2"), task, n_updates=run["updates"], n_rollouts=run["rollouts"],
                             n_reuse=run.get("reuse", 0), seed=run.get("seed", 0),
                             noise_mode=run.get("noise", "rollout"), annealing=run.get("annealing", "linear"))
        return opt.settings()
    except Exception as e:  # noqa: BLE001 - parameters are a courtesy: a run they cannot describe still logs
        log.debug("no optimizer settings for %s: %s", run.get("task"), e)
        return None


def run_totals(run_dir: Path) -> dict[str, float]:
    """What the learner's checkpoint keeps of the run as a whole: rollouts reassigned, rollbacks,
    results dropped (all reasons), workers quarantined, rollouts checked and mismatches."""
    path = Path(run_dir) / "checkpoint.npz"
    if not path.is_file():
        return {}
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["learner_meta"])) if "learner_meta" in z.files else {}
    except (OSError, ValueError, KeyError):
        return {}
    out: dict[str, float] = {}
    for k in ("reassigned", "rollbacks", "rollouts_run"):
        if isinstance(meta.get(k), (int, float)):
            out[f"run/{k}"] = float(meta[k])
    dropped = meta.get("dropped")
    if isinstance(dropped, dict):
        out["run/dropped"] = float(sum(v for v in dropped.values() if isinstance(v, (int, float))))
    verify = meta.get("verify")
    if isinstance(verify, dict):
        out["run/quarantined"] = float(len(verify.get("quarantined") or {}))
        for k in ("checked", "mismatches"):
            if isinstance(verify.get(k), (int, float)):
                out[f"run/verify_{k}"] = float(verify[k])
    return out


# --- the stores -----------------------------------------------------------------------------------
class MlflowSink:
    """Runs in one MLflow experiment (named after the task) at one tracking URI."""

    name = "mlflow"

    def __init__(self, uri: str, experiment: str, run_dir: Path) -> None:
        from mlflow import MlflowClient

        for name in ("mlflow", "alembic"):  # creating the store's tables is no news (after the import:
            logging.getLogger(name).setLevel(logging.WARNING)  # it sets mlflow's own level)

        self.uri = uri
        try:
            self.client = MlflowClient(tracking_uri=uri)
            exp = self.client.get_experiment_by_name(experiment)
            if exp is None:
                art = None
                if uri.startswith("sqlite:///"):  # artifacts beside the database file
                    art = (Path(uri[len("sqlite:///"):]).parent / "mlartifacts").resolve().as_uri()
                self.experiment_id = self.client.create_experiment(experiment, artifact_location=art)
            else:
                self.experiment_id = exp.experiment_id
        except Exception as e:  # noqa: BLE001 - MLflow raises many kinds; the user gets one line
            raise TrackingError(f"--track mlflow:{uri}: {_first_line(e)}") from e

    def open_run(self, key: str, name: str, parent) -> str:
        from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

        tags = {"pi2.run_dir": key}
        if parent is not None:
            tags[MLFLOW_PARENT_RUN_ID] = parent
        return self.client.create_run(self.experiment_id, run_name=name, tags=tags).info.run_id

    def params(self, run: str, params: dict[str, str]) -> None:
        from mlflow.entities import Param

        items = [Param(k, v[:6000]) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(run, params=items[i:i + 100])

    def metrics(self, run: str, rows: list[tuple[int, dict[str, float]]]) -> None:
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        items = [Metric(k, v, ts, step) for step, m in rows for k, v in m.items()]
        for i in range(0, len(items), 1000):
            self.client.log_batch(run, metrics=items[i:i + 1000])

    def tag(self, run: str, key: str, value: str) -> None:
        self.client.set_tag(run, key, value)

    def rewind(self, run: str, step: int) -> None:
        """The rows from ``step`` on are logged again: MLflow keeps both, the newer by timestamp."""
        self.client.set_tag(run, "pi2.relogged_from_update", str(step))

    def artifacts(self, run: str, files: list[Path], subdir: str, step: int) -> None:
        for f in files:
            self.client.log_artifact(run, str(f), artifact_path=subdir)

    def close_run(self, run: str, status: str) -> None:
        self.client.set_terminated(run, status)

    def close(self) -> None:
        pass


class TensorBoardSink:
    """One event file per run under ``root`` (a compare child: ``root/<algo>/seed<k>``)."""

    name = "tensorboard"

    def __init__(self, root: Path) -> None:
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.plugins.scalar import metadata as scalar_md
        from tensorboard.plugins.text import metadata as text_md
        from tensorboard.summary.writer.event_file_writer import EventFileWriter
        from tensorboard.util import tensor_util

        self.root = Path(root)
        self._ev, self._pb, self._tu, self._writer = event_pb2, summary_pb2, tensor_util, EventFileWriter
        self._scalar_md = scalar_md.create_summary_metadata(display_name="", description="")
        self._text_md = text_md.create_summary_metadata(display_name="", description="")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise TrackingError(f"--track tensorboard:{root}: {e}") from e
        if not os.access(self.root, os.W_OK):
            raise TrackingError(f"--track tensorboard:{root}: not writable")

    def open_run(self, key: str, name: str, parent):
        w = self._writer(str(self.root / key if key else self.root), max_queue_size=64, flush_secs=5)
        self._start(w, 0)  # the session's start: a later one (see rewind) then marks a restart
        return w

    def _start(self, w, step: int) -> None:
        w.add_event(self._ev.Event(wall_time=time.time(), step=int(step),
                                   session_log=self._ev.SessionLog(status=self._ev.SessionLog.START)))

    def _emit(self, w, step: int, values: list) -> None:
        w.add_event(self._ev.Event(wall_time=time.time(), step=int(step), summary=self._pb.Summary(value=values)))

    def params(self, w, params: dict[str, str]) -> None:
        table = "| parameter | value |\n|---|---|\n" + "".join(f"| {k} | {v} |\n" for k, v in params.items())
        t = self._tu.make_tensor_proto(table.encode())
        self._emit(w, 0, [self._pb.Summary.Value(tag="config", metadata=self._text_md, tensor=t)])
        w.flush()

    def metrics(self, w, rows: list[tuple[int, dict[str, float]]]) -> None:
        import numpy as np

        for step, m in rows:
            self._emit(w, step, [self._pb.Summary.Value(tag=k, metadata=self._scalar_md,
                                                        tensor=self._tu.make_tensor_proto(np.float64(v)))
                                 for k, v in m.items()])
        w.flush()

    def tag(self, w, key: str, value: str) -> None:
        pass

    def rewind(self, w, step: int) -> None:
        """The rows from ``step`` on are logged again: a session start at ``step`` makes TensorBoard's
        readers drop the events of that step and after."""
        self._start(w, step)

    def artifacts(self, w, files: list[Path], subdir: str, step: int) -> None:
        for f in files:
            if f.suffix.lower() not in (".png", ".gif"):
                continue
            size = _image_size(f)
            if size is None:
                continue
            img = self._pb.Summary.Image(width=size[0], height=size[1], colorspace=3, encoded_image_string=f.read_bytes())
            self._emit(w, step, [self._pb.Summary.Value(tag=f"{subdir}/{f.stem}", image=img)])
        w.flush()

    def close_run(self, w, status: str) -> None:
        w.close()

    def close(self) -> None:
        pass


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a PNG or GIF from its header."""
    head = path.read_bytes()[:32]
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:4] == b"GIF8":
        return int.from_bytes(head[6:8], "little"), int.from_bytes(head[8:10], "little")
    return None


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


# --- following a run directory --------------------------------------------------------------------
class _Followed:
    """One run directory and its run in every store."""

    def __init__(self, run_dir: Path, key: str, name: str, sinks: list, parents: list | None,
                 params: dict[str, str] | None = None) -> None:
        self.dir, self.key, self.sinks = Path(run_dir), key, sinks
        self.handles = [s.open_run(key, name, p) for s, p in zip(sinks, parents or [None] * len(sinks))]
        self.logged: list[tuple[str, ...]] = []
        self.header: list[str] = []
        self.stat: tuple | None = None
        self.meta_stat: tuple | None = None
        self.params: dict[str, str] = {}
        self.done = False
        if params:
            self._params(params)

    def _params(self, params: dict[str, str]) -> None:
        new = {k: v for k, v in params.items() if k not in self.params}
        if new:
            for s, h in zip(self.sinks, self.handles):
                s.params(h, new)
            self.params.update(new)

    def _meta_stat(self) -> tuple:
        out = []
        for name in ("config.toml", "run.json"):
            try:
                st = os.stat(self.dir / name)
                out.append((st.st_ino, st.st_size, st.st_mtime_ns))
            except OSError:
                out.append(None)
        return tuple(out)

    def poll(self) -> None:
        meta = self._meta_stat()
        if meta != self.meta_stat:  # parameters: read again only when their files change
            p = run_params(self.dir)
            if p:
                self._params(p)
            self.meta_stat = meta
        path = self.dir / "curve.csv"
        try:
            st = os.stat(path)
        except OSError:
            return
        stat = (st.st_ino, st.st_size, st.st_mtime_ns)
        if stat == self.stat:
            return
        header, rows = read_rows(path)
        self.stat = stat
        if not header or "update" not in header:
            return
        i = 0 if header != self.header else next(
            (j for j, (a, b) in enumerate(zip(rows, self.logged)) if a != b), min(len(rows), len(self.logged)))
        new = rows[i:]
        if not new:
            self.logged = rows
            return
        if i < len(self.logged):
            for s, h in zip(self.sinks, self.handles):
                s.rewind(h, int(dict(zip(header, rows[i]))["update"]))
        batch = [row_metrics(header, r, rows[j - 1] if j > 0 else None) for j, r in enumerate(rows) if j >= i]
        for s, h in zip(self.sinks, self.handles):
            s.metrics(h, batch)
        self.header, self.logged = header, rows

    @property
    def last_step(self) -> int:
        return int(dict(zip(self.header, self.logged[-1]))["update"]) if self.logged else 0

    def finish(self, status: str, figures: list[Path], video: Path | None) -> None:
        self.poll()
        totals = run_totals(self.dir)
        for s, h in zip(self.sinks, self.handles):
            try:
                if totals:
                    s.metrics(h, [(self.last_step, totals)])
                if figures:
                    s.artifacts(h, figures, "figures", self.last_step)
                if video is not None:
                    s.artifacts(h, [video], "video", self.last_step)
                if isinstance(s, MlflowSink):
                    files = [self.dir / n for n in ("curve.csv", "config.toml", "run.json", "rollouts.csv", "compare.json")]
                    s.artifacts(h, [f for f in files if f.is_file()], "run", self.last_step)
            finally:
                s.close_run(h, status)
        self.done = True


class Tracker:
    """Follows ``run_dir`` (a run, or with ``compare=True`` a compare directory) into ``targets``.

    :meth:`start` opens the stores and the run(s) and starts the thread (``interval`` s between
    looks at the directory); :meth:`finish` logs what is left, the artifacts, and closes the runs
    with ``status`` (FINISHED, FAILED or KILLED). ``video(run_dir, out_path)`` makes a video of a
    single run (None: none); ``plots=False`` logs no figures. ``experiment`` names the MLflow
    experiment (default ``pi2``); ``params`` are logged on the top run at once (a compare's
    settings)."""

    def __init__(self, run_dir: Path, targets: list[Target], *, compare: bool = False, experiment: str | None = None,
                 params: dict | None = None, video: Callable[[Path, Path], Path | None] | None = None,
                 plots: bool = True, interval: float = 0.5) -> None:
        self.dir = Path(run_dir)
        self.targets = list(targets)
        self.compare = compare
        self.experiment = experiment or "pi2"
        self.params = flat_params(params)
        self.video, self.plots, self.interval = video, plots, float(interval)
        self.sinks: list = []
        self.top: _Followed | None = None
        self.children: dict[str, _Followed] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._warned = False

    def _sink(self, t: Target):
        if t.kind == "mlflow":
            return MlflowSink(mlflow_uri(t.where, self.dir), self.experiment, self.dir)
        return TensorBoardSink(tensorboard_dir(t.where, self.dir))

    def start(self) -> "Tracker":
        self.sinks = [self._sink(t) for t in self.targets]
        name = self.dir.resolve().name
        self.top = _Followed(self.dir, "", name, self.sinks, None, self.params)
        if self.compare:
            for s, h in zip(self.sinks, self.top.handles):
                s.tag(h, "pi2.kind", "compare")
        self._thread = threading.Thread(target=self._loop, name="pi2-track", daemon=True)
        self._thread.start()
        return self

    # the thread
    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self._poll()

    def _poll(self) -> None:
        with self._lock:
            try:
                if self.compare:
                    self._discover()
                    for c in self.children.values():
                        if not c.done:
                            c.poll()
                else:
                    self.top.poll()
            except Exception as e:  # noqa: BLE001 - tracking never stops a run; it says so once
                if not self._warned:
                    log.warning("tracking: %s: %s (the run goes on; tracking retries)", type(e).__name__, e)
                    self._warned = True

    def _discover(self) -> None:
        """Seed directories ``DIR/<algo>/seed<k>`` that appeared since the last look."""
        for d in sorted(self.dir.glob("*/seed*")):
            key = f"{d.parent.name}/{d.name}"
            if key in self.children or not d.is_dir() or not re.fullmatch(r"seed\d+", d.name):
                continue
            base = {k: v for k, v in self.params.items() if k not in ("algos", "seeds", "first_seed")}
            base.update(algo=d.parent.name, seed=d.name[len("seed"):])
            self.children[key] = _Followed(d, key, key, self.sinks, self.top.handles, base)

    def finish(self, status: str = "FINISHED") -> None:
        """Stop the thread, log the rest and the artifacts, close every run."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        self._stop.set()
        if self._thread is not None:
            self._thread.join(30.0)
        with self._lock, tempfile.TemporaryDirectory(prefix="pi2-track-") as tmp:
            try:
                if self.compare:
                    try:
                        self._discover()
                    except Exception as e:  # noqa: BLE001 - the children found so far are still closed
                        log.warning("tracking: %s: %s", type(e).__name__, e)
                    for key, c in self.children.items():
                        self._close(c, status, lambda: self._figures(c.dir, Path(tmp) / key, run=True))
                    self._close(self.top, status, lambda: self._figures(self.dir, Path(tmp) / "compare", run=False))
                else:
                    # no video of a run that failed or was stopped: rendering would delay the exit
                    self._close(self.top, status, lambda: self._figures(self.dir, Path(tmp) / "figures", run=True),
                                (lambda: self._video(Path(tmp))) if status == "FINISHED" else None)
            finally:
                for s in self.sinks:
                    s.close()

    def _close(self, f: _Followed, status: str, figures, video=None) -> None:
        """Finish one followed run; an error is a warning (the run directory is complete regardless)."""
        try:
            f.finish(status, figures(), video() if video is not None else None)
        except Exception as e:  # noqa: BLE001 - the command's own result stands
            log.warning("tracking: closing the tracked run of %s failed: %s: %s", f.dir, type(e).__name__, e)

    def _figures(self, d: Path, out: Path, *, run: bool) -> list[Path]:
        if not self.plots or not (d / ("curve.csv" if run else "compare.json")).is_file():
            return []
        try:
            from .plots import plot_dirs, plot_run

            files = plot_run(d, out) if run else plot_dirs([d], out)
        except Exception as e:  # noqa: BLE001 - no figures (matplotlib missing, task gone) is no failure
            log.warning("tracking: no figures of %s: %s: %s", d, type(e).__name__, e)
            return []
        return [Path(f) for f in files if Path(f).is_file()]

    def _video(self, tmp: Path) -> Path | None:
        if self.video is None or not (self.dir / "theta.npy").is_file():
            return None
        try:
            return self.video(self.dir, tmp / "rollout.gif")
        except (Exception, SystemExit) as e:  # noqa: BLE001 - a run without a video is still tracked
            log.warning("tracking: no video of %s: %s", self.dir, e)
            return None


def status_of(exc: BaseException | None) -> str:
    """The run status an exception leaving the run means."""
    if exc is None:
        return "FINISHED"
    if isinstance(exc, KeyboardInterrupt) or (isinstance(exc, SystemExit) and exc.code == 130):
        return "KILLED"
    if isinstance(exc, SystemExit) and exc.code in (0, None):
        return "FINISHED"
    return "FAILED"
