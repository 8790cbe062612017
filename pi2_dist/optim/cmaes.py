"""CMA-ES (Hansen) on the flat DMP parameters, through the ``cma`` package (not reimplemented).

Each update ``cma`` proposes ``K`` parameter vectors; they travel as ``Batch.explicit (K,D,B)`` and
are held over each rollout. Their costs (total cost of the executed parameters, as for PI^BB) go
back with ``es.tell``. The batch's θ (the noiseless evaluation) is the distribution mean.

Determinism without the global RNG: ``cma`` draws its normals through the ``randn`` option, which we
point at a generator seeded by ``(seed, update)`` before each ``ask``. Checkpoints (no pickle) store
the fitness of every update given to ``es.tell`` so far; :meth:`CMAES.load_state` rebuilds the
strategy by replaying ask/tell and checks that the replayed mean equals the saved θ bit for bit.

CMA-ES shares the ask/tell bookkeeping of every updater
(:class:`~pi2_dist.optim.bookkeeping.RolloutOptimizer`) and nothing of PI²'s update rule.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .base import Batch
from .bookkeeping import RolloutOptimizer

#: stream index of cma's normals (rollout indices are small; this cannot collide with them)
CMA_STREAM = 1 << 30
#: checkpoint key of the fitness given to ``es.tell`` per update, as checkpoints on disk spell it
FITNESS_KEY = "told"


class CMAES(RolloutOptimizer):
    """CMA-ES via ``cma.CMAEvolutionStrategy`` (popsize K, σ₀ per DOF as coordinate scales).

    Args: those of :class:`~pi2_dist.optim.bookkeeping.RolloutOptimizer` (``n_reuse`` must be 0;
    ``annealing`` is forced to ``none``: CMA-ES adapts its own step size; ``noise_mode`` is unused:
    the samples travel in the batch), plus ``cma_options`` passed to ``cma``.
    """

    algo = "cma-es"
    reuses_rollouts = False
    no_reuse_reason = "keeps its own population"

    def __init__(self, *args, cma_options: dict | None = None, **kw) -> None:
        kw["annealing"] = "none"
        super().__init__(*args, **kw)
        self.cma_options = dict(cma_options or {})
        self._theta0 = self.theta.copy()
        self._fitness = np.zeros((0, self.K))  # (updates, K) given to es.tell; NaN rows = skipped updates
        self._samples: np.ndarray | None = None  # (K,P) the open batch's es.ask()
        self._es = self._new_es()

    def settings(self) -> dict:
        out = super().settings()
        del out["noise_mode"]
        return {**out, "cma_options": dict(self.cma_options)}

    # --- cma plumbing -----------------------------------------------------------------------------
    def _new_es(self):
        import cma  # the optimizer is cma's; import here so the package stays optional for PI² users

        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, 0, CMA_STREAM])))
        B = self.theta.shape[1]
        s0 = float(np.mean(self.sigma0)) if np.mean(self.sigma0) > 0 else 1.0
        opts = {
            "popsize": self.K, "randn": self._randn, "seed": math.nan, "CMA_stds": np.repeat(self.sigma0 / s0, B),
            "verbose": -9, "verb_log": 0, "verb_disp": 0, "maxiter": 10**9, "tolx": 0, "tolfun": 0,
            "tolfunhist": 0, "tolflatfitness": 10**9, "tolstagnation": 10**9, "tolconditioncov": math.inf,
        }
        opts.update(self.cma_options)
        return cma.CMAEvolutionStrategy(self.theta.reshape(-1).copy(), s0, opts)

    def _randn(self, *shape) -> np.ndarray:
        return self._rng.standard_normal(shape)

    def _sample(self, update: int) -> np.ndarray:
        """``es.ask()`` with the normals of ``(seed, update)`` → ``(K,P)``."""
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, update, CMA_STREAM])))
        return np.array(self._es.ask(), dtype=float)

    def _sync_theta(self) -> None:
        self.theta = np.asarray(self._es.mean, dtype=float).reshape(self.theta.shape).copy()

    # --- ask/tell ---------------------------------------------------------------------------------
    def _adapt_batch(self, batch: Batch) -> Batch:
        if batch.final:
            return batch
        self._samples = self._sample(batch.update)
        D, B = self.theta.shape
        stds = np.asarray(self._es.stds, dtype=float).reshape(D, B)
        return dataclasses.replace(batch, sigma=np.sqrt(np.mean(stds**2, axis=1)),
                                   explicit=self._samples.reshape(-1, D, B))

    def prefetch(self) -> None:
        """Nothing to regenerate: CMA-ES's samples travel in the job (``explicit``), not as seeds."""

    def _learn(self, b: Batch, q_new, phi_new, ok_new) -> int:
        X = np.asarray(b.explicit, float).reshape(len(q_new), -1)
        control = 0.5 * self.n_steps * np.einsum("kdb,bc,kdc->k", b.explicit, self.R, b.explicit)
        J = phi_new + q_new.sum(axis=1) + control
        ok = ok_new & np.isfinite(J)
        if not ok.any():
            self.skipped_updates += 1
            self._fitness = np.vstack([self._fitness, np.full((1, self.K), np.nan)])
            return 0
        worst = float(J[ok].max())
        J = np.where(ok, J, worst + abs(worst) + 1.0)  # failed rollouts rank last
        self._es.tell(list(X), J.tolist())
        self._fitness = np.vstack([self._fitness, J[None]])
        self._sync_theta()
        return int(ok.sum())

    # --- checkpoints: replay ask/tell from the fitness told -------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        state = super().state()
        state[FITNESS_KEY] = self._fitness.copy()
        return state

    def load_state(self, state) -> None:
        if FITNESS_KEY not in state:
            raise ValueError(f"checkpoint for cma-es lacks {FITNESS_KEY!r}")
        fitness = np.asarray(state[FITNESS_KEY], float)
        if fitness.ndim != 2 or fitness.shape[1] != self.K:
            raise ValueError(f"checkpoint {FITNESS_KEY!r} must be (updates, {self.K}), got {fitness.shape}")
        super().load_state(state)
        saved_theta = self.theta
        self.theta = self._theta0.copy()
        self._es = self._new_es()
        for u, row in enumerate(fitness):
            X = self._sample(u)
            if np.all(np.isfinite(row)):
                self._es.tell(list(X), row.tolist())
        self._fitness = fitness.copy()
        self._sync_theta()
        if not np.array_equal(self.theta, saved_theta):
            raise ValueError("cma-es checkpoint does not replay to its saved θ (different cma version or options?)")
