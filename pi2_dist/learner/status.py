"""What a learner says of its run to ``pi2 status`` (:class:`~pi2_dist.protocol.status.RunStatus`).

The learner thread refreshes an immutable snapshot after every update and about once a second while
it waits (:meth:`RunReport.refresh`); a status query, answered on a Zenoh thread, encodes the newest
one. The snapshot is built from the learner's own state on the learner thread, so the query never
reads state that is being changed.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from itertools import islice

from pi2_dist.protocol import status as st

log = logging.getLogger("pi2.learner")

REFRESH_EVERY = 1.0  # seconds between snapshots while an update runs
AFTER_UPDATE_EVERY = 0.25  # and at most this often after updates (a fleet of thousands costs ~ms per snapshot)


class RunReport:
    def __init__(self, learner) -> None:
        self.learner = learner
        self.missed: Counter[str] = Counter()  # missed deadlines per worker, this session of the run
        self._bytes: bytes | None = None
        self._failed = False
        self._at = 0.0
        self._rollouts_at: list[tuple[float, int]] = []  # (monotonic time, rollouts run), the last few

    def missed_deadline(self, worker: str) -> None:
        if worker in self.missed or len(self.missed) < 4 * st.MAX_LISTED:  # bounded under a flood of ids
            self.missed[worker] += 1

    def refresh(self, state: str = "running", *, force: bool = True, every: float = REFRESH_EVERY) -> None:
        """A new snapshot (at most every ``every`` s unless ``force``). Status is advisory: a failure
        here is logged once and never stops the run."""
        now = time.monotonic()
        if not force and now - self._at < every:
            return
        self._at = now
        try:
            self._bytes = self._build(state, now)
        except Exception:
            if not self._failed:
                log.exception("run %s: its status could not be built (pi2 status will not show it)",
                              self.learner.run_id)
            self._failed = True

    def _build(self, state: str, now: float) -> bytes:
        L = self.learner
        cfg = L.cfg
        curve = L.opt.curve
        row = curve[-1] if curve else None
        done = max(len(curve) - 1, 0)  # θ0 is the first row: updates applied
        elapsed = L.elapsed()
        self._rollouts_at = [*self._rollouts_at[-9:], (now, L.rollouts_run)]
        (t0, r0), (t1, r1) = self._rollouts_at[0], self._rollouts_at[-1]
        rate = (r1 - r0) / (t1 - t0) if t1 > t0 else 0.0
        # the session's own pace (a resumed run's earlier updates ran in another session)
        pace = (now - L.t_start) / max(done - L.first_update, 1) if done > L.first_update else None
        eta = None if pace is None or state == "done" else pace * max(cfg.updates - done, 0)
        v = L.verifier
        standing = list(v.standing.items())
        worst = self.missed.most_common(st.MAX_LISTED)  # the workers that missed most, when there are more
        snap = st.RunStatus(
            v=1, run=L.run_id, task=L.task.name, algo=cfg.algo, state=state, update=done, updates=cfg.updates,
            rollouts=int(row.rollouts) if row is not None else 0, elapsed_s=max(elapsed, 0.0),
            eta_s=st.finite_or_none(eta), cost=st.finite_or_none(row.cost if row else None),
            sigma=st.finite_or_none(row.sigma if row else None),
            via_error=st.finite_or_none(row.metrics.get("via_error") if row else None),
            workers=tuple(sorted(islice(L.sched.workers, st.MAX_LISTED))),
            missed=dict(sorted(worst)),
            probation=tuple(sorted(islice((w for w, s in standing if not s.trusted and not s.quarantined),
                                          st.MAX_LISTED))),
            quarantined=tuple(sorted(islice((w for w, s in standing if s.quarantined), st.MAX_LISTED))),
            reassigned=L.sched.stats.reassigned, rollouts_per_s=max(rate, 0.0))
        return st.fit(snap)

    def reply(self, query) -> None:
        data = self._bytes
        if data is not None:
            query.reply(self.learner._status_key, data)
