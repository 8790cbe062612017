"""``pi2 local``: a router, worker processes and a learner on one machine, supervised (restarts, Ctrl-C,
progress)."""
