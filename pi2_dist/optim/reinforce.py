"""Episodic REINFORCE (Williams 1992) with the optimal baseline (Peters & Schaal 2008, eq. for
"episodic REINFORCE"), per parameter component ``h``::

    b_h = Σ_k ψ_{k,h}² J_k / Σ_k ψ_{k,h}²           (variance-minimizing baseline)
    ĝ_h = (1/K) Σ_k ψ_{k,h} (J_k − b_h)

with ``ψ_k`` the episode score and ``J_k`` its total cost (:mod:`.gradient`).
"""

from __future__ import annotations

import numpy as np

from .gradient import GradientUpdater


def reinforce_gradient(psi: np.ndarray, J: np.ndarray) -> np.ndarray:
    """``ĝ (P,)`` from scores ``psi (K,P)`` and costs ``J (K,)`` with the optimal baseline."""
    p2 = psi**2
    den = p2.sum(axis=0)
    b = np.where(den > 0, (p2 * J[:, None]).sum(axis=0) / np.where(den > 0, den, 1.0), J.mean())
    return np.mean(psi * (J[:, None] - b[None]), axis=0)


class Reinforce(GradientUpdater):
    """Episodic REINFORCE with the optimal baseline; see :class:`.gradient.GradientUpdater`."""

    algo = "reinforce"

    def direction(self, psi: np.ndarray, J: np.ndarray) -> np.ndarray:
        return reinforce_gradient(psi, J)
