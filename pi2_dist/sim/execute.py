"""Run the rollouts of a job: the one code path shared by in-process runs, Zenoh workers and robots.

A job names ``(run_seed, update, indices)``, θ, σ and the noise mode; the noise is regenerated here
from the seeds (:mod:`pi2_dist.core.noise`), so only seeds travel.
"""

from __future__ import annotations

import time

import numpy as np

from pi2_dist.core.noise import EVAL_INDEX, batch_noise, rollout_noise
from pi2_dist.core.task import RolloutBatch, Task
from pi2_dist.protocol import codec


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
    """:func:`rollout_params` one rollout at a time, equal to it bit for bit.

    Product code: :func:`rollout_params` runs it for explicit parameters (``explicit``, e.g. CMA-ES's
    samples); without them it is the reference the tests hold the fast path to.
    """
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
    """Run the rollouts ``indices`` (default: all) of an optimizer :class:`~pi2_dist.optim.optimizer.Batch`."""
    return run_rollouts(task, run_seed=batch.run_seed, update=batch.update, theta=batch.theta, sigma=batch.sigma,
                        noise_mode=batch.noise_mode, indices=batch.indices if indices is None else indices,
                        cov_factor=batch.cov_factor, explicit=batch.explicit, threads=threads)


class Stopwatch:
    """The wall-clock interval of an execution, for a result's ``start``/``end``: ``start`` is one
    ``time.time()`` reading, :meth:`end` adds the ``time.monotonic()`` duration since. A wall-clock step
    during the execution (NTP, an operator setting the clock) then never makes ``end < start``, which
    the codec refuses (the learner would drop the result and wait for the ticket's deadline)."""

    __slots__ = ("start", "_t0")

    def __init__(self) -> None:
        self.start = time.time()
        self._t0 = time.monotonic()

    def elapsed(self) -> float:
        """Seconds since :attr:`start` (monotonic, ≥ 0)."""
        return max(0.0, time.monotonic() - self._t0)

    def end(self) -> float:
        """``start`` + :meth:`elapsed`: the end of the interval, never before ``start``."""
        return self.start + self.elapsed()


def within_wire_bounds(q, phi, status: list[str], reason: list[str], metrics: dict[str, np.ndarray]):
    """``q, phi`` with the rows the codec would refuse (an entry beyond ±:data:`codec.MAX_COST`, or a
    non-finite total) reported as ``diverged`` (zeros, NaN metrics; ``status``, ``reason`` and
    ``metrics`` updated in place): one such rollout must not make the whole result unacceptable, its
    ticket reassigned for ever. Costs within the bound are returned untouched (the same arrays)."""
    q, phi = np.asarray(q, float), np.asarray(phi, float)
    with np.errstate(over="ignore", invalid="ignore"):
        bad = ((np.abs(q) > codec.MAX_COST).any(axis=1) | (np.abs(phi) > codec.MAX_COST)
               | ~np.isfinite(q.sum(axis=1) + phi))
    if not bad.any():
        return q, phi
    q, phi = np.where(bad[:, None], 0.0, q), np.where(bad, 0.0, phi)
    for k in np.flatnonzero(bad).tolist():
        status[k] = "diverged"
        reason[k] = f"costs beyond the protocol's bound of +-{codec.MAX_COST:g} (or a non-finite total)"
    for name, v in metrics.items():
        metrics[name] = np.where(bad, np.nan, v)
    return q, phi


def report_rollouts(task: Task, *, run_seed: int, update: int, theta, sigma, noise_mode: str, indices,
                    cov_factor=None, explicit=None, threads: int = 1, on_error=None):
    """``(q, phi, status, reason, metrics)`` of the rollouts exactly as a worker reports them: a task
    that raises reads as aborted rollouts (``on_error()`` is called inside the handler, e.g. to log
    the traceback), rows beyond the wire's bounds as diverged (:func:`within_wire_bounds`). The
    learner recomputes checks through this same function, so an honest worker's result and the
    recomputation agree bit for bit."""
    n = len(indices)
    try:
        res = run_rollouts(task, run_seed=run_seed, update=update, theta=theta, sigma=sigma, noise_mode=noise_mode,
                           indices=list(indices), cov_factor=cov_factor, explicit=explicit, threads=threads)
        q, phi, status, reason, metrics = res.q, res.phi, list(res.status), list(res.reason), res.metrics
    except Exception as e:
        if on_error is not None:
            on_error()
        q, phi = np.zeros((n, task.layout.n_steps)), np.zeros(n)
        status, reason, metrics = ["aborted"] * n, [f"{type(e).__name__}: {e}"[:200]] * n, {}
    reason = list(reason) if reason else [""] * n
    metrics = {k: np.asarray(v, float) for k, v in metrics.items()}
    q, phi = within_wire_bounds(q, phi, status, reason, metrics)
    return q, phi, status, reason, metrics
