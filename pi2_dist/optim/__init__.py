"""Updaters behind one ask/tell interface (pure numpy; CMA-ES through the ``cma`` package).

=============  =====================================================================
``pi2``        Table I (:mod:`pi2_dist.optim.pi2`)
``pi2-cma``    PI² with covariance matrix adaptation (Stulp & Sigaud, ICML 2012)
``pibb``       episode-level PI^BB (black-box PI²)
``cma-es``     CMA-ES via ``cma``; samples travel as ``Batch.explicit``
``reinforce``  episodic REINFORCE with the optimal baseline
``enac``       episodic natural actor-critic
=============  =====================================================================

:mod:`.base` is the interface (:class:`~.base.Optimizer`, :class:`~.base.Batch`,
:class:`~.base.CurveRow`), :mod:`.bookkeeping` the ask/tell bookkeeping they share, one module per
method holds its rule (:mod:`.gradient`: what REINFORCE and eNAC share), :mod:`.factory` builds
them by name with the tuned settings of ``tuned.toml``.
"""

from __future__ import annotations

from .base import Batch, CurveRow, Optimizer, TellError
from .bookkeeping import ANNEALING, RolloutOptimizer
from .cmaes import CMAES
from .enac import ENAC
from .factory import ALGOS, NO_REUSE, algo_names, make_optimizer
from .pi2 import PI2
from .pi2_cma import PI2CMA
from .pibb import PIBB
from .reinforce import Reinforce

__all__ = ["ALGOS", "ANNEALING", "NO_REUSE", "Batch", "CurveRow", "Optimizer", "RolloutOptimizer", "TellError",
           "algo_names", "make_optimizer", "PI2", "PI2CMA", "PIBB", "CMAES", "Reinforce", "ENAC"]
