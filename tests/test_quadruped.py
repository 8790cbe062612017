"""quadruped-gap: the cost's terms, the ``clears_gap`` metric's clauses, and (slow) that PI² learns the
jump with the task's defaults."""

from __future__ import annotations

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.sim.execute import rollout_params
from tasks import quadruped_gap as qg


def _clearing_signals(K: int = 1, N: int = 100) -> dict[str, np.ndarray]:
    """Recorded signals of a jump that clears: every point above the floor, feet beyond the far edge,
    upright and at rest at the end."""
    trunk_pos = np.zeros((K, N, 3))
    trunk_pos[..., 0] = np.linspace(qg.START_X, 0.35, N)
    trunk_pos[..., 2] = 0.26
    trunk_z = np.zeros((K, N, 3))
    trunk_z[..., 2] = 1.0
    feet_x = np.tile(np.array([0.50, 0.50, 0.22, 0.22]), (K, N, 1))
    return {"trunk_pos": trunk_pos, "trunk_z": trunk_z, "trunk_vel": np.zeros((K, N, 3)),
            "low_z": np.full((K, N), 0.01), "feet_x": feet_x, "torque": np.full((K, N, 12), 1.0)}


def test_cost_terms_of_real_rollouts_read_the_signals_they_name():
    t = registry.make("quadruped-gap")
    p = rollout_params(t, run_seed=11, update=0, theta=t.initial_theta(), sigma=t.sigma0(), noise_mode="rollout",
                       indices=[-1, 0, 1, 2])
    sig, ok = t.execute(t.dmp().run(p))
    assert ok.all()
    terms = qg.GapJumpCost().terms(sig)
    q, phi = t.cost(sig)
    # (that the cost is the terms' sum is its definition; tests/data/curves.json holds it to the costs
    # recorded before the terms existed)
    assert terms["pit"].shape == q.shape and terms["land"].shape == phi.shape
    # the pit term is exactly the movement's steps with a body point below the floor's top
    np.testing.assert_array_equal(terms["pit"] > 0, sig["low_z"][:, :q.shape[1]] < 0)
    np.testing.assert_allclose(terms["distance"], -qg.W_DIST * t.metrics(sig)["jump_distance"])


def test_clears_gap_needs_every_clause():
    c = qg.GapJumpCost()
    assert c.metrics(_clearing_signals())["clears_gap"][0] == 1.0
    q, phi = c(_clearing_signals())
    assert np.all(q[0] > 0) and c.terms(_clearing_signals())["pit"].sum() == 0

    def spoiled(**change):
        s = _clearing_signals()
        for k, f in change.items():
            f(s[k])
        return c.metrics(s)

    def dip(a):
        a[0, 70] = -0.01  # one point 1 cm below the floor's top for 10 ms

    def short(a):
        a[0, -1, 2] = 0.05  # a hind foot ends over the gap

    def tilted(a):
        a[0, -1] = [0.6, 0.0, 0.8]

    def moving(a):
        a[0, -1, 0] = 0.4  # still travelling at 0.4 m/s

    m = spoiled(low_z=dip)
    assert m["clears_gap"][0] == 0.0 and m["in_gap"][0] == pytest.approx(0.01)
    assert spoiled(feet_x=short)["clears_gap"][0] == 0.0
    assert spoiled(trunk_z=tilted)["clears_gap"][0] == 0.0
    m = spoiled(trunk_vel=moving)
    assert m["clears_gap"][0] == 0.0 and m["final_speed"][0] == pytest.approx(0.4)
    # the cost ranks them: a dip into the gap costs its depth, a foot short of the far edge its distance
    s = _clearing_signals()
    dip(s["low_z"])
    assert c.terms(s)["pit"].sum() == pytest.approx(qg.W_PIT * 0.01)


def test_settling_phase_holds_the_last_target_and_the_end_is_read_after_it(monkeypatch):
    monkeypatch.setattr(qg, "SETTLE", 0.4)
    t = registry.make("quadruped-gap")
    N, H = t.layout.n_steps, t.settle_steps
    assert H == 40
    traj = t.dmp().run(t.initial_theta()[None])
    u = t.controls(traj)
    assert u.shape == (1, (N + H) * qg.SUBSTEPS, 12)
    np.testing.assert_array_equal(u[0, N * qg.SUBSTEPS:], np.broadcast_to(traj.y[0, -1], (H * qg.SUBSTEPS, 12)))
    sig, ok = t.execute(traj)
    assert ok.all() and sig["trunk_pos"].shape == (1, N + H, 3)
    q, phi = t.cost(sig)
    assert q.shape == (1, N)

    # a landing still moving at the movement's end that comes to rest during the settling phase clears
    c = qg.GapJumpCost(n_move=100)
    s = _clearing_signals(N=140)
    s["trunk_vel"][0, 90:120, 0] = 0.6
    assert c.metrics(s)["clears_gap"][0] == 1.0 and c.terms(s)["final_speed"][0] == 0.0
    # ... and one at rest at the movement's end that slides into the gap afterwards does not, and pays for it
    s = _clearing_signals(N=140)
    s["low_z"][0, 110:] = -0.03
    s["feet_x"][0, 110:, 2:] = 0.05
    m, terms = c.metrics(s), c.terms(s)
    assert m["clears_gap"][0] == 0.0 and m["in_gap"][0] == pytest.approx(0.30)
    assert terms["pit"].sum() == 0 and terms["settle"][0] > qg.W_PIT * 0.03 * 30 * 0.99
    assert terms["land"][0] > 0


@pytest.mark.slow
def test_pi2_learns_to_clear_the_gap_with_the_defaults():
    """One seed, the documented settings (K = 10, reuse 5, σ annealed linearly over 150 updates): the
    learned jump clears the gap with the whole body, at least 15 cm longer than the hand-made one, and
    every θ of the last 30 updates costs less than θ₀."""
    from pi2_dist.learner.inprocess import run_inprocess
    from pi2_dist.optim.factory import make_optimizer

    t = registry.make("quadruped-gap")
    opt = make_optimizer("pi2", t, n_updates=150, n_rollouts=10, n_reuse=5, seed=0, noise_mode="rollout",
                         annealing="linear")
    curve = run_inprocess(t, opt)
    cost = np.array([r.cost for r in curve])
    jump = np.array([r.metrics["jump_distance"] for r in curve])
    assert curve[0].metrics["clears_gap"] == 0.0
    assert curve[-1].metrics["clears_gap"] == 1.0 and curve[-1].metrics["in_gap"] == 0.0
    assert jump[-1] - jump[0] >= 0.15
    assert np.all(cost[-30:] < cost[0]), cost[-30:]
    assert cost[-1] < cost[0] - 300


def _sweep_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "quadruped_sweep.py"
    spec = importlib.util.spec_from_file_location("quadruped_sweep", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_exploration_variants_of_the_sweep_script():
    """The experiment-only variants of scripts/quadruped_sweep.py: with one start and nothing capped
    they are the task; with three starts the cost is the mean of the three single-start costs, each
    counting the distance from its own start; a distance cap stops paying beyond it."""
    sw = _sweep_module()
    base = registry.make("quadruped-gap")
    p = rollout_params(base, run_seed=3, update=0, theta=base.initial_theta(), sigma=base.sigma0(),
                       noise_mode="rollout", indices=[-1, 0, 1])
    ref = base.rollout(p)
    same = sw.Variant(sigma=90.0).rollout(p)
    np.testing.assert_array_equal(same.q, ref.q)
    np.testing.assert_array_equal(same.phi, ref.phi)
    np.testing.assert_array_equal(same.metrics["clears_gap"], ref.metrics["clears_gap"])

    offs = (-0.01, 0.0, 0.01)
    three = sw.Variant(sigma=90.0, offsets=offs).rollout(p)
    singles = []
    for dx in offs:
        v = sw.Variant(sigma=90.0)
        v.offsets = (0.0,)
        qpos = v.initial_qpos()
        qpos[0] += dx
        v.initial_qpos = lambda q=qpos: q.copy()
        b = v.rollout(p)
        # the distance term of a start dx counts from it: the single-start task counts it from START_X
        singles.append((b.q, b.phi + qg.W_DIST * dx, b.metrics["jump_distance"] - dx))
    np.testing.assert_allclose(three.q, np.mean([s[0] for s in singles], axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(three.phi, np.mean([s[1] for s in singles], axis=0), rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(three.metrics["jump_distance"], singles[1][2])
    assert not np.allclose(singles[0][1], singles[2][1])  # the starts differ (the landing term)

    capped = sw.Variant(sigma=90.0, dist_cap=0.40).rollout(p)
    jump = ref.metrics["jump_distance"]
    assert np.any(jump > 0.40) and np.any(jump < 0.40)  # one rollout beyond the cap, others short of it
    np.testing.assert_allclose(capped.phi - ref.phi, qg.W_DIST * np.maximum(0.0, jump - 0.40), atol=1e-9)

    # the cap with several starts: each start's own distance is capped (a distance counted from START_X
    # would cross the cap at another jump), then the mean is taken
    both = sw.Variant(sigma=90.0, offsets=offs, dist_cap=0.37).rollout(p)  # θ₀ jumps 0.376 m from each start
    want = np.mean([s[1] + qg.W_DIST * np.maximum(0.0, s[2] - 0.37) for s in singles], axis=0)
    np.testing.assert_allclose(both.phi, want, rtol=1e-12, atol=1e-9)

    # the speed window: the final-speed term becomes WEIGHT per m/s of the mean speed over the last W steps
    win = sw.Variant(sigma=90.0, speed_window=20, speed_weight=300.0)
    sig, _ = win.execute(base.dmp().run(p))
    v = np.linalg.norm(sig["trunk_vel"], axis=-1)
    want = ref.phi - qg.W_FINAL_SPEED * np.maximum(0.0, v[:, -1] - qg.SPEED_FREE) + 300.0 * v[:, -20:].mean(axis=1)
    np.testing.assert_allclose(win.rollout(p).phi, want, rtol=1e-12, atol=1e-9)
    assert not np.allclose(want, ref.phi)


def test_the_friction_variant_of_the_sweep_script_is_the_mean_over_its_frictions():
    """``frictions=``: each rollout's cost is the mean of its costs under each friction scale (each a
    task whose geoms' sliding friction is scaled), its metrics those at the task's own friction."""
    sw = _sweep_module()
    base = registry.make("quadruped-gap")
    p = rollout_params(base, run_seed=3, update=0, theta=base.initial_theta(), sigma=base.sigma0(),
                       noise_mode="rollout", indices=[-1, 0, 1])
    ref = base.rollout(p)
    scales = (0.75, 1.0, 1.25)
    both = sw.Frictions(sigma=90.0, scales=scales).rollout(p)
    singles = [ref if x == 1.0 else sw._Scaled(sigma=90.0, scale=x).rollout(p) for x in scales]
    assert sw._Scaled(sigma=90.0, scale=1.25).model().geom_friction[0, 0] == 1.25 * base.model().geom_friction[0, 0]
    assert not np.allclose(singles[0].phi, singles[2].phi)  # the frictions change the outcome
    np.testing.assert_allclose(both.q, np.mean([b.q for b in singles], axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(both.phi, np.mean([b.phi for b in singles], axis=0), rtol=1e-12, atol=1e-9)
    for k in ref.metrics:
        np.testing.assert_array_equal(both.metrics[k], ref.metrics[k])
    with pytest.raises(ValueError, match="include 1"):
        sw.Frictions(sigma=90.0, scales=(0.9, 1.1))


def test_abduction_damping_is_the_other_joints_unless_set(monkeypatch):
    from tasks import quadruped_model as qm

    xml = qm.model_xml(gap=qg.GAP, start_x=qg.START_X)
    assert xml.count(f'kv="{qm.KV}"') == 12
    monkeypatch.setattr(qm, "KV_ABD", 3.0)
    xml3 = qm.model_xml(gap=qg.GAP, start_x=qg.START_X)
    assert xml3.count('kv="3.0"') == 4 and xml3.count(f'kv="{qm.KV}"') == 8
