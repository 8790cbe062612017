"""PI² (Theodorou et al. 2010, Table I) as an updater: the update rule is
:func:`pi2_dist.core.pi2.update` (here through :func:`~pi2_dist.core.pi2.update_with_totals`, which
gives the rollouts' total costs — the reuse ranking — from the same pass over ε)."""

from __future__ import annotations

import numpy as np

from pi2_dist.core import pi2 as table1

from .base import Batch
from .bookkeeping import RolloutOptimizer


class PI2(RolloutOptimizer):
    """PI² (Table I) with rollout reuse, noise annealing and three noise modes.

    Args: those of :class:`~pi2_dist.optim.bookkeeping.RolloutOptimizer`, plus
        h: the sensitivity of the probabilities ``P = exp(−h (S − min S)/(max S − min S))`` (step 2.2).
    """

    algo = "pi2"

    def __init__(self, *args, h: float = 10.0, **kw) -> None:
        super().__init__(*args, **kw)
        self.h = float(h)

    def settings(self) -> dict:
        return {**super().settings(), "h": self.h}

    def _resume_settings(self) -> None:
        return None  # PI²'s checkpoints carry no settings of its own

    def _precompute(self, eps: np.ndarray) -> np.ndarray:
        """The projection scalars of ε (step 2.1 without the costs)."""
        return table1.projection(eps, self.g, self.R)

    def _learn(self, b: Batch, q_new, phi_new, ok_new) -> int:
        eps, q, phi, projection = self._usable_rollouts(b, q_new, phi_new, ok_new)
        theta_old = self.theta
        total = None
        if len(q) == 0:
            self.skipped_updates += 1
            new_theta = theta_old
        else:  # δθ and the total costs (the reuse ranking) from one pass over ε
            dtheta, total = table1.update_with_totals(theta_old, eps, q, phi, self.g, self.w, self.R, h=self.h,
                                                      a=projection)
            new_theta = theta_old + dtheta
        self._keep_best(eps, q, phi, total, theta_old, new_theta)
        self.theta = new_theta
        return int(len(q))
