"""A θ that is not finite is never applied nor checkpointed: the run stops naming the update, and
``--resume`` continues from the last good checkpoint to the same curve as an undisturbed run."""

from __future__ import annotations

import numpy as np
import pytest

from support.fleet import KIN, costs, reference


def test_a_non_finite_theta_stops_the_run_unsaved_and_resume_continues_from_the_last_good_update(tmp_path):
    from pi2_dist.learner import checkpoint
    from pi2_dist.learner.distributed import LearnerConfig, PoisonedUpdate
    from pi2_dist.supervisor.local import run_local

    U, K, seed = 8, 6, 4
    cfg = LearnerConfig(task=KIN, updates=U, rollouts=K, seed=seed, out=tmp_path / "run", progress=False)

    def poison(learner):
        opt = learner.opt
        learn = opt._learn

        def bad(b, *a, **kw):
            n = learn(b, *a, **kw)
            if b.update == 4:
                opt.theta = opt.theta * np.nan  # what an overflowing update would leave behind
            return n

        opt._learn = bad

    with pytest.raises(PoisonedUpdate, match=r"^update 4 made theta non-finite"):
        run_local(cfg, workers=2, on_learner=poison)
    state, meta = checkpoint.load(cfg.out)  # loads: what is on disk is finite
    assert np.all(np.isfinite(state["theta"]))
    assert len(costs(cfg.out)) <= 5  # θ_0 … θ_4 at most: nothing after the poisoned update

    cfg2 = LearnerConfig(task=KIN, updates=U, rollouts=K, seed=seed, out=tmp_path / "run", progress=False)
    run_local(cfg2, workers=2, resume=True)
    want, _ = reference(KIN, U, K, seed)
    assert np.array_equal(np.array(costs(cfg.out)), np.array(want))


def test_a_checkpoint_holding_a_non_finite_theta_is_neither_written_nor_resumed(tmp_path):
    from pi2_dist.learner import checkpoint

    good = {"theta": np.zeros((2, 3)), "meta": np.array("{}")}
    checkpoint.save(tmp_path, good, {"run_id": "r"})
    with pytest.raises(checkpoint.NonFiniteState, match="theta"):
        checkpoint.save(tmp_path, {**good, "theta": np.array([[0.0, np.inf, 0.0]] * 2)}, {"run_id": "r"})
    assert np.array_equal(checkpoint.load(tmp_path)[0]["theta"], good["theta"])  # the good one stays
    # a checkpoint written by an older version that did not refuse: loading says what is wrong
    arrays = {"opt_theta": np.full((2, 3), np.nan), "opt_meta": np.array("{}"), "learner_meta": np.array("{}")}
    with open(tmp_path / checkpoint.CHECKPOINT, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(checkpoint.NonFiniteState, match="cannot be resumed"):
        checkpoint.load(tmp_path)
