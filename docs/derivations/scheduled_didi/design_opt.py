"""A simple design (max p' kappa omega, i.e. min r_A) for scalar and scheduled gains under the SAME
constraints: Theorem 2 (corrected; scheduled version of derivation.md), sampled loop S(vbar) <=
2(1 - 1e-3), drag <= drag_max.  Not the repo's `teleop design`: a global search (differential
evolution on log variables, penalty) + SLSQP polish; the result is re-checked by sched.certify.

Reductions (each keeps feasibility and cannot lower the objective, as in design.py's steps 2-5):
psi = gamma = kappa; D (and D_M) at their Dbar minimum (with margin); Q at its Dtil maximum;
omega the largest the sampled budget and the drag limit leave (both linear in omega).
Usage: python3 design_opt.py [robot=iiwa|planar2] [vbar] [drag_max] [dbar] [seed]
"""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
from scipy.optimize import differential_evolution, minimize

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import sched  # noqa: E402

MRG = 1e-3
LIMIT = 2 * (1 - 1e-3)


def build(x, con, dbar, h, vbar, drag_cap, schedm):
    """x (log10 variables) -> gains dict (or None)."""
    if schedm:
        (lsig, lsh, lP, lPh, lKh, lMh, lk, la, lb, lz, lW, laM, leta) = x
    else:
        (lsig, lsh, lP, lPh, lKh, lMh, lk, la, lb, lz, lW) = x
    sig, sh, P, Ph, Kh, Mh, k = (10 ** v for v in (lsig, lsh, lP, lPh, lKh, lMh, lk))
    mu = sig * (1 + 10 ** la)
    nu = sh * (1 + 10 ** lb)
    zeta = 10 ** lz
    W = 1 / (1 + 10 ** (-lW))  # in (0, 1)
    Dh = 4 * (1 - W) / nu
    g = dict(sigma=sig, sigmah=sh, P=P, Ph=Ph, Kh=Kh, Mh=Mh, Q=1.0, gamma=k, mu=mu, nu=nu,
             zeta=zeta, omega=0.0, psi=k, Dh=Dh)
    lam2 = con["lam2"]
    if schedm:
        muM = sig * (1 + 10 ** laM)
        g.update(muM=muM, eta=10 ** leta)
        g["D"] = sh / (2 * zeta) * (1 + MRG) / (1 - sig / mu)
        g["DM"] = sig / 2 * (1 + MRG) / (1 - sig / muM)
    else:
        g["D"] = 0.5 * (sig * lam2 + sh / zeta) * (1 + MRG) / (1 - sig / mu)
    Q = ((1 - MRG) * (1 - sh / nu) * Dh - sig * lam2 / 2 - 1.5 * sh / zeta) / dbar
    if Q <= 0:
        return None, -Q
    g["Q"] = Q
    # omega: sampled value and drag are affine in omega
    S0 = sched.sampled_value(g, con, h, vbar, sched=schedm)
    g1 = dict(g, omega=1.0)
    dS = sched.sampled_value(g1, con, h, vbar, sched=schedm) - S0
    om = (LIMIT - S0) / dS
    if drag_cap is not None:
        d0 = sched.drag_max(g, con, dbar, sched=schedm)
        dd = sched.drag_max(g1, con, dbar, sched=schedm) - d0
        om = min(om, (drag_cap - d0) / dd)
    g["omega"] = om
    if om <= 0:
        return None, -om
    return g, 0.0


def score(x, con, dbar, h, vbar, drag_cap, schedm, tau2):
    g, viol = build(x, con, dbar, h, vbar, drag_cap, schedm)
    if g is None:
        return 1e3 + 10 * min(viol, 1e3)
    conds, Pbar, delta = sched.conditions(g, con, dbar, sched=schedm)
    pen = 0.0
    for name, (v, sc) in conds.items():
        if name == "Kbar":
            continue
        pen += max(0.0, MRG - v / max(sc, 1e-300))
    pen += max(0.0, (g["psi"] - delta) / g["psi"]) if math.isfinite(delta) else 10.0
    J = math.log(min(g["P"], g["Ph"]) * g["psi"] * g["omega"])
    return -J + 1e3 * pen


def bounds(schedm):
    b = [(-5, 3), (-8, 2), (-3, 6), (-3, 8), (-4, 9), (-5, 1), (-5, 3), (-3, 3), (-3, 3),
         (-6, 4), (-4, 4)]
    if schedm:
        b += [(-3, 3), (-7, 2)]
    return b


def design(con, dbar, tau2, h, vbar, drag_cap, schedm, seed=0, maxiter=250):
    args = (con, dbar, h, vbar, drag_cap, schedm, tau2)
    best = None
    for s in range(int(os.environ.get("RESTARTS", "1"))):
        r = differential_evolution(score, bounds(schedm), args=args, seed=seed + s, maxiter=maxiter,
                                   popsize=15, tol=1e-10, polish=False, init="sobol")
        r2 = minimize(score, r.x, args=args, method="Nelder-Mead",
                      options={"maxiter": 20000, "xatol": 1e-10, "fatol": 1e-12})
        x = r2.x if r2.fun < r.fun else r.x
        f = min(r.fun, r2.fun)
        if best is None or f < best[0]:
            best = (f, x)
    g, _ = build(best[1], con, dbar, h, vbar, drag_cap, schedm)
    cert = sched.certify(g, con, dbar, tau2, h, vbar, sched=schedm)
    return g, cert


def constants(robot):
    cm = json.load(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "out", "cM.json")))
    r = cm[robot]
    if os.environ.get("CVARIANT", "A") == "M":
        return dict(lam1=r["lam1"], lam2=r["lam2"], c=r["c"], cK=r["c_M"], cP=r["c_M"] * r["lam2"])
    return dict(lam1=r["lam1"], lam2=r["lam2"], c=r["c"], cK=r["c_A"], cP=r["c_A"])


if __name__ == "__main__":
    robot = sys.argv[1] if len(sys.argv) > 1 else "iiwa"
    vbar = float(sys.argv[2]) if len(sys.argv) > 2 else 26.457513110645905
    drag_cap = None if len(sys.argv) <= 3 or sys.argv[3] == "none" else float(sys.argv[3])
    dbar = float(sys.argv[4]) if len(sys.argv) > 4 else 0.05
    seed = int(sys.argv[5]) if len(sys.argv) > 5 else 0
    con = constants(robot)
    if robot == "iiwa" and os.environ.get("USE_TELEOP_CONSTANTS", "1") == "1":
        # lambda1, lambda2, c exactly as the repo's cached constants (2000 samples, margin 0.1)
        lam2_old = con["lam2"]
        con.update(lam1=0.0008106293027340995, lam2=4.258527889175784, c=2.477815030541833)
        if os.environ.get("CVARIANT", "A") == "M":
            con["cP"] = con["cK"] * con["lam2"]
    tau2, h = 2.0, 1e-3
    res = {"robot": robot, "vbar": vbar, "drag_cap": drag_cap, "dbar": dbar, "constants": con}
    for schedm in (False, True):
        g, cert = design(con, dbar, tau2, h, vbar, drag_cap, schedm, seed=seed)
        res["scheduled" if schedm else "scalar"] = {"gains": g, "cert": cert}
        print(("scheduled" if schedm else "scalar   "),
              "kappa %.4g omega %.4g p' %.4g r_A %.4g rad  S %.4f drag %.4g feasible %s"
              % (cert["kappa"], cert["omega"], cert["p_prime"], cert["r_A"], cert["sampled"],
                 cert["drag"], cert["feasible"]), flush=True)
    tag = f"{robot}_v{vbar:g}_drag{drag_cap}_d{dbar:g}_c{os.environ.get('CVARIANT', 'A')}"
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "out", f"design_{tag}.json"),
              "w") as f:
        json.dump(res, f, indent=1, default=float)
