"""The ask/tell interface every updater implements, and what travels through it.

The cycle for update ``u = 0 … U−1``::

    batch = opt.ask()        # θ_u, σ_u and the noise seeds of the new rollouts (+ the noiseless one)
    ...                      # anyone runs the rollouts: in-process, workers over Zenoh, a robot
    opt.tell(batch.update, q, phi, status, metrics)   # costs per rollout, rows in batch.indices order

Every batch carries the noiseless evaluation rollout of its θ (index ``EVAL_INDEX``, first), so the
cost of θ_u (step 6 of Table I) is known when batch ``u`` returns; after the last update one more
batch holds only the evaluation of the final θ. The learning curve thus has ``U+1`` rows, θ_0 … θ_U.

The learners (in-process, distributed, robot) and the experiments use nothing but :class:`Optimizer`;
:class:`pi2_dist.optim.bookkeeping.RolloutOptimizer` implements it once for every updater.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from pi2_dist.core.noise import EVAL_INDEX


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


class Optimizer(ABC):
    """An updater as the learners see it.

    Attributes every implementation has: ``algo`` (its registry name), ``theta (D,B)`` (the current
    parameters), ``curve`` (the :class:`CurveRow` of every θ evaluated so far), ``update_index`` (the
    update the next :meth:`ask` opens), and the run's shape — ``n_updates`` (U), ``K`` (rollouts per
    update), ``n_reuse``, ``seed``, ``noise_mode``, ``annealing`` — which the distributed learner
    writes into its run configuration.
    """

    algo: str
    theta: np.ndarray
    curve: list[CurveRow]
    update_index: int
    n_updates: int
    K: int
    n_reuse: int
    seed: int
    noise_mode: str
    annealing: str

    @abstractmethod
    def ask(self) -> Batch:
        """The open batch (asking twice before a tell returns the same batch)."""

    @abstractmethod
    def tell(self, update: int, q, phi, status=None, metrics: dict | None = None) -> CurveRow:
        """Costs of the open batch, rows in ``batch.indices`` order: ``q (rollouts,N)``, ``phi
        (rollouts,)``, ``status`` per rollout (failed ones are left out of the update), ``metrics``
        name → per-rollout values (the curve row keeps the noiseless rollout's). Returns the curve row
        of the batch's θ; raises :class:`TellError` for a tell that does not match the open batch."""

    @property
    def done(self) -> bool:
        """All U updates and the final evaluation are told."""
        return len(self.curve) == self.n_updates + 1

    def prefetch(self) -> None:
        """Do the cost-independent part of the next :meth:`tell` now (the distributed learner calls
        this while the workers simulate); the result must be the same bits as without it."""

    @abstractmethod
    def settings(self) -> dict:
        """The settings this optimizer runs with — the ones it uses, after any it forces — as keyword
        arguments of :func:`pi2_dist.optim.factory.make_optimizer` (all but ``seed``)."""

    @abstractmethod
    def state(self) -> dict[str, np.ndarray]:
        """Everything a checkpoint needs to continue bit for bit: arrays, JSON in ``meta`` (no pickle)."""

    @abstractmethod
    def load_state(self, state) -> None:
        """Continue from :meth:`state` (raises ``ValueError`` for a checkpoint of another run)."""
