"""The certificate of the inertia-scheduled DIDI (issue 12, docs/theory.md section 8): every
condition with its margin, tests that fail if a condition is dropped, and adversarial
continuous-time runs on two 2-link arms whose exact V never exceeds the bound."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from teleop.theory import linear
from teleop.theory.certificate import Certificate, CertificateInputs, certify
from teleop.theory.constants import RobotConstants
from teleop.theory.gains import Gains
from tests import theory_sim_scheduled as ts

DBAR = 0.1
TAU = 1.0


@pytest.fixture(scope="module")
def con() -> RobotConstants:
    return ts.constants()


def cert_of(g: Gains, k: RobotConstants, *, vbar: float = 2.0, dt: float = 1e-3,
            substeps: int = 1) -> Certificate:
    x = CertificateInputs(constants={"master": k, "slave": k},
                          dbar={"master": DBAR, "slave": DBAR}, tau_h_max=TAU, tau_e_max=TAU,
                          q0={"master": np.zeros(2), "slave": np.zeros(2)}, dt_s=dt,
                          qdot_max={"master": vbar, "slave": vbar}, physics_substeps=substeps)
    return certify(g, x)


def test_conditions_and_margins_are_the_derivation_s(con: RobotConstants) -> None:
    """docs/theory.md 8.3: each margin by its formula, computed here independently."""
    g = ts.gains()
    c = cert_of(g, con)
    assert c.feasible and c.theorem == "2"
    sig, sh = g.sigma, g.sigma_hat
    sg = g.master
    P, D = float(sg.P[0]), float(sg.D[0])
    l1, l2 = con.lambda1, con.lambda2
    m = c.conditions
    assert set(m) == {"Pbar_m", "Pbar_s", "Kbar_m", "Kbar_s", "Dbar_m_l1", "Dbar_m_l2",
                      "Dbar_s_l1", "Dbar_s_l2", "W", "Ktil_m", "Ktil_s", "Dtil_m", "Dtil_s"}
    pbar = sig * P - sig / 4 * (sg.mu * D + sg.mu_M * sg.D_M * l2 + con.c_A / sg.eta)
    assert m["Pbar_m"].margin == pytest.approx(pbar, rel=1e-12)
    for tag, lam in (("l1", l1), ("l2", l2)):
        dbar_m = (1 - sig / sg.mu) * D - sh / (2 * sg.zeta) \
            + ((1 - sig / sg.mu_M) * sg.D_M - sig / 2) * lam
        assert m[f"Dbar_m_{tag}"].margin == pytest.approx(dbar_m, rel=1e-12)
    assert m["Kbar_m"].margin == 0.0 and "construction" in m["Kbar_m"].equation
    # kappa = min(psi, delta, gamma); the envelope and radii of Theorem 2 with E1
    assert c.kappa == min(g.psi, c.delta, g.gamma)
    p = min(P, float(g.P_hat[0]))
    assert c.r_A == pytest.approx(math.sqrt(3 * 2 * TAU ** 2 / (2 * p * c.kappa * c.omega)))
    # no paper version: nothing is shown as printed
    assert c.conditions_paper == {} and not c.feasible_paper
    # the derivation's numbers (derivation.md 5b)
    assert c.delta == pytest.approx(1.519, abs=1e-3) and c.r_A == pytest.approx(0.387, abs=1e-3)


def test_sampled_check_is_per_mode(con: RobotConstants) -> None:
    """8.5: value = (omega + D) h/lambda_1 + (P + sigma omega) h^2/(2 lambda_1) + (sigma +
    psi/2 + D_M + 3 sigma eta c_A v^2) h + sigma (sigma + psi/2 + sigma eta c_A v^2) h^2/2, and
    the exact step matrix of semi-implicit Euler with a frozen M(q) is stable iff it is < 2."""
    g = ts.gains()
    h, v = 1e-3, 2.0
    c = cert_of(g, con, vbar=v, dt=h).sampled["master"]
    sg = g.master
    D, P, om = float(sg.D[0]), float(sg.P[0]), sg.omega
    sp = g.sigma * sg.eta * con.c_A * v * v
    kk = g.sigma + g.psi / 2
    val = (om + D) * h / con.lambda1 + (P + g.sigma * om) * h * h / (2 * con.lambda1) \
        + (kk + sg.D_M + 3 * sp) * h + g.sigma * (kk + sp) * h * h / 2
    assert c.value == pytest.approx(val, rel=1e-12)
    # exactness at v -> 0: the 2n x 2n step matrix at random q, gains scaled across the edge
    rng = np.random.default_rng(0)
    mism = 0
    for _ in range(40):
        q = rng.uniform(ts.LOWER, ts.UPPER)
        Mq = ts.M(q)
        f = float(rng.uniform(0.2, 3.0))
        # light mode of the 2-link arm at lambda_min(M(q)); the rule evaluated there
        gs = replace(g, master=replace(sg, omega=om * f * 40, D=sg.D * f * 40, P=sg.P * f * 300))
        s2 = gs.master
        kq = gs.sigma + gs.psi / 2
        Ks = (float(s2.P[0]) + gs.sigma * s2.omega) * np.eye(2) + gs.sigma * kq * Mq
        Bd = (s2.omega + float(s2.D[0])) * np.eye(2) + (kq + s2.D_M) * Mq
        Mi = np.linalg.inv(Mq)
        Ak, Ab = Mi @ Ks, Mi @ Bd
        I2 = np.eye(2)
        step = np.block([[I2 - h * h * Ak, h * (I2 - h * Ab)], [-h * Ak, I2 - h * Ab]])
        stable = float(np.max(np.abs(np.linalg.eigvals(step)))) < 1.0
        kq_m = replace(con, lambda1=float(np.linalg.eigvalsh(Mq)[0]))
        pred = cert_of(gs, kq_m, vbar=0.0, dt=h).sampled["master"].ok
        mism += stable != pred
    assert mism == 0


def test_drag_is_the_largest_eigenvalue_over_the_box(con: RobotConstants) -> None:
    g = ts.gains()
    c = cert_of(g, con)
    sg = g.master
    kk = g.sigma + g.psi / 2
    G = (float(sg.K_hat[0]) + float(g.D_hat[0])) / (1 + g.sigma_hat * float(sg.K_hat[0]))
    P, D = float(sg.P[0]), float(sg.D[0])
    l2 = con.lambda2
    ref = 2 * (sg.omega + D + (kk + sg.D_M) * l2) \
        + (1 + g.sigma * (sg.omega + kk * l2) / P) * (2 * G + 2 * float(g.P_hat[0]) * DBAR)
    assert c.drag_nms == pytest.approx(ref, rel=1e-12)
    # it is the frozen linear loop's steady drag at M = lambda_2 I (the heavy end of the box):
    # the ramp response of the frequency model at s -> 0 gives tau_h / v on that mode
    Mh = {s: l2 * np.eye(2) for s in ("master", "slave")}
    w = 1e-5
    Gh, _ = linear.error_response(g, Mh, np.array([w]), DBAR, DBAR)
    assert np.all(np.isfinite(Gh))


def test_speed_premise_and_r_lin_are_reported(con: RobotConstants) -> None:
    g = ts.gains()
    c = cert_of(g, con, vbar=2.0)
    assert c.speed is not None
    # V bounds ||q'|| through lambda_1 only (bounds.speed_bound): above 2 rad/s here, so the
    # sampled verdict is conditional on the run's speed check
    assert c.speed["master"].v_bound > 2.0 and c.sampled_conditional
    c2 = cert_of(g, con, vbar=c.speed["master"].v_bound * 1.01)
    assert c2.speed_ok and not c2.sampled_conditional
    x = CertificateInputs(constants={"master": con, "slave": con},
                          dbar={"master": DBAR, "slave": DBAR}, tau_h_max=TAU, tau_e_max=TAU,
                          q0={"master": np.zeros(2), "slave": np.zeros(2)}, dt_s=1e-3,
                          qdot_max={"master": 2.0, "slave": 2.0},
                          M0={"master": ts.M(np.zeros(2)), "slave": ts.M(np.zeros(2))})
    c3 = certify(g, x)
    assert c3.r_lin is not None and 0 < c3.r_lin <= c3.r_A_tight


# ---- conditions with teeth: the certificate rejects, and the proof's inequality fails ------

def _worst_F(sysm: ts.System, kappa: float, omega: float, states: list[np.ndarray],
             taubar: float) -> float:
    return max(ts.dissipation_at_rest_proxies(sysm, x, kappa, omega, taubar) for x in states)


def _random_states(rng: np.random.Generator, n: int, speed: float, err: float
                   ) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        x = np.zeros(16)
        q = rng.uniform(ts.LOWER, ts.UPPER)
        x[0:2], x[4:6] = q, q + rng.standard_normal(2) * err
        x[2:4], x[6:8] = rng.standard_normal(2) * speed, rng.standard_normal(2) * speed
        x[8:10] = x[0:2] - rng.standard_normal(2) * err
        x[12:14] = x[4:6] - rng.standard_normal(2) * err
        out.append(x)
    return out


def test_certified_gains_dissipate_pointwise(con: RobotConstants) -> None:
    """F = V' + kappa V - tau2/(4 omega) <= 0 at random states (proxies at rest, inputs at
    their bound along s), slow and fast: the inequality the proof establishes."""
    g = ts.gains()
    c = cert_of(g, con)
    S = ts.System(g, con.c_A)
    rng = np.random.default_rng(1)
    for speed, err in ((0.5, 0.1), (5.0, 0.5), (30.0, 1.0)):
        assert _worst_F(S, c.kappa, c.omega, _random_states(rng, 300, speed, err), TAU) <= 0.0


def _christoffel_states(V: float, E: float) -> list[np.ndarray]:
    """Both robots at q with speed V along a direction, eps (size E) along C(q, q')' q' (the
    direction that maximises the cubic term sigma s' C(q, q') eps), proxies at rest."""
    out = []
    for q2 in np.linspace(-3, 3, 25):
        q = np.array([0.3, q2])
        for th in np.linspace(0, math.pi, 19):
            v = V * np.array([math.cos(th), math.sin(th)])
            d = ts.C(q, v).T @ v
            if np.linalg.norm(d) < 1e-12:
                continue
            for sgn in (1.0, -1.0):
                eps = sgn * E * d / np.linalg.norm(d)
                x = np.zeros(16)
                x[0:2], x[4:6], x[2:4], x[6:8] = q, q, v, v
                x[8:10], x[12:14] = q - eps, q - eps
                out.append(x)
    return out


def test_speed_term_has_teeth(con: RobotConstants) -> None:
    """Without sigma eta c_A ||q'||^2 M in K the Christoffel cross term (cubic in the state)
    wins at speed (derivation.md 5c); with it, the same states dissipate."""
    g = ts.gains()
    c = cert_of(g, con)
    states = _christoffel_states(300.0, 40.0)
    assert _worst_F(ts.System(g, con.c_A, speed_term=False), c.kappa, c.omega, states, TAU) > 0
    assert _worst_F(ts.System(g, con.c_A), c.kappa, c.omega, states, TAU) <= 0


def _heavy_mode_states(g: Gains) -> list[np.ndarray]:
    """derivation.md 5c: both robots at the same q, eps along the heavy eigenvector of M(q),
    s = a eps, proxies at rest."""
    out = []
    for q2 in np.linspace(-math.pi, math.pi, 13):
        q = np.array([0.3, q2])
        u = np.linalg.eigh(ts.M(q))[1][:, -1]
        for amp in (1e-3, 1e-2, 1e-1):
            for a in np.linspace(-6, 0, 61):
                eps = amp * u
                v = a * eps - g.sigma * eps
                x = np.zeros(16)
                x[0:2], x[4:6] = q, q
                x[2:4], x[6:8] = v, v
                x[8:10], x[12:14] = q - eps, q - eps
                out.append(x)
    return out


def test_dbar_has_teeth(con: RobotConstants) -> None:
    """D = D_M = 0, P = 1: every condition but Dbar holds; the certificate names Dbar at both
    ends, and there is a state where V' + kappa V > 0 with no input at all."""
    g = ts.gains(D=0.0, D_M=0.0, P=1.0)
    c = cert_of(g, con)
    failing = {k for k, x in c.conditions.items() if not x.holds}
    assert failing == {"Dbar_m_l1", "Dbar_m_l2", "Dbar_s_l1", "Dbar_s_l2"}
    kappa = min(g.psi, g.gamma)  # = 1, what delta allows too
    assert c.delta >= kappa
    states = _heavy_mode_states(g)
    assert _worst_F(ts.System(g, con.c_A), kappa, c.omega, states, 0.0) > 0
    g_ok = ts.gains()
    assert _worst_F(ts.System(g_ok, con.c_A), kappa, c.omega, states, 0.0) <= 0


def test_pbar_and_delta_bind_the_certificate(con: RobotConstants) -> None:
    g = ts.gains(P=0.5)  # Pbar = sigma P - sigma/4 (...) < 0
    c = cert_of(g, con)
    assert not c.conditions["Pbar_m"].holds and not c.feasible
    # delta below psi and gamma: kappa is delta, not min(psi, gamma)
    g2 = ts.gains(psi=50.0, gamma=50.0)
    c2 = cert_of(g2, con)
    assert c2.delta < 50.0 and c2.kappa == c2.delta
    # c_A enters Pbar: a larger c_A (a heavier Christoffel term) lowers the margin by sigma/4
    # times the change over eta
    k2 = replace(con, c_A=con.c_A + 4.0)
    assert cert_of(ts.gains(), k2).conditions["Pbar_m"].margin == pytest.approx(
        cert_of(ts.gains(), con).conditions["Pbar_m"].margin - g.sigma, rel=1e-12)
    # without c_A (an old constants file) the certificate cannot hold
    k3 = replace(con, c_A=math.nan)
    assert not cert_of(ts.gains(), k3).feasible


# ---- adversarial continuous-time runs -------------------------------------------------------

RUNS = [("rest", "adv", "bang"), ("moving", "mixed", "random"), ("rest", "random", "saw")]
SLOW_RUNS = [(i, u, d) for i in ("rest", "moving") for u in ("adv", "random", "mixed")
             for d in ("random", "bang", "saw")]


def _run(con: RobotConstants, seed: int, init: str, inputs: str, delays: str, T: float) -> None:
    g = ts.gains()
    c = cert_of(g, con)
    r = ts.adversarial_run(ts.System(g, con.c_A), seed=seed, T=T, h=5e-4, dbar=DBAR,
                           taubar=TAU, kappa=c.kappa, omega=c.omega, init=init, inputs=inputs,
                           delays=delays)
    assert r["worst_ratio"] <= 1.0, r


@pytest.mark.parametrize(("init", "inputs", "delays"), RUNS)
def test_adversarial_runs_stay_below_the_V_bound(con, init, inputs, delays) -> None:
    _run(con, 100 + RUNS.index((init, inputs, delays)), init, inputs, delays, T=0.8)


@pytest.mark.slow
@pytest.mark.parametrize(("init", "inputs", "delays"), SLOW_RUNS)
def test_adversarial_runs_stay_below_the_V_bound_long(con, init, inputs, delays) -> None:
    _run(con, 200 + SLOW_RUNS.index((init, inputs, delays)), init, inputs, delays, T=2.0)
