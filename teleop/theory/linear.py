"""The frozen linearized continuous-time loop of ``didi``: the drag and r_lin.

Frozen: both mass matrices at the start pose, at speed -> 0, so K_i(q') = K0_i and the Coriolis
term (quadratic in the speed) drops out; gravity is compensated exactly. Every gain is diagonal.
Per site i, with j the other one and d_j the delay of what j sends (eq. 28, 32, 34):

    robot i:  M_i q_i'' = -(K0_i + D_i) q_i' - (sigma K0_i + P_i)(q_i - qh_i) + tau_ext_i
    proxy i:  Mh_i qh_i'' = -(Kh_i + Dh) qh_i' - a_i (P_i + Ph) qh_i + a_i P_i q_i
                            + a_i Ph qh_j(t - d_j),      a_i = sigma_hat Kh_i + 1

(the robot's law -K s - P e - D q' with s = q' + sigma e and e = q - qh; the proxy's as in
``teleop.control.proxy``). docs/theory.md, sections 2 and 3, derives the drag from the ramp
solution of these equations and r_lin from their frequency response (a delay is e^{-s d} there,
exactly).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from teleop.net.roles import SITES, Site, other
from teleop.theory.gains import Gains

Arr = npt.NDArray[np.float64]
CArr = npt.NDArray[np.complex128]

#: delays per direction on a GRID x GRID grid of [0, dbar_m] x [0, dbar_s] (issue 11, item 3)
DELAY_GRID = 5
#: frequency points per decade of the first scan, before the refinement around the peaks
POINTS_PER_DECADE = 30
#: local maxima (over all delay pairs and modes) whose frequency is zoomed into
REFINE = 12
#: points of the fine grid between two neighbours of the first scan
ZOOM = 64


# --------------------------------------------------------------------------------------------
# Drag: operator torque over master speed in free motion (docs/theory.md, section 2)
# --------------------------------------------------------------------------------------------

def drag_per_joint(g: Gains, d_m: float, d_s: float) -> Arr:
    """tau_h / v per joint on the steady ramp of the free loop (slave free, tau_e = 0).

    ``d_m`` is the master-to-slave delay, ``d_s`` the slave-to-master one (only their sum
    enters). ``didi``: with A_i = (Kh_i + Dh)/(sigma_hat Kh_i + 1),

        (K_m + D_m) + (1 + sigma K_m/P_m) [A_m + A_s + Ph (d_m + d_s)
                                           + P_s (K_s + D_s)/(sigma K_s + P_s)];

    ``didi-direct`` (the robots coupled through the delayed remote position):

        (K_m + D_m) + (sigma K_m + P_m) [(d_m + d_s) + (K_s + D_s)/(sigma K_s + P_s)].
    """
    sig = g.sigma
    m, s = g.master, g.slave
    if g.schedule == "inertia":
        raise ValueError("the inertia schedule's drag needs lambda_2: drag_scheduled")
    slave_part = (s.K0 + s.D) / (sig * s.K0 + s.P)
    if g.type == "didi-direct":
        return np.asarray(m.K0 + m.D + (sig * m.K0 + m.P) * ((d_m + d_s) + slave_part), float)
    if g.type != "didi":
        raise ValueError(f"no drag formula for {g.type!r}")
    A = {site: (g.site(site).K_hat + g.D_hat) / (g.sigma_hat * g.site(site).K_hat + 1.0)
         for site in SITES}
    inner = A["master"] + A["slave"] + g.P_hat * (d_m + d_s) + s.P * slave_part
    return np.asarray(m.K0 + m.D + (1.0 + sig * m.K0 / m.P) * inner, float)


def drag_scheduled(g: Gains, lambda2: Mapping[Site, float], d_m: float, d_s: float) -> Arr:
    """``drag_per_joint`` for the inertia schedule (docs/theory.md, 8.6): the same ramp solution
    with K_i = omega_i I + (sigma + psi/2) M_i and D_i = D_i I + D_M_i M_i (speed -> 0), every
    term a polynomial in M_i and increasing in its eigenvalue, so the largest eigenvalue over
    the box is the formula with M_i at lambda_i2 (exact for gains that are multiples of I)."""
    sig = g.sigma
    kk = sig + g.psi / 2.0
    K = {site: g.site(site).omega + kk * lambda2[site] for site in SITES}
    D = {site: g.site(site).D + g.site(site).D_M * lambda2[site] for site in SITES}
    m, s = g.master, g.slave
    A = {site: (g.site(site).K_hat + g.D_hat) / (g.sigma_hat * g.site(site).K_hat + 1.0)
         for site in SITES}
    slave_part = (K["slave"] + D["slave"]) / (sig * K["slave"] + s.P)
    inner = A["master"] + A["slave"] + g.P_hat * (d_m + d_s) + s.P * slave_part
    return np.asarray(K["master"] + D["master"] + (1.0 + sig * K["master"] / m.P) * inner, float)


def drag_nms(g: Gains, dbar: Mapping[Site, float],
             lambda2: Mapping[Site, float] | None = None) -> float | None:
    """The drag the operator feels, both delays at their bounds, the largest over joints
    (N m s/rad; for the inertia schedule the largest over the box, which needs ``lambda2``).
    None for the baselines."""
    if g.type not in ("didi", "didi-direct"):
        return None
    if g.schedule == "inertia":
        if lambda2 is None:
            raise ValueError("the inertia schedule's drag needs lambda_2")
        return float(np.max(drag_scheduled(g, lambda2, dbar["master"], dbar["slave"])))
    return float(np.max(drag_per_joint(g, dbar["master"], dbar["slave"])))


def robot_gains(g: Gains, site: Site, M: Arr) -> tuple[Arr, Arr]:
    """(K + D, sigma K + P) of the frozen loop at M (n x n): diagonal for the paper's gains,
    K = omega I + (sigma + psi/2) M, D = D I + D_M M for the inertia schedule."""
    sg = g.site(site)
    Mi = np.asarray(M, float)
    if g.schedule == "inertia":
        K = sg.omega * np.eye(g.n) + (g.sigma + g.psi / 2.0) * Mi
        KD = K + np.diag(sg.D) + sg.D_M * Mi
        return KD, g.sigma * K + np.diag(sg.P)
    return np.diag(sg.K0 + sg.D), np.diag(g.sigma * sg.K0 + sg.P)


# --------------------------------------------------------------------------------------------
# Frequency response and r_lin (docs/theory.md, section 3)
# --------------------------------------------------------------------------------------------

def loop_matrix(g: Gains, M: Mapping[Site, Arr], s: CArr, d_m: float, d_s: float) -> CArr:
    """A(s) X = T for X = [Q_m, Q_s, Qh_m, Qh_s] and T = [T_m, T_s, 0, 0], shape (F, 4n, 4n).

    ``d_m`` delays what the master's proxy sends (seen by the slave's proxy), ``d_s`` what the
    slave's sends.
    """
    n = g.n
    F = len(s)
    A = np.zeros((F, 4 * n, 4 * n), complex)
    s2 = (s * s)[:, None, None]
    s1 = s[:, None]
    delay = {"master": d_m, "slave": d_s}
    for i, site in enumerate(SITES):
        sg = g.site(site)
        r, h = slice(i * n, (i + 1) * n), slice((2 + i) * n, (3 + i) * n)
        j = SITES.index(other(site))
        hj = slice((2 + j) * n, (3 + j) * n)
        Mi = np.asarray(M[site], float)
        if g.schedule == "inertia":
            KD, St = robot_gains(g, site, Mi)
            A[:, r, r] = s2 * Mi[None] + s[:, None, None] * KD[None] + St[None]
            A[:, r, h] = -St[None]
        else:
            stiff = g.sigma * sg.K0 + sg.P
            A[:, r, r] = s2 * Mi[None] + _diag(s1 * (sg.K0 + sg.D)[None] + stiff[None])
            A[:, r, h] = _diag(np.broadcast_to(-stiff, (F, n)))
        a = g.sigma_hat * sg.K_hat + 1.0
        A[:, h, h] = _diag(s1 * s1 * sg.M_hat[None] + s1 * (sg.K_hat + g.D_hat)[None]
                           + (a * (sg.P + g.P_hat))[None])
        A[:, h, r] = _diag(np.broadcast_to(-a * sg.P, (F, n)).astype(complex))
        A[:, h, hj] = _diag(-(a * g.P_hat)[None] * np.exp(-s1 * delay[other(site)]))
    return A


def _diag(v: npt.ArrayLike) -> CArr:
    """(F, n) -> (F, n, n) diagonal matrices."""
    x = np.asarray(v, complex)
    out = np.zeros((*x.shape, x.shape[-1]), complex)
    idx = np.arange(x.shape[-1])
    out[..., idx, idx] = x
    return out


def error_response(g: Gains, M: Mapping[Site, Arr], omega: Arr, d_m: float,
                   d_s: float) -> tuple[CArr, CArr]:
    """(G_h, G_e), each (F, n, n): E(j omega) = G_h T_h + G_e T_e with E = Q_m - Q_s."""
    n = g.n
    A = loop_matrix(g, M, 1j * np.asarray(omega, float), d_m, d_s)
    rhs = np.zeros((len(omega), 4 * n, 2 * n), complex)
    idx = np.arange(n)
    rhs[:, idx, idx] = 1.0  # T_m = tau_h
    rhs[:, n + idx, n + idx] = 1.0  # T_s = tau_e
    X = np.linalg.solve(A, rhs)
    E = X[:, :n, :] - X[:, n:2 * n, :]
    return E[:, :, :n], E[:, :, n:]


def mode_directions(M: Mapping[Site, Arr]) -> Arr:
    """The unit eigenvectors of M_m and of M_s (rows): the modes the inputs are put on."""
    dirs = [np.linalg.eigh(np.asarray(M[site], float))[1].T for site in SITES]
    return np.asarray(np.concatenate(dirs), float)


def mode_amplitude(g: Gains, M: Mapping[Site, Arr], omega: Arr, d_m: float, d_s: float,
                   tau_h_max: float, tau_e_max: float) -> Arr:
    """Steady amplitude of u' e, (F, modes): tau_h = tau_h_max u cos(omega t), tau_e =
    tau_e_max u cos(omega t + phi) with the worst phi, which makes the magnitudes add."""
    Gh, Ge = error_response(g, M, omega, d_m, d_s)
    U = mode_directions(M)
    gh = np.einsum("ui,fij,uj->fu", U, Gh, U)
    ge = np.einsum("ui,fij,uj->fu", U, Ge, U)
    return np.asarray(np.abs(gh) * tau_h_max + np.abs(ge) * tau_e_max, float)


def frequency_range(g: Gains, M: Mapping[Site, Arr], dbar: Mapping[Site, float]) -> tuple[
        float, float]:
    """A range of omega (rad/s) that holds every resonance and corner of the loop, widely.

    Above the robots' own rates the error falls as 1/(lambda omega^2) (the torque drives a mass),
    so the proxy's damping rate (Kh + Dh)/Mh, a real pole, sets no upper end; its stiffness rate
    sqrt(a (P + Ph)/Mh) does (an underdamped proxy could resonate there). The static end is
    nearly flat below 1e-2 of the slowest rate (r_lin adds one point far below it).
    """
    slow: list[float] = []
    fast: list[float] = []
    for site in SITES:
        sg = g.site(site)
        lam = np.linalg.eigvalsh(np.asarray(M[site], float))
        if g.schedule == "inertia":
            KD, St = robot_gains(g, site, np.asarray(M[site], float))
            kd = np.linalg.eigvalsh(KD)
            st = np.linalg.eigvalsh(St)
            kd_hi, kd_lo, st_hi, st_lo = float(kd[-1]), float(kd[0]), float(st[-1]), float(st[0])
        else:
            stiff = g.sigma * sg.K0 + sg.P
            kd_hi, kd_lo = float(np.max(sg.K0 + sg.D)), float(np.min(sg.K0 + sg.D))
            st_hi, st_lo = float(np.max(stiff)), float(np.min(stiff))
        for m in (float(lam[0]), float(lam[-1])):
            r = [math.sqrt(st_hi / m), math.sqrt(st_lo / m), kd_hi / m, kd_lo / m]
            slow += r
            fast += r
        a = g.sigma_hat * sg.K_hat + 1.0
        fast.append(float(np.max(np.sqrt(a * (sg.P + g.P_hat) / sg.M_hat))))
        slow.append(float(np.min(a * (sg.P + g.P_hat) / (sg.K_hat + g.D_hat))))
    fast += [1.0 / d for d in dbar.values() if d > 0]
    slow = [r for r in slow if math.isfinite(r) and r > 0]
    fast = [r for r in fast if math.isfinite(r) and r > 0]
    return min(slow) * 1e-2, max(fast) * 30.0


def r_lin(g: Gains, M: Mapping[Site, Arr], dbar: Mapping[Site, float], tau_h_max: float,
          tau_e_max: float, *, grid: int = DELAY_GRID) -> tuple[float, dict[str, float]]:
    """The worst steady error of the frozen linear loop under the input bounds (issue 11, 3).

    The maximum over constant delays on a ``grid`` x ``grid`` grid of [0, dbar_m] x [0, dbar_s],
    over the modes of M_m and M_s and over the frequency, of the steady amplitude of the error
    along the mode. Returns (r_lin, where: omega, d_m, d_s, mode index). Every value is the
    amplitude of one admissible input, so r_lin is a lower bound on the worst error of this
    model, and so on any valid r_A of it.

    The search: a log grid of omega per delay pair; the local maxima along omega of every mode;
    the ``REFINE`` largest of them zoomed (a fine grid between the grid neighbours, then a
    bounded scalar search around the best fine point). Lightly damped modes have resonances a
    few per cent wide, narrower than the grid: the zoom is what finds their top.
    """
    lo, hi = frequency_range(g, M, dbar)
    F = max(int(POINTS_PER_DECADE * math.log10(hi / lo)), 50)
    # and one point at 1e-4 lo for the static end: with no resonance the worst case is the limit
    # omega -> 0 (constant inputs), which the response approaches from below, slowly
    omega = np.concatenate([[lo * 1e-4], np.geomspace(lo, hi, F)])
    cands: list[tuple[float, int, float, float, int]] = []  # (amplitude, f, d_m, d_s, mode)
    for d_m in np.linspace(0.0, dbar["master"], grid):
        for d_s in np.linspace(0.0, dbar["slave"], grid):
            amp = mode_amplitude(g, M, omega, float(d_m), float(d_s), tau_h_max, tau_e_max)
            amp = np.where(np.isfinite(amp), amp, -np.inf)
            pad = np.pad(amp, ((1, 1), (0, 0)), constant_values=-np.inf)
            peak = (amp >= pad[:-2]) & (amp >= pad[2:])
            for f, u in zip(*np.nonzero(peak), strict=True):
                cands.append((float(amp[f, u]), int(f), float(d_m), float(d_s), int(u)))
    best: tuple[float, float, float, float, int] = (-math.inf, math.nan, math.nan, math.nan, -1)
    for val0, f, dm, ds, u in sorted(cands, reverse=True)[:REFINE]:
        val, w = _refine(g, M, omega, f, dm, ds, u, tau_h_max, tau_e_max, val0)
        if val > best[0]:
            best = (val, w, dm, ds, u)
    return best[0], {"omega_rad_s": best[1], "d_m_s": best[2], "d_s_s": best[3],
                     "mode": float(best[4])}


def _refine(g: Gains, M: Mapping[Site, Arr], omega: Arr, f: int, d_m: float, d_s: float,
            u: int, tau_h_max: float, tau_e_max: float, at_grid: float) -> tuple[float, float]:
    """The peak of one mode's amplitude between the grid neighbours of point ``f``."""
    lo = math.log(omega[max(f - 1, 0)])
    hi = math.log(omega[min(f + 1, len(omega) - 1)])
    fine = np.exp(np.linspace(lo, hi, ZOOM))
    a = mode_amplitude(g, M, fine, d_m, d_s, tau_h_max, tau_e_max)[:, u]
    a = np.where(np.isfinite(a), a, -np.inf)
    k = int(np.argmax(a))
    lo_k, hi_k = math.log(fine[max(k - 1, 0)]), math.log(fine[min(k + 1, ZOOM - 1)])

    def neg(x: float) -> float:
        v = float(mode_amplitude(g, M, np.array([math.exp(x)]), d_m, d_s, tau_h_max,
                                 tau_e_max)[0, u])
        return -v if math.isfinite(v) else math.inf

    best, w = max((at_grid, float(omega[f])), (float(a[k]), float(fine[k])))
    if hi_k > lo_k:
        # imported here: scipy.optimize costs ~0.3-1.3 s of every process's start-up, and only
        # r_lin (computed on first use, never by a site) needs it
        from scipy.optimize import minimize_scalar

        r = minimize_scalar(neg, bounds=(lo_k, hi_k), method="bounded",
                            options={"xatol": 1e-7})
        if -float(r.fun) > best:
            best, w = -float(r.fun), math.exp(float(r.x))
    return best, w
