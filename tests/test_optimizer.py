"""The ask/tell PI² optimizer: guards, reuse, annealing, checkpoints, learning."""

from pathlib import Path

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.core.noise import EVAL_INDEX
from pi2_dist.optim.optimizer import PI2, TellError
from pi2_dist.learner.inprocess import run_inprocess, step
from pi2_dist.sim.execute import run_batch


def opt_for(name="viapoint-kin-2", **kw):
    task = registry.make(name)
    kw.setdefault("n_updates", 5)
    return task, PI2.for_task(task, **kw)


def test_ask_gives_eval_first_and_reuse_shrinks_new_rollouts():
    task, opt = opt_for(n_rollouts=10, n_reuse=5)
    b0 = opt.ask()
    assert b0.indices == (EVAL_INDEX, *range(10)) and not b0.final
    assert opt.ask() is b0  # asking twice returns the open batch
    step(task, opt)
    b1 = opt.ask()
    assert b1.update == 1 and b1.indices == (EVAL_INDEX, *range(5))


def test_tell_guards():
    task, opt = opt_for()
    b = opt.ask()
    res = run_batch(task, b)
    with pytest.raises(TellError, match="open batch is update 0"):
        opt.tell(1, res.q, res.phi)
    with pytest.raises(TellError, match=r"q must be \(rollouts, N\)"):
        opt.tell(0, res.q[:, :-1], res.phi)
    with pytest.raises(TellError, match=r"phi must be"):
        opt.tell(0, res.q, res.phi[:-1])
    opt.tell(0, res.q, res.phi, res.status)
    with pytest.raises(TellError, match="already told"):
        opt.tell(0, res.q, res.phi, res.status)
    with pytest.raises(TellError, match="status must be"):
        opt.ask()
        opt.tell(1, res.q[:6], res.phi[:6], ["fine"] * 6)


def test_construction_errors():
    task = registry.make("viapoint-kin-2")
    with pytest.raises(ValueError, match="n_reuse"):
        PI2.for_task(task, n_updates=3, n_rollouts=5, n_reuse=5)
    with pytest.raises(ValueError, match="K\\) must be >= 1"):
        PI2.for_task(task, n_updates=3, n_rollouts=0, n_reuse=0)
    with pytest.raises(ValueError, match="unknown noise mode"):
        PI2.for_task(task, n_updates=3, noise_mode="pink")


def test_curve_has_u_plus_one_rows_and_counts_rollouts():
    task, opt = opt_for(n_updates=4, n_rollouts=10, n_reuse=5)
    curve = run_inprocess(task, opt)
    assert [r.update for r in curve] == [0, 1, 2, 3, 4]
    assert [r.rollouts for r in curve] == [0, 10, 15, 20, 25]
    assert opt.done
    with pytest.raises(RuntimeError, match="complete"):
        opt.ask()


def test_linear_annealing():
    _, opt = opt_for(n_updates=10)
    s0 = opt.sigma0
    np.testing.assert_allclose(opt.sigma(0), s0)
    np.testing.assert_allclose(opt.sigma(5), 0.5 * s0)
    np.testing.assert_allclose(opt.sigma(10), 0.1 * s0)


def test_reused_noise_is_re_expressed_against_new_theta():
    task, opt = opt_for(n_rollouts=6, n_reuse=2)
    b0 = opt.ask()
    eps0 = opt.noise(b0)
    res = run_batch(task, b0)
    opt.tell(0, res.q, res.phi, res.status)
    # the reused rollouts' absolute parameters θ_old + ε are preserved
    absolute = opt.theta[None, None] + opt._reuse_eps
    old_absolute = b0.theta[None, None] + eps0
    assert any(np.allclose(absolute[0], old_absolute[k]) for k in range(6))
    assert len(opt._reuse_q) == 2


def test_failed_rollouts_are_left_out():
    task, opt = opt_for(n_rollouts=4, n_reuse=0)
    b = opt.ask()
    res = run_batch(task, b)
    status = list(res.status)
    status[2] = "diverged"
    row = opt.tell(0, res.q, res.phi, status)
    assert row.n_used == 3


def test_noiseless_eval_cost_is_the_curve():
    task, opt = opt_for(n_updates=1)
    b = opt.ask()
    res = run_batch(task, b)
    row = opt.tell(0, res.q, res.phi, res.status, res.metrics)
    th = b.theta
    control = 0.5 * np.sum((th @ opt.R) * th) * opt.n_steps
    assert row.cost == pytest.approx(res.phi[0] + res.q[0].sum() + control, rel=1e-12)
    assert "via_error" in row.metrics


def test_checkpoint_round_trip_continues_bit_identically(tmp_path):
    task, a = opt_for(n_updates=6)
    for _ in range(3):
        step(task, a)
    np.savez(tmp_path / "ck.npz", **a.state())
    _, b = opt_for(n_updates=6)
    b.load_state(np.load(tmp_path / "ck.npz", allow_pickle=False))
    run_inprocess(task, a)
    run_inprocess(task, b)
    assert [r.cost for r in a.curve] == [r.cost for r in b.curve]
    np.testing.assert_array_equal(a.theta, b.theta)
    _, c = opt_for(n_updates=6, seed=99)
    with pytest.raises(ValueError, match="checkpoint is for"):
        c.load_state(np.load(tmp_path / "ck.npz", allow_pickle=False))


@pytest.mark.parametrize("mode,factor", [("step", 0.9), ("rollout", 0.5), ("basis", 0.5)])
def test_learning_reduces_cost_in_every_noise_mode(mode, factor):
    # per-step noise is white in time and the DMP filters most of it: it explores least
    task, opt = opt_for("viapoint-kin-10", n_updates=20, noise_mode=mode)
    curve = run_inprocess(task, opt)
    assert curve[-1].cost < factor * curve[0].cost


def test_same_seed_same_curve_different_seed_different_curve():
    runs = []
    for seed in (3, 3, 4):
        task, opt = opt_for(n_updates=5, seed=seed)
        runs.append([r.cost for r in run_inprocess(task, opt)])
    assert runs[0] == runs[1] and runs[0] != runs[2]


@pytest.mark.parametrize("algo", ["pi2", "pi2-cma", "pibb", "cma-es", "reinforce", "enac"])
def test_prefetched_noise_gives_the_same_bits(algo):
    """The distributed learner regenerates an update's noise while the workers simulate
    (``prefetch``); θ and the curve must be what a plain ask/tell gives, bit for bit."""
    from pi2_dist.core import registry
    from pi2_dist.optim.factory import make_optimizer
    from pi2_dist.sim.execute import run_batch

    task = registry.make("viapoint-kin-2")
    runs = []
    for pre in (False, True):
        opt = make_optimizer(algo, task, n_updates=6, n_rollouts=6, n_reuse=2, seed=4)
        while not opt.done:
            b = opt.ask()
            if pre and hasattr(opt, "prefetch"):
                opt.prefetch()
                opt.prefetch()  # idempotent
            r = run_batch(task, b)
            opt.tell(b.update, r.q, r.phi, r.status, r.metrics)
        runs.append((np.asarray(opt.theta).tobytes(), [row.cost for row in opt.curve]))
    assert runs[0] == runs[1]


#: optimizer states at update 2 of every updater (viapoint-kin-2, U=5, K=6, n_reuse=2, seed 3, rollout
#: noise), ``<algo>/<key>`` → the array ``state()`` gave, written as checkpoints of runs on disk hold them
STATES = Path(__file__).parent / "data" / "optimizer_states.npz"


@pytest.mark.parametrize("algo", ["pi2", "pi2-cma", "pibb", "cma-es", "reinforce", "enac"])
def test_a_stored_checkpoint_state_resumes_to_the_uninterrupted_run(algo):
    from pi2_dist.optim.factory import make_optimizer

    task = registry.make("viapoint-kin-2")
    kw = dict(n_updates=5, n_rollouts=6, n_reuse=2, seed=3, noise_mode="rollout")
    with np.load(STATES, allow_pickle=False) as z:
        state = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(algo + "/")}
    assert state, f"no stored state of {algo}"
    resumed = make_optimizer(algo, task, **kw)
    resumed.load_state(state)
    assert resumed.update_index == 2 and len(resumed.curve) == 2
    whole = make_optimizer(algo, task, **kw)
    step(task, whole)
    step(task, whole)
    now = whole.state()  # what a checkpoint written today holds: the same keys, arrays and JSON
    assert sorted(now) == sorted(state)
    for k in state:
        assert now[k].dtype == state[k].dtype and np.array_equal(now[k], state[k]), k
    run_inprocess(task, whole)
    run_inprocess(task, resumed)
    assert [r.cost for r in resumed.curve] == [r.cost for r in whole.curve]
    assert np.array_equal(resumed.theta, whole.theta)


@pytest.mark.parametrize("algo", ["pi2", "cma-es"])
def test_checkpoint_meta_encodes_one_curve_row_per_update_and_is_json_dumps(algo, monkeypatch):
    """state()'s meta is json.dumps of the state with the whole curve, after every update and after a
    load_state of another curve, while each update's checkpoint encodes only the row it added."""
    import json

    from pi2_dist.optim.factory import make_optimizer

    task = registry.make("viapoint-kin-2")
    opt = make_optimizer(algo, task, n_updates=12, n_rollouts=4, n_reuse=1, seed=2)
    encoded = []
    dumps = json.dumps

    def counting(obj, *a, **kw):
        if isinstance(obj, dict) and "cost" in obj:
            encoded.append(obj["update"])
        return dumps(obj, *a, **kw)

    def meta_of(o):
        return dumps({**o._state_meta(), "curve": [row.__dict__ for row in o.curve]})

    monkeypatch.setattr(json, "dumps", counting)
    for u in range(13):
        encoded.clear()
        st = opt.state()
        # the row of the update before, once; after the load all rows, once
        assert encoded == (list(range(7)) if u == 7 else list(range(u))[-1:])
        assert str(st["meta"]) == meta_of(opt)
        step(task, opt)
        if u == 6:  # back to this checkpoint (6 rows), its costs changed (a rollback whose rows differ)
            meta = json.loads(str(st["meta"]))
            meta["curve"] = [{**row, "cost": row["cost"] + 1.0} for row in meta["curve"]]
            opt.load_state({**st, "meta": np.array(dumps(meta))})
            step(task, opt)
    encoded.clear()
    assert str(opt.state()["meta"]) == meta_of(opt) and encoded == [12]
