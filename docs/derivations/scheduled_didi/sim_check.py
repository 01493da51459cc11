"""Adversarial continuous-time simulation of the scheduled loop on two 2-link arms (derivation.md 5b).

RK4, step 2e-4 s; random bounded time-varying delays (buffers: the age of the sample in use,
including the hold over a step, never exceeds dbar); inputs tau_h, tau_e at their norm bounds
(adversarial s-aligned, random switching, mixed); V = V1 + V2 evaluated exactly along the run (V2 as
THEORY.md's windowed sum, trapezoid on the step grid); checks V(t) <= e^{-kappa t} V0 + tau2/(4 kappa omega).
Usage: python3 sim_check.py [n_runs] [T] [variant A|M] [teeth: none|nospeed|nosigM] [mode offset]
"""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import planar_sys as ps  # noqa: E402
import sched  # noqa: E402

H = 5e-4


def run(seed, T, g, con, dbar, taubar, *, flags, init, in_mode, d_mode, kappa, omega):
    rng = np.random.default_rng(seed)
    S = ps.System(g, con, dbar, **flags)
    nsteps = int(round(T / H))
    kmax = int(math.floor(dbar / H + 1e-9)) - 1  # age k*H + H <= dbar
    x = np.zeros(16)
    qm0 = rng.uniform(-math.pi, math.pi, 2)
    off = rng.standard_normal(2); off *= rng.uniform(0.0, 1.0) / np.linalg.norm(off)
    x[0:2], x[4:6] = qm0, qm0 - off
    x[8:10], x[12:14] = x[0:2], x[4:6]  # proxies on their robots
    if init == "moving":
        x[2:4] = rng.standard_normal(2) * 2.0
        x[6:8] = rng.standard_normal(2) * 2.0
        x[10:12] = rng.standard_normal(2) * 0.5
        x[14:16] = rng.standard_normal(2) * 0.5
    elif init == "fast":
        x[2:4] = rng.standard_normal(2) * 15.0
        x[6:8] = rng.standard_normal(2) * 15.0
    hist_h = np.zeros((nsteps + 1, 2, 2))  # qh_m, qh_s
    hist_u = np.zeros((nsteps + 1, 2, 2))  # qh_m', qh_s'
    hist_h[0] = [x[8:10], x[12:14]]
    hist_u[0] = [x[10:12], x[14:16]]
    Nw = int(round(dbar / H))
    a = np.arange(Nw + 1) * H
    wts = (dbar - a) * np.exp(-g["gamma"] * a) * H
    wts[0] *= 0.5; wts[-1] *= 0.5

    def V2(k):
        tot = 0.0
        for i in range(2):
            idx = k - np.arange(Nw + 1)
            u = np.where((idx >= 0)[:, None], hist_u[np.maximum(idx, 0), i], 0.0)
            # before t=0 the history is at rest (constant buffer)
            u[idx < 0] = 0.0
            tot += float(wts @ (g["Q"] * np.einsum("ij,ij->i", u, u)))
        return tot

    V0 = S.V1(x) + V2(0)
    tau2 = 2 * taubar ** 2
    Vinf = tau2 / (4 * kappa * omega)
    kd = [rng.integers(0, kmax + 1), rng.integers(0, kmax + 1)]
    next_switch = [0.0, 0.0]
    dirs = [rng.standard_normal(2), rng.standard_normal(2)]
    next_dir = 0.0
    worst = -np.inf; worst_t = 0.0; vmax = 0.0; worst_late = -np.inf
    for k in range(nsteps):
        t = k * H
        for i in range(2):  # delay processes
            if d_mode == "random" and t >= next_switch[i]:
                kd[i] = int(rng.integers(0, kmax + 1)); next_switch[i] = t + rng.exponential(0.02)
            elif d_mode == "bang" and t >= next_switch[i]:
                kd[i] = kmax if kd[i] == 0 else 0; next_switch[i] = t + rng.exponential(0.05)
            elif d_mode == "saw":
                kd[i] = kd[i] + 1 if kd[i] < kmax else int(rng.integers(0, 3))
        # delayed proxy positions: master sees qh_s(t - age), slave sees qh_m(t - age)
        qsd = hist_h[max(k - kd[1], 0), 1]
        qmd = hist_h[max(k - kd[0], 0), 0]
        qhd = (qsd, qmd)
        if in_mode == "random" and t >= next_dir:
            dirs = [rng.standard_normal(2), rng.standard_normal(2)]; next_dir = t + rng.exponential(0.1)
        sm = x[2:4] + g["sigma"] * (x[0:2] - x[8:10])
        ss = x[6:8] + g["sigma"] * (x[4:6] - x[12:14])
        if in_mode == "adv":
            dh, de = sm, ss
        elif in_mode == "random":
            dh, de = dirs
        else:  # mixed: operator adversarial, environment random
            dh, de = sm, dirs[1]
            if t >= next_dir:
                dirs = [rng.standard_normal(2), rng.standard_normal(2)]; next_dir = t + rng.exponential(0.1)
        th = taubar * dh / max(np.linalg.norm(dh), 1e-12)
        te = taubar * de / max(np.linalg.norm(de), 1e-12)
        k1 = S.f(x, qhd, th, te)
        k2 = S.f(x + H / 2 * k1, qhd, th, te)
        k3 = S.f(x + H / 2 * k2, qhd, th, te)
        k4 = S.f(x + H * k3, qhd, th, te)
        x = x + H / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        hist_h[k + 1] = [x[8:10], x[12:14]]
        hist_u[k + 1] = [x[10:12], x[14:16]]
        if (k + 1) % 10 == 0:
            tt = (k + 1) * H
            V = S.V1(x) + V2(k + 1)
            bound = math.exp(-kappa * tt) * V0 + Vinf
            r = V / bound
            vmax = max(vmax, float(np.linalg.norm(x[2:4])), float(np.linalg.norm(x[6:8])))
            if r > worst:
                worst, worst_t = r, tt
            if tt >= 1.0:
                worst_late = max(worst_late, r)
            if not np.isfinite(V):
                break
    return dict(seed=seed, init=init, inputs=in_mode, delays=d_mode, V0=V0, Vinf=Vinf,
                worst_ratio=worst, worst_t=worst_t, worst_ratio_t_ge_1s=worst_late, max_speed=vmax)


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    T = float(sys.argv[2]) if len(sys.argv) > 2 else 5.0
    variant = sys.argv[3] if len(sys.argv) > 3 else "A"
    teeth = sys.argv[4] if len(sys.argv) > 4 else "none"
    off = int(sys.argv[5]) if len(sys.argv) > 5 else 0
    con = ps.constants(variant)
    g = ps.default_gains(con)
    dbar, taubar = 0.1, 1.0
    cert = sched.certify(g, con, dbar, 2 * taubar ** 2, 1e-3, 2.0, sched=True)
    assert cert["feasible"], cert
    flags = dict(speed_term=teeth != "nospeed", sigM=teeth != "nosigM")
    kappa, omega = cert["kappa"], cert["omega"]
    modes = [(i, d, m) for i in ("rest", "moving") for d in ("random", "bang", "saw")
             for m in ("adv", "random", "mixed")]
    if teeth != "none":
        modes = [("fast", d, m) for d in ("random", "bang") for m in ("adv", "mixed")]
    res = []
    for r in range(n):
        init, d_mode, in_mode = modes[(r + off) % len(modes)]
        o = run(1000 + r + off, T, g, con, dbar, taubar, flags=flags, init=init, in_mode=in_mode,
                d_mode=d_mode, kappa=kappa, omega=omega)
        print(json.dumps(o), flush=True)
        res.append(o)
    summary = dict(variant=variant, teeth=teeth, gains=g, cert=cert, dbar=dbar, taubar=taubar,
                   runs=res, worst_ratio=max(o["worst_ratio"] for o in res))
    print("WORST V/bound:", summary["worst_ratio"])
    with open(os.path.join(ps.HERE, "out", f"sim_{variant}_{teeth}_{off}.json"), "w") as f:
        json.dump(summary, f, indent=1, default=float)
