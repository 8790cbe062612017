"""The example task's own tests (``pytest tests`` here once the package is installed);
``pi2 check-task arm-obstacle`` checks the rest of what a worker needs."""

import numpy as np

from pi2_dist.core import registry

from pi2_obstacle_arm.task import GOAL, TARGET, ObstacleArm


def test_the_entry_point_registers_the_task():
    assert isinstance(registry.make("arm-obstacle"), ObstacleArm)


def test_the_goal_angles_put_the_end_effector_on_the_target():
    np.testing.assert_allclose(ObstacleArm().forward_kinematics(GOAL), TARGET, atol=1e-4)


def test_the_straight_movement_hits_the_post():
    task = ObstacleArm()
    traj = task.dmp().run(task.initial_theta()[None])
    signals, ok = task.execute(traj)
    assert ok.all()
    assert task.metrics(signals)["clearance"][0] < -0.02  # θ₀ sweeps the outer link through the post
    # the simulated end effector is the kinematic chain's
    np.testing.assert_allclose(task.forward_kinematics(signals["qpos"][0]), signals["ee"][0], atol=1e-9)
