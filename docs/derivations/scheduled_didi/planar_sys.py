"""Two 2-link planar arms (analytic M, heavy proximal / light distal link) under the
inertia-scheduled DIDI controller with proxies (derivation.md Sec. 0), the exact V = V1 + V2 and its
exact time derivative.  Shared by sim_check.py and dissipation_check.py.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

import sched

HERE = os.path.dirname(os.path.abspath(__file__))
PAR = dict(m1=5.0, l1=0.8, lc1=0.4, I1=0.5, m2=0.5, lc2=0.4, I2=0.005)
_a = PAR["I1"] + PAR["I2"] + PAR["m1"] * PAR["lc1"] ** 2 + PAR["m2"] * (PAR["l1"] ** 2 + PAR["lc2"] ** 2)
_b = PAR["m2"] * PAR["l1"] * PAR["lc2"]
_d = PAR["I2"] + PAR["m2"] * PAR["lc2"] ** 2


def M(q):
    c2 = math.cos(q[1])
    return np.array([[_a + 2 * _b * c2, _d + _b * c2], [_d + _b * c2, _d]])


def dM(q):
    """dM/dq_l as array [l, :, :]."""
    s2 = math.sin(q[1])
    return np.array([np.zeros((2, 2)), [[-2 * _b * s2, -_b * s2], [-_b * s2, 0.0]]])


def Cmat(q, x):
    """Christoffel matrix C(q, x)_kj = sum_l Gamma_kjl x_l (exact)."""
    D = dM(q)  # D[l, k, j] = dM_kj/dq_l
    G = 0.5 * (np.einsum("lkj->kjl", D) + np.einsum("jkl->kjl", D) - np.einsum("kjl->kjl", D))
    return G @ x


def constants(variant="A"):
    r = json.load(open(os.path.join(HERE, "out", "cM.json")))["planar2"]
    con = dict(lam1=r["lam1"], lam2=r["lam2"], c=r["c"])
    if variant == "M":
        con.update(cK=r["c_M"], cP=r["c_M"] * r["lam2"])
    else:
        con.update(cK=r["c_A"], cP=r["c_A"])
    return con


def default_gains(con, drop=None):
    """Hand-picked scheduled gains that satisfy every condition (checked by sched.certify)."""
    sig, psi, gam = 2.0, 2.0, 1.0
    mu = muM = 2 * sig
    sh, zeta = 0.1, 1.0
    g = dict(sigma=sig, sigmah=sh, P=30.0, Ph=20.0, Kh=10.0, Mh=0.05, Q=25.0, gamma=gam, mu=mu,
             nu=2 * sh, zeta=zeta, omega=1.0, psi=psi, Dh=10.0, muM=muM, eta=1.0)
    g["D"] = sh / (2 * zeta) / (1 - sig / mu) * 1.01
    g["DM"] = sig / 2 / (1 - sig / muM) * 1.01
    return g


class System:
    """State x = [q_m, v_m, q_s, v_s, qh_m, vh_m, qh_s, vh_s] (2 each).

    flags (for the teeth tests): speed_term (sigma eta cK ||q'||^2 M in K), sigM (sigma M in K),
    psiM (psi/2 M in K)."""

    def __init__(self, g, con, dbar, *, speed_term=True, sigM=True, psiM=True):
        self.g, self.con, self.dbar = g, con, dbar
        self.speed_term, self.sigM, self.psiM = speed_term, sigM, psiM

    # ---- gains
    def K(self, q, v):
        g = self.g
        k = (g["sigma"] if self.sigM else 0.0) + (g["psi"] / 2 if self.psiM else 0.0)
        if self.speed_term:
            k += g["sigma"] * g["eta"] * self.con["cK"] * float(v @ v)
        return g["omega"] * np.eye(2) + k * M(q)

    def Dm(self, q):
        return self.g["D"] * np.eye(2) + self.g["DM"] * M(q)

    # ---- dynamics; qhd = (qh_sd seen by master, qh_md seen by slave)
    def accel(self, x, qhd, tau_h, tau_e):
        g = self.g
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        out = []
        for q, v, h, tk in ((qm, vm, hm, tau_h), (qs, vs, hs, tau_e)):
            eps = q - h
            s = v + g["sigma"] * eps
            tau = -self.K(q, v) @ s - g["P"] * eps - self.Dm(q) @ v
            out.append(np.linalg.solve(M(q), tau + tk - Cmat(q, v) @ v))
        ph = []
        for h, uh, q, hjd in ((hm, uhm, qm, qhd[0]), (hs, uhs, qs, qhd[1])):
            e_d = g["P"] * (h - q) + g["Ph"] * (h - hjd)
            ph.append((-g["Kh"] * (uh + g["sigmah"] * e_d) - g["Dh"] * uh - e_d) / g["Mh"])
        return out[0], out[1], ph[0], ph[1]

    def f(self, x, qhd, tau_h, tau_e):
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        am, as_, ahm, ahs = self.accel(x, qhd, tau_h, tau_e)
        return np.concatenate([vm, am, vs, as_, uhm, ahm, uhs, ahs])

    # ---- V1 and its exact derivative
    def V1(self, x):
        g = self.g
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        V = 0.0
        for q, v, h, uh, hj in ((qm, vm, hm, uhm, hs), (qs, vs, hs, uhs, hm)):
            eps = q - h
            s = v + g["sigma"] * eps
            e = g["P"] * (h - q) + g["Ph"] * (h - hj)
            sh = uh + g["sigmah"] * e
            V += 0.5 * s @ M(q) @ s + 0.5 * g["P"] * eps @ eps + 0.5 * g["Mh"] * sh @ sh
        return V + 0.5 * g["Ph"] * (hm - hs) @ (hm - hs)

    def V1dot(self, x, qhd, tau_h, tau_e):
        g = self.g
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        am, as_, ahm, ahs = self.accel(x, qhd, tau_h, tau_e)
        Vd = 0.0
        for q, v, a, h, uh, ah, hj, uhj in ((qm, vm, am, hm, uhm, ahm, hs, uhs),
                                           (qs, vs, as_, hs, uhs, ahs, hm, uhm)):
            eps = q - h
            s = v + g["sigma"] * eps
            sd = a + g["sigma"] * (v - uh)
            Md = np.einsum("lkj,l->kj", dM(q), v)
            e = g["P"] * (h - q) + g["Ph"] * (h - hj)
            ed = g["P"] * (uh - v) + g["Ph"] * (uh - uhj)
            sh = uh + g["sigmah"] * e
            shd = ah + g["sigmah"] * ed
            Vd += s @ M(q) @ sd + 0.5 * s @ Md @ s + g["P"] * eps @ (v - uh) + g["Mh"] * sh @ shd
        return Vd + g["Ph"] * (uhm - uhs) @ (hm - hs)


def V0_rest(g, d):
    """THEORY.md default start: proxies on robots, rest, buffers pre-filled: V0."""
    return (g["sigmah"] ** 2 * g["Mh"] * g["Ph"] ** 2 + g["Ph"] / 2) * float(d @ d)
