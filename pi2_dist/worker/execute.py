"""Run the rollouts of a job: the one code path shared by in-process runs, Zenoh workers and robots.

A job names ``(run_seed, update, indices)``, θ, σ and the noise mode; the noise is regenerated here
from the seeds (:mod:`pi2_dist.core.noise`), so only seeds travel.
"""

from __future__ import annotations

import numpy as np

from pi2_dist.core.noise import EVAL_INDEX, batch_noise, rollout_noise
from pi2_dist.core.task import RolloutBatch, Task


def rollout_params(task: Task, *, run_seed: int, update: int, theta, sigma, noise_mode: str, indices,
                   cov_factor=None, explicit=None) -> np.ndarray:
    """θ + ε per rollout and step, ``(K,N,D,B)``, for the given rollout indices.

    ``explicit (n,D,B)``: parameters of rollout index ``i >= 0`` are ``explicit[i]`` (held over the
    rollout) instead of θ + ε(seed); the evaluation index is always θ.
    """
    dmp = task.dmp()
    theta = np.asarray(theta, float)
    N, B = dmp.n_steps, dmp.n_basis
    active = dmp.most_active if noise_mode == "basis" else None
    if explicit is None:  # fast path: the noise of all rollouts in one array, θ added in place
        out = batch_noise(run_seed, update, [int(i) for i in indices], sigma=sigma, n_steps=N, n_basis=B,
                          mode=noise_mode, active=active, cov_factor=cov_factor)
        out += theta[None, None]
        return out
    return rollout_params_reference(task, run_seed=run_seed, update=update, theta=theta, sigma=sigma,
                                    noise_mode=noise_mode, indices=indices, cov_factor=cov_factor, explicit=explicit)


def rollout_params_reference(task: Task, *, run_seed: int, update: int, theta, sigma, noise_mode: str, indices,
                             cov_factor=None, explicit=None) -> np.ndarray:
    """:func:`rollout_params` one rollout at a time (the reference of its fast path; equal bit for bit)."""
    dmp = task.dmp()
    theta = np.asarray(theta, float)
    N, B = dmp.n_steps, dmp.n_basis
    active = dmp.most_active if noise_mode == "basis" else None
    out = np.empty((len(indices), N) + theta.shape)
    for r, i in enumerate(indices):
        i = int(i)
        if explicit is not None and i != EVAL_INDEX:
            out[r] = np.asarray(explicit, float)[i][None]
        else:
            out[r] = theta[None] + rollout_noise(run_seed, update, i, sigma=sigma, n_steps=N, n_basis=B,
                                                 mode=noise_mode, active=active, cov_factor=cov_factor)
    return out


def run_rollouts(task: Task, *, run_seed: int, update: int, theta, sigma, noise_mode: str, indices,
                 cov_factor=None, explicit=None, threads: int = 1) -> RolloutBatch:
    """Simulate the rollouts ``indices`` of update ``update`` and return their costs."""
    params = rollout_params(task, run_seed=run_seed, update=update, theta=theta, sigma=sigma,
                            noise_mode=noise_mode, indices=indices, cov_factor=cov_factor, explicit=explicit)
    return task.rollout(params, threads=threads)


def run_batch(task: Task, batch, indices=None, *, threads: int = 1) -> RolloutBatch:
    """Run the rollouts ``indices`` (default: all) of an optimizer :class:`~pi2_dist.core.optimizer.Batch`."""
    return run_rollouts(task, run_seed=batch.run_seed, update=batch.update, theta=batch.theta, sigma=batch.sigma,
                        noise_mode=batch.noise_mode, indices=batch.indices if indices is None else indices,
                        cov_factor=batch.cov_factor, explicit=batch.explicit, threads=threads)
