"""Theorem 2 / Theorem 1 certificates against hand computations written in scalar form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop.theory.certificate import CertificateInputs, certify, default_K0
from teleop.theory.constants import RobotConstants
from teleop.theory.gains import Gains, SiteGains


def consts(l1: float = 0.05, l2: float = 3.0, c: float = 1.0) -> RobotConstants:
    return RobotConstants.from_raw(l1, l2, c, n_samples=1, seed=0, margin=0.0)


def gains(n: int = 2, *, sigma=0.5, sigma_hat=0.2, P=6.0, P_hat=2.0, D=6.0, D_hat=8.0,
          K_hat=10.0, M_hat=0.5, Q=10.0, gamma=0.5, mu=2.0, nu=0.4, zeta=1.0, omega=1.0,
          psi=0.2, typ="didi", kappa=0.2) -> Gains:
    v = lambda x: np.full(n, float(x))  # noqa: E731
    sg = SiteGains(P=v(P), D=v(D), K0=v(0), K_hat=v(K_hat), M_hat=v(M_hat), Q=v(Q), mu=mu,
                   zeta=zeta, omega=omega, K_v=v(1), K_p=v(1), P_eps=v(1))
    return Gains(type=typ, n=n, sigma=sigma, sigma_hat=sigma_hat, P_hat=v(P_hat), D_hat=v(D_hat),
                 gamma=gamma, nu=nu, psi=psi, kappa=kappa, master=sg, slave=sg)


def inputs(n: int = 2, dbar: float = 0.05, q0m=None, q0s=None, k=None) -> CertificateInputs:
    k = k or consts()
    return CertificateInputs(
        constants={"master": k, "slave": k}, dbar={"master": dbar, "slave": dbar},
        tau_h_max=1.0, tau_e_max=1.0,
        q0={"master": np.zeros(n) if q0m is None else np.asarray(q0m, float),
            "slave": np.zeros(n) if q0s is None else np.asarray(q0s, float)},
        dt_s=1e-3, qdot_max={"master": 1.0, "slave": 1.0})


def test_hand_checked_feasible_example():
    c = certify(gains(), inputs())
    m = {k: v.margin for k, v in c.conditions.items()}
    # Pbar = sigma P - sigma/4 (c + mu D) = 3 - 0.125 * 13
    assert m["Pbar_m"] == pytest.approx(1.375, rel=1e-12)
    assert m["W"] == pytest.approx(1 - 0.4 / 4 * 8, rel=1e-12)
    assert m["Kbar_m"] == pytest.approx(0.0, abs=1e-12)  # default K0 meets it with equality
    f = math.expm1(0.5 * 0.05) / (4 * 0.5)  # erratum 5
    ktil = 10 - 0.2 * 1 * 0.5 * (4 + 36) * 0.5 - f * (0.2 * 10 + 1) ** 2 * 4 / 10 - 0.2 / 2 * 0.5
    assert m["Ktil_m"] == pytest.approx(ktil, rel=1e-12)
    assert m["Dbar_s"] == pytest.approx(0.75 * 6 - 0.5 * (0.5 * 3 + 0.2), rel=1e-12)
    assert m["Dtil_m"] == pytest.approx(0.5 * 8 - 0.05 * 10 - (0.75 + 0.2 + 0.1), rel=1e-12)
    # delta from the 3x3 form in closed form: symmetric/antisymmetric split, B = diag(6, 6, 2)
    a = (1.375 + 0.04 * 36) / 6
    cc = 2 * 0.04 * 4 / 2
    b = 0.04 * 6 * 2 / math.sqrt(12)
    lam = min(a, ((a + cc) - math.sqrt((a - cc) ** 2 + 8 * b * b)) / 2)
    assert c.delta == pytest.approx(2 * lam, rel=1e-10)
    assert c.kappa == pytest.approx(min(0.2, 2 * lam, 0.5), rel=1e-12)
    assert c.p_prime == 2.0 and c.omega == 1.0
    assert c.feasible
    r_A = math.sqrt(3 * 2 / (2 * 2 * c.kappa * 1))
    assert c.r_A == pytest.approx(r_A, rel=1e-12)
    # the printed radii take the printed kappa (issue 11, item 4)
    assert c.kappa_paper != c.kappa
    assert c.r_A_paper == pytest.approx(math.sqrt(2 / (2 * c.kappa_paper)), rel=1e-12)
    # erratum 1: sqrt(3/2) at equal kappa
    assert c.r_A / c.r_A_paper == pytest.approx(
        math.sqrt(1.5 * c.kappa_paper / c.kappa), rel=1e-12)
    assert c.V0 == 0.0 and c.r_I == pytest.approx(c.r_A, rel=1e-12)


def test_V0_and_r_I_with_initial_offset():
    q0m, q0s = [0.3, -0.1], [0.0, 0.2]
    c = certify(gains(), inputs(q0m=q0m, q0s=q0s))
    d2 = 0.3 ** 2 + 0.3 ** 2
    # scalar gains: V0 = (sigma_hat^2 Mh Ph^2 + Ph/2) ||d||^2
    V0 = (0.2 ** 2 * 0.5 * 2 ** 2 + 2 / 2) * d2
    assert c.V0 == pytest.approx(V0, rel=1e-12)
    assert c.r_I == pytest.approx(math.sqrt(6 / 2 * (V0 + 2 / (4 * c.kappa))), rel=1e-12)
    assert c.r_I_paper == pytest.approx(math.sqrt(4 / 2 * (V0 + 2 / (4 * c.kappa_paper))),
                                        rel=1e-12)


def test_long_delay_rejected_and_failing_condition_named():
    c = certify(gains(), inputs(dbar=1.0))
    assert not c.feasible
    assert not c.conditions["Dtil_m"].holds and not c.conditions["Dtil_s"].holds
    assert c.conditions["Dtil_m"].margin == pytest.approx(4 - 10 - 1.05, rel=1e-12)


def test_printed_certificate_blind_spot_erratum5():
    """Large gamma: the printed delay factor vanishes; the corrected one explodes."""
    g = gains(Q=1.0, gamma=10.0)
    c = certify(g, inputs(dbar=2.0))
    assert c.feasible_paper
    assert not c.feasible
    assert not c.conditions["Ktil_m"].holds
    assert c.conditions_paper["Ktil_m"].holds


def test_erratum7_asymmetric_zeta():
    g = gains()
    from dataclasses import replace
    g = replace(g, slave=replace(g.slave, zeta=2.0))
    c = certify(g, inputs())
    sh = 0.2
    want = 0.5 * 8 - 0.05 * 10 - (0.75 + sh / 1.0 + sh / (2 * 2.0))
    assert c.conditions["Dtil_m"].margin == pytest.approx(want, rel=1e-12)
    assert c.conditions_paper["Dtil_m"].margin == pytest.approx(
        0.5 * 8 - 0.5 - (0.75 + 3 * sh / 2), rel=1e-12)


def test_explicit_K0_checked():
    g = default_K0(gains(), {"master": consts(), "slave": consts()})
    from dataclasses import replace
    low = replace(g, K0_given=True, master=replace(g.master, K0=g.master.K0 - 0.01))
    c = certify(low, inputs())
    assert c.conditions["Kbar_m"].margin == pytest.approx(-0.01, rel=1e-9)
    assert not c.feasible


def test_sampled_loop_check():
    g = gains()
    c = certify(g, inputs())
    k = consts()
    K0 = 0.5 * 3 + 1 + 0.2 * 3 / 2
    b = K0 + 3 * 0.5 * 1 * 1 + 6
    kk = 6 + 0.5 * (K0 + 0.5 * 1 * 1)
    want = b * 1e-3 / k.lambda1 + kk * 1e-6 / (2 * k.lambda1)
    assert c.sampled["master"].value == pytest.approx(want, rel=1e-12)
    assert c.sampled_ok
    c2 = certify(gains(D=200.0, mu=2.0), inputs())
    assert not c2.sampled_ok


def test_theorem1():
    g = gains(typ="didi-direct", kappa=0.5)
    k = consts()
    M0 = {"master": np.eye(2), "slave": 2 * np.eye(2)}
    x = inputs(q0m=[0.1, 0.0], q0s=[0.0, 0.0])
    x = CertificateInputs(**{**x.__dict__, "M0": M0, "dbar": {"master": 0.0, "slave": 0.0}})
    c = certify(g, x)
    assert set(c.conditions) == {"Pbar", "Kbar_m", "Kbar_s", "Dbar_m", "Dbar_s"}
    # Pbar = 2 sigma P - sigma/4 (2 mu D + 2c) - kappa/2 P = 6 - 0.125 (24 + 2) - 1.5
    assert c.conditions["Pbar"].margin == pytest.approx(6 - 3.25 - 1.5, rel=1e-12)
    assert c.conditions["Dbar_m"].margin == pytest.approx(0.75 * 6 - 0.25 * 6, rel=1e-12)
    V0 = 0.25 / 2 * (0.01 + 0.02) + 0.5 * 6 * 0.01
    assert c.V0 == pytest.approx(V0, rel=1e-12)
    assert c.r_A == pytest.approx(math.sqrt(2 / (2 * 6 * 0.5 * 1)), rel=1e-12)
    assert c.feasible
    assert k.lambda2 == 3.0


@settings(max_examples=60, deadline=None)
@given(w1=st.floats(0.1, 10), w2=st.floats(0.1, 10))
def test_r_A_shrinks_as_omega_grows(w1, w2):
    lo, hi = sorted((w1, w2))
    a = certify(gains(omega=lo), inputs())
    b = certify(gains(omega=hi), inputs())
    assert b.r_A <= a.r_A * (1 + 1e-12)
    if hi > lo * 1.001:
        assert b.r_A < a.r_A
    assert a.feasible == b.feasible  # omega only moves K0 (default) and the radii


@settings(max_examples=60, deadline=None)
@given(which=st.sampled_from(["D_hat", "P", "D", "K_hat", "Q"]), scale=st.floats(1.5, 50))
def test_violating_a_condition_makes_infeasible(which, scale):
    base = dict(sigma=0.5, sigma_hat=0.2, P=6.0, P_hat=2.0, D=6.0, D_hat=8.0, K_hat=10.0, Q=10.0)
    assert certify(gains(**base), inputs()).feasible
    kw = dict(base)
    # push each gain in the direction that breaks the condition it enters
    if which == "D_hat":
        kw["D_hat"] = 10.0 * scale  # W = 1 - nu/4 D_hat <= 0
    elif which == "P":
        kw["P"] = 6.0 / (4 * scale)  # Pbar
    elif which == "D":
        kw["D"] = 6.0 / (6 * scale)  # Dbar
    elif which == "K_hat":
        kw["K_hat"] = 2.0 / scale  # Ktil
    else:
        kw["Q"] = 10.0 * 8 * scale  # Dtil
    assert not certify(gains(**kw), inputs()).feasible
