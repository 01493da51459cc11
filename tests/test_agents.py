"""Operator models and environment scenes with real PyBullet robots (no processes)."""

from __future__ import annotations

import numpy as np
import pytest

from master_site.operators import make_operator
from slave_site.scenes import make_scene
from teleop.errors import ConfigError
from teleop.plan import make_plan
from teleop.robot.arm import Robot
from teleop.scenario import parse_scenario


def plan_of(text: str):
    return make_plan(parse_scenario(text))


@pytest.fixture
def arm():
    with Robot("planar2") as r:
        yield r


def test_force_profiles_bounded_and_released(arm):
    for prof in ("step", "ramp", "sine", "chirp", "pulses"):
        pl = plan_of(f"""
[operator]
model = "force"
profile = "{prof}"
direction = [3.0, 4.0]
magnitude_nm = 5.0
tau_max_nm = 2.0
release_s = 1.0
""")
        op = make_operator(pl, arm)
        q = np.zeros(2)
        norms = []
        for t in np.arange(0, 1.5, 0.01):
            applied, measured = op.torque(float(t), q, q)
            np.testing.assert_array_equal(applied, measured)
            norms.append(np.linalg.norm(applied))
            if t >= 1.0:
                assert np.all(applied == 0)
            elif np.linalg.norm(applied) > 0:
                # along the direction (or against it for sine/chirp), never past the bound
                cosang = abs(applied @ np.array([0.6, 0.8])) / np.linalg.norm(applied)
                assert cosang == pytest.approx(1.0)
        assert max(norms) <= 2.0 + 1e-12
        assert max(norms) > 0.5, prof


def test_impedance_hold_restores_start_pose(arm):
    pl = plan_of("""
[robot]
q0_master = [0.3, -0.2]
[operator]
model = "impedance"
stiffness = 4.0
damping = 0.0
tau_max_nm = 10.0
""")
    op = make_operator(pl, arm)
    tau, _ = op.torque(0.0, np.array([0.4, -0.2]), np.zeros(2))
    np.testing.assert_allclose(tau, [-0.4, 0.0], atol=1e-12)


def test_replay_trace(tmp_path, arm):
    f = tmp_path / "op.csv"
    f.write_text("t,tau1,tau2\n0.0,0.1,0.2\n0.5,-0.3,0.0\n")
    pl = plan_of(f"""
[operator]
model = "replay"
trace = "{f}"
tau_max_nm = 1.0
""")
    op = make_operator(pl, arm)
    np.testing.assert_allclose(op.torque(0.2, np.zeros(2), np.zeros(2))[0], [0.1, 0.2])
    np.testing.assert_allclose(op.torque(0.7, np.zeros(2), np.zeros(2))[0], [-0.3, 0.0])


def test_bad_trace_is_config_error(tmp_path, arm):
    f = tmp_path / "bad.csv"
    f.write_text("t,a\n0,1\n")
    pl = plan_of(f'[operator]\nmodel = "replay"\ntrace = "{f}"\n')
    with pytest.raises(ConfigError, match=r"operator\.trace.*expected 3 columns"):
        make_operator(pl, arm)
    pl = plan_of('[operator]\nmodel = "replay"\ntrace = "/nonexistent.csv"\n')
    with pytest.raises(ConfigError, match=r"operator\.trace.*cannot read"):
        make_operator(pl, arm)


def test_wall_contact_torque_matches_statics():
    """Press link 2 into the wall with a PD toward a pose behind it: at rest, J^T F = -tau."""
    pl = plan_of("""
[environment]
scene = "wall"
position_m = [1.2, 0.0, 0.0]
normal = [-1.0, 0.0, 0.0]
""")
    with Robot("planar2") as rb:
        scene = make_scene(pl, rb)
        q = np.array([0.95, 0.0])  # tip at x = 2 cos(0.95) = 1.16: just short of the wall
        rb.reset(q)
        target = np.array([0.85, 0.0])  # behind the wall
        for _ in range(4000):
            qq, qd = map(np.array, rb.state())
            tau = 5.0 * (target - qq) - 2.0 * qd
            rb.apply_torque(tau)
            rb.step()
        qq, qd = map(np.array, rb.state())
        tau = 5.0 * (target - qq) - 2.0 * qd
        assert np.linalg.norm(tau) > 0.2  # it really presses
        assert np.linalg.norm(qd) < 1e-2
        _, tau_e = scene.torque(0.0, qq, qd)
        np.testing.assert_allclose(tau_e, -tau, atol=0.05)


def test_soft_object_spring():
    pl = plan_of("""
[environment]
scene = "soft"
position_m = [1.5, 0.0, 0.0]
normal = [-1.0, 0.0, 0.0]
stiffness_n_per_m = 100.0
damping_n_s_per_m = 0.0
""")
    with Robot("planar2") as rb:
        scene = make_scene(pl, rb)
        rb.reset(np.zeros(2))  # tip at x = 2.0: 0.5 m deep
        applied, measured = scene.torque(0.0, np.zeros(2), np.zeros(2))
        J = rb.jacobian(np.zeros(2))[:3]
        np.testing.assert_allclose(applied, J.T @ np.array([-50.0, 0, 0]), atol=1e-5)
        np.testing.assert_array_equal(applied, measured)
        rb.reset(np.array([1.2, 0.0]))  # outside
        a2, _ = scene.torque(0.0, np.array([1.2, 0.0]), np.zeros(2))
        assert np.all(a2 == 0)
