"""The optional hooks of the Task interface and the code that calls them instead of naming tasks:
``robot_reference`` (the robot runner), ``robot_model`` (``--robot sim``), ``forward_kinematics`` (the
ROS 2 driver's ``ee``), ``render_spec`` (``pi2 render``), ``path_markers`` (``pi2 plot``'s paths)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.core.dmp import DMP
from pi2_dist.core.task import Layout, RenderSpec, RobotModel, Task

ROOT = Path(__file__).resolve().parents[1]


class Bare(Task):
    """A task that defines only what the interface requires."""

    name = "bare"

    def __init__(self):
        self.layout = Layout(n_dof=2, n_basis=4, duration=0.1, dt=0.01)
        self._dmp = DMP(np.array([0.1, -0.2]), np.ones(2), n_basis=4, duration=0.1, dt=0.01)

    def dmp(self):
        return self._dmp

    def sigma0(self):
        return np.ones(2)

    def control_cost_matrix(self):
        return np.eye(4)

    def execute(self, traj, *, threads=1):
        return {"y": traj.y}, np.ones(traj.y.shape[0], bool)

    def cost(self, signals):
        return np.zeros(signals["y"].shape[:2]), np.zeros(signals["y"].shape[0])


def test_the_hooks_default_to_nothing_and_the_reference_to_the_dmp_output(tmp_path):
    t = Bare()
    rng = np.random.default_rng(0)
    traj = t.dmp().run(rng.normal(size=(3, t.layout.n_steps, 2, 4)))
    ref = t.robot_reference(traj, 1)
    np.testing.assert_array_equal(ref["home"], [0.1, -0.2])
    for key, a in (("q", traj.y), ("qd", traj.yd), ("qdd", traj.ydd)):
        np.testing.assert_array_equal(ref[key], a[1])
    assert "gains" not in ref
    assert t.robot_model() is None and t.forward_kinematics(traj.y[0]) is None
    assert t.render_spec(t.initial_theta()) is None
    assert t.path_markers() == {} and t.plot_run(tmp_path, tmp_path / "fig") == []
    assert not (tmp_path / "fig").exists()


@pytest.fixture(scope="module", params=registry.names())
def task(request):
    return registry.make(request.param)


def test_every_task_hook_is_consistent_with_the_simulation(task):
    """Each registered task's hooks agree with its own ``execute``: the kinematics give the recorded ``ee``,
    the robot arm has one actuator per DOF, the scene replays the task's controls."""
    theta = task.initial_theta()
    traj = task.dmp().run(theta[None])
    sig, ok = task.execute(traj)
    assert ok.all()
    fk = task.forward_kinematics(sig["qpos"][0]) if "qpos" in sig else None
    if fk is not None:
        np.testing.assert_allclose(fk, sig["ee"][0], rtol=0, atol=1e-9)
    model = task.robot_model()
    if model is not None:
        import mujoco

        m = mujoco.MjModel.from_xml_string(model.xml)
        assert m.nu == task.layout.n_dof and model.inertia.shape == (m.nu,) and np.all(model.inertia > 0)
        assert model.substeps * m.opt.timestep == pytest.approx(task.layout.dt)
        assert m.sensor(model.end_effector).dim[0] >= 2
    spec = task.render_spec(theta)
    if spec is not None:
        assert isinstance(spec, RenderSpec) and spec.ctrl.shape[1] == spec.model.nu
        assert spec.ctrl.shape[0] % task.layout.n_steps == 0 and spec.camera
    for label, point in task.path_markers().items():
        assert isinstance(label, str) and np.shape(point) == (2,)
    ref = task.robot_reference(traj, 0)
    assert ref["q"].shape[0] == task.layout.n_steps and np.shape(ref["home"]) == (ref["q"].shape[1],)


def test_the_via_point_arms_give_what_a_robot_needs():
    assert registry.make("viapoint-kin-2").robot_model() is None  # nothing to simulate as a robot
    assert registry.make("viapoint-2").robot_model().substeps == 5
    assert registry.make("quadruped-gap").forward_kinematics(np.zeros((3, 12))) is None
    assert registry.make("viapoint-kin-10").path_markers().keys() == {"via-point G"}


# --- the callers -------------------------------------------------------------------------------------
def test_the_sim_robot_drives_the_arm_the_task_gives(monkeypatch):
    from pi2_dist.robot.sim import TORQUE_LIMIT, SimRobot

    arm = registry.make("viapoint-2")
    spec = arm.robot_model()
    monkeypatch.setattr(arm, "robot_model", lambda: RobotModel(spec.xml, spec.substeps, np.array([1.0, 0.25])))
    robot = SimRobot(seed=0, realtime=False)
    robot.prepare(arm)
    np.testing.assert_allclose(robot.torque_limits(), TORQUE_LIMIT * np.array([1.0, 0.5]))
    np.testing.assert_allclose(robot.model.actuator_forcerange[:, 1], TORQUE_LIMIT * np.array([1.0, 0.5]))
    with pytest.raises(ValueError, match="cannot drive quadruped-gap: the task gives no robot_model"):
        robot.prepare(registry.make("quadruped-gap"))
    # advertised without --tasks: the tasks it can drive
    assert SimRobot().tasks == tuple(n for n in registry.names() if registry.make(n).robot_model() is not None)
    assert {"viapoint-2", "viapoint-10", "viapoint-50"} <= set(SimRobot().tasks)
    assert "viapoint-kin-2" not in SimRobot().tasks


def test_the_ros2_driver_takes_the_end_effector_from_the_task():
    pytest.importorskip("pycdr2")
    from pi2_dist.robot.driver import Limits
    from pi2_dist.robot.ros2 import Ros2Arm

    class Arm(Ros2Arm):
        def limits(self):
            return Limits(position=np.tile([-3.0, 3.0], (2, 1)), velocity=np.full(2, 5.0))

    arm = Arm()
    q = np.random.default_rng(1).normal(size=(7, 2))
    assert arm.end_effector(q) is None  # no task prepared yet: nothing to compute it with

    class Shifted(type(registry.make("viapoint-2"))):
        def forward_kinematics(self, qpos):
            return super().forward_kinematics(qpos) + 1.0

    arm.task = Shifted(2)
    from tasks.viapoint import forward_kinematics

    np.testing.assert_array_equal(arm.end_effector(q), forward_kinematics(q) + 1.0)


def test_path_figures_mark_the_points_the_task_gives():
    pytest.importorskip("matplotlib")
    from pi2_dist.experiments import plots

    class Marked(type(registry.make("viapoint-kin-2"))):
        def path_markers(self):
            return {"target T": np.array([0.2, -0.3])}

    plt = plots._plt()
    for task, label, point in ((Marked(2), "target T", (0.2, -0.3)),
                               (registry.make("viapoint-kin-2"), "via-point G", (0.5, 0.5))):
        fig, ax = plt.subplots()
        assert plots._draw_paths(ax, task, {"pi2": task.initial_theta()}, "paths")
        marks = {ln.get_label(): (ln.get_xdata()[0], ln.get_ydata()[0]) for ln in ax.lines}
        plt.close(fig)
        assert marks[label] == pytest.approx(point)
        assert ("via-point G" in marks) == (label == "via-point G")


def test_render_refuses_a_task_without_a_scene_in_one_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"task": "viapoint-kin-2"}))
    np.save(run / "theta.npy", registry.make("viapoint-kin-2").initial_theta())
    p = subprocess.run([sys.executable, "-m", "pi2_dist.cli", "render", str(run), "--out", str(tmp_path / "v.gif")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()] and "cannot be rendered" in p.stderr
    assert not (tmp_path / "v.gif").exists()
