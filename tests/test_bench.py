"""``pi2 bench``: the fast paths it relies on against their references, and a smoke run over real
processes and real Zenoh on a tiny configuration."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pi2_dist.core import noise, pi2
from pi2_dist.core.dmp import DMP
from support import references


def _problem(seed, K=7, N=30, D=4, B=6, diag=False):
    rng = np.random.default_rng(seed)
    dmp = DMP(np.zeros(D), np.ones(D), n_basis=B, duration=N * 0.01, dt=0.01)
    A = rng.standard_normal((B, B))
    R = np.diag(rng.random(B) + 0.1) * 1e-3 if diag else A @ A.T + B * np.eye(B)
    return dict(theta=rng.standard_normal((D, B)) * 50, eps=rng.standard_normal((K, N, D, B)) * 5,
                q=rng.random((K, N)) * 10, phi=rng.random(K) * 100, g=dmp.g, w=dmp.w, R=R)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("diag", [False, True])
def test_fast_pi2_update_matches_reference(seed, diag):
    p = _problem(seed, diag=diag)
    np.testing.assert_allclose(pi2.update(**p), references.update_reference(**p), rtol=1e-12, atol=1e-12)
    Meps = pi2.project_noise(p["eps"], p["g"], p["R"])
    np.testing.assert_allclose(Meps, references.project_noise_reference(p["eps"], p["g"], p["R"]), rtol=1e-12, atol=1e-12)
    c = pi2.control_costs(p["theta"], Meps, p["R"])
    np.testing.assert_allclose(c, references.control_costs_reference(p["theta"], Meps, p["R"]), rtol=1e-12)
    total = p["phi"] + p["q"].sum(1) + c.sum(1)
    np.testing.assert_allclose(pi2.total_costs(p["theta"], p["eps"], p["q"], p["phi"], p["g"], p["R"]), total,
                               rtol=1e-12)


def test_fast_update_refuses_non_finite_noise():
    p = _problem(0)
    p["eps"][1, 2, 3, 4] = np.inf
    with pytest.raises(ValueError, match="eps has non-finite"):
        pi2.update(**p)


def test_seed_states_equal_numpy_seed_sequence():
    rng = np.random.default_rng(1)
    cases = [(0, 0), (2**32 - 1, 1), (2**32, 7), (2**63 - 1, 2**31 - 1)]
    cases += [(int(rng.integers(0, 2**63)), int(rng.integers(0, 2**31))) for _ in range(10)]
    for seed, upd in cases:
        idx = [0, 1, 2**31 - 1, *map(int, rng.integers(0, 2**31, 17))]  # >= 16: the vectorized seeding
        st = noise.seed_states(seed, upd, idx)
        for k, i in enumerate(idx):
            np.testing.assert_array_equal(st[k], np.random.SeedSequence([seed, upd, i]).generate_state(4, np.uint64))
        for g, i in zip(noise.batch_rngs(seed, upd, idx), idx):
            assert g.bit_generator.state == noise.rollout_rng(seed, upd, i).bit_generator.state


@pytest.mark.parametrize("mode", noise.NOISE_MODES)
def test_batch_noise_bitwise_equal_reference(mode):
    kw = dict(sigma=np.array([1.0, 2.5, 0.3]), n_steps=20, n_basis=5, mode=mode, active=np.repeat(np.arange(5), 4))
    for idx in ([noise.EVAL_INDEX, 0, 3, 4, 99], list(range(20)), [noise.EVAL_INDEX, *range(20)], [3, noise.EVAL_INDEX, 5],
                [noise.EVAL_INDEX]):  # with and without the noiseless row, anywhere; few and >= 16 (vectorized seeding)
        ref = noise.batch_noise_reference(7, 2, idx, **kw)
        np.testing.assert_array_equal(noise.batch_noise(7, 2, idx, **kw).view(np.uint64), ref.view(np.uint64))
        out = np.full(ref.shape, np.nan)
        assert noise.batch_noise(7, 2, idx, out=out, **kw) is out
        np.testing.assert_array_equal(out.view(np.uint64), ref.view(np.uint64))
    idx = [noise.EVAL_INDEX, 0, 3, 4, 99]
    L = np.broadcast_to(np.tril(np.ones((5, 5))) * 0.3, (3, 5, 5)).copy()
    np.testing.assert_array_equal(noise.batch_noise(7, 2, idx, cov_factor=L, **kw),
                                  noise.batch_noise_reference(7, 2, idx, cov_factor=L, **kw))
    assert noise.batch_noise(7, 2, [], **kw).shape == (0, 20, 3, 5)


def test_rollout_params_bitwise_equal_reference():
    from pi2_dist.core import registry
    from pi2_dist.sim.execute import rollout_params, rollout_params_reference

    task = registry.make("viapoint-kin-10")
    theta = np.random.default_rng(0).standard_normal((10, 10)) * 100
    for mode in noise.NOISE_MODES:
        kw = dict(run_seed=3, update=2, theta=theta, sigma=task.sigma0(), noise_mode=mode, indices=[-1, 0, 4, 5])
        np.testing.assert_array_equal(rollout_params(task, **kw), rollout_params_reference(task, **kw))


def test_ray_column_skips_with_a_clear_message(monkeypatch):
    from pi2_dist.bench import baselines

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    why = baselines.ray_available()
    assert "Ray column skipped" in why and "pip install" in why


def test_bench_smoke_over_real_processes(tmp_path):
    """A tiny `pi2 bench` end to end: raw, pi2 local, Pool, latency, wire, capacity, scaling, work (verify:
    its own smoke below)."""
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "pi2_dist.cli", "bench", "--task", "viapoint-kin-2", "--workers", "2",
           "--updates", "2", "--warmup", "1", "--rounds", "2", "--tiny-updates", "3", "--fake-workers", "3", "--fake-per-worker", "1",
           "--fake-processes", "1", "--fake-updates", "2", "--scaling", "1", "--skip", "ray,verify", "--json", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads(out.read_text())
    thr = rep["throughput"]
    for mode in ("sim_only", "raw", "local", "pool"):
        assert thr[mode]["rollouts_per_s"] > 0, mode
    # the same ask/tell and the same rollouts in every mode: the learning curves are equal bit for bit
    assert rep["curves_equal"] and all(rep["curves_equal"].values()), rep["curves_equal"]
    assert set(rep["latency"]) >= {"raw", "local", "pool"}
    w = rep["wire"]
    assert w["measured"]["result_B"] > 0 and w["eps_B"] > w["result_B_per_rollout_codec"]
    cap = rep["capacity"][0]
    # the only drops allowed: losing copies of a ticket the scheduler gave to more than one newcomer
    assert cap["joined"] == 3 and cap["absorb_per_s_cpu"] > 0 and cap["absorb_per_s_thread"] > 0, cap
    assert set(cap["dropped"]) <= {"stale", "late"}, cap
    assert rep["scaling"][0]["workers"] == 1
    assert rep["work"]["50x10_K10_N250"]["tell_ms"] > 0
    assert any(t["target"].startswith("pi2 local / raw") for t in rep["targets"])


def test_bench_bad_flags_give_one_line():
    p = subprocess.run([sys.executable, "-m", "pi2_dist.cli", "bench", "--task", "nope"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "unknown task" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "pi2_dist.cli", "bench", "--task", "viapoint-kin-2", "--only", "bogus"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "unknown section" in p.stderr


def test_bench_verify_section_smoke(tmp_path):
    """`pi2 bench --only verify` on a tiny run: verification off, default and all, each with numbers, the
    probation phase apart, the same curve in every mode (no timing asserted)."""
    out = tmp_path / "verify.json"
    cmd = [sys.executable, "-m", "pi2_dist.cli", "bench", "--task", "viapoint-kin-2", "--workers", "2", "--only",
           "verify", "--warmup", "1", "--rounds", "1", "--verify-updates", "3", "--verify-lead", "0", "--json", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    v = json.loads(out.read_text())["verify"]
    for mode in ("off", "default", "all"):
        assert v[mode]["rollouts_per_s"] > 0 and v[mode]["updates_measured"] >= 3, (mode, v[mode])
    assert v["off"]["rollouts_checked"] == 0
    assert v["all"]["rollouts_checked"] > 0 and v["all"]["updates_with_a_check"] > 0
    assert v["default"]["vs_off_by_round"] and v["all"]["vs_off_median"] > 0
    pr = v["probation_phase"]
    assert pr["updates_median"] >= 1 and pr["default_ms_median"] > 0 and pr["off_ms_median"] > 0
    assert pr["rounds"][0]["default_checked"] > 0  # every rollout of a new worker is checked
    assert all(v["curves_equal"].values()) and not v["quarantined"], v
    assert "Verification (pi2 local" in p.stdout
