"""Episodic natural actor-critic (eNAC; Peters & Schaal 2008).

The natural gradient ``w`` and a constant baseline ``J₀`` come from a linear regression of the
episode costs on the episode scores (compatible function approximation)::

    J_k ≈ ψ_kᵀ w + J₀,   k = 1 … K         →   θ ← θ − α w

With ``K ≤ P`` rollouts per update (here always: K = 10 against P = 20 … 500 parameters) the
regression is underdetermined; we take the minimum-norm ``w`` with ``J₀`` free (centering both
sides), which for ``K ≥ P+1`` is the ordinary least-squares eNAC solution. Same rollouts per update
as every other method, so eNAC is *not* given the ``P+1`` rollouts its regression wants.
"""

from __future__ import annotations

import numpy as np

from .gradient import GradientUpdater


def enac_natural_gradient(psi: np.ndarray, J: np.ndarray) -> np.ndarray:
    """``w (P,)``: minimum-norm least squares of ``J (K,)`` on ``[psi (K,P), 1]`` with a free intercept."""
    X = psi - psi.mean(axis=0, keepdims=True)
    y = J - J.mean()
    w, *_ = np.linalg.lstsq(X, y, rcond=None)
    return w


class ENAC(GradientUpdater):
    """Episodic natural actor-critic; see :class:`.gradient.GradientUpdater`."""

    algo = "enac"

    def direction(self, psi: np.ndarray, J: np.ndarray) -> np.ndarray:
        return enac_natural_gradient(psi, J)
