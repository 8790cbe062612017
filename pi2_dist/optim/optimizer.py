"""Ask/tell optimizers around the PI² update. They know nothing of transport.

The cycle for update ``u = 0 … U−1``::

    batch = opt.ask()        # θ_u, σ_u and the noise seeds of the new rollouts (+ the noiseless one)
    ...                      # anyone runs the rollouts: in-process, workers over Zenoh, a robot
    opt.tell(batch.update, q, phi, status)   # costs per rollout, rows in batch.indices order

Every batch carries the noiseless evaluation rollout of its θ (index ``EVAL_INDEX``, first), so the
cost of θ_u (step 6 of Table I) is known when batch ``u`` returns; after the last update one more
batch holds only the evaluation of the final θ. The learning curve thus has ``U+1`` rows, θ_0 … θ_U.

Rollout reuse (authors' practice): the ``n_reuse`` best rollouts of an update (by total cost) are kept
for the next; their noise is re-expressed against the new θ (``ε' = θ_old + ε − θ_new``) and their
state costs stay valid, so only ``K − n_reuse`` rollouts are run per update after the first.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from pi2_dist.core import pi2
from pi2_dist.core.noise import EVAL_INDEX, NOISE_MODES, batch_noise
from pi2_dist.core.task import STATUSES, Task

ANNEALING = ("none", "linear", "exp")


class TellError(ValueError):
    """A ``tell`` that does not match the open batch (wrong update, repeated, wrong shapes)."""


@dataclass(frozen=True)
class Batch:
    """One update's work: evaluate θ noiselessly, and run ``θ + ε(run_seed, update, i)`` for ``i`` in
    ``indices`` (``EVAL_INDEX`` is the noiseless rollout)."""

    run_seed: int
    update: int
    theta: np.ndarray  # (D,B)
    sigma: np.ndarray  # (D,)
    noise_mode: str
    indices: tuple[int, ...]
    final: bool = False  # evaluation only, after the last update
    #: optional ``(D,B,B)`` lower-triangular factor L_d: correlated noise ε_{t,d} = σ_d L_d z_{t,d}
    #: (PI²-CMA); None means identity.
    cov_factor: np.ndarray | None = None
    #: optional ``(n_new,D,B)`` explicit parameters of the new rollouts, held over each rollout
    #: (optimizers whose samples do not come from the seeded noise, e.g. CMA-ES). Workers then use
    #: these instead of θ + ε(seed).
    explicit: np.ndarray | None = None

    @property
    def n_new(self) -> int:
        return sum(1 for i in self.indices if i != EVAL_INDEX)


@dataclass
class CurveRow:
    update: int
    rollouts: int  # noisy rollouts executed before θ_update was evaluated
    cost: float  # noiseless total cost of θ_update (φ + Σ q + Σ ½θᵀRθ)
    sigma: float  # mean exploration σ used to learn from θ_update
    metrics: dict[str, float] = field(default_factory=dict)
    n_used: int = 0  # rollouts that entered the update from θ_update (after dropping failed ones)


class PI2:
    """PI² (Table I) with rollout reuse, noise annealing and three noise modes.

    Args:
        theta0: ``(D,B)`` initial parameters.
        g, w: ``(N,B)`` basis vectors and kernel activations of the policy.
        R: ``(B,B)`` control-cost matrix.
        sigma0: ``(D,)`` initial exploration standard deviation per DOF.
        n_updates: number of updates U (needed by linear annealing and to know when to stop).
        n_rollouts: K rollouts per update (new plus reused).
        n_reuse: rollouts kept from the previous update (0 disables reuse; must be < K).
        noise_mode: ``step``, ``rollout`` or ``basis`` (see :mod:`pi2_dist.core.noise`).
        annealing: ``none``, ``linear`` (σ₀·max(0.1, (U−u)/U)) or ``exp`` (σ₀·decay^u).
        seed: run seed; the noise of rollout i at update u is a pure function of (seed, u, i).
        active: ``(N,)`` most active kernel per step (required for ``basis`` noise).
    """

    algo = "pi2"

    def __init__(self, theta0, g, w, R, sigma0, *, n_updates: int, n_rollouts: int = 10, n_reuse: int = 5,
                 h: float = 10.0, noise_mode: str = "rollout", annealing: str = "linear", decay: float = 0.98,
                 seed: int = 0, active=None) -> None:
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
        if n_updates < 0:
            raise ValueError(f"n_updates must be >= 0, got {n_updates}")
        if n_rollouts < 1:
            raise ValueError(f"n_rollouts (K) must be >= 1, got {n_rollouts}")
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
        self.h = float(h)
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
        self._open: Batch | None = None
        self._prefetched: tuple | None = None  # (batch, ε, projection scalars or None) of prefetch()
        self._curve_cache: tuple[int, CurveRow | None, str] = (0, None, "[")  # rows, last row, JSON so far

    @classmethod
    def for_task(cls, task: Task, **kw) -> "PI2":
        dmp = task.dmp()
        kw.setdefault("active", dmp.most_active)
        return cls(task.initial_theta(), dmp.g, dmp.w, task.control_cost_matrix(), task.sigma0(), **kw)

    # --- schedule ---------------------------------------------------------------------------
    def sigma(self, update: int) -> np.ndarray:
        if self.annealing == "linear" and self.n_updates > 0:
            return self.sigma0 * max(0.1, (self.n_updates - update) / self.n_updates)
        if self.annealing == "exp":
            return self.sigma0 * self.decay**update
        return self.sigma0.copy()

    @property
    def done(self) -> bool:
        return len(self.curve) == self.n_updates + 1

    # --- ask/tell ---------------------------------------------------------------------------
    def ask(self) -> Batch:
        """The open batch (asking twice before a tell returns the same batch)."""
        if self.done:
            raise RuntimeError(f"the run is complete: {self.n_updates} updates and the final evaluation are done")
        if self._open is None:
            u = self.update_index
            final = u == self.n_updates
            n_new = 0 if final else self.K - len(self._reuse_q)
            self._open = Batch(self.seed, u, self.theta.copy(), self.sigma(u), self.noise_mode,
                               (EVAL_INDEX, *range(n_new)), final)
        return self._open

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
        b = self._open
        if b is not None and not b.final and (self._prefetched is None or self._prefetched[0] is not b):
            eps = np.concatenate([self._reuse_eps, self.noise(b)])
            try:
                a = self._project(eps)
            except ValueError:  # non-finite ε: tell() raises it where it always did
                a = None
            self._prefetched = (b, eps, a)

    def _project(self, eps: np.ndarray) -> np.ndarray | None:
        """The cost-independent part of the update prefetched beside the noise (PI²: the projection
        scalars of ε; other updaters: nothing)."""
        return pi2.projection(eps, self.g, self.R)

    def _all_noise(self, b: Batch, *, with_projection: bool = False):
        """ε of the reused rollouts then of the batch's new ones ``(K,N,D,B)`` (prefetched or now);
        ``with_projection``: also the prefetched projection scalars (or None)."""
        pre, self._prefetched = self._prefetched, None
        if pre is not None and pre[0] is b:
            eps, a = pre[1], pre[2]
        else:
            eps, a = np.concatenate([self._reuse_eps, self.noise(b)]), None
        return (eps, a) if with_projection else eps

    def eval_cost(self, theta: np.ndarray, q: np.ndarray, phi: float) -> float:
        """Noiseless total cost ``φ + Σ_t (q_t + ½ Σ_d θ_dᵀ R θ_d)`` (step 6)."""
        control = 0.5 * float(np.sum((theta @ self.R) * theta))
        return float(phi + np.sum(q) + self.n_steps * control)

    def tell(self, update: int, q, phi, status=None, metrics: dict | None = None) -> CurveRow:
        """Costs of the open batch, rows in ``batch.indices`` order (the noiseless rollout first).

        ``status`` (default all ``ok``) marks failed rollouts, which are left out of the update.
        Returns the curve row of the evaluated θ.
        """
        b = self._open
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
        self._open = None
        return row

    def _learn(self, b: Batch, q_new, phi_new, ok_new) -> int:
        eps, a = self._all_noise(b, with_projection=True)
        q = np.concatenate([self._reuse_q, q_new])
        phi = np.concatenate([self._reuse_phi, phi_new])
        ok = np.concatenate([np.ones(len(self._reuse_q), bool), ok_new])
        if not ok.all():
            eps, q, phi = eps[ok], q[ok], phi[ok]
            a = None if a is None else a[ok]
        theta_old = self.theta
        total = None
        if len(q) == 0:
            self.skipped_updates += 1
            new_theta = theta_old
        else:  # δθ and the total costs (the reuse ranking) from one pass over ε
            dtheta, total = pi2.update_with_totals(theta_old, eps, q, phi, self.g, self.w, self.R, h=self.h, a=a)
            new_theta = theta_old + dtheta
        # keep the n_reuse best (total cost) and re-express their noise against the new θ
        keep = min(self.n_reuse, len(q))
        if keep:
            best = np.argsort(total, kind="stable")[:keep]
            self._reuse_eps = theta_old[None, None] + eps[best] - new_theta[None, None]
            self._reuse_q, self._reuse_phi = q[best], phi[best]
        else:
            self._reuse_eps = self._reuse_eps[:0]
            self._reuse_q, self._reuse_phi = self._reuse_q[:0], self._reuse_phi[:0]
        self.theta = new_theta
        return int(len(q))

    # --- checkpoints (no pickle: arrays in .npz, the rest as JSON) -------------------------
    def _state_meta(self) -> dict:
        """The JSON part of the state, without the curve (see :meth:`state`)."""
        return {"algo": self.algo, "update_index": self.update_index, "rollouts_done": self.rollouts_done,
                "skipped_updates": self.skipped_updates, "seed": self.seed, "K": self.K, "n_reuse": self.n_reuse}

    def _curve_json(self) -> str:
        """The curve as a JSON list. Rows are never changed after their update, so each is encoded
        once, onto the cached text of the rows before it (``_curve_cache``: how many rows it holds,
        the last of them, the text without its closing bracket): a checkpoint per update encodes one
        row, not the whole curve. A curve that no longer holds that last row (replaced by
        :meth:`load_state`) is encoded anew."""
        n, last, text = self._curve_cache
        curve = self.curve
        if n > len(curve) or (n and curve[n - 1] is not last):
            n, text = 0, "["
        if len(curve) > n:
            new = ", ".join(json.dumps(row.__dict__) for row in curve[n:])
            text = text + (", " if n else "") + new
            self._curve_cache = (len(curve), curve[-1], text)
        return text + "]"

    def state(self) -> dict[str, np.ndarray]:
        head = json.dumps(self._state_meta())
        meta = head[:-1] + ', "curve": ' + self._curve_json() + "}"
        return {"theta": self.theta, "reuse_eps": self._reuse_eps, "reuse_q": self._reuse_q,
                "reuse_phi": self._reuse_phi, "meta": np.array(meta)}

    def load_state(self, state) -> None:
        meta = json.loads(str(state["meta"]))
        if meta["algo"] != self.algo or meta["seed"] != self.seed or meta["K"] != self.K:
            raise ValueError(f"checkpoint is for {meta['algo']} seed={meta['seed']} K={meta['K']}, "
                             f"not {self.algo} seed={self.seed} K={self.K}")
        theta = np.asarray(state["theta"], float)
        if theta.shape != self.theta.shape:
            raise ValueError(f"checkpoint θ has shape {theta.shape}, the task needs {self.theta.shape}")
        self.theta = theta
        self._reuse_eps = np.asarray(state["reuse_eps"], float)
        self._reuse_q = np.asarray(state["reuse_q"], float)
        self._reuse_phi = np.asarray(state["reuse_phi"], float)
        self.update_index = int(meta["update_index"])
        self.rollouts_done = int(meta["rollouts_done"])
        self.skipped_updates = int(meta["skipped_updates"])
        self.curve = [CurveRow(**row) for row in meta["curve"]]
        self._open = None
