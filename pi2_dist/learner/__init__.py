"""The learner: the updater's ask/tell loop with rollouts run by workers over Zenoh (:mod:`.distributed`:
broadcasting jobs, :mod:`.scheduler` handing out tickets, :mod:`.verify` recomputing samples, rollback
and replay, :mod:`.checkpoint`), or in this process (:mod:`.inprocess`, ``pi2 run``)."""
