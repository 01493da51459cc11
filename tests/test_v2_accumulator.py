"""V2Accumulator (teleop/theory/lyapunov.py): the delay term of eq. 35, one tick at a time."""

from __future__ import annotations

import math

import numpy as np

from teleop.theory.lyapunov import V2Accumulator

DT = 1e-3


def v2_reference(qhd: np.ndarray, Q: np.ndarray, dbar: float, gamma: float, k: int) -> float:
    """V2_i(t_k) = int_{t-dbar}^t (dbar - (t - xi)) e^{-gamma (t - xi)} qh'(xi)' Q qh'(xi) dxi,
    by the rectangle rule at the ages m dt < dbar, the proxy at rest before t = 0."""
    total = 0.0
    m = 0
    while m * DT < dbar - 1e-12:
        if k - m >= 0:
            v = qhd[k - m]
            age = m * DT
            total += (dbar - age) * math.exp(-gamma * age) * float(v @ (Q * v)) * DT
        m += 1
    return total


def test_each_push_gives_the_windowed_integral_of_eq35() -> None:
    rng = np.random.default_rng(2)
    n, dbar, gamma = 3, 0.02, 0.7
    Q = np.array([4.0, 2.0, 0.5])
    qhd = rng.normal(size=(120, n))
    acc = V2Accumulator(Q, dbar, gamma, DT)
    for k in range(len(qhd)):
        got = acc.push(qhd[k])
        assert math.isclose(got, v2_reference(qhd, Q, dbar, gamma, k), rel_tol=1e-12)
    # the window, oldest first, is the last dbar/dt values of qh' Q qh'
    w = np.einsum("kj,j,kj->k", qhd[-20:], Q, qhd[-20:])
    np.testing.assert_allclose(acc.buf, w, rtol=1e-15)


def test_a_steady_velocity_approaches_the_closed_form_integral() -> None:
    """qh' constant: V2 = (qh' Q qh') (dbar / gamma - (1 - e^{-gamma dbar}) / gamma^2)."""
    dbar, gamma = 0.05, 2.0
    Q, v = np.array([3.0, 1.0]), np.array([0.4, -1.2])
    acc = V2Accumulator(Q, dbar, gamma, DT)
    for _ in range(200):
        got = acc.push(v)
    exact = float(v @ (Q * v)) * (dbar / gamma - (1 - math.exp(-gamma * dbar)) / gamma**2)
    assert math.isclose(got, exact, rel_tol=2 * DT / dbar)  # rectangle rule: O(dt / dbar)


def test_no_delay_bound_no_delay_term() -> None:
    acc = V2Accumulator(np.ones(2), 0.5 * DT, 1.0, DT)  # dbar shorter than a tick
    assert acc.push(np.array([3.0, 4.0])) == 0.0
    assert acc.buf.shape == (0,)
