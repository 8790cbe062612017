"""The names the learners, commands, benchmarks and scripts import from ``pi2_dist.optim.optimizer``
(``PI2``, ``Batch``, ``CurveRow``, ``TellError``, ``ANNEALING``); each is defined in the module named
below and is the same object here."""

from __future__ import annotations

from .base import Batch, CurveRow, Optimizer, TellError
from .bookkeeping import ANNEALING, RolloutOptimizer
from .pi2 import PI2

__all__ = ["ANNEALING", "Batch", "CurveRow", "Optimizer", "PI2", "RolloutOptimizer", "TellError"]
