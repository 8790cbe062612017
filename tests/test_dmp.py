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
    # the forcing still matters at 300 ms (with τ = T it would be gone)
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


# --- the fast path of integrate (a precomputed linear map) against the reference loop -------------

def _close(fast, ref, rtol=1e-12):
    """Agreement to ``rtol`` of each output relative to its own magnitude (elementwise and normwise)."""
    for a, b in zip((fast.y, fast.yd, fast.ydd), (ref.y, ref.yd, ref.ydd)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(1.0, float(np.abs(b).max())))


@pytest.mark.parametrize("D", [1, 2, 3, 10, 50])
def test_integrate_matches_reference(D):
    rng = np.random.default_rng(D)
    dmp = DMP(rng.standard_normal(D), rng.standard_normal(D), n_basis=10, duration=0.5, dt=0.01)
    assert dmp.n_steps == 50
    for K in (1, 3, 64):
        p = rng.standard_normal((K, dmp.n_steps, D, 10)) * 300  # θ + ε of the tasks' order
        f = dmp.forcing(p)
        for n in (None, 1, 17, 50, 200, 1000):  # shorter, equal, and run on with zero forcing
            _close(dmp.integrate(f, n), dmp.integrate_reference(f, n))
    zero = dmp.forcing(np.zeros(dmp.shape))  # θ = 0: exactly the reference (the free response)
    for n in (None, 200):
        a, b = dmp.integrate(zero, n), dmp.integrate_reference(zero, n)
        assert np.array_equal(a.y, b.y) and np.array_equal(a.yd, b.yd) and np.array_equal(a.ydd, b.ydd)


def test_integrate_matches_reference_on_the_tasks():
    from pi2_dist.core import registry
    from pi2_dist.sim.execute import rollout_params

    for name in ("viapoint-kin-2", "viapoint-kin-10", "viapoint-kin-50", "viapoint-10", "phantom-gains",
                 "quadruped-gap"):
        if name not in registry.names():
            continue
        task = registry.make(name)
        dmp = task.dmp()
        theta = task.initial_theta() + 50.0
        params = rollout_params(task, run_seed=3, update=1, theta=theta, sigma=task.sigma0(),
                                noise_mode="step", indices=range(-1, 6))
        f = dmp.forcing(params)
        _close(dmp.integrate(f), dmp.integrate_reference(f))


def test_integrate_per_dof_coefficients():
    """A subclass with per-DOF α_z, β_z (tasks/phantom_gains.py) gets one map per coefficient pair."""
    dmp = make(3)
    dmp.alpha_z = np.array([25.0, 100.0, 25.0])
    dmp.beta_z = dmp.alpha_z / 4
    maps, free = dmp.linear_map(dmp.n_steps)
    assert [list(i) for i, _ in maps] == [[0, 2], [1]] and free.shape == (3, dmp.n_steps, 3)
    p = np.random.default_rng(4).standard_normal((9, dmp.n_steps, *dmp.shape)) * 100
    f = dmp.forcing(p)
    for n in (None, 120):
        full = dmp.integrate(f, n)
        _close(full, dmp.integrate_reference(f, n))
        alone = dmp.integrate(f[4:5], n)
        assert np.array_equal(alone.y[0], full.y[4]) and np.array_equal(alone.ydd[0], full.ydd[4])


def test_linear_map_follows_the_attributes():
    dmp = make()
    f = dmp.forcing(np.random.default_rng(5).standard_normal((2, *dmp.shape)) * 100)
    before = dmp.integrate(f)
    dmp.goal = dmp.goal + 1.0  # the cache is keyed by goal, start and coefficients
    _close(dmp.integrate(f), dmp.integrate_reference(f))
    assert not np.allclose(dmp.integrate(f).y, before.y)
    dmp.tau = 0.7
    _close(dmp.integrate(f), dmp.integrate_reference(f))


@pytest.mark.parametrize("D", [1, 2, 10, 50])
def test_batch_independence_bitwise_all_sizes(D):
    """Per rollout one fixed-shape product: K = 1, 7, 64 rows equal bit for bit, at any offset."""
    dmp = DMP(np.zeros(D), np.linspace(0.1, 1.0, D), n_basis=10, duration=0.5, dt=0.01)
    rng = np.random.default_rng(10 + D)
    f = dmp.forcing(rng.standard_normal((64, dmp.n_steps, D, 10)) * 300)
    for n in (None, 200):  # (200,50)@(50,50) is above OpenBLAS's threading threshold
        full = dmp.integrate(f, n)
        for K, start in ((1, 0), (1, 63), (7, 0), (7, 30), (13, 51)):
            part = dmp.integrate(f[start:start + K], n)
            for a, b in zip((part.y, part.yd, part.ydd), (full.y, full.yd, full.ydd)):
                assert np.array_equal(a, b[start:start + K])
        # a non-contiguous forcing (a view) gives the same bits as its contiguous copy
        view = dmp.integrate(f[::3], n)
        assert np.array_equal(view.ydd, full.ydd[::3])


_DIGEST = """
import hashlib, sys
import numpy as np
from pi2_dist.core.dmp import DMP
h = hashlib.sha256()
for D in (2, 10, 50):
    dmp = DMP(np.zeros(D), np.linspace(0.1, 1.0, D), n_basis=10, duration=0.5, dt=0.01)
    f = dmp.forcing(np.random.default_rng(D).standard_normal((int(sys.argv[1]), dmp.n_steps, D, 10)) * 300)
    for n in (None, 200):
        t = dmp.integrate(f, n)
        h.update(t.y[:1].tobytes() + t.yd[:1].tobytes() + t.ydd[:1].tobytes())
print(h.hexdigest())
"""


def test_deterministic_across_processes_and_blas_threads():
    """Fresh processes, 1 or 2 OpenBLAS threads, first rollout of a batch of 1 or 64: same bits."""
    import os
    import subprocess
    import sys

    digests = set()
    for threads, K in (("1", 1), ("2", 64), ("2", 1)):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads)
        out = subprocess.run([sys.executable, "-c", _DIGEST, str(K)], env=env, capture_output=True, text=True,
                             check=True, timeout=120)
        digests.add(out.stdout.strip())
    assert len(digests) == 1


# --- the worker batch's other fixed costs (tasks/viapoint.py): rewrites equal bit for bit ----------

def test_forward_kinematics_equals_reference_bitwise():
    from tasks.viapoint import forward_kinematics, forward_kinematics_reference

    rng = np.random.default_rng(7)
    for shape in ((2,), (1, 50, 2), (3, 50, 2), (6, 50, 10), (4, 50, 50)):
        q = rng.standard_normal(shape)
        assert np.array_equal(forward_kinematics(q), forward_kinematics_reference(q))
    q = rng.standard_normal((9, 50, 10))[::2, :, ::-1]  # a strided view
    assert np.array_equal(forward_kinematics(q), forward_kinematics_reference(q))


def test_viapoint_cost_equals_the_formulas_bitwise():
    from tasks.viapoint import VIA_POINT, VIA_WEIGHT, ViaPointCost

    rng = np.random.default_rng(8)
    for d in (2, 10, 50):
        cost = ViaPointCost(d, 0.01, acc_weight=1e-3)
        sig = {"qacc": rng.standard_normal((5, 50, d)) * 300, "ee": rng.standard_normal((5, 50, 2))}
        q, phi = cost(sig)
        via = np.sum((sig["ee"][:, cost.via_step] - VIA_POINT) ** 2, axis=-1)  # as first written
        ref = 1e-3 * np.sum(cost.dof_weights * sig["qacc"] ** 2, axis=-1)
        ref[:, cost.via_step] += VIA_WEIGHT * via
        assert np.array_equal(q, ref) and np.array_equal(phi, np.zeros(5))
        q2, phi2 = cost.cost_reference(sig)
        assert np.array_equal(q, q2) and np.array_equal(phi, phi2)
        assert np.array_equal(cost.metrics(sig)["via_error"], np.sqrt(via))


@pytest.mark.parametrize("name", ["viapoint-kin-2", "viapoint-kin-50", "viapoint-10"])
def test_worker_batch_fast_matches_reference_paths(name, monkeypatch):
    """run_rollouts with every fast path against the same batch with the reference paths swapped in."""
    import tasks.viapoint as vp
    from pi2_dist.core import registry
    from pi2_dist.sim.execute import run_rollouts

    task = registry.make(name)
    kw = dict(run_seed=1, update=2, theta=task.initial_theta() + 30.0, sigma=task.sigma0(), noise_mode="step",
              indices=[-1, 0, 3])
    fast = run_rollouts(task, **kw)
    monkeypatch.setattr(DMP, "integrate", DMP.integrate_reference)
    monkeypatch.setattr(vp, "forward_kinematics", vp.forward_kinematics_reference)
    monkeypatch.setattr(vp.ViaPointCost, "__call__", vp.ViaPointCost.cost_reference)
    ref = run_rollouts(task, **kw)
    assert fast.status == ref.status == ["ok"] * 3
    # measured: ~1e-15 of the largest q (MuJoCo included), via error ~1e-15 relative
    np.testing.assert_allclose(fast.q, ref.q, rtol=1e-12, atol=1e-12 * np.abs(ref.q).max())
    np.testing.assert_allclose(fast.metrics["via_error"], ref.metrics["via_error"], rtol=1e-12)


def test_non_finite_forcing_flags_the_same_rollouts():
    dmp = make()
    f = dmp.forcing(np.random.default_rng(6).standard_normal((4, dmp.n_steps, *dmp.shape)) * 100)
    f[1, 20, 2] = np.nan
    f[3, 49, 0] = np.inf
    with np.errstate(invalid="ignore"):  # inf - inf: both warn, as numpy does
        fast, ref = dmp.integrate(f), dmp.integrate_reference(f)
    for a, b in ((fast.y, ref.y), (fast.ydd, ref.ydd)):
        assert np.array_equal(np.isfinite(a).all(axis=(1, 2)), np.isfinite(b).all(axis=(1, 2)))
    assert np.isfinite(fast.y[[0, 2]]).all() and np.isfinite(fast.y[1][:, :2]).all()  # others untouched


def test_reference_switch_in_a_fresh_process():
    """``PI2_DMP_REFERENCE=1``: integrate is the reference loop (for fleets of mixed CPU families)."""
    import os
    import subprocess
    import sys

    code = ("import numpy as np; from pi2_dist.core.dmp import DMP; d = DMP(np.zeros(3), np.ones(3)); "
            "f = d.forcing(np.random.default_rng(0).standard_normal((2, 50, 3, 10)) * 100); "
            "a, b = d.integrate(f), d.integrate_reference(f); "
            "print(DMP.fast_path, np.array_equal(a.y, b.y) and np.array_equal(a.ydd, b.ydd))")
    for value, want in (("1", "False True"), ("0", "True False"), ("", "True False")):
        env = dict(os.environ, PI2_DMP_REFERENCE=value)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                             timeout=120)
        assert out.stdout.strip() == want, (value, out.stdout, out.stderr)
