"""The simulation worker over Zenoh (:mod:`.service`, ``pi2 worker``): takes a run's jobs and its own
tickets, regenerates the noise from the seeds, runs the rollouts (:mod:`pi2_dist.sim.execute`) and puts
back per-step costs. Several runs' assignments are taken in turn (:mod:`.fair`); :mod:`.status` is
what it says of itself to ``pi2 status``."""
