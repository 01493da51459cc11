"""The Lyapunov(-Krasovskii) functionals evaluated along a run.

Theorem 2 (eq. 35): V = V1 + V2 with
    V1 = 1/2 sum_i [s_i' M_i s_i + (q_i - qh_i)' P_i (q_i - qh_i)]
         + 1/2 sum_i sh_i' Mh_i sh_i + 1/2 (qh_m - qh_s)' Ph (qh_m - qh_s),
    s_i = q_i' + sigma (q_i - qh_i)  (eq. 32),  sh_i = qh_i' + sigma_hat e_i  (eq. 29),
    e_i = P_i (qh_i - q_i) + Ph (qh_i - qh_j)  (eq. 30, undelayed),
and, swapping the double integral,
    V2 = sum_i int_{t-dbar_i}^t (dbar_i - (t-xi)) e^{-gamma (t-xi)} qh_i'(xi)' Q_i qh_i'(xi) dxi,
a weighted sum over each site's own recent proxy velocities.

Theorem 1 (eq. 11): V = 1/2 sum_i s_i' M_i s_i + 1/2 (q_m - q_s)' P (q_m - q_s),
s_i = q_i' + sigma (q_i - q_j).

All functions take arrays over ticks (shape (N, n), mass matrices (N, n, n)).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from teleop.theory.gains import Gains, SiteGains

Arr = npt.NDArray[np.float64]


def v2_weights(dbar_s: float, gamma: float, dt_s: float) -> Arr:
    """Rectangle-rule weights w_m for V2_i(t_k) = sum_m w_m qh'(t_{k-m})' Q qh'(t_{k-m})."""
    n = int(np.floor(dbar_s / dt_s + 1e-9))
    age = np.arange(n) * dt_s
    return np.asarray((dbar_s - age) * np.exp(-gamma * age) * dt_s, float)


class V2Accumulator:
    """V2_i with the weights of ``v2_weights``, one tick at a time, for a site's own telemetry.

    The window of the last ``L`` values is kept twice in a ring of length ``2 L`` (each value
    written at ``h`` and ``h + L``), so the window oldest-first is always the contiguous slice
    ``[h + 1, h + 1 + L)``: no shift per tick, and ``window . w`` is the same dot product on the
    same values in the same order as with a shifted buffer.
    """

    def __init__(self, Q: Arr, dbar_s: float, gamma: float, dt_s: float) -> None:
        self.Q = Q
        self.w = v2_weights(dbar_s, gamma, dt_s)[::-1].copy()  # oldest first
        self._L = len(self.w)
        self._ring = np.zeros(2 * self._L)
        self._h = 0
        # the window views, made once: _win[h] is the window after a push at h
        self._win = [self._ring[h + 1:h + 1 + self._L] for h in range(self._L)]

    @property
    def buf(self) -> Arr:
        """The window, oldest first (a copy)."""
        if self._L == 0:
            return np.zeros(0)
        return self._win[(self._h - 1) % self._L].copy()

    def push(self, qhd: Arr) -> float:
        L = self._L
        if L == 0:
            return 0.0
        h = self._h
        # .dot, not @: for 1-D float64 arrays matmul ends in the same BLAS dot (checked bit for
        # bit on 20000 random vectors, lengths 1-260, offset views too), without its ~0.4 us
        # of ufunc dispatch
        x = float(qhd.dot(self.Q * qhd))
        ring = self._ring
        ring[h] = x
        ring[h + L] = x
        self._h = h + 1 if h + 1 < L else 0
        return float(self._win[h].dot(self.w))


def _quad(x: Arr, M: Arr) -> Arr:
    """x_k' M_k x_k per tick; M is (N, n, n) or a diagonal (n,)."""
    if M.ndim == 1:
        return np.asarray(np.einsum("kj,kj->k", x * M, x), float)
    return np.asarray(np.einsum("kj,kjl,kl->k", x, M, x), float)


def robot_terms(g: Gains, sg: SiteGains, q: Arr, qd: Arr, qh: Arr, M: Arr) -> Arr:
    """1/2 s_i' M_i s_i + 1/2 (q_i - qh_i)' P_i (q_i - qh_i) per tick (Theorem 2)."""
    e = q - qh
    s = qd + g.sigma * e
    return 0.5 * _quad(s, M) + 0.5 * _quad(e, sg.P)


def V_theorem2(g: Gains, *, q_m: Arr, qd_m: Arr, qh_m: Arr, qhd_m: Arr, M_m: Arr,
               q_s: Arr, qd_s: Arr, qh_s: Arr, qhd_s: Arr, M_s: Arr,
               V2_m: Arr, V2_s: Arr) -> Arr:
    V = robot_terms(g, g.master, q_m, qd_m, qh_m, M_m) + robot_terms(g, g.slave, q_s, qd_s,
                                                                    qh_s, M_s)
    dh = qh_m - qh_s
    e_m = g.master.P * (qh_m - q_m) + g.P_hat * dh
    e_s = g.slave.P * (qh_s - q_s) - g.P_hat * dh
    sh_m = qhd_m + g.sigma_hat * e_m
    sh_s = qhd_s + g.sigma_hat * e_s
    V = V + 0.5 * _quad(sh_m, g.master.M_hat) + 0.5 * _quad(sh_s, g.slave.M_hat)
    V = V + 0.5 * _quad(dh, g.P_hat)
    return np.asarray(V + V2_m + V2_s, float)


def V_theorem1(g: Gains, *, q_m: Arr, qd_m: Arr, M_m: Arr, q_s: Arr, qd_s: Arr,
               M_s: Arr) -> Arr:
    d = q_m - q_s
    s_m = qd_m + g.sigma * d
    s_s = qd_s - g.sigma * d
    return np.asarray(0.5 * _quad(s_m, M_m) + 0.5 * _quad(s_s, M_s)
                      + 0.5 * _quad(d, g.master.P), float)
