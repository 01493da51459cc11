"""A continuous-time model of the inertia-scheduled ``didi`` loop on two 2-link planar arms, for
the theory tests (issue 12; adapted from docs/derivations/scheduled_didi/planar_sys.py and
sim_check.py): analytic M(q) and C(q, q') (heavy proximal, light distal link, lambda_2/lambda_1
~ 40), the scheduled law exactly in continuous time, the proxies of eq. 28, V = V1 + V2 of
eq. 35 and the exact V1'. Symmetric scalar gains (one value per gain, both sites equal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from teleop.theory.constants import RobotConstants, estimate_constants
from teleop.theory.gains import Gains, SiteGains

Arr = npt.NDArray[np.float64]
PAR = dict(m1=5.0, l1=0.8, lc1=0.4, I1=0.5, m2=0.5, lc2=0.4, I2=0.005)
_A = PAR["I1"] + PAR["I2"] + PAR["m1"] * PAR["lc1"] ** 2 + PAR["m2"] * (PAR["l1"] ** 2
                                                                         + PAR["lc2"] ** 2)
_B = PAR["m2"] * PAR["l1"] * PAR["lc2"]
_D = PAR["I2"] + PAR["m2"] * PAR["lc2"] ** 2
LOWER, UPPER = np.array([-math.pi, -math.pi]), np.array([math.pi, math.pi])


def M(q: Arr) -> Arr:
    c2 = math.cos(float(q[1]))
    return np.array([[_A + 2 * _B * c2, _D + _B * c2], [_D + _B * c2, _D]])


def dM(q: Arr) -> Arr:
    """dM/dq_l as [l, :, :]."""
    s2 = math.sin(float(q[1]))
    return np.array([np.zeros((2, 2)), [[-2 * _B * s2, -_B * s2], [-_B * s2, 0.0]]])


def C(q: Arr, x: Arr) -> Arr:
    """C(q, x)_kj = sum_l Gamma_kjl x_l (exact)."""
    D = dM(q)  # D[l, k, j] = dM_kj/dq_l
    G = 0.5 * (np.einsum("lkj->kjl", D) + np.einsum("jkl->kjl", D) - np.einsum("kjl->kjl", D))
    return np.asarray(G @ x, float)


def constants(n_samples: int = 300) -> RobotConstants:
    return estimate_constants(M, LOWER, UPPER, n_samples=n_samples)


def gains(**over: float) -> Gains:
    """Scheduled gains that Theorem 2 (docs/theory.md 8) certifies at dbar = 0.1 s on this arm
    (derivation.md 5b), with any of them replaced."""
    sig, sh, zeta = 2.0, 0.1, 1.0
    p = dict(sigma=sig, sigma_hat=sh, P=30.0, P_hat=20.0, K_hat=10.0, M_hat=0.05, Q=25.0,
             gamma=1.0, mu=2 * sig, nu=2 * sh, zeta=zeta, omega=1.0, psi=2.0, D_hat=10.0,
             mu_M=2 * sig, eta=1.0, D=sh / (2 * zeta) / 0.5 * 1.01, D_M=sig / 2 / 0.5 * 1.01)
    p.update(over)
    v = lambda k: np.full(2, float(p[k]))  # noqa: E731
    sg = SiteGains(P=v("P"), D=v("D"), K0=np.zeros(2), K_hat=v("K_hat"), M_hat=v("M_hat"),
                   Q=v("Q"), mu=p["mu"], zeta=p["zeta"], omega=p["omega"], D_M=p["D_M"],
                   mu_M=p["mu_M"], eta=p["eta"])
    return Gains(type="didi", n=2, sigma=p["sigma"], sigma_hat=p["sigma_hat"], P_hat=v("P_hat"),
                 D_hat=v("D_hat"), gamma=p["gamma"], nu=p["nu"], psi=p["psi"], kappa=p["psi"],
                 master=sg, slave=sg, schedule="inertia")


@dataclass
class System:
    """State x = [q_m, v_m, q_s, v_s, qh_m, vh_m, qh_s, vh_s] (2 each). ``speed_term=False``
    drops sigma eta c_A ||q'||^2 M from K (a controller the certificate does not cover)."""

    g: Gains
    c_A: float
    speed_term: bool = True

    def _s(self, name: str) -> float:
        return float(np.asarray(getattr(self.g.master, name)).flat[0])

    def K(self, q: Arr, v: Arr) -> Arr:
        g = self.g
        k = g.sigma + g.psi / 2
        if self.speed_term:
            k += g.sigma * self.g.master.eta * self.c_A * float(v @ v)
        return np.asarray(self._s("omega") * np.eye(2) + k * M(q), float)

    def Dq(self, q: Arr) -> Arr:
        return np.asarray(self._s("D") * np.eye(2) + self._s("D_M") * M(q), float)

    def accel(self, x: Arr, rq: tuple[Arr, Arr], tau_h: Arr,
              tau_e: Arr) -> tuple[Arr, Arr, Arr, Arr]:
        """rq: (the slave proxy's position the master's proxy uses, the master's the slave's)."""
        g = self.g
        P, Ph, Kh, Mh = self._s("P"), float(g.P_hat[0]), self._s("K_hat"), self._s("M_hat")
        Dh = float(g.D_hat[0])
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        out = []
        for q, v, h, tk in ((qm, vm, hm, tau_h), (qs, vs, hs, tau_e)):
            eps = q - h
            s = v + g.sigma * eps
            tau = -self.K(q, v) @ s - P * eps - self.Dq(q) @ v
            out.append(np.linalg.solve(M(q), tau + tk - C(q, v) @ v))
        ph = []
        for h, uh, q, hjd in ((hm, uhm, qm, rq[0]), (hs, uhs, qs, rq[1])):
            e_d = P * (h - q) + Ph * (h - hjd)
            ph.append((-Kh * (uh + g.sigma_hat * e_d) - Dh * uh - e_d) / Mh)
        return out[0], out[1], ph[0], ph[1]

    def f(self, x: Arr, rq: tuple[Arr, Arr], tau_h: Arr, tau_e: Arr) -> Arr:
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        am, as_, ahm, ahs = self.accel(x, rq, tau_h, tau_e)
        return np.concatenate([vm, am, vs, as_, uhm, ahm, uhs, ahs])

    def V1(self, x: Arr) -> float:
        g = self.g
        P, Ph, Mh = self._s("P"), float(g.P_hat[0]), self._s("M_hat")
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        V = 0.0
        for q, v, h, uh, hj in ((qm, vm, hm, uhm, hs), (qs, vs, hs, uhs, hm)):
            eps = q - h
            s = v + g.sigma * eps
            e = P * (h - q) + Ph * (h - hj)
            sh = uh + g.sigma_hat * e
            V += 0.5 * s @ M(q) @ s + 0.5 * P * eps @ eps + 0.5 * Mh * sh @ sh
        return float(V + 0.5 * Ph * (hm - hs) @ (hm - hs))

    def V1dot(self, x: Arr, rq: tuple[Arr, Arr], tau_h: Arr, tau_e: Arr) -> float:
        g = self.g
        P, Ph, Mh = self._s("P"), float(g.P_hat[0]), self._s("M_hat")
        qm, vm, qs, vs, hm, uhm, hs, uhs = x.reshape(8, 2)
        am, as_, ahm, ahs = self.accel(x, rq, tau_h, tau_e)
        Vd = 0.0
        for q, v, a, h, uh, ah, hj, uhj in ((qm, vm, am, hm, uhm, ahm, hs, uhs),
                                            (qs, vs, as_, hs, uhs, ahs, hm, uhm)):
            eps = q - h
            s = v + g.sigma * eps
            sd = a + g.sigma * (v - uh)
            Md = np.einsum("lkj,l->kj", dM(q), v)
            e = P * (h - q) + Ph * (h - hj)
            ed = P * (uh - v) + Ph * (uh - uhj)
            sh = uh + g.sigma_hat * e
            shd = ah + g.sigma_hat * ed
            Vd += s @ M(q) @ sd + 0.5 * s @ Md @ s + P * eps @ (v - uh) + Mh * sh @ shd
        return float(Vd + Ph * (uhm - uhs) @ (hm - hs))


def adversarial_run(sysm: System, *, seed: int, T: float, h: float, dbar: float, taubar: float,
                    kappa: float, omega: float, init: str, inputs: str, delays: str
                    ) -> dict[str, float]:
    """RK4 at step h; the received proxy positions read from the stored history with an age k h
    held over the step ((k + 1) h <= dbar); inputs at their norm bounds ("adv": along s_i, the
    direction that maximises s'tau; "random": random directions switching at Exp(0.1 s)
    times); V = V1 + V2 (V2 the windowed sum of eq. 35, trapezoid on the step grid) against
    e^{-kappa t} V0 + tau2/(4 kappa omega) every 10 steps. Returns the largest ratio."""
    g = sysm.g
    rng = np.random.default_rng(seed)
    n_steps = int(round(T / h))
    kmax = int(math.floor(dbar / h + 1e-9)) - 1
    x = np.zeros(16)
    qm0 = rng.uniform(-math.pi, math.pi, 2)
    off = rng.standard_normal(2)
    off *= rng.uniform(0.0, 1.0) / np.linalg.norm(off)
    x[0:2], x[4:6] = qm0, qm0 - off
    x[8:10], x[12:14] = x[0:2], x[4:6]  # proxies on their robots
    if init == "moving":
        x[2:4], x[6:8] = rng.standard_normal(2) * 2.0, rng.standard_normal(2) * 2.0
        x[10:12], x[14:16] = rng.standard_normal(2) * 0.5, rng.standard_normal(2) * 0.5
    hist_h = np.zeros((n_steps + 1, 2, 2))
    hist_u = np.zeros((n_steps + 1, 2, 2))
    hist_h[0] = [x[8:10], x[12:14]]
    hist_u[0] = [x[10:12], x[14:16]]
    Nw = int(round(dbar / h))
    a = np.arange(Nw + 1) * h
    w = (dbar - a) * np.exp(-g.gamma * a) * h
    w[0] *= 0.5
    w[-1] *= 0.5
    Q = float(g.master.Q[0])

    def V2(k: int) -> float:
        # before t = 0 the history is at rest (the positions are held: hist_h[0])
        idx = k - np.arange(Nw + 1)
        tot = 0.0
        for i in range(2):
            u = np.where((idx >= 0)[:, None], hist_u[np.maximum(idx, 0), i], 0.0)
            tot += float(w @ (Q * np.einsum("ij,ij->i", u, u)))
        return tot

    V0 = sysm.V1(x) + V2(0)
    Vinf = 2 * taubar ** 2 / (4 * kappa * omega)
    kd = [int(rng.integers(0, kmax + 1)), int(rng.integers(0, kmax + 1))]
    nxt = [0.0, 0.0]
    dirs = [rng.standard_normal(2), rng.standard_normal(2)]
    next_dir = 0.0
    worst, vmax = -math.inf, 0.0
    for k in range(n_steps):
        t = k * h
        for i in range(2):
            if delays == "random" and t >= nxt[i]:
                kd[i], nxt[i] = int(rng.integers(0, kmax + 1)), t + rng.exponential(0.02)
            elif delays == "bang" and t >= nxt[i]:
                kd[i], nxt[i] = (kmax if kd[i] == 0 else 0), t + rng.exponential(0.05)
            elif delays == "saw":
                kd[i] = kd[i] + 1 if kd[i] < kmax else int(rng.integers(0, 3))
        rq = (hist_h[max(k - kd[1], 0), 1], hist_h[max(k - kd[0], 0), 0])
        if t >= next_dir:
            dirs, next_dir = [rng.standard_normal(2), rng.standard_normal(2)], \
                t + rng.exponential(0.1)
        sm = x[2:4] + g.sigma * (x[0:2] - x[8:10])
        ss = x[6:8] + g.sigma * (x[4:6] - x[12:14])
        dh, de = (sm, ss) if inputs == "adv" else (dirs[0], dirs[1]) if inputs == "random" \
            else (sm, dirs[1])
        th = taubar * dh / max(float(np.linalg.norm(dh)), 1e-12)
        te = taubar * de / max(float(np.linalg.norm(de)), 1e-12)
        k1 = sysm.f(x, rq, th, te)
        k2 = sysm.f(x + h / 2 * k1, rq, th, te)
        k3 = sysm.f(x + h / 2 * k2, rq, th, te)
        k4 = sysm.f(x + h * k3, rq, th, te)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        hist_h[k + 1] = [x[8:10], x[12:14]]
        hist_u[k + 1] = [x[10:12], x[14:16]]
        if (k + 1) % 10 == 0:
            V = sysm.V1(x) + V2(k + 1)
            if not math.isfinite(V):
                return {"worst_ratio": math.inf, "V0": V0, "max_speed": math.inf}
            worst = max(worst, V / (math.exp(-kappa * (k + 1) * h) * V0 + Vinf))
            vmax = max(vmax, float(np.linalg.norm(x[2:4])), float(np.linalg.norm(x[6:8])))
    return {"worst_ratio": worst, "V0": V0, "max_speed": vmax}


def dissipation_at_rest_proxies(sysm: System, x: Arr, kappa: float, omega: float,
                                taubar: float) -> float:
    """F = V' + kappa V - (||tau_h||^2 + ||tau_e||^2)/(4 omega) at a state whose proxies are at
    rest with a history at rest (so V2 = V2' = 0 and the received positions are the current
    ones), the inputs at their bound along s_i (the worst direction for s'tau). The proof
    (docs/theory.md 8) gives F <= 0 at every state."""
    g = sysm.g
    sm = x[2:4] + g.sigma * (x[0:2] - x[8:10])
    ss = x[6:8] + g.sigma * (x[4:6] - x[12:14])
    th = taubar * sm / max(float(np.linalg.norm(sm)), 1e-300)
    te = taubar * ss / max(float(np.linalg.norm(ss)), 1e-300)
    rq = (x[12:14].copy(), x[8:10].copy())
    return sysm.V1dot(x, rq, th, te) + kappa * sysm.V1(x) - 2 * taubar ** 2 / (4 * omega)
