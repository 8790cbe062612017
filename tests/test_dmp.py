"""The DMP: reaches its goal with θ=0, is linear in θ, batch-independent."""

import numpy as np
import pytest

from pi2_dist.core.dmp import DMP


def make(D=3):
    return DMP(np.zeros(D), np.array([1.0, -0.5, 2.0])[:D], n_basis=10, duration=0.5, dt=0.01)


def test_reaches_goal_with_zero_theta():
    dmp = make()
    traj = dmp.integrate(dmp.forcing(np.zeros(dmp.shape)), n_steps=4 * dmp.n_steps)
    np.testing.assert_allclose(traj.y[0, -1], dmp.goal, atol=1e-4)
    np.testing.assert_allclose(traj.yd[0, -1], 0.0, atol=1e-3)
    # within 2 % of the way at the end of the movement (τ = 2T, see the module docstring)
    end = dmp.run(np.zeros(dmp.shape)).y[0, -1]
    assert np.all(np.abs(end - dmp.goal) <= 0.02 * np.abs(dmp.goal))


def test_linear_in_theta():
    dmp = make()
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((2, *dmp.shape)) * 50
    y0 = dmp.run(np.zeros(dmp.shape)).y
    ya, yb, yab = (dmp.run(t).y for t in (a, b, 2 * a + 3 * b))
    np.testing.assert_allclose(yab - y0, 2 * (ya - y0) + 3 * (yb - y0), atol=1e-9)
    f = dmp.forcing(a)
    np.testing.assert_allclose(f[0], dmp.g @ a.T, atol=1e-12)


def test_basis_properties():
    dmp = make()
    assert dmp.g.shape == dmp.w.shape == (dmp.n_steps, dmp.n_basis)
    x = dmp.phase(dmp.n_steps)
    np.testing.assert_allclose(dmp.g.sum(axis=1), x, rtol=1e-12)  # normalized kernels times x
    assert np.all(np.diff(dmp.most_active) >= 0)  # kernels take turns in order
    assert set(dmp.most_active) == set(range(dmp.n_basis))
    # the forcing still matters at 300 ms (the SPEC §2 pitfall)
    assert x[29] > 0.05


def test_batch_independence_bitwise():
    dmp = make()
    rng = np.random.default_rng(1)
    p = rng.standard_normal((7, dmp.n_steps, *dmp.shape)) * 30
    full = dmp.run(p)
    for k in (0, 3, 6):
        alone = dmp.run(p[k:k + 1])
        assert np.array_equal(alone.y[0], full.y[k]) and np.array_equal(alone.ydd[0], full.ydd[k])


def test_flat_vector_and_errors():
    dmp = make()
    th = np.arange(30.0).reshape(3, 10)
    np.testing.assert_array_equal(dmp.unflatten(dmp.flatten(th)), th)
    with pytest.raises(ValueError, match="expected 30 parameters"):
        dmp.unflatten(np.zeros(29))
    with pytest.raises(ValueError, match="params must be"):
        dmp.forcing(np.zeros((3, 9)))
