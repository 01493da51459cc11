"""Sampled-loop check (derivation.md Sec. 3, 5e): spectral radius of the exact 2n x 2n
semi-implicit Euler step matrix of the linearized, M-frozen robot loop with scheduled gains, iiwa M.

 (1) v = 0: the per-mode prediction is exact: rho < 1 iff S_q < 2, with S_q the per-mode value at
     m = lambda_min(M(q)).  Tested by scaling the constant parts (omega + D, P) so that S_q crosses 2.
 (2) v != 0: rho vs S(||v||) (all modes given the largest speed term), random q, v.
Usage: python3 sampled_check.py [design json] (default: a hand-made design)
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cM_estimate import iiwa_M_fn  # noqa: E402


def step_matrix(M, g, cK, v, h):
    n = M.shape[0]
    I = np.eye(n)
    k = g["sigma"] + g["psi"] / 2 + g["sigma"] * g["eta"] * cK * float(v @ v)
    K = g["omega"] * I + k * M
    Ks = g["P"] * I + g["sigma"] * K
    B = (g["omega"] + g["D"]) * I + (k + g["DM"]) * M + 2 * g["sigma"] * g["eta"] * cK * M @ np.outer(v, v)
    Ak = np.linalg.solve(M, Ks)
    Ab = np.linalg.solve(M, B)
    return np.block([[I - h * h * Ak, h * (I - h * Ab)], [-h * Ak, I - h * Ab]])


def S_mode(g, cK, m, vn, h, speed_factor=3.0):
    return ((g["omega"] + g["D"]) * h / m + (g["P"] + g["sigma"] * g["omega"]) * h * h / (2 * m)
            + (g["sigma"] + g["psi"] / 2 + g["DM"] + speed_factor * g["sigma"] * g["eta"] * cK * vn ** 2) * h
            + g["sigma"] * (g["sigma"] + g["psi"] / 2 + g["sigma"] * g["eta"] * cK * vn ** 2) * h * h / 2)


if __name__ == "__main__":
    h = 1e-3
    if len(sys.argv) > 1:
        d = json.load(open(sys.argv[1]))
        g = d["scheduled"]["gains"]; cK = d["constants"]["cK"]; vbar = d["vbar"]
    else:
        g = dict(sigma=10.0, psi=20.0, eta=1e-3, omega=0.8, D=0.05, DM=10.1, P=600.0)
        cK, vbar = 2.027, 3.0
    Mf, lo, hi = iiwa_M_fn()
    rng = np.random.default_rng(0)
    res = {"gains": g, "cK": cK, "vbar": vbar, "v0": [], "v": []}
    # (1) v = 0, scale constant parts so S_q sweeps across 2
    worst_mismatch = 0
    for i in range(30):
        q = rng.uniform(lo, hi)
        M = Mf(q)
        m = np.linalg.eigvalsh(M)[0]
        for scale in np.geomspace(0.3, 6.0, 25):
            base = S_mode(g, cK, m, 0.0, h)
            # scale omega, D, P together
            gg = dict(g, omega=g["omega"] * scale, D=g["D"] * scale, P=g["P"] * scale)
            Sq = S_mode(gg, cK, m, 0.0, h)
            rho = max(abs(np.linalg.eigvals(step_matrix(M, gg, cK, np.zeros(7), h))))
            agree = (rho < 1 - 1e-9) == (Sq < 2 - 1e-9)
            if not agree and abs(Sq - 2) > 1e-6:
                worst_mismatch += 1
            res["v0"].append((float(Sq), float(rho)))
    res["v0_mismatches"] = worst_mismatch
    # (2) with speed: rho vs S(||v||) with speed factor 3 (check) and 1
    viol = 0; tot = 0; maxrho_when_ok = 0.0
    for i in range(400):
        q = rng.uniform(lo, hi)
        M = Mf(q)
        m = np.linalg.eigvalsh(M)[0]
        v = rng.standard_normal(7); v *= rng.uniform(0, vbar) / np.linalg.norm(v)
        # speed term made significant: 3 sigma eta cK vbar^2 h in [0, 1.5]; constant parts scaled
        gg = dict(g, eta=rng.uniform(0, 1.5) / (3 * g["sigma"] * cK * vbar ** 2 * h))
        sc = rng.uniform(0.2, 4.0)
        gg.update(omega=g["omega"] * sc, D=g["D"] * sc, P=g["P"] * sc)
        S3 = S_mode(gg, cK, m, np.linalg.norm(v), h, 3.0)
        S1 = S_mode(gg, cK, m, np.linalg.norm(v), h, 1.0)
        rho = max(abs(np.linalg.eigvals(step_matrix(M, gg, cK, v, h))))
        if S1 >= 2 and rho < 1:
            res.setdefault("stable_though_S1_ge_2", 0); res["stable_though_S1_ge_2"] += 1
        if S1 < 2 and rho >= 1:
            res.setdefault("unstable_though_S1_lt_2", 0); res["unstable_though_S1_lt_2"] += 1
        res["v"].append((float(S3), float(rho)))
        tot += 1
        if S3 < 2:
            maxrho_when_ok = max(maxrho_when_ok, rho)
            if rho >= 1:
                viol += 1
    res["v_checked"] = tot; res["v_rho_ge_1_while_S_lt_2"] = viol
    res["v_max_rho_while_S_lt_2"] = maxrho_when_ok
    print(json.dumps({k: v for k, v in res.items() if k not in ("v0", "v")}, indent=1))
    S0s = np.array(res["v0"])
    print("v=0: S range %.3f..%.3f, rho<1 count %d, S<2 count %d, mismatches %d"
          % (S0s[:, 0].min(), S0s[:, 0].max(), (S0s[:, 1] < 1).sum(), (S0s[:, 0] < 2).sum(), worst_mismatch))
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "out", "sampled_check.json" if len(sys.argv) < 2 else "sampled_check_design.json"), "w") as f:
        json.dump(res, f, indent=1, default=float)
