"""``pi2 bench``: rollouts per second and update latency, measured side by side in one run.

Modules (one measurement each; :mod:`.report` runs them all and builds the table):

- :mod:`.raw` — the limit: the in-process runner (batched ``mujoco.rollout`` on all cores, no messaging);
- :mod:`.local` — ``pi2 local`` (router + W worker processes + learner over Zenoh), learner and update included;
- :mod:`.baselines` — the same job on ``multiprocessing.Pool`` and on Ray actors, written as a user would;
- :mod:`.wire` — bytes on the wire per rollout, beside a design that ships ε;
- :mod:`.fake` and :mod:`.capacity` — the learner's capacity with many lightweight fake workers;
- :mod:`.work` — the learner's own work per update (noise regeneration + PI² update);
- :mod:`.verify` — ``pi2 local`` with verification off, at the default rate and checking every rollout.

Every throughput counts the rollouts simulated (the noiseless evaluation rollout included) over the
wall time of the measured updates, after ``warmup`` updates that build models and fill caches.
"""
