"""Verifying workers by recomputation: who is trusted, which results are checked, and how rows compare.

A simulated rollout's costs are a pure function of ``(seed, update, index, θ, σ)``, so any result can
be recomputed — by another worker or by the learner itself — and compared bit for bit. This module is
the bookkeeping of that (no transport, no clock of its own); :mod:`pi2_dist.learner.distributed` does
the messaging.

- A worker starts on **probation**: every rollout it delivers is checked before its update is applied,
  until ``probation`` of its rollouts have been confirmed; then it is **trusted**, and each rollout it
  delivers is checked with probability ``rate`` (a random sample the worker cannot predict: the
  decision is drawn after its result has arrived, from a generator seeded by the learner).
- A check runs on another trusted worker, or on the learner when there is none. When the two disagree
  the learner recomputes the rollouts itself and whoever differs from that is **quarantined** for the
  run: its results are refused from then on, and what it delivered unverified is void.
- Robot workers cannot be recomputed (a robot's run is not a function of the seed): they are trusted by
  their identity alone and never checked.
"""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass, field

import numpy as np

PROBATION = 10  # rollouts of a new worker confirmed before it is trusted
RATE = 0.05  # chance that a rollout of a trusted worker is checked (docs/protocol.md: cost and risk)


def parse_rate(text: str | float) -> float:
    """``--verify`` values: a probability in [0, 1], ``all`` (1) or ``off`` (0)."""
    if isinstance(text, (int, float)):
        v = float(text)
    elif text.strip().lower() == "all":
        v = 1.0
    elif text.strip().lower() in ("off", "none"):
        v = 0.0
    else:
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"--verify must be a rate in [0, 1], 'all' or 'off', got {text!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"--verify must be a rate in [0, 1], 'all' or 'off', got {text!r}")
    return v


@dataclass
class Check:
    """Rollouts of one accepted ticket waiting to be recomputed and compared."""

    update: int
    indices: tuple[int, ...]
    original: str  # the worker whose rows are checked
    since: float  # when the check was created
    rows: list = field(default_factory=list)  # the accepted rows under check, in ``indices`` order
    batch: object = None  # the optimizer batch they belong to (what a recomputation runs)
    job: str = ""  # digest of that update's job message (what the check's assignment names)
    sync: bool = True  # the update waits for it (probation); else it is settled while later updates run
    checker: str | None = None  # the worker recomputing them (None: not yet given to anyone)
    ticket: int = 0  # the check's own ticket, once given to a worker
    deadline: float = math.inf


@dataclass
class Standing:
    """What the learner knows of one worker's honesty in this run."""

    confirmed: int = 0  # rollouts of it confirmed by a recomputation
    trusted: bool = False
    quarantined: str = ""  # why, when it is


@dataclass
class Verifier:
    """Trust of the workers of one run and the sampling of checks."""

    rate: float = RATE
    probation: int = PROBATION
    seed: int | None = None
    standing: dict[str, Standing] = field(default_factory=dict)
    stats: dict[str, int] = field(default_factory=lambda: {"checked": 0, "on_learner": 0, "mismatches": 0})

    def __post_init__(self) -> None:
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"verification rate must be in [0, 1], got {self.rate}")
        if self.probation < 0:
            raise ValueError(f"probation must be >= 0 rollouts, got {self.probation}")
        self._rng = np.random.default_rng(secrets.randbits(64) if self.seed is None else self.seed)

    def _get(self, worker: str) -> Standing:
        s = self.standing.get(worker)
        if s is None:
            s = self.standing[worker] = Standing(trusted=self.probation == 0)
        return s

    def trusted(self, worker: str) -> bool:
        s = self.standing.get(worker)
        if s is None:
            return self.probation == 0
        return s.trusted and not s.quarantined

    def quarantined(self, worker: str) -> bool:
        s = self.standing.get(worker)
        return s is not None and bool(s.quarantined)

    def select(self, worker: str, kind: str, indices) -> tuple[int, ...]:
        """The rollouts of an accepted result that must be checked: all of them on probation, a random
        sample once trusted, none of a robot's."""
        if kind == "robot":
            return ()
        s = self._get(worker)
        if not s.trusted:
            return tuple(indices)
        if self.rate >= 1.0:
            return tuple(indices)
        if self.rate <= 0.0:
            return ()
        draw = self._rng.random(len(indices))
        return tuple(i for i, d in zip(indices, draw) if d < self.rate)

    def confirm(self, worker: str, n: int) -> bool:
        """``n`` rollouts of ``worker`` matched their recomputation; True when that ends its probation."""
        s = self._get(worker)
        s.confirmed += n
        if not s.trusted and s.confirmed >= self.probation and not s.quarantined:
            s.trusted = True
            return True
        return False

    def quarantine(self, worker: str, why: str) -> bool:
        """Quarantine ``worker`` for the run; False if it already was."""
        s = self._get(worker)
        if s.quarantined:
            return False
        s.quarantined = why
        s.trusted = False
        return True

    def quarantined_workers(self) -> dict[str, str]:
        return {w: s.quarantined for w, s in self.standing.items() if s.quarantined}

    # --- checkpoints: who is quarantined survives a resume; probation starts again ----------------------
    def meta(self) -> dict:
        return {"quarantined": self.quarantined_workers(), **self.stats}

    def load_meta(self, meta: dict) -> None:
        for w, why in dict(meta.get("quarantined", {})).items():
            self.quarantine(str(w), str(why))
        for k in self.stats:
            self.stats[k] = int(meta.get(k, 0))


def same_rows(a_q, a_phi, a_status, a_metrics, b_q, b_phi, b_status, b_metrics) -> bool:
    """Two computations of the same rollouts agree bit for bit: q and φ (their float64 bytes), the
    statuses and every metric (NaN equal to NaN, through the bytes)."""
    if list(a_status) != list(b_status):
        return False
    if np.asarray(a_q, float).tobytes() != np.asarray(b_q, float).tobytes():
        return False
    if np.asarray(a_phi, float).tobytes() != np.asarray(b_phi, float).tobytes():
        return False
    if set(a_metrics) != set(b_metrics):
        return False
    return all(np.asarray(a_metrics[k], float).tobytes() == np.asarray(b_metrics[k], float).tobytes()
               for k in a_metrics)
