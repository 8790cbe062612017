"""Costs, weights and noise of whole episodes: what the black-box and gradient updaters (PI^BB,
REINFORCE, eNAC) use instead of PI²'s per-step cost-to-go.

Pure numpy: no zenoh, no mujoco.
"""

from __future__ import annotations

import numpy as np


def rollout_control_costs(theta: np.ndarray, eps: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Control cost of the parameters each rollout actually ran, ``Σ_t ½ Σ_d (θ_d+ε_{t,d})ᵀR(θ_d+ε_{t,d})``.

    ``theta (D,B)``, ``eps (K,N,D,B)``, ``R (B,B)`` → ``(K,)``. Unlike PI² (which projects the
    noise with ``M_t``), the black-box and gradient methods charge the executed parameters.
    """
    u = theta[None, None] + eps
    return 0.5 * np.sum((u @ R) * u, axis=(1, 2, 3))


def episode_costs(theta: np.ndarray, eps: np.ndarray, q: np.ndarray, phi: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Total cost per rollout ``J_k = φ_k + Σ_t q_{t,k} + Σ_t ½ (θ+ε_t)ᵀR(θ+ε_t)`` → ``(K,)``.

    For ``ε = 0`` this is the learning-curve cost of
    :meth:`~pi2_dist.optim.bookkeeping.RolloutOptimizer.eval_cost`.
    """
    return phi + q.sum(axis=1) + rollout_control_costs(theta, eps, R)


def episode_weights(J: np.ndarray, h: float) -> np.ndarray:
    """PI^BB / PI²-style soft-max over whole episodes: ``P_k ∝ exp(−h (J_k − min J)/(max J − min J))``.

    ``J (K,)`` → ``(K,)`` summing to 1 (uniform when all costs are equal).
    """
    span = float(J.max() - J.min())
    if span <= 0.0:
        return np.full(len(J), 1.0 / len(J))
    e = np.exp(-h * (J - J.min()) / span)
    return e / e.sum()


def episode_noise(eps: np.ndarray, mode: str) -> np.ndarray:
    """The per-rollout Gaussian draw in parameter space, ``(K,N,D,B)`` → ``(K,D,B)``.

    ``rollout`` noise is constant over the rollout (one draw); ``step`` noise is N independent
    draws, summarized by their sum (the sufficient statistic of the score of θ).
    """
    if mode == "rollout":
        return eps[:, 0]
    if mode == "step":
        return eps.sum(axis=1)
    raise ValueError(f"episodic methods need noise mode 'rollout' or 'step', not {mode!r} "
                     "(basis noise is not a Gaussian over θ)")
