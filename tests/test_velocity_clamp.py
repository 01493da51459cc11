"""PyBullet's silent 100 rad/s joint velocity clamp is lifted (teleop.robot.arm, FACTS.md): a
fast joint keeps its speed, so a runaway loop diverges visibly instead of sitting at 100."""

from __future__ import annotations

import numpy as np
import pybullet as p

from teleop.robot.arm import MAX_JOINT_VELOCITY_RAD_S, Robot


def _speed_after_one_step(rb: Robot) -> np.ndarray:
    rb.reset([0.0, 0.0], [150.0, -150.0])  # relative speeds of one ms: Coriolis changes little
    rb.apply_torque([0.0, 0.0])
    rb.step()
    return np.abs(np.array(rb.state()[1]))


def test_a_joint_faster_than_100_rad_s_keeps_its_speed() -> None:
    with Robot("planar2", gravity=False, time_step_s=1e-3) as rb:
        assert MAX_JOINT_VELOCITY_RAD_S >= 1e4
        qd = _speed_after_one_step(rb)
        assert np.all(qd > 140.0), qd
        # the same step with PyBullet's default clamp restored pins both joints at 100: what
        # the facade's lifting of it changes
        for j in range(p.getNumJoints(rb.body_id, physicsClientId=rb.client_id)):
            p.changeDynamics(rb.body_id, j, maxJointVelocity=100.0,
                             physicsClientId=rb.client_id)
        assert np.allclose(_speed_after_one_step(rb), 100.0)
