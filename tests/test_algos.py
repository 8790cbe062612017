"""The updaters beside PI² (pi2-cma, pibb, cma-es, reinforce, enac): one ask/tell interface, the
same guards and checkpoints, determinism for a seed, and the math of each update."""

import io

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.optim import ALGOS, NO_REUSE
from pi2_dist.optim.episodic import episode_costs, episode_weights
from pi2_dist.optim.enac import enac_natural_gradient
from pi2_dist.optim.reinforce import reinforce_gradient
from pi2_dist.core.noise import EVAL_INDEX
from pi2_dist.optim.optimizer import Batch, CurveRow, TellError
from pi2_dist.optim.factory import algo_names, make_optimizer
from pi2_dist.optim.tuned import tuned_params
from pi2_dist.learner.inprocess import run_inprocess, step
from pi2_dist.sim.execute import rollout_params, run_batch

NEW = [a for a in ALGOS if a != "pi2"]


def make(algo, name="viapoint-kin-2", **kw):
    task = registry.make(name)
    kw.setdefault("n_updates", 4)
    kw.setdefault("seed", 3)
    return task, make_optimizer(algo, task, **kw)


def test_registry_lists_every_algorithm():
    assert set(algo_names()) == set(ALGOS) == {"pi2", "pi2-cma", "pibb", "cma-es", "reinforce", "enac"}
    with pytest.raises(ValueError, match="unknown algorithm 'sgd'"):
        make("sgd")


@pytest.mark.parametrize("algo", NEW)
def test_ask_tell_interface(algo):
    task, opt = make(algo)
    b = opt.ask()
    assert isinstance(b, Batch) and b.update == 0 and not b.final
    assert b.indices[0] == EVAL_INDEX and b.indices[1:] == tuple(range(10))
    assert opt.ask() is b
    D, B = task.layout.n_dof, task.layout.n_basis
    assert b.theta.shape == (D, B) and b.sigma.shape == (D,)
    assert b.cov_factor is None or b.cov_factor.shape == (D, B, B)
    assert b.explicit is None or b.explicit.shape == (10, D, B)
    row = step(task, opt)
    assert isinstance(row, CurveRow) and row.update == 0 and row.rollouts == 0 and "via_error" in row.metrics
    curve = run_inprocess(task, opt)
    assert len(curve) == 5 and opt.done and [r.update for r in curve] == list(range(5))
    n_new = 10 if algo in NO_REUSE else 5
    assert opt.rollouts_done == 10 + 3 * n_new == curve[-1].rollouts
    with pytest.raises(RuntimeError, match="complete"):
        opt.ask()


@pytest.mark.parametrize("algo", NEW)
def test_tell_guards(algo):
    task, opt = make(algo)
    b = opt.ask()
    res = run_batch(task, b)
    with pytest.raises(TellError, match="open batch is update 0"):
        opt.tell(1, res.q, res.phi)
    with pytest.raises(TellError, match=r"q must be"):
        opt.tell(0, res.q[:, :-1], res.phi)
    with pytest.raises(TellError, match=r"phi must be"):
        opt.tell(0, res.q, res.phi[:-1])
    opt.tell(0, res.q, res.phi, res.status, res.metrics)
    with pytest.raises(TellError, match="already told"):
        opt.tell(0, res.q, res.phi, res.status)


@pytest.mark.parametrize("algo", NEW)
def test_deterministic_for_a_seed(algo):
    c1 = run_inprocess(*make(algo))
    c2 = run_inprocess(*make(algo))
    c3 = run_inprocess(*make(algo, seed=4))
    assert [r.cost for r in c1] == [r.cost for r in c2]
    assert [r.cost for r in c1] != [r.cost for r in c3]


@pytest.mark.parametrize("algo", NEW)
def test_checkpoint_roundtrip_without_pickle(algo):
    task, opt = make(algo, n_updates=6)
    for _ in range(3):
        step(task, opt)
    buf = io.BytesIO()
    np.savez(buf, **opt.state())
    buf.seek(0)
    state = dict(np.load(buf, allow_pickle=False))
    _, other = make(algo, n_updates=6)
    other.load_state(state)
    run_inprocess(task, opt)
    run_inprocess(task, other)
    assert [r.cost for r in opt.curve] == [r.cost for r in other.curve]
    assert np.array_equal(opt.theta, other.theta)
    _, wrong = make(algo, n_updates=6, seed=9)
    with pytest.raises(ValueError, match="checkpoint"):
        wrong.load_state(state)


@pytest.mark.parametrize("algo", NEW)
def test_failed_rollouts_are_left_out(algo):
    task, opt = make(algo)
    b = opt.ask()
    res = run_batch(task, b)
    status = list(res.status)
    status[3] = "diverged"
    q = res.q.copy()
    q[3] = np.nan
    row = opt.tell(0, q, res.phi, status)
    assert row.n_used == 9 and np.all(np.isfinite(opt.theta))


@pytest.mark.parametrize("algo", NEW)
def test_learns_on_the_2_dof_arm(algo):
    task, opt = make(algo, n_updates=30, **({"alpha": 0.5, "step": "normalized"} if algo in ("reinforce", "enac") else {}))
    curve = run_inprocess(task, opt)
    assert curve[-1].cost < 0.3 * curve[0].cost


def test_no_global_rng_and_cma_samples_travel_explicitly():
    task, opt = make("cma-es")
    before = np.random.get_state()[1].copy()
    b = opt.ask()
    assert np.array_equal(np.random.get_state()[1], before)
    params = rollout_params(task, run_seed=b.run_seed, update=b.update, theta=b.theta, sigma=b.sigma,
                            noise_mode=b.noise_mode, indices=b.indices, explicit=b.explicit)
    assert np.array_equal(params[0], np.broadcast_to(b.theta, params[0].shape))
    assert np.array_equal(params[4], np.broadcast_to(b.explicit[3], params[4].shape))
    assert np.allclose(b.theta.reshape(-1), opt._es.mean)


def test_pi2_cma_adapts_a_bounded_covariance_that_workers_regenerate():
    task, opt = make("pi2-cma", n_updates=10)
    b0 = opt.ask()
    assert np.allclose(b0.sigma, task.sigma0()) and np.allclose(b0.cov_factor, np.eye(10))
    run = [step(task, opt) for _ in range(3)]
    b = opt.ask()
    assert not np.allclose(b.cov_factor, np.eye(10))
    # the worker's θ + ε(seed) with the batch's factor is the learner's noise
    params = rollout_params(task, run_seed=b.run_seed, update=b.update, theta=b.theta, sigma=b.sigma,
                            noise_mode=b.noise_mode, indices=b.indices[1:], cov_factor=b.cov_factor)
    assert np.array_equal(params, b.theta[None, None] + opt.noise(b))
    lam = np.linalg.eigvalsh(opt.covar)
    assert np.all(lam >= (0.1 * task.sigma0()[:, None]) ** 2 * (1 - 1e-9))
    emp = np.einsum("daa->d", b.sigma[:, None, None] ** 2 * b.cov_factor @ np.swapaxes(b.cov_factor, 1, 2))
    assert np.allclose(emp, np.trace(opt.covar, axis1=1, axis2=2))
    assert len(run) == 3


def test_episode_weights_and_pibb_update():
    J = np.array([3.0, 1.0, 2.0])
    P = episode_weights(J, 10.0)
    assert np.isclose(P.sum(), 1) and P.argmax() == 1
    assert np.allclose(episode_weights(J * 7 + 5, 10.0), P)  # invariant to affine cost changes
    assert np.allclose(episode_weights(np.ones(4), 10.0), 0.25)
    assert np.allclose(episode_weights(J, 1e6), [0, 1, 0])


def test_episode_costs_match_the_learning_curve_cost():
    task, opt = make("pibb")
    theta = np.random.default_rng(0).normal(size=opt.theta.shape) * 50
    res = task.rollout(theta[None, None].repeat(opt.n_steps, 1))
    J = episode_costs(theta, np.zeros((1, opt.n_steps) + theta.shape), res.q, res.phi, opt.R)
    assert np.isclose(J[0], opt.eval_cost(theta, res.q[0], res.phi[0]))


def test_reinforce_and_enac_estimate_the_gradient_of_a_quadratic():
    # J(θ+ε) = |θ+ε−c|²,  ε ~ N(0, σ² I):  ∇E[J] = 2(θ−c),  natural gradient = σ² · 2(θ−c)
    rng = np.random.default_rng(1)
    P, K, sigma = 4, 20000, 0.5
    theta, c = np.array([1.0, -2.0, 0.5, 0.0]), np.zeros(4)
    eps = rng.normal(size=(K, P)) * sigma
    J = np.sum((theta + eps - c) ** 2, axis=1)
    psi = eps / sigma**2
    assert np.allclose(reinforce_gradient(psi, J), 2 * (theta - c), atol=0.15)
    assert np.allclose(enac_natural_gradient(psi, J), sigma**2 * 2 * (theta - c), atol=0.02)
    # the optimal baseline never makes the estimate worse than the mean baseline on this problem
    b = J.mean()
    g_mean = np.mean(psi * (J - b)[:, None], axis=0)
    assert np.linalg.norm(reinforce_gradient(psi, J) - 2 * theta) <= np.linalg.norm(g_mean - 2 * theta) + 0.02


def test_gradient_methods_refuse_reuse_and_basis_noise():
    task = registry.make("viapoint-kin-2")
    with pytest.raises(ValueError, match="n_reuse must be 0"):
        ALGOS["reinforce"].for_task(task, n_updates=3, n_reuse=5)
    with pytest.raises(ValueError, match="noise mode"):
        ALGOS["enac"].for_task(task, n_updates=3, noise_mode="basis")
    with pytest.raises(ValueError, match="step rule"):
        ALGOS["enac"].for_task(task, n_updates=3, step="adam")
    with pytest.raises(ValueError, match="n_reuse must be 0"):
        ALGOS["cma-es"].for_task(task, n_updates=3, n_reuse=2)
    # the registry gives the no-reuse methods n_reuse = 0 whatever the shared setting, and the swept rate
    opt = make_optimizer("enac", task, n_updates=3, n_reuse=5)
    tuned = tuned_params("viapoint-kin-2", "enac")
    assert opt.n_reuse == 0 and {"alpha": opt.alpha, "step": opt.step} == tuned
    assert make_optimizer("enac", task, n_updates=3, alpha=tuned["alpha"] * 2).alpha == tuned["alpha"] * 2


def test_gradient_checkpoint_names_its_learning_rate():
    task, opt = make("reinforce", n_updates=3)
    step(task, opt)
    _, other = make("reinforce", n_updates=3, alpha=0.3, step="normalized")
    with pytest.raises(ValueError, match="alpha"):
        other.load_state(opt.state())


def test_every_updater_implements_the_interface_and_only_pi2_has_table_i():
    from pi2_dist.optim.base import Optimizer
    from pi2_dist.optim.bookkeeping import RolloutOptimizer
    from pi2_dist.optim.pi2 import PI2

    for name, cls in ALGOS.items():
        assert issubclass(cls, Optimizer) and issubclass(cls, RolloutOptimizer), name
        assert issubclass(cls, PI2) == (name == "pi2"), name
    with pytest.raises(TypeError, match="abstract"):  # the bookkeeping has no update rule of its own
        RolloutOptimizer.for_task(registry.make("viapoint-kin-2"), n_updates=1)


#: settings other than the defaults, per updater
OWN = {"pi2": {"h": 5.0}, "pi2-cma": {"h": 5.0, "covar_lr": 0.5, "min_sigma_ratio": 0.2}, "pibb": {"h": 5.0},
       "cma-es": {"cma_options": {"CMA_active": False}}, "reinforce": {"alpha": 0.3, "step": "plain"},
       "enac": {"alpha": 0.2, "step": "normalized"}}


@pytest.mark.parametrize("algo", list(ALGOS))
def test_settings_rebuild_the_same_run(algo):
    task = registry.make("viapoint-kin-2")
    opt = make_optimizer(algo, task, n_updates=3, n_rollouts=5, n_reuse=2, noise_mode="step", annealing="exp",
                         decay=0.9, seed=2, **OWN[algo])
    settings = opt.settings()
    assert {k: settings[k] for k in OWN[algo]} == OWN[algo]
    again = make_optimizer(algo, task, seed=2, **settings)
    assert again.settings() == settings
    run_inprocess(task, opt)
    run_inprocess(task, again)
    assert [r.cost for r in opt.curve] == [r.cost for r in again.curve]
    assert np.array_equal(opt.theta, again.theta)


def test_settings_say_what_an_updater_forces_and_leave_out_what_it_does_not_use():
    task = registry.make("viapoint-kin-2")
    shared = dict(n_updates=3, n_reuse=3, annealing="linear")
    cma = make_optimizer("cma-es", task, **shared).settings()
    assert cma["n_reuse"] == 0 and cma["annealing"] == "none" and not {"noise_mode", "h", "decay"} & set(cma)
    assert make_optimizer("pi2-cma", task, **shared).settings()["annealing"] == "none"
    enac = make_optimizer("enac", task, **shared).settings()
    assert enac["n_reuse"] == 0 and enac["annealing"] == "linear" and "h" not in enac and "decay" not in enac
    assert make_optimizer("pi2", task, **shared, decay=0.9, h=4).settings()["n_reuse"] == 3


def test_tuned_settings_fall_back_to_the_kinematic_twin_then_the_defaults(monkeypatch):
    from pi2_dist.optim import tuned

    fake = {"tasks": {"viapoint-kin-3": {"enac": {"alpha": 1.0}}, "viapoint-3": {"reinforce": {"alpha": 3.0}}},
            "defaults": {"enac": {"alpha": 2.0}}}
    monkeypatch.setattr(tuned, "table", lambda: fake)
    assert tuned.tuned_params("viapoint-3", "enac") == {"alpha": 1.0}
    assert tuned.tuned_params("viapoint-3", "reinforce") == {"alpha": 3.0}
    assert tuned.tuned_params("viapoint-4", "enac") == {"alpha": 2.0}
    assert tuned.tuned_params("viapoint-4", "pi2") == {}
    tuned.tuned_params("viapoint-3", "enac")["alpha"] = 9.0
    assert fake["tasks"]["viapoint-kin-3"]["enac"] == {"alpha": 1.0}  # callers get a copy


def test_every_tuned_entry_is_what_the_factory_builds():
    from pi2_dist.optim.tuned import table

    entries = table()
    assert entries["tasks"] and set(entries["defaults"]) <= set(ALGOS)
    for name, algos in entries["tasks"].items():
        assert name in registry.names(), name
        task = registry.make(name)
        for algo, kw in algos.items():
            settings = make_optimizer(algo, task, n_updates=1).settings()
            assert {k: settings[k] for k in kw} == kw, (name, algo)
