"""One conformance test over every registered task (dm_control suite_test style)."""

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.core.task import STATUSES
from pi2_dist.sim.execute import rollout_params

NAMES = registry.names()


def test_paper_tasks_are_registered():
    for d in (2, 10, 50):
        assert f"viapoint-kin-{d}" in NAMES
        assert f"viapoint-{d}" in NAMES


def test_unknown_task_lists_known_ones():
    with pytest.raises(registry.UnknownTaskError, match="known tasks: .*viapoint-kin-2"):
        registry.make("no-such-task")


def test_duplicates_are_rejected():
    e = registry.entries()[0]
    with pytest.raises(ValueError, match="already registered"):
        registry.register(e.name, e.factory)


@pytest.fixture(scope="module", params=NAMES)
def task(request):
    return registry.make(request.param)


def params(task, seed, K=3):
    sigma = task.sigma0()
    return rollout_params(task, run_seed=seed, update=0, theta=task.initial_theta(), sigma=sigma,
                          noise_mode="rollout", indices=list(range(-1, K - 1)))


def test_layout_and_policy(task):
    lay = task.layout
    dmp = task.dmp()
    assert (dmp.n_dof, dmp.n_basis, dmp.n_steps) == (lay.n_dof, lay.n_basis, lay.n_steps)
    assert task.initial_theta().shape == (lay.n_dof, lay.n_basis)
    assert task.sigma0().shape == (lay.n_dof,) and np.all(task.sigma0() >= 0)
    R = task.control_cost_matrix()
    assert R.shape == (lay.n_basis, lay.n_basis)
    assert np.all(np.linalg.eigvalsh(R) > 0)


def test_costs_finite_right_length_and_deterministic(task):
    p = params(task, seed=1)
    a = task.rollout(p)
    b = task.rollout(p.copy())
    N = task.layout.n_steps
    assert a.q.shape == (3, N) and a.phi.shape == (3,)
    assert a.status == ["ok"] * 3 and all(s in STATUSES for s in a.status)
    assert np.all(np.isfinite(a.q)) and np.all(np.isfinite(a.phi))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.phi, b.phi)
    for k, v in a.metrics.items():
        assert v.shape == (3,), k
        np.testing.assert_array_equal(v, b.metrics[k])


def test_rollout_alone_equals_rollout_in_batch(task):
    p = params(task, seed=2)
    full = task.rollout(p)
    alone = task.rollout(p[2:3])
    np.testing.assert_array_equal(alone.q[0], full.q[2])
    np.testing.assert_array_equal(alone.phi[0], full.phi[2])
