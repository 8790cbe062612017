"""The learner's own work per update: ``opt.tell`` = noise regeneration from the seeds + the PI² update
(+ rollout reuse bookkeeping), timed on a synthetic policy of any size (no simulation needed)."""

from __future__ import annotations

import statistics
import time

import numpy as np

from pi2_dist.core.dmp import DMP
from pi2_dist.optim.optimizer import PI2


def learner_work(n_dof: int = 50, n_basis: int = 10, rollouts: int = 10, n_steps: int = 250, *, reuse: int = 5,
                 updates: int = 20, noise_mode: str = "rollout", seed: int = 0) -> dict:
    """Median seconds of ``tell`` (and of its noise regeneration alone) for ``D×B`` parameters, K rollouts, N steps."""
    dt = 0.5 / n_steps
    dmp = DMP(np.zeros(n_dof), np.ones(n_dof), n_basis=n_basis, duration=0.5, dt=dt)
    opt = PI2(np.zeros((n_dof, n_basis)), dmp.g, dmp.w, 1e-8 * np.eye(n_basis), np.full(n_dof, 20.0),
              n_updates=updates + 2, n_rollouts=rollouts, n_reuse=reuse, noise_mode=noise_mode, seed=seed,
              active=dmp.most_active)
    rng = np.random.default_rng(seed)
    tells, noise = [], []
    for u in range(updates + 1):
        b = opt.ask()
        n = len(b.indices)
        q, phi = rng.random((n, n_steps)), rng.random(n)
        t0 = time.perf_counter()
        opt.noise(b)
        t1 = time.perf_counter()
        opt.tell(b.update, q, phi)
        t2 = time.perf_counter()
        if u:  # the first update has no reuse yet and warms the caches
            noise.append(t1 - t0)
            tells.append(t2 - t1)
    return {"n_dof": n_dof, "n_basis": n_basis, "rollouts": rollouts, "n_steps": n_steps, "reuse": reuse,
            "noise_mode": noise_mode, "tell_ms": round(1e3 * statistics.median(tells), 3),
            "tell_ms_min": round(1e3 * min(tells), 3), "noise_ms": round(1e3 * statistics.median(noise), 3)}
