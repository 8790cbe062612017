"""PI²-CMA: PI² with covariance matrix adaptation (Stulp & Sigaud, ICML 2012).

The mean update is PI²'s (Table I, steps 2–5, on correlated noise). The exploration covariance of
each DOF, ``Σ_d (B,B)``, is re-estimated from the same probabilities ``P_{i,k}``::

    Σ_{t_i,d}^new = Σ_k P_{i,k} ε_{i,k,d} ε_{i,k,d}ᵀ              (ε = θ_k − θ, old mean)
    Σ_d^new       = Σ_i (N−i) Σ_{t_i,d}^new / Σ_i (N−i)           (temporal averaging)
    Σ_d           ← (1−λ_Σ) Σ_d + λ_Σ Σ_d^new                       (λ_Σ = 1 in the paper)

then bounded below: eigenvalues ``≥ (min_sigma_ratio · σ₀_d)²`` so the search cannot collapse
(the paper's lower bound; 0.1 mirrors the floor of PI²'s linear annealing). The σ schedule is
replaced by the adaptation (no annealing). Sampling stays seeded: a batch carries
``σ_d = sqrt(tr Σ_d / B)`` and ``L_d = chol(Σ_d)/σ_d`` as ``cov_factor``, and every worker draws
``ε_{t,d} = σ_d L_d z_{t,d}`` from the same seeded normals ``z`` (:mod:`pi2_dist.core.noise`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pi2_dist.core import pi2

from .base import Batch
from .bookkeeping import RolloutOptimizer


class PI2CMA(RolloutOptimizer):
    """PI² with per-DOF covariance adaptation.

    Args (beyond :class:`~pi2_dist.optim.bookkeeping.RolloutOptimizer`'s; ``annealing`` is forced to
    ``none``):
        h: as PI²'s (:class:`pi2_dist.optim.pi2.PI2`).
        covar_lr: λ_Σ, weight of the new covariance estimate (1 = replace, as in the paper).
        min_sigma_ratio: eigenvalue floor as a fraction of σ₀ (per DOF).
    """

    algo = "pi2-cma"
    _state_arrays = ("covar",)

    def __init__(self, *args, h: float = 10.0, covar_lr: float = 1.0, min_sigma_ratio: float = 0.1, **kw) -> None:
        kw["annealing"] = "none"
        super().__init__(*args, **kw)
        self.h = float(h)
        if self.noise_mode not in ("rollout", "step"):
            raise ValueError(f"pi2-cma needs noise mode 'rollout' or 'step', not {self.noise_mode!r}")
        if not 0.0 < covar_lr <= 1.0:
            raise ValueError(f"covar_lr must be in (0, 1], got {covar_lr}")
        if not 0.0 <= min_sigma_ratio:
            raise ValueError(f"min_sigma_ratio must be >= 0, got {min_sigma_ratio}")
        self.covar_lr = float(covar_lr)
        self.min_sigma_ratio = float(min_sigma_ratio)
        D, B = self.theta.shape
        #: (D,B,B) exploration covariance per DOF
        self.covar = (self.sigma0**2)[:, None, None] * np.eye(B)[None]

    def settings(self) -> dict:
        return {**super().settings(), "h": self.h, "covar_lr": self.covar_lr, "min_sigma_ratio": self.min_sigma_ratio}

    def exploration(self) -> tuple[np.ndarray, np.ndarray]:
        """``σ (D,)`` and lower-triangular ``L (D,B,B)`` with ``σ_d² L_d L_dᵀ = Σ_d``."""
        B = self.theta.shape[1]
        sigma = np.sqrt(np.trace(self.covar, axis1=1, axis2=2) / B)
        safe = np.where(sigma > 0, sigma, 1.0)
        L = np.linalg.cholesky(self.covar / (safe**2)[:, None, None] + 1e-12 * np.eye(B)[None])
        return sigma, L

    def _adapt_batch(self, batch: Batch) -> Batch:
        if batch.final:
            return batch
        sigma, L = self.exploration()
        return dataclasses.replace(batch, sigma=sigma, cov_factor=L)

    def _learn(self, b: Batch, q_new, phi_new, ok_new) -> int:
        eps, q, phi, _ = self._usable_rollouts(b, q_new, phi_new, ok_new)
        if len(q) == 0:
            return self._skip(eps, q, phi)
        theta_old = self.theta
        N = self.n_steps
        Meps = pi2.project_noise(eps, self.g, self.R)  # 2.1
        c = pi2.control_costs(theta_old, Meps, self.R)  # (K,N)
        P = pi2.probabilities(pi2.cost_to_go(q, phi, c), self.h)  # 2.2–2.3, (K,N)
        new_theta = theta_old + pi2.update(theta_old, eps, q, phi, self.g, self.w, self.R, h=self.h)
        # covariance: per-step weighted outer products, averaged over time with weights (N−i)
        tw = (N - np.arange(N)).astype(float)
        tw /= tw.sum()
        cov_new = np.einsum("kn,n,knda,kndb->dab", P, tw, eps, eps, optimize=True)  # (D,B,B)
        cov = (1.0 - self.covar_lr) * self.covar + self.covar_lr * cov_new
        self.covar = self._bounded(cov)
        total = phi + q.sum(axis=1) + c.sum(axis=1)
        self._keep_best(eps, q, phi, total, theta_old, new_theta)
        self.theta = new_theta
        return int(len(q))

    def _bounded(self, cov: np.ndarray) -> np.ndarray:
        """Symmetrize and floor the eigenvalues of each ``(B,B)`` block at ``(ratio σ₀_d)²``."""
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        lam, V = np.linalg.eigh(cov)  # (D,B), (D,B,B)
        floor = (self.min_sigma_ratio * self.sigma0) ** 2
        lam = np.maximum(lam, np.maximum(floor, 1e-300)[:, None])
        return np.einsum("dab,db,dcb->dac", V, lam, V)
