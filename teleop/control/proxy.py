"""The proxy of eq. 28, integrated exactly over one control period with its inputs held.

Per joint (all gains diagonal) the proxy is a linear 2-state system driven by the robot position
q_i and the received proxy position qh_jd:

    Mh qh'' = -Kh [qh' + sh (P_i (qh - q_i) + Ph (qh - qh_jd))] - Dh qh' - P_i (qh - q_i)
              - Ph (qh - qh_jd)
            = -(Kh + Dh) qh' - a (P_i + Ph) qh + a (P_i q_i + Ph qh_jd),   a = sh Kh + 1.

With the inputs held over a step (zero-order hold) the exact discretization x+ = Ad x + Bd u
comes from one matrix exponential per joint, computed once. It is stable for any positive gains:
the continuous system is, and the exact map preserves that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from teleop.theory.gains import Vec


@dataclass(frozen=True)
class ProxyState:
    qh: Vec
    qhd: Vec


class Proxy:
    def __init__(self, *, M_hat: Vec, K_hat: Vec, D_hat: Vec, P: Vec, P_hat: Vec,
                 sigma_hat: float, dt_s: float) -> None:
        n = len(M_hat)
        self.n = n
        self.dt_s = dt_s
        self.Ad = np.zeros((n, 2, 2))
        self.Bd = np.zeros((n, 2, 2))
        for k in range(n):
            a = sigma_hat * K_hat[k] + 1.0
            A = np.array([[0.0, 1.0],
                          [-a * (P[k] + P_hat[k]) / M_hat[k], -(K_hat[k] + D_hat[k]) / M_hat[k]]])
            B = np.array([[0.0, 0.0], [a * P[k] / M_hat[k], a * P_hat[k] / M_hat[k]]])
            # exp([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]: exact ZOH
            big = np.zeros((4, 4))
            big[:2, :2] = A
            big[:2, 2:] = B
            E = scipy.linalg.expm(big * dt_s)
            self.Ad[k] = E[:2, :2]
            self.Bd[k] = E[:2, 2:]
        # Both rows of x+ = Ad x + Bd u at once, per joint (n is 2..7: no einsum or matmul):
        # row r of c_j is the coefficient of the j-th input (qh, qhd, q, qh_remote) in qh+ (r=0)
        # and qhd+ (r=1); each element is summed in the same order as written out per row.
        self._c0 = np.stack([self.Ad[:, 0, 0], self.Ad[:, 1, 0]])
        self._c1 = np.stack([self.Ad[:, 0, 1], self.Ad[:, 1, 1]])
        self._c2 = np.stack([self.Bd[:, 0, 0], self.Bd[:, 1, 0]])
        self._c3 = np.stack([self.Bd[:, 0, 1], self.Bd[:, 1, 1]])
        # The same coefficients as Python floats, per joint: the qh+ row then the qhd+ row,
        # each the coefficients of (qh, qhd, q, qh_remote), for the loop over floats of
        # `Didi.step_lists` (for n = 2..7 it costs less than seven numpy calls on (2, n)).
        c = [m.tolist() for m in (self._c0, self._c1, self._c2, self._c3)]
        self.rows: list[tuple[float, float, float, float, float, float, float, float]] = [
            (c[0][0][k], c[1][0][k], c[2][0][k], c[3][0][k],
             c[0][1][k], c[1][1][k], c[2][1][k], c[3][1][k]) for k in range(n)]

    def step(self, x: ProxyState, q: Vec, qh_remote: Vec) -> ProxyState:
        """Advance one period with q_i and qh_jd held."""
        nxt = self._c0 * x.qh + self._c1 * x.qhd + self._c2 * q + self._c3 * qh_remote
        return ProxyState(nxt[0], nxt[1])
