"""Experiment tooling on top of the services: ``pi2 compare`` (several updaters, one task), ``pi2 sweep``
(a learning-rate grid) and the figures (``pi2 plot``)."""
