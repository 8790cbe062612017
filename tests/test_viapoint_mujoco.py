"""The MuJoCo via-point arms: generator, bitwise determinism of every execution path, divergence, learning."""

import mujoco
import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.optim.optimizer import PI2
from pi2_dist.learner.inprocess import curve_costs, run_inprocess
from pi2_dist.sim.execute import rollout_params
from pi2_dist.sim.mjsim import quiet_mujoco_log
from tasks import planar_arm
from tasks.viapoint import ViaPointArmBase, forward_kinematics
from tasks.viapoint_mujoco import MuJoCoViaPointArm, make


@pytest.fixture(autouse=True, scope="module")
def _no_mujoco_log_file():
    with quiet_mujoco_log():  # divergence tests would write MUJOCO_LOG.TXT into the working tree
        yield


@pytest.fixture(scope="module")
def arm2():
    return registry.make("viapoint-2")


@pytest.fixture(scope="module")
def arm10():
    return registry.make("viapoint-10")


def noisy_params(task, K, seed=0, scale=1.0):
    return rollout_params(task, run_seed=seed, update=0, theta=task.initial_theta(),
                          sigma=scale * task.sigma0(), noise_mode="rollout", indices=list(range(-1, K - 1)))


def test_registered_with_the_shared_base(arm2):
    for d in (2, 10, 50):
        t = registry.make(f"viapoint-{d}")
        assert isinstance(t, ViaPointArmBase) and t.open_loop and t.name == f"viapoint-{d}"
        assert (t.layout.n_dof, t.layout.n_steps, t.layout.dt) == (d, 50, 0.01)
    assert "mujoco" in next(e for e in registry.entries() if e.name == "viapoint-2").tags


@pytest.mark.parametrize("n", [1, 2, 10, 50])
def test_generator_builds_the_chain(n):
    m = planar_arm.load(n)
    assert (m.nq, m.nv, m.nu) == (n, n, n)
    assert m.opt.timestep == 0.002
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(n)]
    assert names == [f"joint_{i + 1}" for i in range(n)]
    np.testing.assert_allclose(m.body_mass[2:].sum(), 1.0, rtol=1e-12)  # world, base, links
    kp, kv = planar_arm.servo_gains(n)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], kp, rtol=1e-15)
    np.testing.assert_allclose(-m.actuator_biasprm[:, 2], kv, rtol=1e-15)
    # the end-effector site is the kinematic arm's end effector
    d = mujoco.MjData(m)
    d.qpos[:] = np.random.default_rng(n).uniform(-1, 1, n)
    mujoco.mj_kinematics(m, d)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
    np.testing.assert_allclose(d.site_xpos[site, :2], forward_kinematics(d.qpos.copy()), atol=1e-12)


def test_generator_checks_its_arguments():
    with pytest.raises(ValueError, match="at least one link"):
        planar_arm.make_model(0)
    with pytest.raises(ValueError, match="omega must be positive"):
        planar_arm.make_model(3, omega=0)


def test_controls_interpolate_to_the_dmp_samples(arm2):
    traj = arm2.dmp().run(noisy_params(arm2, 3))
    u = arm2.controls(traj)
    assert u.shape == (3, 250, 2)
    assert np.array_equal(u[:, 4::5], traj.y)  # the target at each policy time is y itself
    np.testing.assert_allclose(u[:, 0], 0.8 * arm2.dmp().y0 + 0.2 * traj.y[:, 0], rtol=1e-14)
    one = MuJoCoViaPointArm(2, substeps=1)
    assert np.array_equal(one.controls(one.dmp().run(noisy_params(one, 2))), one.dmp().run(noisy_params(one, 2)).y)


@pytest.mark.parametrize("name", ["arm2", "arm10"])
def test_every_execution_path_is_bitwise_identical(name, request):
    task = request.getfixturevalue(name)
    p = noisy_params(task, 5, seed=3)
    traj = task.dmp().run(p)
    ref, ok_ref = task.execute(traj, reference=True)
    assert ok_ref.all()
    for threads in (1, 2):
        sig, ok = task.execute(traj, threads=threads)
        assert np.array_equal(ok, ok_ref)
        for k in ref:
            assert np.array_equal(sig[k], ref[k]), (k, threads)
    # alone, in a reversed batch and via task.rollout (costs) for 1 and 2 threads
    full = task.rollout(p, threads=2)
    rev = task.rollout(p[::-1].copy(), threads=1)
    assert np.array_equal(rev.q[::-1], full.q)
    for k in (0, 4):
        alone = task.rollout(p[k:k + 1], threads=1)
        assert np.array_equal(alone.q[0], full.q[k]) and np.array_equal(alone.phi[0], full.phi[k])
        assert alone.metrics["via_error"][0] == full.metrics["via_error"][k]
    q_ref, phi_ref = task.cost(ref)
    assert np.array_equal(q_ref, full.q) and np.array_equal(phi_ref, full.phi)


def test_signals_are_the_simulated_arm(arm2):
    sig, ok = arm2.execute(arm2.dmp().run(noisy_params(arm2, 2)))
    assert sig["qpos"].shape == sig["qvel"].shape == sig["qacc"].shape == (2, 50, 2)
    assert sig["ee"].shape == (2, 50, 2)
    np.testing.assert_allclose(sig["ee"], forward_kinematics(sig["qpos"]), atol=1e-12)
    dv = np.diff(np.concatenate([np.zeros((2, 1, 2)), sig["qvel"]], axis=1), axis=1) / 0.01
    np.testing.assert_allclose(sig["qacc"], dv, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("absurd", [np.nan, 1e30])
def test_absurd_theta_is_a_diverged_rollout(arm2, absurd):
    p = noisy_params(arm2, 4, seed=5)
    p[2] = absurd
    for threads in (1, 2):
        res = arm2.rollout(p, threads=threads)
        assert res.status == ["ok", "ok", "diverged", "ok"]
        assert res.q[2].sum() == 0 and np.isnan(res.metrics["via_error"][2])
        assert "diverged" in res.reason[2]
    sig, ok = arm2.execute(arm2.dmp().run(p), reference=True)
    assert ok.tolist() == [True, True, False, True] and np.isnan(sig["qpos"][2]).all()
    healthy = arm2.rollout(p[3:4])
    assert np.array_equal(healthy.q[0], res.q[3])


def test_an_unstable_model_diverges_without_raising():
    task = make(2, omega=2e4)  # servo far too stiff for a 2 ms step
    res = task.rollout(noisy_params(task, 3), threads=2)
    assert res.status == ["diverged"] * 3


def test_learning_smoke(arm2):
    opt = PI2.for_task(arm2, n_updates=20, n_rollouts=10, n_reuse=5, seed=1)
    curve = run_inprocess(arm2, opt, threads=2)
    costs = curve_costs(curve)
    assert len(costs) == 21 and np.all(np.isfinite(costs))
    assert costs[-1] < 0.1 * costs[0]
    assert curve[-1].metrics["via_error"] < curve[0].metrics["via_error"]


@pytest.mark.parametrize("n", [2, 10, 50])
def test_servos_are_stable_at_the_2ms_step(n):
    m = planar_arm.load(n)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    M = np.zeros((n, n))
    mujoco.mj_fullM(m, d, M)
    kp, _ = planar_arm.servo_gains(n)
    stiffest = np.sqrt(np.max(np.linalg.eigvals(np.linalg.solve(M, np.diag(kp))).real))
    assert m.opt.timestep * stiffest < 1.5  # semi-implicit Euler needs h·ω < 2


def test_another_process_computes_the_same_bits(arm10):
    """A worker in another process (spawned, 2 threads) returns the learner's bits."""
    import hashlib
    import subprocess
    import sys

    code = (
        "import hashlib, numpy as np\n"
        "from pi2_dist.core import registry\n"
        "from pi2_dist.sim.execute import run_rollouts\n"
        "t = registry.make('viapoint-10')\n"
        "r = run_rollouts(t, run_seed=11, update=3, theta=np.full((10, 10), 5.0), sigma=t.sigma0(),\n"
        "                 noise_mode='rollout', indices=[-1, 0, 1, 2], threads=2)\n"
        "print(hashlib.sha256(r.q.tobytes() + r.phi.tobytes()).hexdigest())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    from pi2_dist.sim.execute import run_rollouts

    r = run_rollouts(arm10, run_seed=11, update=3, theta=np.full((10, 10), 5.0), sigma=arm10.sigma0(),
                     noise_mode="rollout", indices=[-1, 0, 1, 2], threads=1)
    assert out.stdout.strip() == hashlib.sha256(r.q.tobytes() + r.phi.tobytes()).hexdigest()


def test_render_spec_replays_the_noiseless_rollout(arm2):
    theta = np.random.default_rng(0).normal(0, 50, (2, 10))
    model, state0, ctrl, camera = arm2.render_spec(theta)
    assert ctrl.shape == (250, 2) and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0
    d = mujoco.MjData(model)
    mujoco.mj_setState(model, d, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for t in range(150):
        d.ctrl[:] = ctrl[t]
        mujoco.mj_step(model, d)
    sig, _ = arm2.execute(arm2.dmp().run(theta[None]))
    assert np.array_equal(d.qpos, sig["qpos"][0, 29])  # the state at 300 ms


@pytest.mark.slow
@pytest.mark.parametrize("d", [2, 10, 50])
def test_learns_the_via_point_within_1cm(d):
    """Issue 2's acceptance: K=10, reuse 5, at most 100 updates, within 1 cm (docs/results.md)."""
    task = registry.make(f"viapoint-{d}")
    opt = PI2.for_task(task, n_updates=100, n_rollouts=10, n_reuse=5, seed=0)
    curve = run_inprocess(task, opt, threads=2)
    assert curve[-1].metrics["via_error"] < 0.01
