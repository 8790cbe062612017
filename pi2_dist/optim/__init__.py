"""Updaters behind PI²'s ask/tell interface (pure numpy; CMA-ES through the ``cma`` package).

=============  =====================================================================
``pi2``        Table I (:class:`pi2_dist.optim.optimizer.PI2`)
``pi2-cma``    PI² with covariance matrix adaptation (Stulp & Sigaud, ICML 2012)
``pibb``       episode-level PI^BB (black-box PI²)
``cma-es``     CMA-ES via ``cma``; samples travel as ``Batch.explicit``
``reinforce``  episodic REINFORCE with the optimal baseline
``enac``       episodic natural actor-critic
=============  =====================================================================
"""

from __future__ import annotations

from pi2_dist.optim.optimizer import PI2

from .cmaes import CMAES
from .enac import ENAC
from .pi2_cma import PI2CMA
from .pibb import PIBB
from .reinforce import Reinforce

ALGOS: dict[str, type[PI2]] = {
    "pi2": PI2,
    "pi2-cma": PI2CMA,
    "pibb": PIBB,
    "cma-es": CMAES,
    "reinforce": Reinforce,
    "enac": ENAC,
}

#: updaters that learn on-policy or keep their own population: no rollout reuse
NO_REUSE = ("cma-es", "reinforce", "enac")

__all__ = ["ALGOS", "NO_REUSE", "PI2", "PI2CMA", "PIBB", "CMAES", "Reinforce", "ENAC"]
