"""Pointwise check of the dissipation inequality the proof establishes (derivation.md Sec. 2, 5c):

    F = V' + kappa V - ||tau_h||^2/(4 omega_m) - ||tau_e||^2/(4 omega_s)  <= 0

for EVERY state, every proxy-velocity history on the windows, every delay in [0, dbar] and every
input (V' exact: the derivative of V1 along the exact dynamics plus V2' = -gamma V2 + dbar qh'Qqh'
- int e^{-gamma a} qh'Qqh').  History: piecewise constant qh_i' on K pieces of the window.
Maximises R = F / (V + ||tau||^2/(4 omega) ) over all of it (random starts + L-BFGS-B).
R > 0 is a counterexample.  Run with all conditions (expect max R <= 0) and with one condition
dropped (expect R > 0 found: the conditions have teeth).
Usage: python3 dissipation_check.py [n_starts] [variant A|M]
"""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import planar_sys as ps  # noqa: E402
import sched  # noqa: E402

KP = 2  # history pieces per window
DBAR = 0.1
TAUBAR = 1.0


def gl_weights(gam, dbar, K):
    L = dbar / K
    x, w = np.polynomial.legendre.leggauss(20)
    I0, I1 = [], []
    for k in range(K):
        a = k * L + (x + 1) * L / 2
        ww = w * L / 2
        I0.append(float(ww @ np.exp(-gam * a)))
        I1.append(float(ww @ ((dbar - a) * np.exp(-gam * a))))
    return np.array(I0), np.array(I1)


def unpack(z, dbar):
    i = 0
    def take(n):
        nonlocal i
        v = z[i:i + n]; i += n; return v
    qm, qs, vm, vs, em, es, um, us = (take(2) for _ in range(8))
    wm = take(2 * KP).reshape(KP, 2); ws = take(2 * KP).reshape(KP, 2)
    dd = take(2); th = take(2); te = take(2)
    d = dbar / (1 + np.exp(-dd))  # in (0, dbar)

    def clip(t):
        n = np.linalg.norm(t)
        return t * (TAUBAR * math.tanh(n) / n) if n > 1e-12 else t * 0
    return qm, qs, vm, vs, em, es, um, us, wm, ws, d, clip(th), clip(te)


def F_ratio(z, S, kappa, omega, I0, I1, dbar):
    g = S.g
    qm, qs, vm, vs, em, es, um, us, wm, ws, d, th, te = unpack(z, dbar)
    hm, hs = qm - em, qs - es
    x = np.concatenate([qm, vm, qs, vs, hm, um, hs, us])
    L = dbar / KP
    def integ(w, dj):  # int_{t-dj}^t qh_j' = sum over pieces of overlap
        ov = np.clip(dj - np.arange(KP) * L, 0, L)
        return ov @ w
    qsd = hs - integ(ws, d[1])  # master receives the slave proxy, delay d_s
    qmd = hm - integ(wm, d[0])
    V1 = S.V1(x)
    V1d = S.V1dot(x, (qsd, qmd), th, te)
    V2 = 0.0; V2d = 0.0
    for u, w in ((um, wm), (us, ws)):
        n2 = g["Q"] * np.einsum("ij,ij->i", w, w)
        v2 = float(I1 @ n2)
        V2 += v2
        V2d += -g["gamma"] * v2 + dbar * g["Q"] * float(u @ u) - float(I0 @ n2)
    V = V1 + V2
    inp = (th @ th + te @ te) / (4 * omega)
    Fv = V1d + V2d + kappa * V - inp
    return Fv / (V + inp + 1e-12)


def search(S, kappa, omega, n_starts, seed, scale_speed=1.0):
    rng = np.random.default_rng(seed)
    I0, I1 = gl_weights(S.g["gamma"], DBAR, KP)
    nz = 16 + 4 * KP + 6
    best = -np.inf; bz = None
    f = lambda z: -F_ratio(z, S, kappa, omega, I0, I1, DBAR)
    for s in range(n_starts):
        z = rng.standard_normal(nz) * rng.choice([0.1, 1.0, 5.0])
        z[0:4] = rng.uniform(-math.pi, math.pi, 4)
        z[4:8] *= scale_speed * rng.choice([1.0, 10.0])
        r = minimize(f, z, method="L-BFGS-B", options={"maxiter": 80})
        v = -r.fun
        if v > best:
            best, bz = v, r.x
    return best, bz


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    variant = sys.argv[2] if len(sys.argv) > 2 else "A"
    con = ps.constants(variant)
    g0 = ps.default_gains(con)
    cert = sched.certify(g0, con, DBAR, 2.0, 1e-3, 2.0, sched=True)
    out = {"variant": variant, "cert": cert, "cases": {}}
    cases = {
        "all conditions": (g0, {}, cert["kappa"]),
        "Kbar: speed term dropped": (g0, dict(speed_term=False), cert["kappa"]),
        "Kbar: sigma M dropped": (g0, dict(sigM=False), cert["kappa"]),
        "Dbar: D = D_M = 0": (dict(g0, D=0.0, DM=0.0), {}, cert["kappa"]),
        "Dbar: D_M = 0 only": (dict(g0, DM=0.0), {}, cert["kappa"]),
        "delta >= kappa dropped (claim kappa = 3 delta)": (dict(g0, psi=3 * cert["delta"], gamma=3 * cert["delta"]), {}, 3 * cert["delta"]),
        "Pbar dropped (P = 1, claim old kappa)": (dict(g0, P=1.0), {}, cert["kappa"]),
    }
    for name, (g, flags, kappa) in cases.items():
        c = sched.certify(g, con, DBAR, 2.0, 1e-3, 2.0, sched=True)
        S = ps.System(g, con, DBAR, **flags)
        best, bz = search(S, kappa, g["omega"], n, 7)
        out["cases"][name] = dict(max_R=best, certificate_feasible=c["feasible"],
                                  failing=[k for k, v in c["margins"].items() if v < 0] + (
                                      ["speed term"] if flags.get("speed_term") is False else []) + (
                                      ["sigma M"] if flags.get("sigM") is False else []),
                                  kappa_claimed=kappa)
        print(f"{name:50s} max R = {best:+.4g}   cert feasible={c['feasible']}", flush=True)
    with open(os.path.join(ps.HERE, "out", f"dissipation_{variant}.json"), "w") as f:
        json.dump(out, f, indent=1, default=float)
