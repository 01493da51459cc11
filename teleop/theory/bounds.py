"""What V's bound implies: the speed bound per site and the tight error weight.

eq. 61 gives V(t) <= e^{-kappa t} V0 + tau2/(4 kappa omega) <= Vbar = V0 + tau2/(4 kappa omega)
for every t >= 0. docs/theory.md derives the two consequences used here:

- speed (section 1): V contains 1/2 s_i' M_i s_i + 1/2 e_i' P_i e_i with s_i = q_i' + sigma e_i,
  so ||q_i'|| <= ||s_i|| + sigma ||e_i|| <= sqrt(2 Vbar (1/lambda_i1 + sigma^2/p_i)), p_i the
  smallest entry of P_i (Theorem 2: e_i = q_i - qh_i; Theorem 1: e_i = q_i - q_j and P_i = P);
- error (section 4): ||q_m - q_s||^2 <= w V with w = 2 max_k (1/P_m,k + 1/P_s,k + 1/Ph_k)
  (Theorem 2; 6/p' is the case of equal weights, so w <= 6/p') or w = 2 max_k 1/P_k (Theorem 1).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Arr = npt.NDArray[np.float64]


def V_bar(V0: float, tau2: float, kappa: float, omega: float) -> float:
    """sup_t of eq. 61's right side: V0 + tau2/(4 kappa omega) (inf without a certificate)."""
    if not (kappa > 0 and omega > 0):
        return math.inf
    return V0 + tau2 / (4.0 * kappa * omega)


def speed_bound(Vbar: float, lambda1: float, sigma: float, p: float) -> float:
    """||q_i'|| <= sqrt(2 Vbar (1/lambda_i1 + sigma^2/p_i)) (docs/theory.md, section 1)."""
    if not (math.isfinite(Vbar) and lambda1 > 0 and p > 0):
        return math.inf
    return math.sqrt(2.0 * Vbar * (1.0 / lambda1 + sigma * sigma / p))


def tight_weight(*P: Arr) -> float:
    """w = 2 max_k sum_l 1/P_l,k over the position weights of V that e is the sum of
    (Theorem 2: P_m, P_s, Ph; Theorem 1: P alone)."""
    inv = sum(1.0 / np.asarray(x, float) for x in P)
    if not np.all(np.asarray([np.all(np.asarray(x) > 0) for x in P])):
        return math.inf
    return float(2.0 * np.max(inv))


def tight_radii(w: float, V0: float, tau2: float, kappa: float,
                omega: float) -> tuple[float, float]:
    """(r_I_tight, r_A_tight) = (sqrt(w Vbar), sqrt(w tau2/(4 kappa omega)))."""
    if not (kappa > 0 and omega > 0 and math.isfinite(w)):
        return math.inf, math.inf
    return math.sqrt(w * V_bar(V0, tau2, kappa, omega)), \
        math.sqrt(w * tau2 / (4.0 * kappa * omega))
