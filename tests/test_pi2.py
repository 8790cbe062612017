"""The vectorized PI² update against the loop transcription of Table I, and the properties the paper states for it."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pi2_dist.core import pi2
from pi2_dist.core.dmp import DMP
from support.references import update_loop


def problem(seed=0, K=6, N=12, D=3, B=5, R_scale=1.0):
    rng = np.random.default_rng(seed)
    dmp = DMP(np.zeros(D), np.ones(D), n_basis=B, duration=N * 0.01, dt=0.01)
    A = rng.standard_normal((B, B))
    R = R_scale * (A @ A.T + B * np.eye(B))
    return dict(
        theta=rng.standard_normal((D, B)) * 3,
        eps=rng.standard_normal((K, N, D, B)),
        q=rng.random((K, N)) * 10,
        phi=rng.random(K) * 100,
        g=dmp.g,
        w=dmp.w,
        R=R,
    )


@pytest.mark.parametrize("seed", range(5))
def test_matches_loop_transcription(seed):
    p = problem(seed)
    fast = pi2.update(**p)
    slow = update_loop(**p)
    assert fast.shape == p["theta"].shape
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-12)


def test_matches_loop_with_diagonal_R_and_h():
    p = problem(7, R_scale=1e-3)
    p["R"] = np.diag(np.linspace(0.5, 2.0, p["theta"].shape[1]))
    np.testing.assert_allclose(pi2.update(**p, h=3.0), update_loop(**p, h=3.0), rtol=1e-12, atol=1e-12)


def test_projection_formula():
    p = problem(1)
    M = pi2.projections(p["g"], p["R"])
    Meps = np.einsum("tab,ktdb->ktda", M, p["eps"])
    np.testing.assert_allclose(pi2.project_noise(p["eps"], p["g"], p["R"]), Meps, rtol=1e-12, atol=1e-12)
    # M_t is a projection: M² = M
    np.testing.assert_allclose(M @ M, M, atol=1e-12)


def weights(p, h=10.0):
    Meps = pi2.project_noise(p["eps"], p["g"], p["R"])
    S = pi2.cost_to_go(p["q"], p["phi"], pi2.control_costs(p["theta"], Meps, p["R"]))
    return pi2.probabilities(S, h)


def test_weights_sum_to_one_per_step():
    P = weights(problem(2))
    np.testing.assert_allclose(P.sum(axis=0), 1.0, rtol=0, atol=1e-14)
    assert np.all(P >= 0)


@settings(max_examples=30, deadline=None)
@given(shift=st.floats(-1e6, 1e6), scale=st.floats(1e-3, 1e3), seed=st.integers(0, 100))
def test_invariant_to_shift_and_positive_scale_of_costs(shift, scale, seed):
    """Adding a constant to every cost, or scaling all costs by a positive factor, changes nothing
    (the control cost is scaled with them through R)."""
    p = problem(seed, K=5, N=8, D=2, B=4)
    base = pi2.update(**p)
    shifted = dict(p, phi=p["phi"] + shift)
    np.testing.assert_allclose(pi2.update(**shifted), base, rtol=1e-6, atol=1e-9)
    scaled = dict(p, q=p["q"] * scale, phi=p["phi"] * scale, R=p["R"] * scale)
    np.testing.assert_allclose(pi2.update(**scaled), base, rtol=1e-7, atol=1e-9)


def test_equal_costs_give_uniform_weights():
    S = np.full((4, 7), 3.5)
    np.testing.assert_array_equal(pi2.probabilities(S), np.full((4, 7), 0.25))
    # the update then is the plain mean of the projected noises, time-averaged
    p = problem(3)
    p["eps"][:] = p["eps"][:1]  # identical rollouts → identical costs
    p["q"][:] = p["q"][:1]
    p["phi"][:] = p["phi"][0]
    Meps = pi2.project_noise(p["eps"][:1], p["g"], p["R"])[0]
    N = Meps.shape[0]
    wts = (N - np.arange(N))[:, None] * p["w"]
    expect = np.sum(wts[:, None, :] * Meps, axis=0) / wts.sum(axis=0)
    np.testing.assert_allclose(pi2.update(**p), expect, rtol=1e-12, atol=1e-12)


def test_large_h_puts_all_weight_on_the_cheapest_rollout():
    p = problem(4, K=5)
    p["R"] = 1e-9 * np.eye(p["theta"].shape[1])  # control cost negligible
    p["q"][:] = 0.0
    p["phi"] = np.array([5.0, 1.0, 3.0, 4.0, 2.0])
    P = weights(p, h=1e4)
    np.testing.assert_allclose(P[1], 1.0, atol=1e-12)
    Meps = pi2.project_noise(p["eps"], p["g"], p["R"])
    np.testing.assert_allclose(pi2.update(**p, h=1e4), pi2.update(**dict(p, eps=p["eps"][[1]], q=p["q"][[1]], phi=p["phi"][[1]])), atol=1e-9)
    assert Meps.shape == p["eps"].shape


def test_zero_noise_leaves_theta_unchanged():
    p = problem(5)
    p["eps"] = np.zeros_like(p["eps"])
    np.testing.assert_array_equal(pi2.update(**p), np.zeros_like(p["theta"]))


@pytest.mark.parametrize("seed", range(3))
def test_update_in_convex_hull_of_projected_noises(seed):
    """Per kernel, δθ is a convex combination (over rollouts and steps) of the projected noises,
    so it lies between their minimum and maximum."""
    p = problem(seed)
    d = pi2.update(**p)
    Meps = pi2.project_noise(p["eps"], p["g"], p["R"])  # (K,N,D,B)
    lo = Meps.min(axis=(0, 1))
    hi = Meps.max(axis=(0, 1))
    assert np.all(d >= lo - 1e-12) and np.all(d <= hi + 1e-12)


def test_shape_errors_name_the_argument():
    p = problem(0)
    with pytest.raises(ValueError, match=r"q must be \(K,N\)"):
        pi2.update(**dict(p, q=p["q"][:, :-1]))
    with pytest.raises(ValueError, match=r"eps must be"):
        pi2.update(**dict(p, eps=p["eps"][0]))
    with pytest.raises(ValueError, match="non-finite"):
        bad = p["phi"].copy()
        bad[0] = np.nan
        pi2.update(**dict(p, phi=bad))
