"""Controllers: the exact proxy step against fine RK4, and one conformance suite for all four."""

from __future__ import annotations

import numpy as np
import pytest

from teleop.control.base import CONTROLLER_TYPES, Observation, Remote, make_controller
from teleop.control.proxy import Proxy, ProxyState
from teleop.theory.certificate import default_K0
from teleop.theory.constants import RobotConstants
from teleop.theory.gains import Gains, SiteGains

N = 3


def gains(typ: str) -> Gains:
    v = lambda *x: np.array(x, float)  # noqa: E731
    sg = SiteGains(P=v(6, 5, 4), D=v(3, 2, 1), K0=np.zeros(N), K_hat=v(8, 9, 10),
                   M_hat=v(0.3, 0.5, 1.0), Q=v(4, 4, 4), mu=2.0, zeta=1.0, omega=2.0,
                   K_v=v(2, 2, 2), K_p=v(4, 3, 2), P_eps=v(1, 1, 1))
    g = Gains(type=typ, n=N, sigma=1.0, sigma_hat=0.3, P_hat=v(3, 2, 1), D_hat=v(2, 2, 2),
              gamma=0.2, nu=1.0, psi=0.2, kappa=0.2, master=sg, slave=sg)
    k = RobotConstants.from_raw(0.05, 3.0, 1.0, n_samples=1, seed=0, margin=0.0)
    return default_K0(g, {"master": k, "slave": k})


def rk4_proxy(x0, qd0, q, qj, g: Gains, T: float, h: float):
    sg = g.master
    Mh, Kh, Dh, P, Ph, sh = sg.M_hat, sg.K_hat, g.D_hat, sg.P, g.P_hat, g.sigma_hat

    def f(y):
        qh, v = y[:N], y[N:]
        e = P * (qh - q) + Ph * (qh - qj)  # eq. 28, with the received (delayed) proxy
        acc = (-Kh * (v + sh * e) - Dh * v - P * (qh - q) - Ph * (qh - qj)) / Mh
        return np.concatenate([v, acc])

    y = np.concatenate([x0, qd0])
    for _ in range(round(T / h)):
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y[:N], y[N:]


def test_exact_proxy_step_matches_fine_rk4():
    g = gains("didi")
    sg = g.master
    dt = 1e-3
    px = Proxy(M_hat=sg.M_hat, K_hat=sg.K_hat, D_hat=g.D_hat, P=sg.P, P_hat=g.P_hat,
               sigma_hat=g.sigma_hat, dt_s=dt)
    rng = np.random.default_rng(1)
    x = ProxyState(rng.normal(size=N), rng.normal(size=N))
    q, qj = rng.normal(size=N), rng.normal(size=N)
    ref_q, ref_v = rk4_proxy(x.qh, x.qhd, q, qj, g, 0.2, 1e-5)
    for _ in range(200):
        x = px.step(x, q, qj)
    np.testing.assert_allclose(x.qh, ref_q, atol=1e-9)
    np.testing.assert_allclose(x.qhd, ref_v, atol=1e-8)


def test_exact_proxy_is_stable_for_stiff_gains_at_coarse_steps():
    """Explicit Euler would blow up here (K_hat/M_hat dt = 1000); the exact map cannot."""
    v = np.full(1, 1.0)
    px = Proxy(M_hat=v * 1e-3, K_hat=v * 1e3, D_hat=v, P=v * 50, P_hat=v * 50, sigma_hat=0.5,
               dt_s=1e-2)
    x = ProxyState(np.array([1.0]), np.array([0.0]))
    for _ in range(2000):
        x = px.step(x, np.zeros(1), np.zeros(1))
    assert np.all(np.isfinite(x.qh)) and abs(x.qh[0]) < 1e-6


@pytest.mark.parametrize("typ", CONTROLLER_TYPES)
def test_conformance(typ):
    g = gains(typ)
    rng = np.random.default_rng(7)
    for site in ("master", "slave"):
        ctrl = make_controller(g, site, c=1.0, dt_s=1e-3)
        assert ctrl.kind == typ and ctrl.sends in ("proxy", "robot")
        q0 = rng.normal(size=N)
        st = ctrl.initial_state(q0)
        # equilibrium: robot at rest where the remote is -> no torque
        obs = Observation(q0.copy(), np.zeros(N))
        out = ctrl.outgoing(st, obs)
        assert out.q.shape == (N,) and out.qd.shape == (N,)
        np.testing.assert_allclose(out.q, q0)
        tau, st2 = ctrl.step(st, obs, Remote(q0.copy(), np.zeros(N)))
        np.testing.assert_allclose(tau, 0.0, atol=1e-12)
        # purity: same inputs, same outputs, inputs untouched
        q, qd = rng.normal(size=N), rng.normal(size=N)
        rq, rqd = rng.normal(size=N), rng.normal(size=N)
        obs = Observation(q.copy(), qd.copy())
        rem = Remote(rq.copy(), rqd.copy())
        t1, s1 = ctrl.step(st, obs, rem)
        t2, s2 = ctrl.step(st, obs, rem)
        np.testing.assert_array_equal(t1, t2)
        np.testing.assert_array_equal(obs.q, q)
        np.testing.assert_array_equal(rem.q, rq)
        assert t1.shape == (N,) and np.all(np.isfinite(t1))
        # restoring: at rest, displaced from the remote (and from the proxy at rest on q0),
        # the torque pulls back
        st = ctrl.initial_state(q0)
        dq = 0.01 * rng.normal(size=N)
        tau, _ = ctrl.step(st, Observation(q0 + dq, np.zeros(N)), Remote(q0.copy(), np.zeros(N)))
        assert float(tau @ dq) < 0
        # damping: moving at q = remote with the proxy on the robot, torque opposes velocity
        v = 0.1 * rng.normal(size=N)
        tau, _ = ctrl.step(ctrl.initial_state(q0), Observation(q0.copy(), v),
                           Remote(q0.copy(), np.zeros(N)))
        assert float(tau @ v) < 0


def test_didi_sends_proxy_and_uses_only_remote_position():
    g = gains("didi")
    ctrl = make_controller(g, "master", c=1.0, dt_s=1e-3)
    st = ctrl.initial_state(np.zeros(N))
    obs = Observation(np.full(N, 0.1), np.full(N, 0.2))
    a = ctrl.step(st, obs, Remote(np.ones(N), np.zeros(N)))
    b = ctrl.step(st, obs, Remote(np.ones(N), np.full(N, 9.0)))  # remote velocity ignored
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1].qh, b[1].qh)
    out = ctrl.outgoing(a[1], obs)
    np.testing.assert_array_equal(out.q, a[1].qh)  # the proxy's position crosses the network


def test_didi_torque_eq34():
    g = gains("didi")
    ctrl = make_controller(g, "slave", c=1.5, dt_s=1e-3)
    qh = np.array([0.1, -0.2, 0.3])
    st = ProxyState(qh, np.zeros(N))
    q, qd = np.array([0.2, 0.0, 0.1]), np.array([0.5, -0.5, 0.1])
    tau, _ = ctrl.step(st, Observation(q, qd), Remote(np.zeros(N), np.zeros(N)))
    sg = g.slave
    K = sg.K0 + g.sigma * 1.5 * float(qd @ qd)
    s = qd + g.sigma * (q - qh)
    np.testing.assert_allclose(tau, -K * s - sg.P * (q - qh) - sg.D * qd, rtol=1e-14)


def test_didi_list_kernel_is_bit_identical_to_step():
    """The site's hot path (`Didi.step_lists`, plain floats) computes exactly what `step` does:
    the same torque and the same next proxy state, to the last bit, on random inputs."""
    g = gains("didi")
    rng = np.random.default_rng(11)
    for site in ("master", "slave"):
        ctrl = make_controller(g, site, c=1.3, dt_s=1e-3)
        for _ in range(2000):
            qh, qhd, q, qd, rq = (rng.normal(scale=s, size=N) for s in (1, 3, 1, 3, 1))
            st = ProxyState(qh, qhd)
            tau, nxt = ctrl.step(st, Observation(q, qd), Remote(rq, rng.normal(size=N)))
            t2, qh2, qhd2 = ctrl.step_lists(qh.tolist(), qhd.tolist(), q.tolist(), qd.tolist(),
                                            float(qd.dot(qd)), rq.tolist())
            assert np.asarray(t2).tobytes() == np.asarray(tau, float).tobytes()
            assert np.asarray(qh2).tobytes() == nxt.qh.tobytes()
            assert np.asarray(qhd2).tobytes() == nxt.qhd.tobytes()
