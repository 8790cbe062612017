"""``pi2 local``: a router, worker processes and a learner on one machine, supervised (restarts, Ctrl-C,
progress); and ``pi2 status`` (:mod:`.status`), the fleet read from its status queryables."""
