"""The frozen linear loop (teleop.theory.linear): the drag and r_lin against simulations."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from teleop.theory.certificate import default_K0
from teleop.theory.constants import RobotConstants
from teleop.theory.gains import Gains, SiteGains
from teleop.theory.linear import drag_per_joint, error_response, mode_directions, r_lin
from tests.theory_sim import simulate


def consts() -> RobotConstants:
    return RobotConstants.from_raw(0.05, 3.0, 1.0, n_samples=1, seed=0, margin=0.0)


def asym_gains() -> Gains:
    """Diagonal, different per joint and per site (a stable loop; not necessarily certified)."""
    def site(P: list[float], D: list[float], Kh: list[float], Mh: list[float]) -> SiteGains:
        z = np.zeros(2)
        return SiteGains(P=np.array(P), D=np.array(D), K0=z, K_hat=np.array(Kh),
                         M_hat=np.array(Mh), Q=np.full(2, 10.0), mu=2.0, zeta=1.0, omega=1.0)
    g = Gains(type="didi", n=2, sigma=0.5, sigma_hat=0.2, P_hat=np.array([2.0, 3.0]),
              D_hat=np.array([8.0, 6.0]), gamma=0.5, nu=0.4, psi=0.2, kappa=0.2,
              master=site([6.0, 5.0], [6.0, 4.0], [10.0, 8.0], [0.5, 0.3]),
              slave=site([8.0, 7.0], [5.0, 7.0], [12.0, 9.0], [0.4, 0.6]))
    return default_K0(g, {"master": consts(), "slave": consts()})


M_FROZEN = {"master": np.array([[1.2, 0.3], [0.3, 0.4]]),
            "slave": np.array([[0.9, -0.2], [-0.2, 0.5]])}


def test_drag_reduces_to_the_symmetric_formula() -> None:
    """Symmetric scalar gains: the issue's independent formula
    2(K0+D) + (1 + sigma K0/P)(2(Kh+Dh)/(sigma_hat Kh + 1) + Ph (d_m + d_s))."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        sig, sh, P, Ph, D, Dh, Kh, K0 = rng.uniform(0.1, 10.0, 8)
        dm, ds = rng.uniform(0.0, 0.2, 2)
        v = lambda x: np.full(3, float(x))  # noqa: E731
        sg = SiteGains(P=v(P), D=v(D), K0=v(K0), K_hat=v(Kh), M_hat=v(1), Q=v(1), mu=2.0,
                       zeta=1.0, omega=1.0)
        g = Gains(type="didi", n=3, sigma=sig, sigma_hat=sh, P_hat=v(Ph), D_hat=v(Dh),
                  gamma=1.0, nu=1.0, psi=1.0, kappa=1.0, master=sg, slave=sg, K0_given=True)
        want = 2 * (K0 + D) + (1 + sig * K0 / P) * (2 * (Kh + Dh) / (sh * Kh + 1)
                                                    + Ph * (dm + ds))
        assert drag_per_joint(g, dm, ds) == pytest.approx(np.full(3, want), rel=1e-12)


@pytest.mark.parametrize("joint", [0, 1])
def test_drag_against_the_linear_loop(joint: int) -> None:
    """Constant tau_h on one joint, the slave free: the ramp's tau_h / v is the per-joint drag
    (asymmetric diagonal gains, coupled constant mass matrices, both delays at 50 ms)."""
    g = asym_gains()
    dm, ds = 0.05, 0.03
    tau = np.zeros(2)
    tau[joint] = 0.5
    z = np.zeros(2)
    run = simulate(g, M_FROZEN, q0={"master": z, "slave": z}, T=60.0, h=5e-3,
                   tau_h=lambda t: tau, tau_e=lambda t: z, d_m=lambda t: dm, d_s=lambda t: ds)
    v = run.qd["master"][-1]
    want = drag_per_joint(g, dm, ds)[joint]
    assert tau[joint] / v[joint] == pytest.approx(want, rel=2e-4)
    assert abs(v[1 - joint]) < 1e-6 * abs(v[joint])  # the joints decouple at constant speed
    # every position moves at the same speed: a steady ramp
    for s in ("master", "slave"):
        assert run.qhd[s][-1][joint] == pytest.approx(v[joint], rel=1e-4)
    # and the delays matter: without them the drag is lower by Ph (d_m + d_s) (1 + ...)
    assert drag_per_joint(g, 0.0, 0.0)[joint] < want


def test_drag_against_the_testbed_loop() -> None:
    """The in-process testbed loop (PyBullet planar arm, demo gains, lockstep delays at their
    caps): a small constant push on the master, the slave free; torque/speed at the end."""
    from teleop.lab.inproc import run_single
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    plan = make_plan(load_scenario("scenarios/demo.toml",
                                   {"robot.q0_master": [0.3, 0.2],
                                    "robot.q0_slave": [0.3, 0.2]}))
    tau = np.array([0.05, 0.0])

    class Push:
        def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray,
                                                                            np.ndarray]:
            return tau, tau

    # 20 s: the designed demo's slowest mode has not settled at 6 s (4 % off there)
    res = run_single(plan, agents={"master": Push()}, n_ticks=20000)
    d = {s: res.min_ticks[s] * plan.dt_s for s in ("master", "slave")}
    qd = res.view.master["qd"]
    v = float(np.mean(qd[-500:, 0]))
    want = drag_per_joint(plan.gains, d["master"], d["slave"])[0]
    assert plan.cert.drag_nms == pytest.approx(
        float(np.max(drag_per_joint(plan.gains, plan.dbar["master"], plan.dbar["slave"]))))
    # the sampled loop adds about one period of hold to each delay: within 1 %
    assert tau[0] / v == pytest.approx(want, rel=1e-2)


def _aligned(g: Gains, w: float, d_m: float, d_s: float, u_idx: int
             ) -> tuple[np.ndarray, complex, complex]:
    """The mode direction and u' G_h u, u' G_e u at omega (its limit as omega -> 0 for w=0)."""
    Gh, Ge = error_response(g, M_FROZEN, np.array([max(w, 1e-7)]), d_m, d_s)
    u = mode_directions(M_FROZEN)[u_idx]
    return u, complex(u @ Gh[0] @ u), complex(u @ Ge[0] @ u)


def _drive(g: Gains, w: float, d_m: float, d_s: float, u_idx: int, th: float, te: float,
           T: float, h: float) -> tuple[float, float]:
    """(steady amplitude of u' e in the simulation, the frequency response's prediction)."""
    u, gh, ge = _aligned(g, w, d_m, d_s, u_idx)
    # u' e = Re(gh Th e^{j(wt + ph)} + ge Te e^{j(wt + pe)}): phases that align both terms
    ph, pe = -math.atan2(gh.imag, gh.real), -math.atan2(ge.imag, ge.real)
    z = np.zeros(2)
    run = simulate(g, M_FROZEN, q0={"master": z, "slave": z}, T=T, h=h,
                   tau_h=lambda t: th * u * math.cos(w * t + ph),
                   tau_e=lambda t: te * u * math.cos(w * t + pe),
                   d_m=lambda t: d_m, d_s=lambda t: d_s)
    tail = run.t > T - (2 * math.pi / w if w > 0 else 1.0)
    return float(np.max(np.abs(run.e[tail] @ u))), abs(gh) * th + abs(ge) * te


def test_r_lin_against_a_time_domain_simulation() -> None:
    """r_lin of these gains is attained as omega -> 0 (no resonance): constant inputs on the
    worst mode with the aligning signs settle at r_lin in a simulation of the frozen linear
    loop with the delays as buffers."""
    g = asym_gains()
    dbar = {"master": 0.05, "slave": 0.05}
    th, te = 1.0, 0.7
    r, at = r_lin(g, M_FROZEN, dbar, th, te)
    assert math.isfinite(r) and r > 0 and at["omega_rad_s"] < 1e-2
    amp, pred = _drive(g, 0.0, at["d_m_s"], at["d_s_s"], int(at["mode"]), th, te, T=40.0,
                       h=5e-3)
    assert pred == pytest.approx(r, rel=1e-4)
    assert amp == pytest.approx(r, rel=5e-3)


def test_frequency_response_against_a_time_domain_simulation() -> None:
    """At a frequency near the loop's corner, both delays different and non-zero: the steady
    amplitude in the simulation is the frequency response's (delays as e^{-s d} vs buffers)."""
    g = asym_gains()
    amp, pred = _drive(g, 3.0, 0.04, 0.02, 2, 1.0, 0.7, T=25.0, h=2.5e-3)
    assert amp == pytest.approx(pred, rel=5e-3)


def test_r_lin_finds_a_resonance() -> None:
    """The demo's gains have a peak at a finite frequency: r_lin is attained there."""
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    plan = make_plan(load_scenario("scenarios/demo.toml"))
    c = plan.cert
    assert c.r_lin is not None and 0.1 < c.r_lin_at["omega_rad_s"] < 100
    assert c.r_lin < c.r_A_tight < c.r_A


def test_r_lin_is_the_worst_over_the_grid_and_frequencies() -> None:
    """No other admissible input of the search space (random frequency, delay pair on the grid,
    mode) gives a larger steady amplitude; a finer frequency never beats it by more than 1e-3."""
    g = asym_gains()
    dbar = {"master": 0.08, "slave": 0.02}
    r, at = r_lin(g, M_FROZEN, dbar, 1.0, 1.0)
    from teleop.theory.linear import mode_amplitude
    omega = np.geomspace(1e-3, 1e4, 4000)
    for d_m in np.linspace(0, 0.08, 5):
        for d_s in np.linspace(0, 0.02, 5):
            amp = mode_amplitude(g, M_FROZEN, omega, float(d_m), float(d_s), 1.0, 1.0)
            assert float(np.max(amp)) <= r * (1 + 1e-3)


def test_r_lin_grows_with_the_inputs_linearly() -> None:
    g = asym_gains()
    dbar = {"master": 0.05, "slave": 0.05}
    r1, _ = r_lin(g, M_FROZEN, dbar, 1.0, 0.0)
    r2, _ = r_lin(g, M_FROZEN, dbar, 2.0, 0.0)
    assert r2 == pytest.approx(2 * r1, rel=1e-9)
    # a stiffer proxy coupling shrinks the worst error
    stiff = replace(g, P_hat=g.P_hat * 4)
    assert r_lin(stiff, M_FROZEN, dbar, 1.0, 0.0)[0] < r1
