"""A continuous-time simulation of the ``didi`` loop, independent of the testbed, for the theory
tests: constant mass matrices (C = 0, a robot with P.1-P.3 for any c >= 0), RK4 at a fine step,
each proxy's received position read from the other's history at t - d(t) (the delays as buffers,
linearly interpolated; a constant history before t = 0, the pre-filled buffers).

The robot law is eq. 32/34 with K(q') = K0 + sigma c ||q'||^2 (``c = 0``: the frozen linear
loop), the proxy eq. 28 with the received position in the bracket. V = V1 + V2 of eq. 35, V2 by
the trapezoid rule on the stored proxy velocities.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from teleop.theory.gains import Gains

Arr = npt.NDArray[np.float64]
Fn = Callable[[float], Arr]
Delay = Callable[[float], float]


@dataclass
class Run:
    t: Arr  # (N,)
    q: dict[str, Arr]  # (N, n) per site
    qd: dict[str, Arr]
    qh: dict[str, Arr]
    qhd: dict[str, Arr]

    @property
    def e(self) -> Arr:
        return self.q["master"] - self.q["slave"]


def simulate(g: Gains, M: dict[str, Arr], *, q0: dict[str, Arr], T: float, h: float,
             tau_h: Fn, tau_e: Fn, d_m: Delay, d_s: Delay, c: float = 0.0) -> Run:
    """``d_m(t)``: age of the master proxy's position the slave's proxy uses; ``d_s(t)`` the
    other way. A delay is 0 or at least h/2 (an RK4 midpoint must lie in the stored history).

    The state is [q_m, q_s, qd_m, qd_s, qh_m, qh_s, qhd_m, qhd_s]; its derivative is
    A x + B_r r + B_t tau (+ the sigma c ||q'||^2 part of K), r the two received positions.
    """
    n = g.n
    N = int(round(T / h)) + 1
    t = np.arange(N) * h
    sites = ("master", "slave")
    blk = {name: i for i, name in enumerate(("q", "qd", "qh", "qhd"))}

    def sl(name: str, i: int) -> slice:
        b = (2 * blk[name] + i) * n
        return slice(b, b + n)

    A = np.zeros((8 * n, 8 * n))
    Br = np.zeros((8 * n, 2 * n))  # inputs: the position received by the master, the slave
    Bt = np.zeros((8 * n, 2 * n))  # tau_h, tau_e
    Kc = {}  # sigma c ||q'||^2 enters the acceleration as -Minv (qd + sigma e) times it
    for i, s in enumerate(sites):
        sg = g.site(s)
        Mi = np.linalg.inv(M[s])
        A[sl("q", i), sl("qd", i)] = np.eye(n)
        A[sl("qh", i), sl("qhd", i)] = np.eye(n)
        # robot: -(K0 + D) qd - (sigma K0 + P)(q - qh) (eq. 32, 34)
        stiff = np.diag(g.sigma * sg.K0 + sg.P)
        A[sl("qd", i), sl("qd", i)] = -Mi @ np.diag(sg.K0 + sg.D)
        A[sl("qd", i), sl("q", i)] = -Mi @ stiff
        A[sl("qd", i), sl("qh", i)] = Mi @ stiff
        Bt[sl("qd", i), i * n:(i + 1) * n] = Mi
        Kc[s] = Mi
        # proxy (eq. 28): -(Kh + Dh) qhd - a (P + Ph) qh + a P q + a Ph r
        a = g.sigma_hat * sg.K_hat + 1.0
        A[sl("qhd", i), sl("qhd", i)] = np.diag(-(sg.K_hat + g.D_hat) / sg.M_hat)
        A[sl("qhd", i), sl("qh", i)] = np.diag(-a * (sg.P + g.P_hat) / sg.M_hat)
        A[sl("qhd", i), sl("q", i)] = np.diag(a * sg.P / sg.M_hat)
        Br[sl("qhd", i), i * n:(i + 1) * n] = np.diag(a * g.P_hat / sg.M_hat)
    hist = np.zeros((N, 2, n))  # qh_m, qh_s
    X = np.zeros((N, 8 * n))
    x = np.zeros(8 * n)
    for i, s in enumerate(sites):
        x[sl("q", i)] = q0[s]
        x[sl("qh", i)] = q0[s]
    delays = (d_s, d_m)  # the master's proxy receives the slave's, delayed by d_s
    qh_sl = (sl("qh", 0), sl("qh", 1))

    def received(tt: float, k: int, st: Arr) -> Arr:
        r = np.empty(2 * n)
        for i in range(2):
            j = 1 - i
            d = delays[i](tt)
            if d == 0.0:
                v = st[qh_sl[j]]
            else:
                xa = (tt - d) / h
                if xa <= 0:
                    v = hist[0, j]
                else:
                    i0 = min(int(xa), k)
                    f = xa - i0
                    v = hist[k, j] if i0 >= k else (1 - f) * hist[i0, j] + f * hist[i0 + 1, j]
            r[i * n:(i + 1) * n] = v
        return r

    def deriv(tt: float, k: int, st: Arr) -> Arr:
        u = np.concatenate([tau_h(tt), tau_e(tt)])
        dx = A @ st + Br @ received(tt, k, st) + Bt @ u
        if c:
            for i, s in enumerate(sites):
                qd = st[sl("qd", i)]
                e = st[sl("q", i)] - st[sl("qh", i)]
                dx[sl("qd", i)] -= Kc[s] @ (g.sigma * c * float(qd @ qd) * (qd + g.sigma * e))
        return dx

    for k in range(N):
        X[k] = x
        hist[k, 0], hist[k, 1] = x[qh_sl[0]], x[qh_sl[1]]
        if k == N - 1:
            break
        tk = t[k]
        k1 = deriv(tk, k, x)
        k2 = deriv(tk + h / 2, k, x + h / 2 * k1)
        k3 = deriv(tk + h / 2, k, x + h / 2 * k2)
        k4 = deriv(tk + h, k, x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out = {name: {s: X[:, sl(name, i)] for i, s in enumerate(sites)}
           for name in ("q", "qd", "qh", "qhd")}
    return Run(t, out["q"], out["qd"], out["qh"], out["qhd"])


def V_exact(g: Gains, M: dict[str, Arr], run: Run, dbar: dict[str, float]) -> Arr:
    """V = V1 + V2 (eq. 35) at every sample; V2 by the trapezoid rule over [t - dbar_i, t]."""
    h = float(run.t[1] - run.t[0])
    V = np.zeros(len(run.t))
    dh = run.qh["master"] - run.qh["slave"]
    for s, sign in (("master", 1.0), ("slave", -1.0)):
        sg = g.site(s)
        e = run.q[s] - run.qh[s]
        srob = run.qd[s] + g.sigma * e
        V += 0.5 * np.einsum("ki,ij,kj->k", srob, M[s], srob) + 0.5 * np.sum(sg.P * e * e, 1)
        eh = sg.P * (run.qh[s] - run.q[s]) + sign * g.P_hat * dh
        sh = run.qhd[s] + g.sigma_hat * eh
        V += 0.5 * np.sum(sg.M_hat * sh * sh, 1)
        # V2_i: weights (dbar - age) e^{-gamma age} on the last dbar/h samples, trapezoid
        L = int(np.floor(dbar[s] / h + 1e-9))
        age = np.arange(L + 1) * h
        w = (dbar[s] - age) * np.exp(-g.gamma * age) * h
        w[0] *= 0.5
        w[-1] *= 0.5
        x = np.sum(sg.Q * run.qhd[s] ** 2, 1)
        V += np.convolve(x, w)[:len(x)]
    V += 0.5 * np.sum(g.P_hat * dh * dh, 1)
    return V
