"""Certificate (Theorem 2 with THEORY.md's errata) for scalar and inertia-scheduled DIDI gains.

Symmetric design, scalar multiples of I for every gain (one value per gain, both sites equal).
Robot constants: lam1, lam2, c (Euclidean, scalar cert); scheduled cert: cK (coefficient in the
schedule k(q') = sigma + psi/2 + sigma eta cK ||q'||^2) and cP (its Pbar term): cK = c_M, cP = c_M lambda_2
(dimensionless c_M) or cK = cP = c_A (Euclidean eps slot).
Formulas: derivation.md Sec. 2-4.  Self-contained (numpy only).
"""
from __future__ import annotations

import math

import numpy as np

KEYS_COMMON = ("sigma", "sigmah", "P", "Ph", "D", "Kh", "Mh", "Q", "gamma", "mu", "nu", "zeta",
               "omega", "psi", "Dh")
KEYS_SCHED = KEYS_COMMON + ("DM", "muM", "eta")


def delay_factor(gamma, dbar):
    return dbar / 4 if gamma * dbar < 1e-10 else math.expm1(gamma * dbar) / (4 * gamma)


def ptilde(g, Pbar):
    sh = g["sigmah"]; W = 1 - g["nu"] / 4 * g["Dh"]; P = g["P"]; Ph = g["Ph"]
    B = np.array([[Pbar + sh * W * P * P, 0, -sh * W * P * Ph],
                  [0, Pbar + sh * W * P * P, sh * W * P * Ph],
                  [-sh * W * P * Ph, sh * W * P * Ph, 2 * sh * W * Ph * Ph]])
    return B


def delta_of(g, Pbar):
    B = ptilde(g, Pbar)
    b = np.array([g["P"], g["P"], g["Ph"]])
    if np.any(b <= 0):
        return -math.inf
    s = 1 / np.sqrt(b)
    return 2 * float(np.linalg.eigvalsh(B * s[:, None] * s[None, :])[0])


def conditions(g, con, dbar, *, sched):
    """Margins (lhs - rhs; >= 0 required, Pbar and W strictly) and scales."""
    sig, sh, psi = g["sigma"], g["sigmah"], g["psi"]
    lam1, lam2 = con["lam1"], con["lam2"]
    out = {}
    if sched:
        cP, eta, muM, DM = con["cP"], g["eta"], g["muM"], g["DM"]
        # cP = c_M lambda_2 (M-weighted eps slot) or c_A (Euclidean eps slot), derivation Sec. 1
        Pbar = sig * g["P"] - sig / 4 * (g["mu"] * g["D"] + muM * DM * lam2 + cP / eta)
        # Dbar per eigenvalue m, affine in m: check both ends
        for tag, m in (("l1", lam1), ("l2", lam2)):
            out["Dbar_" + tag] = ((1 - sig / g["mu"]) * g["D"] - sh / (2 * g["zeta"])
                                  + ((1 - sig / muM) * DM - sig / 2) * m,
                                  max(abs(g["D"]), sh / (2 * g["zeta"]), DM * m, sig * m))
        out["Kbar"] = (0.0, 1.0)  # by construction
    else:
        c = con["c"]
        Pbar = sig * g["P"] - sig / 4 * (c + g["mu"] * g["D"])
        K0 = sig * lam2 + g["omega"] + psi * lam2 / 2
        out["Kbar"] = (0.0, K0)  # K0 at its minimum: equality
        out["Dbar"] = ((1 - sig / g["mu"]) * g["D"] - 0.5 * (sig * lam2 + sh / g["zeta"]),
                       max(g["D"], sig * lam2))
    out["Pbar"] = (Pbar, sig * g["P"])
    W = 1 - g["nu"] / 4 * g["Dh"]
    out["W"] = (W, 1.0)
    f = delay_factor(g["gamma"], dbar)
    amp = sh * g["Kh"] + 1
    zt = sh * g["zeta"] * g["Mh"] ** 2 * (g["Ph"] ** 2 + g["P"] ** 2)
    dt_ = f * amp * g["Ph"] ** 2 / g["Q"] * amp
    out["Ktil"] = (g["Kh"] - zt - dt_ - psi / 2 * g["Mh"], max(g["Kh"], zt, dt_))
    rhs = dbar * g["Q"] + sig * lam2 / 2 + sh / g["zeta"] + sh / (2 * g["zeta"])
    out["Dtil"] = ((1 - sh / g["nu"]) * g["Dh"] - rhs, max(g["Dh"], rhs))
    delta = delta_of(g, Pbar)
    return out, Pbar, delta


def sampled_value(g, con, h, vbar, *, sched):
    sig, psi, om = g["sigma"], g["psi"], g["omega"]
    l1 = con["lam1"]
    if sched:
        cM, eta = con["cK"], g["eta"]
        S = ((om + g["D"]) * h / l1 + (g["P"] + sig * om) * h * h / (2 * l1)
             + (sig + psi / 2 + g["DM"] + 3 * sig * eta * cM * vbar ** 2) * h
             + sig * (sig + psi / 2 + sig * eta * cM * vbar ** 2) * h * h / 2)
    else:
        c = con["c"]; lam2 = con["lam2"]
        K0 = sig * lam2 + om + psi * lam2 / 2
        b = K0 + 3 * sig * c * vbar ** 2 + g["D"]
        k = g["P"] + sig * (K0 + sig * c * vbar ** 2)
        S = b * h / l1 + k * h * h / (2 * l1)
    return S


def drag_max(g, con, dbar, *, sched):
    """Largest eigenvalue over the box of Drag(q) = 2(K+D) + (sigma K + P)/P (2G + 2 Ph dbar)."""
    sig, psi, om = g["sigma"], g["psi"], g["omega"]
    G = (g["Kh"] + g["Dh"]) / (1 + g["sigmah"] * g["Kh"])
    if sched:
        m = con["lam2"]
        K = om + (sig + psi / 2) * m
        D = g["D"] + g["DM"] * m
    else:
        K = sig * con["lam2"] + om + psi * con["lam2"] / 2
        D = g["D"]
    return 2 * (K + D) + (sig * K + g["P"]) / g["P"] * (2 * G + 2 * g["Ph"] * dbar)


def certify(g, con, dbar, tau2, h, vbar, *, sched, V0=0.0):
    conds, Pbar, delta = conditions(g, con, dbar, sched=sched)
    kappa = min(g["psi"], delta, g["gamma"])
    omega = g["omega"]
    pp = min(g["P"], g["Ph"])
    ok = all(v >= -1e-9 * max(sc, 1e-300) for v, sc in conds.values()) and conds["Pbar"][0] > 0 \
        and conds["W"][0] > 0 and kappa > 0
    if kappa > 0 and omega > 0 and pp > 0:
        rA = math.sqrt(3 * tau2 / (2 * pp * kappa * omega))
        rI = math.sqrt(6 / pp * (V0 + tau2 / (4 * kappa * omega)))
    else:
        rA = rI = math.inf
    S = sampled_value(g, con, h, vbar, sched=sched)
    return dict(feasible=bool(ok), margins={k: v for k, (v, _) in conds.items()}, delta=delta,
                kappa=kappa, omega=omega, p_prime=pp, r_A=rA, r_I=rI, sampled=S,
                sampled_ok=bool(S < 2), drag=drag_max(g, con, dbar, sched=sched),
                Vbar_inf=tau2 / (4 * kappa * omega) if kappa > 0 else math.inf)
