"""The proxy of eq. 28, integrated exactly over one control period with its inputs held.

Per joint (all gains diagonal) the proxy is a linear 2-state system driven by the robot position
q_i and the received proxy position qh_jd:

    Mh qh'' = -Kh [qh' + sh (P_i (qh - q_i) + Ph (qh - qh_jd))] - Dh qh' - P_i (qh - q_i)
              - Ph (qh - qh_jd)
            = -(Kh + Dh) qh' - a (P_i + Ph) qh + a (P_i q_i + Ph qh_jd),   a = sh Kh + 1.

With the inputs held over a step (zero-order hold) the exact discretization x+ = Ad x + Bd u
comes from one matrix exponential per joint, computed once. It is stable for any positive gains:
the continuous system is, and the exact map preserves that. The step itself is written out in
`teleop.control.base.Didi.step`, fused with the control law in one loop over the joints.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg

from teleop.theory.gains import Vec

#: per joint, the coefficients of (qh, qhd, q, qh_remote) in qh+, then the same in qhd+
ZohRow = tuple[float, float, float, float, float, float, float, float]


class ProxyState(NamedTuple):
    """The proxy's position and velocity (lists of floats, one per joint)."""

    qh: list[float]
    qhd: list[float]


def zoh_rows(*, M_hat: Vec, K_hat: Vec, D_hat: Vec, P: Vec, P_hat: Vec, sigma_hat: float,
             dt_s: float) -> list[ZohRow]:
    """The exact ZOH map of eq. 28 over ``dt_s``, one row per joint (see ``ZohRow``)."""
    rows: list[ZohRow] = []
    for k in range(len(M_hat)):
        a = sigma_hat * K_hat[k] + 1.0
        A = np.array([[0.0, 1.0],
                      [-a * (P[k] + P_hat[k]) / M_hat[k], -(K_hat[k] + D_hat[k]) / M_hat[k]]])
        B = np.array([[0.0, 0.0], [a * P[k] / M_hat[k], a * P_hat[k] / M_hat[k]]])
        # exp([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]: exact ZOH
        big = np.zeros((4, 4))
        big[:2, :2] = A
        big[:2, 2:] = B
        E = scipy.linalg.expm(big * dt_s).tolist()
        rows.append((E[0][0], E[0][1], E[0][2], E[0][3], E[1][0], E[1][1], E[1][2], E[1][3]))
    return rows
