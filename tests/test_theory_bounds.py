"""What V's bound implies (teleop.theory.bounds): the tight radii and the speed bound, by hand
and against adversarial simulations of the continuous-time loop with V evaluated exactly."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from teleop.theory.bounds import speed_bound, tight_weight
from teleop.theory.certificate import CertificateInputs, certify
from tests.test_certificate import gains, inputs
from tests.theory_sim import V_exact, simulate


def test_tight_weight_is_cauchy_schwarz_and_at_most_six_over_p() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 7))
        Pm, Ps, Ph = (rng.uniform(0.01, 100.0, n) for _ in range(3))
        w = tight_weight(Pm, Ps, Ph)
        p_prime = min(Pm.min(), Ps.min(), Ph.min())
        assert w <= 6.0 / p_prime * (1 + 1e-12)
        # the constant is attained: a = t/P_m, b = -t/P_s, c = t/P_hat on the worst joint
        k = int(np.argmax(1 / Pm + 1 / Ps + 1 / Ph))
        a, b, c = np.zeros(n), np.zeros(n), np.zeros(n)
        a[k], b[k], c[k] = 1 / Pm[k], -1 / Ps[k], 1 / Ph[k]
        e = a + c - b  # (q_m - qh_m) + (qh_m - qh_s) + (qh_s - q_s)
        V_pos = 0.5 * (a @ (Pm * a) + b @ (Ps * b) + c @ (Ph * c))
        assert e @ e == pytest.approx(w * V_pos, rel=1e-12)
        # and it bounds every other split
        for _ in range(20):
            a, b, c = (rng.normal(size=n) for _ in range(3))
            e = a + c - b
            assert e @ e <= w * 0.5 * (a @ (Pm * a) + b @ (Ps * b) + c @ (Ph * c)) * (1 + 1e-12)
    p = rng.uniform(1, 5)
    assert tight_weight(np.full(3, p), np.full(3, p), np.full(3, p)) == pytest.approx(6 / p)


def test_certificate_reports_tight_radii_and_speed() -> None:
    q0m, q0s = [0.3, -0.1], [0.0, 0.2]
    c = certify(gains(), inputs(q0m=q0m, q0s=q0s))
    w = 2 * (1 / 6 + 1 / 6 + 1 / 2)  # P_m = P_s = 6, P_hat = 2
    Vbar = c.V0 + 2 / (4 * c.kappa * c.omega)
    assert c.r_I_tight == pytest.approx(math.sqrt(w * Vbar), rel=1e-12)
    assert c.r_A_tight == pytest.approx(math.sqrt(w * 2 / (4 * c.kappa * c.omega)), rel=1e-12)
    assert c.r_A_tight < c.r_A and c.r_I_tight < c.r_I
    assert c.envelope_tight_sq(0.7) == pytest.approx(w * c.V_bound(0.7), rel=1e-12)
    vb = math.sqrt(2 * Vbar * (1 / 0.05 + 0.5 ** 2 / 6))  # lambda_1 = 0.05, sigma, p_i = 6
    assert c.speed is not None
    assert c.speed["master"].v_bound == pytest.approx(vb, rel=1e-12)
    d = c.to_dict()
    assert d["speed"]["slave"] == {"v_bound_rad_s": pytest.approx(vb), "qdot_max_rad_s": 1.0,
                                   "ok": vb <= 1.0}
    assert d["speed_ok"] is (vb <= 1.0)
    assert d["w_tight"] == pytest.approx(w) and d["r_A_tight"] == pytest.approx(c.r_A_tight)
    assert d["sampled_conditional"] is (vb > 1.0)
    # a speed premise V's bound implies: the sampled verdict is unconditional
    fast = certify(gains(), replace(inputs(q0m=q0m, q0s=q0s),
                                    qdot_max={"master": vb * 1.01, "slave": vb * 1.01}))
    assert fast.speed_ok is True and fast.sampled_conditional is False


def test_baselines_and_theorem1() -> None:
    for typ in ("p+d", "pd+d"):
        c = certify(gains(typ=typ), inputs())
        d = c.to_dict()
        assert d["speed"] is None and d["speed_ok"] is None
        assert d["sampled_conditional"] is True and d["drag_nms"] is None
        assert d["r_A_tight"] is None
    g = gains(typ="didi-direct", kappa=0.5)
    x = inputs(q0m=[0.1, 0.0], q0s=[0.0, 0.0])
    x = CertificateInputs(**{**x.__dict__, "M0": {"master": np.eye(2), "slave": 2 * np.eye(2)},
                             "dbar": {"master": 0.0, "slave": 0.0}})
    c = certify(g, x)
    # Theorem 1's V >= 1/2 d' P d: w = 2/p, the tight radii are r_I, r_A
    assert c.r_A_tight == pytest.approx(c.r_A, rel=1e-12)
    assert c.r_I_tight == pytest.approx(c.r_I, rel=1e-12)
    Vbar = c.V0 + 2 / (4 * 0.5 * 1.0)
    assert c.speed is not None
    assert c.speed["slave"].v_bound == pytest.approx(
        speed_bound(Vbar, 0.05, 0.5, 6.0), rel=1e-12)
    # direct coupling without delay: drag = (K_m + D) + (K_s + D) for symmetric gains
    K0 = float(c.K0["master"][0])
    assert c.drag_nms == pytest.approx(2 * (K0 + 6.0), rel=1e-12)


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow),
                                  pytest.param(2, marks=pytest.mark.slow)])
def test_adversarial_runs_stay_inside_the_tight_envelope(seed: int) -> None:
    """Random bounded delays (jumps included), both inputs at their norm bounds rotating at the
    loop's worst frequency, a random start: V never above eq. 61, the error never above the
    tight envelope, no speed above its bound (C = 0 robots: constant M with eigenvalues in
    [lambda_1, lambda_2] and c = 1 >= 0 meet P.1-P.3; K keeps its sigma c ||q'||^2 term)."""
    rng = np.random.default_rng(seed)
    g = gains()
    dbar = 0.05
    q0m = rng.uniform(-0.6, 0.6, 2)
    q0s = q0m + rng.uniform(-0.5, 0.5, 2)
    R = _rot(rng.uniform(0, math.pi))
    M = {"master": R @ np.diag([0.06, 2.5]) @ R.T,
         "slave": R.T @ np.diag([0.05, 3.0]) @ R}
    x = replace(inputs(dbar=dbar, q0m=q0m, q0s=q0s), M0=M)
    cert = certify(g, x)
    assert cert.feasible and cert.r_lin is not None
    w = cert.r_lin_at["omega_rad_s"]
    h = 1e-3
    # a delay process: piecewise constant on random intervals, 0 or within [h, dbar]
    T = 4.0
    edges = np.cumsum(rng.exponential(0.05, 400))

    def delay_fn(values: np.ndarray):
        def d(t: float) -> float:
            return float(values[min(int(np.searchsorted(edges, t)), len(values) - 1)])
        return d

    def draw() -> np.ndarray:
        v = rng.uniform(h, dbar, len(edges))
        v[rng.random(len(edges)) < 0.2] = 0.0
        v[rng.random(len(edges)) < 0.2] = dbar
        return v

    ph = rng.uniform(0, 2 * math.pi)
    th, te = x.tau_h_max, x.tau_e_max
    gk = replace(g, master=replace(g.master, K0=np.asarray(cert.K0["master"])),
                 slave=replace(g.slave, K0=np.asarray(cert.K0["slave"])))
    run = simulate(gk, M, q0={"master": q0m, "slave": q0s}, T=T, h=h,
                   tau_h=lambda t: th * np.array([math.cos(w * t), math.sin(w * t)]),
                   tau_e=lambda t: te * np.array([math.cos(w * t + ph), math.sin(w * t + ph)]),
                   d_m=delay_fn(draw()), d_s=delay_fn(draw()), c=1.0)
    V = V_exact(gk, M, run, {"master": dbar, "slave": dbar})
    Vb = np.array([cert.V_bound(t) for t in run.t])
    assert V[0] == pytest.approx(cert.V0, rel=1e-9)
    assert np.all(V <= Vb * (1 + 1e-6))
    err2 = np.sum(run.e ** 2, axis=1)
    assert np.all(err2 <= cert.w_tight * Vb * (1 + 1e-6))
    assert cert.speed is not None
    for s in ("master", "slave"):
        speed = np.linalg.norm(run.qd[s], axis=1)
        assert np.all(speed <= cert.speed[s].v_bound)
    # the run is not trivial: the error uses a visible part of the tight envelope
    assert float(np.max(err2 / (cert.w_tight * Vb))) > 1e-3
