"""What the updaters beside PI² share: episode costs, the score of the Gaussian exploration, the
reuse bookkeeping, extra checkpoint arrays, and a hook to decorate the batch that :class:`PI2` builds.

Every updater is a subclass of :class:`pi2_dist.optim.optimizer.PI2`, so the ask/tell cycle, the
noiseless evaluation rollout, the learning curve, the tell guards and the noise-from-seed are the
same code for all of them; a subclass changes only

- :meth:`Updater._decorate` — the open batch (adapted σ, covariance factor, explicit samples), and
- :meth:`PI2._learn` — how the costs of one batch move θ.

Pure numpy: no zenoh, no mujoco.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from pi2_dist.optim.optimizer import PI2, Batch


def rollout_control_costs(theta: np.ndarray, eps: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Control cost of the parameters each rollout actually ran, ``Σ_t ½ Σ_d (θ_d+ε_{t,d})ᵀR(θ_d+ε_{t,d})``.

    ``theta (D,B)``, ``eps (K,N,D,B)``, ``R (B,B)`` → ``(K,)``. Unlike PI² (which projects the
    noise with ``M_t``), the black-box and gradient methods charge the executed parameters.
    """
    u = theta[None, None] + eps
    return 0.5 * np.sum((u @ R) * u, axis=(1, 2, 3))


def episode_costs(theta: np.ndarray, eps: np.ndarray, q: np.ndarray, phi: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Total cost per rollout ``J_k = φ_k + Σ_t q_{t,k} + Σ_t ½ (θ+ε_t)ᵀR(θ+ε_t)`` → ``(K,)``.

    For ``ε = 0`` this is the learning-curve cost of :meth:`PI2.eval_cost`.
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


class Updater(PI2):
    """Base of the updaters other than plain PI²: a hook on the batch, shared reuse and checkpoints."""

    algo = "base"
    #: names of extra ``np.ndarray`` attributes a subclass saves in :meth:`state`
    _state_arrays: tuple[str, ...] = ()

    # --- the batch ------------------------------------------------------------------------------
    def _decorate(self, batch: Batch) -> Batch:
        """Change the batch :meth:`PI2.ask` built (σ, covariance factor, explicit samples)."""
        return batch

    def ask(self) -> Batch:
        fresh = self._open is None
        b = super().ask()
        if fresh:
            b = self._open = self._decorate(b)
        return b

    @staticmethod
    def _replace(batch: Batch, **changes) -> Batch:
        return dataclasses.replace(batch, **changes)

    def _project(self, eps):
        return None  # the updaters below need only ε from the prefetch

    # --- shared pieces of _learn ------------------------------------------------------------------
    def _gather(self, b: Batch, q_new, phi_new, ok_new):
        """Reused plus new rollouts of batch ``b``, failed ones dropped → ``eps (K,N,D,B), q, phi``."""
        eps = self._all_noise(b)
        q = np.concatenate([self._reuse_q, q_new])
        phi = np.concatenate([self._reuse_phi, phi_new])
        ok = np.concatenate([np.ones(len(self._reuse_q), bool), ok_new])
        return eps[ok], q[ok], phi[ok]

    def _keep_best(self, eps, q, phi, total, theta_old, theta_new) -> None:
        """Reuse bookkeeping (as in :class:`PI2`): keep the ``n_reuse`` lowest ``total`` and re-express
        their noise against the new θ."""
        keep = min(self.n_reuse, len(q))
        best = np.argsort(total, kind="stable")[:keep]
        self._reuse_eps = theta_old[None, None] + eps[best] - theta_new[None, None]
        self._reuse_q, self._reuse_phi = q[best], phi[best]

    def _episode_costs(self, eps, q, phi) -> np.ndarray:
        return episode_costs(self.theta, eps, q, phi, self.R)

    # --- checkpoints --------------------------------------------------------------------------------
    def _extra_meta(self) -> dict:
        return {}

    def _load_extra_meta(self, meta: dict) -> None:
        pass

    def _state_meta(self) -> dict:
        meta = super()._state_meta()
        meta["extra"] = self._extra_meta()
        return meta

    def state(self) -> dict[str, np.ndarray]:
        st = super().state()
        for name in self._state_arrays:
            st[name] = np.asarray(getattr(self, name))
        return st

    def load_state(self, state) -> None:
        missing = [n for n in self._state_arrays if n not in state]
        if missing:
            raise ValueError(f"checkpoint for {self.algo} lacks {', '.join(missing)}")
        super().load_state(state)
        for name in self._state_arrays:
            ref = np.asarray(getattr(self, name))
            arr = np.asarray(state[name], dtype=ref.dtype)
            if arr.shape != ref.shape:
                raise ValueError(f"checkpoint {name} has shape {arr.shape}, expected {ref.shape}")
            setattr(self, name, arr.copy())
        self._load_extra_meta(json.loads(str(state["meta"])).get("extra", {}))
