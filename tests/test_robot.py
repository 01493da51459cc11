"""The PyBullet facade against the closed-form two-link arm and against itself on the iiwa/panda."""

from __future__ import annotations

import pathlib
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from teleop.errors import ConfigError
from teleop.robot.arm import ASSETS_DIR, Robot, resolve_urdf

# planar2.urdf: M = [[a + 2 b cos q2, d + b cos q2], [d + b cos q2, d]] with
# a = m1 lc1^2 + I1 + m2 (l1^2 + lc2^2) + I2, b = m2 l1 lc2, d = m2 lc2^2 + I2.
M1 = M2 = 1.0
L1 = L2 = 1.0
LC1 = LC2 = 0.5
I1 = I2 = 0.05
A = M1 * LC1**2 + I1 + M2 * (L1**2 + LC2**2) + I2
B = M2 * L1 * LC2
D = M2 * LC2**2 + I2


def M_closed(q: np.ndarray) -> np.ndarray:
    c2 = np.cos(q[1])
    return np.array([[A + 2 * B * c2, D + B * c2], [D + B * c2, D]])


def C_closed(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """The Christoffel matrix of the two-link arm (h = -b sin q2)."""
    h = -B * np.sin(q[1])
    return np.array([[h * qd[1], h * (qd[0] + qd[1])], [-h * qd[0], 0.0]])


def J_closed(q: np.ndarray) -> np.ndarray:
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    return np.array(
        [
            [-L1 * s1 - L2 * s12, -L2 * s12],
            [L1 * c1 + L2 * c12, L2 * c12],
            [0.0, 0.0],
            [0.0, 0.0],
            [0.0, 0.0],
            [1.0, 1.0],
        ]
    )


@pytest.fixture(scope="module")
def planar() -> Iterator[Robot]:
    with Robot("planar2") as r:
        yield r


@pytest.fixture(scope="module")
def iiwa() -> Iterator[Robot]:
    with Robot("kuka_iiwa") as r:
        yield r


@pytest.fixture(scope="module")
def panda() -> Iterator[Robot]:
    with Robot("franka_panda") as r:
        yield r


def random_q(r: Robot, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(r.joint_lower, r.joint_upper)


# -- resolve_urdf ---------------------------------------------------------------------------------
def test_resolve_shipped_names_and_paths(tmp_path: pathlib.Path) -> None:
    assert resolve_urdf("planar2") == ASSETS_DIR / "planar2.urdf"
    assert resolve_urdf("kuka_iiwa").parts[-2:] == ("kuka_iiwa", "model.urdf")
    assert resolve_urdf("franka_panda").parts[-2:] == ("franka_panda", "panda.urdf")
    assert resolve_urdf("kuka_iiwa/model.urdf") == resolve_urdf("kuka_iiwa")
    f = tmp_path / "x.urdf"
    f.write_text("<robot/>")
    assert resolve_urdf(str(f)) == f.resolve()


def test_missing_urdf_is_config_error() -> None:
    with pytest.raises(ConfigError, match="no_such_robot.urdf"):
        resolve_urdf("no_such_robot.urdf")
    with pytest.raises(ConfigError, match="not found"):
        Robot("/nonexistent/dir/robot.urdf")


def test_unloadable_urdf_is_config_error(tmp_path: pathlib.Path) -> None:
    bad = tmp_path / "bad.urdf"
    bad.write_text("this is not xml <robot")
    with pytest.raises(ConfigError, match="cannot load"):
        Robot(str(bad))


def test_urdf_without_revolute_joint_is_config_error(tmp_path: pathlib.Path) -> None:
    box = tmp_path / "box.urdf"
    box.write_text(
        '<robot name="box"><link name="b"><inertial><mass value="1"/>'
        '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link></robot>'
    )
    with pytest.raises(ConfigError, match="no revolute joint"):
        Robot(str(box))


# -- identity -------------------------------------------------------------------------------------
def test_planar2_properties(planar: Robot) -> None:
    assert planar.n == 2
    assert planar.name == "planar2"
    np.testing.assert_array_equal(planar.joint_lower, [-3.0, -3.0])
    np.testing.assert_array_equal(planar.joint_upper, [3.0, 3.0])
    np.testing.assert_array_equal(planar.qdot_max, [5.0, 5.0])
    np.testing.assert_array_equal(planar.torque_limit, [50.0, 50.0])
    assert planar.link_names[planar.ee_link] == "ee"
    assert planar.locked_joints == {}


def test_panda_controls_seven_arm_joints_and_locks_fingers(panda: Robot) -> None:
    assert panda.n == 7
    assert len(panda.locked_joints) == 2
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.3, 1.5, 0.4])
    assert np.shape(panda.mass_matrix(q)) == (7, 7)
    assert np.shape(panda.gravity(q)) == (7,)
    assert panda.coriolis(q, np.ones(7)).shape == (7,)
    assert panda.jacobian(q).shape == (6, 7)
    # The locked block: the 7x7 block of the full 9x9 mass matrix at the lock positions.
    full_q = q.tolist() + list(panda.locked_joints.values())
    full = np.array(p.calculateMassMatrix(panda.body_id, full_q, physicsClientId=panda.client_id))
    np.testing.assert_allclose(panda.mass_matrix(q), full[:7, :7], rtol=0, atol=1e-14)
    # Fingers stay at their lock positions while the arm moves under torque.
    panda.reset(q, np.full(7, 0.5))
    for _ in range(200):
        panda.apply_torque(panda.gravity(panda.state()[0]))
        panda.step()
    for j, q_lock in panda.locked_joints.items():
        q_j = p.getJointState(panda.body_id, j, physicsClientId=panda.client_id)[0]
        assert abs(q_j - q_lock) < 1e-3


def test_iiwa_limits(iiwa: Robot) -> None:
    assert iiwa.n == 7
    assert np.all(iiwa.joint_lower < 0) and np.all(iiwa.joint_upper > 0)
    np.testing.assert_array_equal(iiwa.qdot_max, np.full(7, 10.0))
    np.testing.assert_array_equal(iiwa.torque_limit, np.full(7, 300.0))


# -- dynamics vs closed form ----------------------------------------------------------------------
def test_planar2_mass_matrix_closed_form(planar: Robot) -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = random_q(planar, rng)
        np.testing.assert_allclose(planar.mass_matrix(q), M_closed(q), rtol=0, atol=1e-12)


def test_planar2_coriolis_and_christoffel_closed_form(planar: Robot) -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        q, qd = random_q(planar, rng), rng.uniform(-5, 5, 2)
        Cq = C_closed(q, qd)
        np.testing.assert_allclose(planar.coriolis(q, qd), Cq @ qd, rtol=0, atol=1e-12)
        np.testing.assert_allclose(planar.christoffel(q, qd), Cq, rtol=0, atol=1e-8)
        qdd = rng.uniform(-5, 5, 2)
        np.testing.assert_allclose(
            planar.inverse_dynamics(q, qd, qdd), M_closed(q) @ qdd + Cq @ qd, rtol=0, atol=1e-11
        )


def test_planar2_jacobian_and_ee(planar: Robot) -> None:
    rng = np.random.default_rng(2)
    for _ in range(10):
        q = random_q(planar, rng)
        np.testing.assert_allclose(planar.jacobian(q), J_closed(q), rtol=0, atol=1e-12)
        planar.reset(q)
        tip = [np.cos(q[0]) + np.cos(q[0] + q[1]), np.sin(q[0]) + np.sin(q[0] + q[1]), 0.0]
        np.testing.assert_allclose(planar.ee_position(), tip, atol=1e-6)  # float32 link state
    q = np.array([0.4, -0.9])
    # A point 0.5 m along link 2 (link index 1), given in the link frame.
    J_mid = planar.jacobian(q, link=1, local_position=(0.5, 0.0, 0.0))
    s12, c12 = np.sin(q.sum()), np.cos(q.sum())
    np.testing.assert_allclose(J_mid[:2, 1], [-0.5 * s12, 0.5 * c12], atol=1e-12)


def test_jacobian_offset_is_in_link_frame_with_rotated_inertia(tmp_path: pathlib.Path) -> None:
    # PyBullet reads localPosition in the inertial frame's axes; the facade takes link axes.
    text = (ASSETS_DIR / "planar2.urdf").read_text()
    i = text.index('<link name="link2">')
    old = '<origin xyz="0.5 0 0" rpy="0 0 0"/>'
    j = text.index(old, i)
    rotated = text[:j] + '<origin xyz="0.5 0 0" rpy="0.3 0.2 0.7"/>' + text[j + len(old) :]
    f = tmp_path / "rot.urdf"
    f.write_text(rotated)
    with Robot(str(f)) as r:
        q = np.array([0.4, -0.9])
        np.testing.assert_allclose(
            r.jacobian(q, link=1, local_position=(1.0, 0.0, 0.0)), r.jacobian(q), atol=1e-12
        )


def test_gravity_zero_on_planar2_nonzero_on_iiwa(planar: Robot, iiwa: Robot) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        assert np.abs(planar.gravity(random_q(planar, rng))).max() < 1e-12
    q = np.array([0.0, 0.8, 0.0, -0.8, 0.0, 0.5, 0.0])
    g = iiwa.gravity(q)
    assert abs(g[1]) > 1.0  # the shoulder holds the whole arm out of the vertical
    with Robot("kuka_iiwa", gravity=False) as weightless:
        assert np.abs(weightless.gravity(q)).max() < 1e-12


def test_iiwa_gravity_compensation_holds_pose(iiwa: Robot) -> None:
    """Applying g(q) every step keeps the arm at rest: ID's gravity is the simulation's."""
    q = np.array([0.3, 0.8, -0.2, -0.9, 0.4, 0.5, 0.1])
    iiwa.reset(q)
    for _ in range(200):
        iiwa.apply_torque(iiwa.gravity(iiwa.state()[0]))
        iiwa.step()
    q1, qd1 = iiwa.state()
    assert np.abs(qd1).max() < 1e-6
    np.testing.assert_allclose(q1, q, atol=1e-7)


@pytest.mark.parametrize("fixture", ["planar", "iiwa", "panda"])
def test_christoffel_gives_coriolis_and_skew_property(
    fixture: str, request: pytest.FixtureRequest
) -> None:
    """Along q(t) = q0 + a sin(w t): C(q, q') q' = ID - g and M' - 2 C(q, q') is skew (P.2)."""
    r: Robot = request.getfixturevalue(fixture)
    rng = np.random.default_rng(4)
    mid = 0.5 * (r.joint_lower + r.joint_upper)
    amp = 0.3 * (r.joint_upper - r.joint_lower)
    w = rng.uniform(0.5, 2.0, r.n)
    ph = rng.uniform(0, 2 * np.pi, r.n)

    def traj(t: float) -> tuple[np.ndarray, np.ndarray]:
        return mid + amp * np.sin(w * t + ph), amp * w * np.cos(w * t + ph)

    h = 1e-5
    for t in np.linspace(0.0, 2.0, 9):
        q, qd = traj(t)
        Mdot = (np.array(r.mass_matrix(traj(t + h)[0])) - r.mass_matrix(traj(t - h)[0])) / (2 * h)
        C = r.christoffel(q, qd)
        N = Mdot - 2 * C
        scale = max(1.0, float(np.abs(Mdot).max()))
        assert np.abs(N + N.T).max() < 1e-7 * scale
        np.testing.assert_allclose(C @ qd, r.coriolis(q, qd), rtol=0, atol=1e-7 * scale)


# -- torque-controlled simulation -----------------------------------------------------------------
def test_planar2_free_motion_conserves_energy_and_momentum() -> None:
    """Zero torque for 1 s: kinetic energy and p1 = (M q')_1 (q1 is cyclic) stay put."""
    with Robot("planar2") as r:
        r.reset([0.3, 0.5], [1.5, -2.0])
        q, qd = map(np.array, r.state())
        E0 = 0.5 * qd @ M_closed(q) @ qd
        p0 = (M_closed(q) @ qd)[0]
        zero = np.zeros(2)
        for _ in range(1000):
            r.apply_torque(zero)
            r.step()
            q, qd = map(np.array, r.state())
            assert abs(0.5 * qd @ M_closed(q) @ qd - E0) < 2e-3 * E0
            assert abs((M_closed(q) @ qd)[0] - p0) < 2e-3 * abs(p0)
        assert np.abs(qd).min() > 0.1  # it moved freely: no motor held it


def test_planar2_torque_step_matches_forward_dynamics() -> None:
    with Robot("planar2") as r:
        q0, qd0 = np.array([0.2, 1.1]), np.array([0.7, -0.4])
        tau = np.array([3.0, -1.5])
        r.reset(q0, qd0)
        r.apply_torque(tau)
        r.step()
        q1, qd1 = map(np.array, r.state())
        qdd = np.linalg.solve(M_closed(q0), tau - C_closed(q0, qd0) @ qd0)
        np.testing.assert_allclose(qd1, qd0 + r.time_step_s * qdd, rtol=0, atol=1e-9)
        # Torques are cleared by every step: the next step without a torque is free motion.
        r.step()
        _, qd2 = map(np.array, r.state())
        qdd_free = np.linalg.solve(M_closed(q1), -C_closed(q1, qd1) @ qd1)
        np.testing.assert_allclose(qd2, qd1 + r.time_step_s * qdd_free, rtol=0, atol=1e-9)


def test_state_reset_roundtrip_and_shapes(iiwa: Robot) -> None:
    q = np.linspace(-0.5, 0.5, 7)
    qd = np.linspace(1.0, -1.0, 7)
    iiwa.reset(q, qd)
    q1, qd1 = iiwa.state()
    assert all(type(x) is float for x in q1 + qd1)  # the engine computes on Python floats
    np.testing.assert_allclose(q1, q, atol=1e-15)
    np.testing.assert_allclose(qd1, qd, atol=1e-15)
    with pytest.raises(ValueError):
        iiwa.reset(np.zeros(6))
    with pytest.raises(ValueError):
        iiwa.apply_torque(np.zeros(6))


@pytest.mark.parametrize("fixture", ["iiwa", "panda"])
def test_accessors_take_lists_or_arrays_alike(fixture: str, request: pytest.FixtureRequest) -> None:
    """The engine hands its own lists straight to PyBullet; any other caller may pass arrays
    (converted, never handed to PyBullet: they can segfault it). A wrong length is an error,
    not a silently padded call (the panda's mass matrix would accept 7 of its 9 DOFs)."""
    r: Robot = request.getfixturevalue(fixture)
    q = random_q(r, np.random.default_rng(5))
    assert r.gravity(q.tolist()) == r.gravity(q)
    assert np.array_equal(np.array(r.mass_matrix(q.tolist())), np.array(r.mass_matrix(q)))
    assert np.shape(r.mass_matrix(q)) == (r.n, r.n)
    with pytest.raises(ValueError, match="joint values"):
        r.gravity(q.tolist()[:-1])
    with pytest.raises(ValueError, match="joint values"):
        r.mass_matrix([*q.tolist(), 0.0])
    with pytest.raises(ValueError, match="entries"):
        r.apply_torque([0.0] * (r.n - 1))


def test_close_and_context_manager() -> None:
    with Robot("planar2") as r:
        cid = r.client_id
        assert p.getConnectionInfo(physicsClientId=cid)["isConnected"] == 1
    assert p.getConnectionInfo(physicsClientId=cid)["isConnected"] == 0
    r.close()  # idempotent


def test_two_robots_have_separate_clients() -> None:
    with Robot("planar2") as a, Robot("planar2") as b:
        assert a.client_id != b.client_id
        a.reset([1.0, 1.0])
        b.reset([-1.0, 0.5])
        np.testing.assert_allclose(a.state()[0], [1.0, 1.0])
        np.testing.assert_allclose(b.state()[0], [-1.0, 0.5])
