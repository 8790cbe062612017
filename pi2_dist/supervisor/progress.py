"""The learner's progress display: a rich bar on a terminal (update, cost, rollouts/s, workers
alive), plain log lines otherwise (logs, CI, tests)."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("pi2.learner")


class ProgressUI:
    def __init__(self, total: int, *, enabled: bool = True, every: float = 2.0) -> None:
        self.total = total
        self.live = enabled and sys.stderr.isatty()
        self.every = every
        self._last = 0.0
        self._t0 = time.monotonic()
        self._r0: int | None = None
        self._bar = None
        self._task = None
        self._workers = -1

    def __enter__(self) -> "ProgressUI":
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("[bold]update"), MofNCompleteColumn(), BarColumn(),
                                 TextColumn("cost {task.fields[cost]}"), TextColumn("{task.fields[rate]} rollouts/s"),
                                 TextColumn("workers {task.fields[workers]}"), TimeElapsedColumn(),
                                 console=Console(stderr=True), transient=False)
            self._bar.__enter__()
            self._task = self._bar.add_task("learn", total=self.total + 1, cost="-", rate="-", workers=0)
            _route_logging_to(self._bar.console)
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            _route_logging_to(None)

    def update(self, row, learner) -> None:
        now = time.monotonic()
        if self._r0 is None:
            self._r0, self._t0 = learner.rollouts_run, now
        rate = (learner.rollouts_run - self._r0) / max(now - self._t0, 1e-9)
        workers = len(learner.sched.workers)
        if self._bar is not None:
            self._bar.update(self._task, completed=row.update + 1, cost=f"{row.cost:.6g}", rate=f"{rate:,.0f}",
                             workers=workers)
        elif now - self._last >= self.every or row.update == self.total:
            self._last = now
            log.info("update %d/%d cost %.6g, %.0f rollouts/s, %d workers", row.update, self.total, row.cost, rate,
                     workers)

    def tick(self, learner) -> None:
        """Called on every loop of the learner: touches the bar only when the fleet changed."""
        if self._bar is not None:
            n = len(learner.sched.workers)
            if n != self._workers:
                self._workers = n
                self._bar.update(self._task, workers=n)


_saved: list[logging.Handler] = []


def _route_logging_to(console) -> None:
    """While the bar is shown, log through rich so lines do not tear the bar; restore after."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_pi2", False):
            root.removeHandler(h)
    if console is None:
        while _saved:
            root.addHandler(_saved.pop())
        return
    from rich.logging import RichHandler

    for old in list(root.handlers):
        if type(old) is logging.StreamHandler:
            root.removeHandler(old)
            _saved.append(old)
    h = RichHandler(console=console, show_path=False, show_time=False)
    h._pi2 = True  # type: ignore[attr-defined]
    root.addHandler(h)
