"""Run the rollouts of a job: the one code path shared by in-process runs, Zenoh workers and robots.

A job names ``(run_seed, update, indices)``, θ, σ and the noise mode; the noise is regenerated here
from the seeds (:mod:`pi2_dist.core.noise`), so only seeds travel.
"""

from __future__ import annotations

import numpy as np

from pi2_dist.core.noise import rollout_noise
from pi2_dist.core.task import RolloutBatch, Task


def rollout_params(task: Task, *, run_seed: int, update: int, theta, sigma, noise_mode: str, indices) -> np.ndarray:
    """θ + ε per rollout and step, ``(K,N,D,B)``, for the given rollout indices."""
    dmp = task.dmp()
    theta = np.asarray(theta, float)
    N, B = dmp.n_steps, dmp.n_basis
    active = dmp.most_active if noise_mode == "basis" else None
    out = np.empty((len(indices), N) + theta.shape)
    for r, i in enumerate(indices):
        out[r] = theta[None] + rollout_noise(run_seed, update, int(i), sigma=sigma, n_steps=N, n_basis=B,
                                             mode=noise_mode, active=active)
    return out


def run_rollouts(task: Task, *, run_seed: int, update: int, theta, sigma, noise_mode: str, indices,
                 threads: int = 1) -> RolloutBatch:
    """Simulate the rollouts ``indices`` of update ``update`` and return their costs."""
    params = rollout_params(task, run_seed=run_seed, update=update, theta=theta, sigma=sigma,
                            noise_mode=noise_mode, indices=indices)
    return task.rollout(params, threads=threads)
