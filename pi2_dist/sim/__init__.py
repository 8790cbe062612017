"""Running rollouts: the batch of a job on a task (:mod:`.execute`, shared by workers and the learner's
recomputation) and MuJoCo's batched rollouts (:mod:`.mjsim`)."""
