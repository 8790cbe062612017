"""The ask/tell bookkeeping every updater shares: :class:`RolloutOptimizer`. It holds no update rule.

What it does for all of them: the σ schedule (annealing), the batches (the noiseless evaluation
rollout first, the new rollouts' noise seeds), the noise regenerated from those seeds (and its
prefetch), the tell guards, the learning curve, rollout reuse and the checkpoint state.

Rollout reuse (authors' practice): the ``n_reuse`` best rollouts of an update (by total cost) are kept
for the next; their noise is re-expressed against the new θ (``ε' = θ_old + ε − θ_new``) and their
state costs stay valid, so only ``K − n_reuse`` rollouts are run per update after the first.

An updater subclasses :class:`RolloutOptimizer` and implements :meth:`~RolloutOptimizer._learn`
(how the costs of one batch move θ); it may also change the batch (:meth:`~RolloutOptimizer._adapt_batch`),
prefetch cost-independent work (:meth:`~RolloutOptimizer._precompute`), name the settings it runs
with (:meth:`~RolloutOptimizer.settings`) and save more arrays or settings in its checkpoints.
"""

from __future__ import annotations

import json
from abc import abstractmethod
from dataclasses import dataclass

import numpy as np

from pi2_dist.core.noise import EVAL_INDEX, NOISE_MODES, batch_noise
from pi2_dist.core.task import STATUSES, Task

from .base import Batch, CurveRow, Optimizer, TellError

ANNEALING = ("none", "linear", "exp")

#: key of an updater's own resume settings (:meth:`RolloutOptimizer._resume_settings`) in the
#: checkpoint's JSON meta, as checkpoints on disk spell it
RESUME_SETTINGS_KEY = "extra"


@dataclass(frozen=True)
class _Prefetched:
    """The noise of an open batch regenerated before its costs arrived (:meth:`RolloutOptimizer.prefetch`)."""

    batch: Batch
    eps: np.ndarray  # (K,N,D,B): the reused rollouts' ε, then the new ones'
    precomputed: np.ndarray | None  # what _precompute(eps) gave, one row per rollout (None: nothing)


class RolloutOptimizer(Optimizer):
    """Ask/tell over batches of rollouts around θ, with rollout reuse, noise annealing and three noise
    modes; subclasses implement the update rule (:meth:`_learn`).

    Args:
        theta0: ``(D,B)`` initial parameters.
        g, w: ``(N,B)`` basis vectors and kernel activations of the policy.
        R: ``(B,B)`` control-cost matrix.
        sigma0: ``(D,)`` initial exploration standard deviation per DOF.
        n_updates: number of updates U (needed by linear annealing and to know when to stop).
        n_rollouts: K rollouts per update (new plus reused).
        n_reuse: rollouts kept from the previous update (0 disables reuse; must be < K). Default 5,
            or 0 for an updater that does not reuse rollouts (:attr:`reuses_rollouts`), which refuses
            any other value.
        noise_mode: ``step``, ``rollout`` or ``basis`` (see :mod:`pi2_dist.core.noise`).
        annealing: ``none``, ``linear`` (σ₀·max(0.1, (U−u)/U)) or ``exp`` (σ₀·decay^u).
        seed: run seed; the noise of rollout i at update u is a pure function of (seed, u, i).
        active: ``(N,)`` most active kernel per step (required for ``basis`` noise).
        sigma_scale: multiplies the task's ``sigma0`` (a positive finite number; 1 leaves it as the
            task gives it). σ travels in every batch, so workers need nothing else.
    """

    algo = ""  # the registry name, set by each updater
    #: False for updaters that learn on-policy or keep their own population: ``n_reuse`` must be 0
    reuses_rollouts = True
    #: why an updater that does not reuse rollouts refuses them (its error message)
    no_reuse_reason = ""
    #: names of ``np.ndarray`` attributes saved in :meth:`state` beside θ and the reused rollouts
    _state_arrays: tuple[str, ...] = ()

    def __init__(self, theta0, g, w, R, sigma0, *, n_updates: int, n_rollouts: int = 10, n_reuse: int | None = None,
                 noise_mode: str = "rollout", annealing: str = "linear", decay: float = 0.98, seed: int = 0,
                 active=None, sigma_scale: float = 1.0) -> None:
        self.theta = np.array(theta0, dtype=float)
        if self.theta.ndim != 2:
            raise ValueError(f"theta0 must be (D,B), got {self.theta.shape}")
        D, B = self.theta.shape
        self.g = np.asarray(g, float)
        self.w = np.asarray(w, float)
        self.R = np.asarray(R, float)
        self.sigma0 = np.asarray(sigma0, float)
        if self.g.ndim != 2 or self.g.shape[1] != B or self.w.shape != self.g.shape:
            raise ValueError(f"g and w must be (N,{B}), got {self.g.shape} and {self.w.shape}")
        if self.R.shape != (B, B):
            raise ValueError(f"R must be ({B},{B}), got {self.R.shape}")
        if self.sigma0.shape != (D,) or np.any(self.sigma0 < 0):
            raise ValueError(f"sigma0 must be ({D},) and non-negative, got {self.sigma0.shape}")
        self.sigma_scale = check_sigma_scale(sigma_scale)
        if self.sigma_scale != 1.0:
            self.sigma0 = self.sigma0 * self.sigma_scale
        if n_updates < 0:
            raise ValueError(f"n_updates must be >= 0, got {n_updates}")
        if n_rollouts < 1:
            raise ValueError(f"n_rollouts (K) must be >= 1, got {n_rollouts}")
        if n_reuse is None:
            n_reuse = 5 if self.reuses_rollouts else 0
        if not self.reuses_rollouts and n_reuse != 0:
            raise ValueError(f"{self.algo} {self.no_reuse_reason}: n_reuse must be 0, got {n_reuse}")
        if not 0 <= n_reuse < n_rollouts:
            raise ValueError(f"n_reuse must be in [0, K) = [0, {n_rollouts}), got {n_reuse}")
        if noise_mode not in NOISE_MODES:
            raise ValueError(f"unknown noise mode {noise_mode!r}; known: {', '.join(NOISE_MODES)}")
        if annealing not in ANNEALING:
            raise ValueError(f"unknown annealing {annealing!r}; known: {', '.join(ANNEALING)}")
        if noise_mode == "basis" and active is None:
            active = np.argmax(self.w, axis=1)
        self.active = None if active is None else np.asarray(active, dtype=int)
        self.n_steps = self.g.shape[0]
        self.n_updates = int(n_updates)
        self.K = int(n_rollouts)
        self.n_reuse = int(n_reuse)
        self.noise_mode = noise_mode
        self.annealing = annealing
        self.decay = float(decay)
        self.seed = int(seed)
        self.update_index = 0
        self.rollouts_done = 0
        self.curve: list[CurveRow] = []
        self.skipped_updates = 0
        # rollouts carried over for reuse: noise re-expressed against self.theta, and their costs
        self._reuse_eps = np.zeros((0, self.n_steps, D, B))
        self._reuse_q = np.zeros((0, self.n_steps))
        self._reuse_phi = np.zeros(0)
        self._open_batch: Batch | None = None
        self._prefetched: _Prefetched | None = None
        self._curve_cache: list[tuple[CurveRow, str]] = []  # curve rows and their JSON (state())

    @classmethod
    def for_task(cls, task: Task, **kw) -> "RolloutOptimizer":
        dmp = task.dmp()
        kw.setdefault("active", dmp.most_active)
        return cls(task.initial_theta(), dmp.g, dmp.w, task.control_cost_matrix(), task.sigma0(), **kw)

    def settings(self) -> dict:
        """The shared settings; updaters add their own (and drop those they do not use)."""
        out = {"n_updates": self.n_updates, "n_rollouts": self.K, "n_reuse": self.n_reuse,
               "noise_mode": self.noise_mode, "annealing": self.annealing, "sigma_scale": self.sigma_scale}
        if self.annealing == "exp":
            out["decay"] = self.decay
        return out

    # --- schedule ---------------------------------------------------------------------------
    def sigma(self, update: int) -> np.ndarray:
        """The annealing schedule's σ ``(D,)`` of ``update`` (an updater that adapts its exploration
        sends its own σ in the batch)."""
        if self.annealing == "linear" and self.n_updates > 0:
            return self.sigma0 * max(0.1, (self.n_updates - update) / self.n_updates)
        if self.annealing == "exp":
            return self.sigma0 * self.decay**update
        return self.sigma0.copy()

    # --- ask/tell ---------------------------------------------------------------------------
    def ask(self) -> Batch:
        """The open batch (asking twice before a tell returns the same batch)."""
        if self.done:
            raise RuntimeError(f"the run is complete: {self.n_updates} updates and the final evaluation are done")
        if self._open_batch is None:
            u = self.update_index
            final = u == self.n_updates
            n_new = 0 if final else self.K - len(self._reuse_q)
            self._open_batch = self._adapt_batch(Batch(self.seed, u, self.theta.copy(), self.sigma(u), self.noise_mode,
                                                       (EVAL_INDEX, *range(n_new)), final))
        return self._open_batch

    def _adapt_batch(self, batch: Batch) -> Batch:
        """The batch to send, from the one the schedule gives (adapted σ, covariance factor, explicit
        samples); called once per update."""
        return batch

    def noise(self, batch: Batch) -> np.ndarray:
        """ε ``(K_new,N,D,B)`` of the batch's new rollouts, regenerated from their seeds."""
        new = [i for i in batch.indices if i != EVAL_INDEX]
        return batch_noise(batch.run_seed, batch.update, new, sigma=batch.sigma, n_steps=self.n_steps,
                           n_basis=self.theta.shape[1], mode=batch.noise_mode, active=self.active,
                           cov_factor=batch.cov_factor)

    def prefetch(self) -> None:
        """Regenerate the open batch's noise now, before its costs exist (the distributed learner
        calls this while the workers simulate), so :meth:`tell` does not: the same function of the
        seeds, the same bits."""
        b = self._open_batch
        if b is not None and not b.final and (self._prefetched is None or self._prefetched.batch is not b):
            eps = self._with_reused(self.noise(b))
            try:
                precomputed = self._precompute(eps)
            except ValueError:  # non-finite ε: tell() raises it where it always did
                precomputed = None
            self._prefetched = _Prefetched(b, eps, precomputed)

    def _precompute(self, eps: np.ndarray) -> np.ndarray | None:
        """The cost-independent part of the update, prefetched beside the noise: an array with one
        row per rollout of ``eps``, handed to :meth:`_learn` through :meth:`_usable_rollouts` (None:
        nothing)."""
        return None

    def _rollout_noise(self, b: Batch) -> tuple[np.ndarray, np.ndarray | None]:
        """ε of the reused rollouts then of the batch's new ones ``(K,N,D,B)`` (prefetched or now), and
        what :meth:`_precompute` gave for them if it was prefetched (else None)."""
        pre, self._prefetched = self._prefetched, None
        if pre is not None and pre.batch is b:
            return pre.eps, pre.precomputed
        return self._with_reused(self.noise(b)), None

    def _with_reused(self, new_eps: np.ndarray) -> np.ndarray:
        """ε of the reused rollouts followed by ``new_eps`` (``new_eps`` itself when nothing is reused:
        a fresh ``(K,N,D,B)`` array costs its page faults again on a VM)."""
        if len(self._reuse_eps) == 0:
            return new_eps
        return np.concatenate([self._reuse_eps, new_eps])

    def eval_cost(self, theta: np.ndarray, q: np.ndarray, phi: float) -> float:
        """Noiseless total cost ``φ + Σ_t (q_t + ½ Σ_d θ_dᵀ R θ_d)`` (step 6)."""
        control = 0.5 * float(np.sum((theta @ self.R) * theta))
        return float(phi + np.sum(q) + self.n_steps * control)

    def tell(self, update: int, q, phi, status=None, metrics: dict | None = None) -> CurveRow:
        """Costs of the open batch, rows in ``batch.indices`` order (the noiseless rollout first).

        ``status`` (default all ``ok``) marks failed rollouts, which are left out of the update.
        Returns the curve row of the evaluated θ.
        """
        b = self._open_batch
        if b is None:
            if update < self.update_index or (self.curve and update == self.curve[-1].update):
                raise TellError(f"update {update} was already told; tell() is once per batch")
            raise TellError("tell() without an open batch: call ask() first")
        if update != b.update:
            raise TellError(f"tell() for update {update}, but the open batch is update {b.update}")
        n = len(b.indices)
        q = np.asarray(q, dtype=float)
        phi = np.asarray(phi, dtype=float)
        if q.shape != (n, self.n_steps):
            raise TellError(f"q must be (rollouts, N) = ({n}, {self.n_steps}) for update {update}, got {q.shape}")
        if phi.shape != (n,):
            raise TellError(f"phi must be ({n},) for update {update}, got {phi.shape}")
        status = ["ok"] * n if status is None else list(status)
        if len(status) != n or any(s not in STATUSES for s in status):
            raise TellError(f"status must be {n} entries from {STATUSES}")
        ok = np.array([s == "ok" for s in status]) & np.all(np.isfinite(q), axis=1) & np.isfinite(phi)
        metrics = metrics or {}
        # step 6 of the previous update: the noiseless cost of θ_u (index 0 of the batch)
        row = CurveRow(
            update=b.update,
            rollouts=self.rollouts_done,
            cost=self.eval_cost(b.theta, q[0], phi[0]) if ok[0] else float("nan"),
            sigma=float(np.mean(b.sigma)),
            metrics={k: float(np.asarray(v, float)[0]) for k, v in metrics.items()},
        )
        if not b.final:
            row.n_used = self._learn(b, q[1:], phi[1:], ok[1:])
            self.rollouts_done += b.n_new
        self.curve.append(row)
        self.update_index += 1
        self._open_batch = None
        return row

    @abstractmethod
    def _learn(self, b: Batch, q_new: np.ndarray, phi_new: np.ndarray, ok_new: np.ndarray) -> int:
        """Move θ (and the reused rollouts) with the costs of batch ``b``'s new rollouts — ``q_new
        (n_new,N)``, ``phi_new (n_new,)``, ``ok_new (n_new,)`` False for failed ones; returns how many
        rollouts entered the update."""

    # --- shared pieces of _learn ------------------------------------------------------------------
    def _usable_rollouts(self, b: Batch, q_new, phi_new, ok_new):
        """The reused plus the new rollouts of batch ``b``, failed ones dropped → ``eps (K,N,D,B), q
        (K,N), phi (K,)`` and the prefetched :meth:`_precompute` rows (or None)."""
        eps, precomputed = self._rollout_noise(b)
        q = np.concatenate([self._reuse_q, q_new])
        phi = np.concatenate([self._reuse_phi, phi_new])
        ok = np.concatenate([np.ones(len(self._reuse_q), bool), ok_new])
        if not ok.all():
            eps, q, phi = eps[ok], q[ok], phi[ok]
            precomputed = None if precomputed is None else precomputed[ok]
        return eps, q, phi, precomputed

    def _skip(self, eps, q, phi) -> int:
        """No usable rollout in the update: θ stays, the update counts as skipped and nothing is kept
        for reuse; returns the rollouts used (0)."""
        self.skipped_updates += 1
        self._keep_best(eps, q, phi, None, self.theta, self.theta)
        return 0

    def _keep_best(self, eps, q, phi, total, theta_old, theta_new) -> None:
        """Rollout reuse: keep the ``n_reuse`` rollouts of lowest ``total (K,)`` and re-express their
        noise against the new θ (``total`` may be None when there are no rollouts)."""
        keep = min(self.n_reuse, len(q))
        if keep:
            best = np.argsort(total, kind="stable")[:keep]
            self._reuse_eps = theta_old[None, None] + eps[best] - theta_new[None, None]
            self._reuse_q, self._reuse_phi = q[best], phi[best]
        else:
            self._reuse_eps = self._reuse_eps[:0]
            self._reuse_q, self._reuse_phi = self._reuse_q[:0], self._reuse_phi[:0]

    # --- checkpoints (no pickle: arrays in .npz, the rest as JSON) -------------------------
    def _resume_settings(self) -> dict | None:
        """The updater's own settings a checkpoint must match to resume; saved in the JSON meta under
        :data:`RESUME_SETTINGS_KEY` (None: the meta has no such entry)."""
        return {}

    def _state_meta(self) -> dict:
        """The JSON part of the state, without the curve (see :meth:`state`)."""
        meta = {"algo": self.algo, "update_index": self.update_index, "rollouts_done": self.rollouts_done,
                "skipped_updates": self.skipped_updates, "seed": self.seed, "K": self.K, "n_reuse": self.n_reuse}
        settings = self._resume_settings()
        if settings is not None:
            meta[RESUME_SETTINGS_KEY] = settings
        if self.sigma_scale != 1.0:  # checkpoints from before the option have none: 1
            meta["sigma_scale"] = self.sigma_scale
        return meta

    def _curve_json(self) -> str:
        """The curve as a JSON list; each row is encoded once (rows are never changed after their
        update), so a checkpoint per update costs O(1) Python work instead of O(updates)."""
        cache = self._curve_cache
        n = len(cache)
        if n > len(self.curve) or (n and cache[n - 1][0] is not self.curve[n - 1]):  # curve replaced (load)
            cache.clear()
        cache.extend((row, json.dumps(row.__dict__)) for row in self.curve[len(cache):])
        return "[" + ", ".join(text for _, text in cache) + "]"

    def state(self) -> dict[str, np.ndarray]:
        head = json.dumps(self._state_meta())
        meta = head[:-1] + ', "curve": ' + self._curve_json() + "}"
        state = {"theta": self.theta, "reuse_eps": self._reuse_eps, "reuse_q": self._reuse_q,
                 "reuse_phi": self._reuse_phi, "meta": np.array(meta)}
        for name in self._state_arrays:
            state[name] = np.asarray(getattr(self, name))
        return state

    def load_state(self, state) -> None:
        """Continue from ``state``; everything is checked before anything changes."""
        meta = json.loads(str(state["meta"]))
        if meta["algo"] != self.algo or meta["seed"] != self.seed or meta["K"] != self.K:
            raise ValueError(f"checkpoint is for {meta['algo']} seed={meta['seed']} K={meta['K']}, "
                             f"not {self.algo} seed={self.seed} K={self.K}")
        theta = np.asarray(state["theta"], float)
        if theta.shape != self.theta.shape:
            raise ValueError(f"checkpoint θ has shape {theta.shape}, the task needs {self.theta.shape}")
        missing = [name for name in self._state_arrays if name not in state]
        if missing:
            raise ValueError(f"checkpoint for {self.algo} lacks {', '.join(missing)}")
        arrays = {}
        for name in self._state_arrays:
            ref = np.asarray(getattr(self, name))
            arrays[name] = np.array(state[name], dtype=ref.dtype)
            if arrays[name].shape != ref.shape:
                raise ValueError(f"checkpoint {name} has shape {arrays[name].shape}, expected {ref.shape}")
        saved = meta.get(RESUME_SETTINGS_KEY) or {}
        mine = self._resume_settings() or {}
        if saved and saved != mine:
            raise ValueError(f"checkpoint is for {self.algo} {_settings_text(saved)}, not {_settings_text(mine)}")
        if float(meta.get("sigma_scale", 1.0)) != self.sigma_scale:
            raise ValueError(f"checkpoint is for sigma_scale={meta.get('sigma_scale', 1.0):g}, "
                             f"not sigma_scale={self.sigma_scale:g}")
        self.theta = theta
        self._reuse_eps = np.asarray(state["reuse_eps"], float)
        self._reuse_q = np.asarray(state["reuse_q"], float)
        self._reuse_phi = np.asarray(state["reuse_phi"], float)
        self.update_index = int(meta["update_index"])
        self.rollouts_done = int(meta["rollouts_done"])
        self.skipped_updates = int(meta["skipped_updates"])
        self.curve = [CurveRow(**row) for row in meta["curve"]]
        for name, arr in arrays.items():
            setattr(self, name, arr)
        self._open_batch = None
        self._prefetched = None


def check_sigma_scale(value) -> float:
    """``value`` as the σ scale of a run: a positive finite number (raises ``ValueError`` naming it)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"sigma_scale must be a positive finite number, got {value!r}") from None
    if isinstance(value, bool) or not (np.isfinite(v) and v > 0):
        raise ValueError(f"sigma_scale must be a positive finite number, got {value!r}")
    return v


def _settings_text(settings: dict) -> str:
    return " ".join(f"{k}={v}" for k, v in settings.items())
