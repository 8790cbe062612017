"""Noise from seeds: deterministic, independent streams, identical in another process."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pi2_dist.core.noise import EVAL_INDEX, NOISE_MODES, rollout_noise, standard_noise

KW = dict(n_steps=20, n_basis=5, sigma=np.array([1.0, 2.0, 0.5]))
ACTIVE = np.repeat(np.arange(5), 4)


@pytest.mark.parametrize("mode", NOISE_MODES)
def test_same_seed_same_noise_other_seed_other_noise(mode):
    a = rollout_noise(7, 3, 2, mode=mode, active=ACTIVE, **KW)
    b = rollout_noise(7, 3, 2, mode=mode, active=ACTIVE, **KW)
    assert a.shape == (20, 3, 5)
    np.testing.assert_array_equal(a, b)
    for other in [(8, 3, 2), (7, 4, 2), (7, 3, 3)]:
        assert not np.array_equal(a, rollout_noise(*other, mode=mode, active=ACTIVE, **KW))


def test_modes_structure_and_scale():
    z = standard_noise(1, 0, 0, n_steps=20, n_dof=3, n_basis=5, mode="rollout")
    assert np.all(z == z[0])
    zb = standard_noise(1, 0, 0, n_steps=20, n_dof=3, n_basis=5, mode="basis", active=ACTIVE)
    assert np.all(np.count_nonzero(zb, axis=-1) == 1)  # only the most active kernel is perturbed
    assert np.all(zb[np.arange(20), :, ACTIVE] != 0)
    eps = rollout_noise(1, 0, 0, mode="rollout", **KW)
    np.testing.assert_allclose(eps / KW["sigma"][None, :, None], z)
    big = standard_noise(3, 1, 1, n_steps=2000, n_dof=2, n_basis=5, mode="step")
    assert abs(big.std() - 1) < 0.02 and abs(big.mean()) < 0.02


def test_eval_index_is_noiseless_and_bad_seeds_are_refused():
    np.testing.assert_array_equal(rollout_noise(1, 0, EVAL_INDEX, mode="step", **KW), 0.0)
    with pytest.raises(ValueError, match="run_seed"):
        rollout_noise(-1, 0, 0, mode="step", **KW)
    with pytest.raises(ValueError, match="unknown noise mode"):
        rollout_noise(1, 0, 0, mode="pink", **KW)
    with pytest.raises(ValueError, match="basis noise needs"):
        rollout_noise(1, 0, 0, mode="basis", **KW)


def test_global_rng_untouched():
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    rollout_noise(1, 2, 3, mode="step", **KW)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_identical_in_a_fresh_process():
    code = (
        "import json, numpy as np; from pi2_dist.core.noise import rollout_noise;"
        "e = rollout_noise(11, 5, 4, sigma=np.array([1.0, 2.0, 0.5]), n_steps=20, n_basis=5, mode='step');"
        "print(json.dumps(e.ravel().tolist()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    other = np.array(json.loads(out)).reshape(20, 3, 5)
    np.testing.assert_array_equal(other, rollout_noise(11, 5, 4, mode="step", **KW))


def test_cov_factor():
    L = np.stack([np.linalg.cholesky(np.eye(5) + 0.5) for _ in range(3)])
    e = rollout_noise(1, 0, 0, mode="step", cov_factor=L, **KW)
    z = standard_noise(1, 0, 0, n_steps=20, n_dof=3, n_basis=5, mode="step")
    np.testing.assert_allclose(e, np.einsum("dab,tdb->tda", L, z) * KW["sigma"][None, :, None], atol=1e-12)
