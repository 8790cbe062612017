"""The robot tasks (quadruped-gap, phantom-gains) and ``pi2 render``.

Fast: a handful of rollouts per task (the shared conformance test covers the rest of the task
contract), real MuJoCo, the render command in a real subprocess.
"""

import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.sim.execute import rollout_params

ROBOT_TASKS = ("quadruped-gap", "phantom-gains")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=ROBOT_TASKS)
def task(request):
    return registry.make(request.param)


def _params(task, seed, K=3, sigma_scale=1.0):
    return rollout_params(task, run_seed=seed, update=0, theta=task.initial_theta(),
                          sigma=task.sigma0() * sigma_scale, noise_mode="rollout", indices=list(range(-1, K - 1)))


def test_registered_and_models_load(task):
    assert task.name in registry.names()
    lay = task.layout
    assert task.dmp().n_dof == lay.n_dof and task.initial_theta().shape == (lay.n_dof, lay.n_basis)
    m = task.render_spec(task.initial_theta())[0]
    assert m.nu > 0 and m.nq > 0


def test_costs_finite_deterministic_and_batch_independent(task):
    p = _params(task, seed=3)
    a = task.rollout(p)
    b = task.rollout(p.copy(), threads=2)
    alone = task.rollout(p[1:2])
    N = task.layout.n_steps
    assert a.q.shape == (3, N) and a.phi.shape == (3,)
    assert a.status == ["ok"] * 3
    assert np.all(np.isfinite(a.q)) and np.all(np.isfinite(a.phi))
    np.testing.assert_array_equal(a.q, b.q)  # same seed, other thread count: bitwise
    np.testing.assert_array_equal(a.phi, b.phi)
    np.testing.assert_array_equal(alone.q[0], a.q[1])  # alone == in a batch, bitwise
    np.testing.assert_array_equal(alone.phi[0], a.phi[1])
    for k, v in a.metrics.items():
        assert v.shape == (3,), k
        np.testing.assert_array_equal(v, b.metrics[k])


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning", "ignore:overflow:RuntimeWarning")
def test_diverging_rollout_is_reported_not_raised(task):
    p = _params(task, seed=4)
    p[1] = np.nan  # a non-finite policy (e.g. a corrupted θ from a foreign updater)
    p[2] = np.inf  # an overflowing one
    res = task.rollout(p)
    assert res.status[0] == "ok"
    assert res.status[1] == "diverged" and res.status[2] == "diverged"
    assert res.reason[1] and np.all(np.isfinite(res.q)) and np.all(np.isfinite(res.phi))


def test_cost_code_runs_on_recorded_signals_alone(task):
    """A robot driver that records the same signals reuses cost() and metrics() unchanged."""
    traj = task.dmp().run(task.initial_theta()[None])
    sig, ok = task.execute(traj)
    recorded = {k: np.array(v) for k, v in sig.items()}  # as if loaded from a log
    q, phi = task.cost(recorded)
    q2, phi2 = task.cost(sig)
    np.testing.assert_array_equal(q, q2)
    np.testing.assert_array_equal(phi, phi2)


def test_quadruped_hand_jump_barely_fails_to_clear():
    t = registry.make("quadruped-gap")
    traj = t.dmp().run(t.initial_theta()[None])
    sig, ok = t.execute(traj)
    m = t.metrics(sig)
    assert ok[0]
    assert 0.25 < m["jump_distance"][0] < 0.5  # front legs land beyond the gap...
    assert m["clears_gap"][0] == 0.0  # ...but the hind feet stay on the near edge
    assert m["hind_margin"][0] < 0
    # the DMP fit reproduces the hand-designed target trajectory
    from tasks.quadruped_gap import hand_jump

    assert np.sqrt(np.mean((traj.y[0] - hand_jump()) ** 2)) < 0.12  # rad; the 30 ms push corners are smoothed


def test_phantom_gain_schedule_is_open_loop_pd():
    """The affine-gain actuators reproduce K_p (q_des − q) + K_d (q̇_des − q̇) exactly."""
    import mujoco

    from tasks import phantom_gains as pg

    t = registry.make("phantom-gains")
    theta = np.zeros((6, t.layout.n_basis))
    theta[3:, 4] = 300.0  # a gain bump
    traj = t.dmp().run(theta[None])
    model, s0, ctrl, _ = t.render_spec(theta)
    d = mujoco.MjData(model)
    mujoco.mj_setState(model, d, s0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d.qvel[:] = [0.3, -0.2, 0.1]
    d.ctrl[:] = ctrl[250]
    mujoco.mj_forward(model, d)
    k = 250 // pg.SUBSTEPS
    kp, kd = pg.gains(traj.y[0, k, 3:])
    want = kp * (traj.y[0, k, :3] - d.qpos) + kd * (traj.yd[0, k, :3] - d.qvel)
    got = d.actuator_force.reshape(3, 3).sum(axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    assert np.all(kp >= 10 - 1e-9) and np.all(kp <= 1000 + 1e-9)


def test_phantom_on_a_robot_gets_targets_and_gains_and_one_run_is_one_condition():
    """``robot_reference`` gives a 3-joint robot the joint targets and the gain schedule the simulation
    applies; the cost of one run (one friction condition, as a robot records it) is the task's cost
    restricted to that condition."""
    from types import SimpleNamespace

    from pi2_dist.robot.driver import Limits, check_reference
    from pi2_dist.robot.runner import cost_of, references
    from tasks import phantom_gains as pg

    t = registry.make("phantom-gains")
    job = SimpleNamespace(seed=7, update=2, theta=t.initial_theta(), sigma=t.sigma0(), noise_mode="rollout",
                          cov_factor=None, explicit=None, run="r")
    refs = references(t, job, [0, 1])
    params = rollout_params(t, run_seed=7, update=2, theta=job.theta, sigma=job.sigma, noise_mode="rollout",
                            indices=[0, 1])
    traj = t.dmp().run(params)
    sig, ok = t.execute(traj)
    assert ok.all()
    u = t.controls(traj).reshape(2, -1, 3, 3)[:, ::pg.SUBSTEPS]  # (K,N,joint,(ff,kp,kd)) the simulation applied
    N = t.layout.n_steps
    lim = Limits(position=np.tile([-3.0, 3.0], (3, 1)), velocity=np.full(3, 50.0))
    for k, ref in enumerate(refs):
        assert ref.q.shape == (N, 3) and check_reference(ref, lim) == ""
        np.testing.assert_array_equal(ref.home, pg.Q_START)
        np.testing.assert_array_equal(ref.q, traj.y[k, :, :3])
        np.testing.assert_array_equal(ref.gains["kp"], u[k, :, :, 1])
        np.testing.assert_array_equal(ref.gains["kd"], u[k, :, :, 2])
        for c in range(len(pg.CONDITIONS)):
            recorded = {"tip": sig["tip"][k, :, c], "qvel": sig["qvel"][k, :, c], "kp": ref.gains["kp"]}
            q, phi, mets = cost_of(t, recorded, N)
            want_q, want_phi = t.cost({"tip": sig["tip"][k:k + 1, :, c:c + 1], "qvel": sig["qvel"][k:k + 1, :, c:c + 1],
                                       "kp": sig["kp"][k:k + 1]})
            np.testing.assert_array_equal(q, want_q[0])
            assert phi == want_phi[0] and np.isfinite(mets["via_error"])
    # averaged over the three conditions, the single runs give the simulation's cost (q and φ are linear in
    # the per-condition terms)
    runs = [cost_of(t, {"tip": sig["tip"][0, :, c], "qvel": sig["qvel"][0, :, c], "kp": refs[0].gains["kp"]}, N)
            for c in range(3)]
    q_all, phi_all = t.cost({k: v[:1] for k, v in sig.items()})
    np.testing.assert_allclose(np.mean([r[0] for r in runs], axis=0), q_all[0], rtol=1e-12)
    np.testing.assert_allclose(np.mean([r[1] for r in runs]), phi_all[0], rtol=1e-12)


def test_phantom_refuses_a_robot_with_other_joints_and_bad_gains_are_not_executed():
    from dataclasses import replace

    from pi2_dist.robot.driver import Limits, RobotDriver, check_reference
    from pi2_dist.robot.runner import RobotRunner

    class Arm(RobotDriver):
        def __init__(self, n):
            self.n = n

        def limits(self):
            return Limits(position=np.tile([-3.0, 3.0], (self.n, 1)), velocity=np.full(self.n, 50.0))

        def go_home(self, home, should_stop):
            pass

        def execute(self, ref, should_stop):
            raise AssertionError("not moved in this test")

    t = registry.make("phantom-gains")
    RobotRunner(Arm(3)).prepare(t)  # 3 joints: the ones the task moves
    with pytest.raises(ValueError, match="robot has 6 joints, task phantom-gains has 3 joints to move"):
        RobotRunner(Arm(6)).prepare(t)  # 6 = the DMP's DOFs, but not joints
    ref = t.robot_reference(t.dmp().run(t.initial_theta()[None]), 0)
    from pi2_dist.robot.driver import Reference

    r = Reference(dt=t.layout.dt, home=ref["home"], q=ref["q"], qd=ref["qd"], qdd=ref["qdd"], gains=ref["gains"])
    lim = Arm(3).limits()
    assert check_reference(r, lim) == ""
    bad = dict(ref["gains"], kp=np.where(np.arange(len(ref["q"]))[:, None] == 5, np.nan, ref["gains"]["kp"]))
    assert "gain 'kp' has non-finite" in check_reference(replace(r, gains=bad), lim)
    assert "gain 'kd' has shape" in check_reference(replace(r, gains={"kd": ref["gains"]["kd"][:, :2]}), lim)


def _gl_backend() -> str | None:
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if ctypes.util.find_library("OSMesa"):
        return "osmesa"
    if ctypes.util.find_library("EGL"):
        return "egl"
    return None


def test_render_writes_a_small_gif(tmp_path):
    pytest.importorskip("imageio", reason="pip install -e '.[render]' to test pi2 render")
    if _gl_backend() is None:
        pytest.skip("no offscreen GL backend: install libosmesa6 (MUJOCO_GL=osmesa) or an EGL driver")
    run = tmp_path / "run"
    run.mkdir()
    t = registry.make("phantom-gains")
    np.save(run / "theta.npy", t.initial_theta())
    (run / "run.json").write_text(json.dumps({"task": "phantom-gains"}))
    out = tmp_path / "v.gif"
    pi2 = [sys.executable, "-c", "from pi2_dist.cli import main; main()"]
    r = subprocess.run(pi2 + ["render", str(run), "--out", str(out), "--width", "96", "--height", "72",
                              "--fps", "10"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.is_file() and 1000 < out.stat().st_size < 400_000
    import imageio.v2 as imageio

    frames = imageio.mimread(out)
    assert len(frames) >= 5 and frames[0].shape[:2] == (72, 96)
    # a run directory without θ of the asked update is a one-line user error
    r = subprocess.run(pi2 + ["render", str(run), "--out", str(out), "--update", "7"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no θ of update 7" in r.stderr


@pytest.mark.parametrize("name", ROBOT_TASKS)
def test_plot_run_draws_the_task_figures(name, tmp_path):
    pytest.importorskip("matplotlib")
    from pi2_dist.optim.optimizer import PI2
    from pi2_dist.learner.inprocess import run_inprocess
    from pi2_dist.optim.rundir import write_curve

    t = registry.make(name)
    opt = PI2.for_task(t, n_updates=2, n_rollouts=4, n_reuse=2, seed=0)
    run_inprocess(t, opt)
    run = tmp_path / "run"
    run.mkdir()
    write_curve(run / "curve.csv", opt.curve)
    np.save(run / "theta.npy", opt.theta)
    files = t.plot_run(run, tmp_path / "fig")
    assert len(files) == 2 and all(p.is_file() and p.stat().st_size > 5000 for p in files)
