"""Gain design for ``didi``: minimise r_A subject to Theorem 2 (corrected) and the sampled loop.

The problem
-----------
Free parameters (THEORY.md, Theorem 2): sigma, sigma_hat, P, P_hat, D, D_hat, K_hat, M_hat, Q,
gamma, mu, nu, zeta, omega, psi; K0 is left at its default minimum sigma lambda_2 + omega +
psi lambda_2 / 2, so Kbar holds with equality and needs no margin. Minimise

    r_A = sqrt(3 tau2 / (2 p' kappa omega)),   i.e. maximise  J = p' kappa omega,

subject to every other Theorem 2 condition of ``certificate.py`` (Pbar_i, W, Ktil_i, Dbar_i,
Dtil_i) holding with a relative margin (``margin * scale``, scale as in the certificate),
kappa = min(psi, delta, gamma) > 0, and the sampled-loop check at the control rate:

    value = (K0 + 3 sigma c vbar^2 + D) dt / lambda_1
            + (P + sigma (K0 + sigma c vbar^2)) dt^2 / (2 lambda_1)  <=  2 (1 - sampled_margin).

Why that is the sampled-loop condition (THEORY.md, "Sampled loop"): PyBullet steps semi-implicit
Euler. Freeze M and the proxy and linearise the robot loop at joint speed v: each mode of M with
mass m sees the damping b = d/dq' [K(q') q' + D q'] = K0 + 3 sigma c v^2 + D and the stiffness
k = P + sigma K(q') = P + sigma (K0 + sigma c v^2) (the control is -K(q') s - P e - D q' with
s = q' + sigma e). Semi-implicit Euler (v+ = v + h (-b v - k x)/m, x+ = x + h v+) on
m x'' = -b x' - k x has the step matrix [[1 - k h^2/m, h (1 - b h/m)], [-k h/m, 1 - b h/m]], with
characteristic polynomial z^2 - (2 - b h/m - k h^2/m) z + (1 - b h/m); the Jury conditions give
stability iff 0 < b h/m and b h/m + k h^2/(2m) < 2.
Both b and k grow with the speed, so the bound vbar = qdot_max is the worst case, and the lightest
mode m = lambda_1 is the worst mode. The margin keeps the design off the stability edge (THEORY.md
reports divergence setting in between 1.996 and 2.026 of this sum on the 2-link arm).

Structure used (each step is an exact reduction, not a heuristic)
-------------------------------------------------------------------
1. Scalar gains. The robot constants are scalars, so every per-joint inequality has the same form
   on every joint: copying the joint where p' is attained to all joints keeps every condition,
   cannot raise any maximum entry (the sampled check uses the largest entries) and cannot lower
   p' or delta. So one value per gain is no loss. Both sites use the same URDF and the same dbar
   (delay_max_s both ways); the design is symmetric (same gains at both sites). This is a choice:
   the symmetric problem is not proven to contain the asymmetric optimum (swapping the sites
   maps designs to designs of equal J, but the feasible set is not known to be convex).
2. psi = gamma = kappa. kappa = min(psi, delta, gamma); psi above kappa only raises K0 (the
   sampled budget) and the Ktil right side, gamma above kappa only grows the delay factor
   (e^{gamma dbar} - 1)/(4 gamma). So both equal kappa and delta >= kappa is a constraint.
3. omega in closed form: omega appears only in K0, and the sampled value is linear in K0, so
   omega = K0_max - sigma lambda_2 - psi lambda_2 / 2 with K0_max solving value = limit.
4. D in closed form: Dbar wants D large, Pbar (through mu D), delta and the sampled value want
   it small, so D sits at its Dbar minimum
   (sigma lambda_2 + sigma_hat/zeta) / (2 (1 - m)(1 - sigma/mu)).
5. Q in closed form: Q enters Ktil (wants Q large) and Dtil (wants Q small) only, so Q sits at its
   Dtil maximum ((1 - m)(1 - sigma_hat/nu) D_hat - sigma lambda_2/2 - 3 sigma_hat/(2 zeta)) / dbar.
6. K_hat in closed form: K_hat enters Ktil only, whose left side K_hat - f (sigma_hat K_hat + 1)^2
   P_hat^2/Q is concave in K_hat; its maximiser is sigma_hat K_hat + 1 = u with
   u = (1 - m) Q / (2 f sigma_hat P_hat^2), and Ktil becomes
   (1 - m)(u/2 - 1)/sigma_hat >= zeta term + psi M_hat/2.
7. delta in closed form: with symmetric scalar gains the 3x3 form of Ptil splits into the mode
   (1, 1, 0) (eigenvalue a = alpha + beta P, alpha = Pbar/P, beta = sigma_hat W) and a 2x2 block
   [[a, -sqrt(2 beta P . beta P_hat)], [., 2 beta P_hat]] relative to diag(P, P_hat); delta is twice
   its smaller eigenvalue. Its determinant is 2 alpha beta P_hat whatever beta P is, so raising
   beta P only lowers the smaller eigenvalue: delta <= 2 min(alpha, 2 B), B = sigma_hat W P_hat.
8. The proxy bound. Steps 5-6 with Ktil >= 0 give 4 f sigma_hat P_hat^2 dbar <= (1 - m)^2
   4 r (1 - r)(1 - W)/sigma_hat (r = sigma_hat/nu, D_hat = 4 (1 - W)/nu), hence
   B^2 <= (1 - m)^2 W^2 (1 - W)/(4 f dbar) <= (1 - m)^2/(27 f dbar) (at W = 2/3, r = 1/2), so
   kappa <= 4 (1 - m)/sqrt(27 f(kappa) dbar): the delay caps kappa at about 1.54/dbar.
9. The supremum (stage 1). Steps 2-8 leave a relaxation in four robot-side variables (sigma, P,
   mu, kappa) whose value is a rigorous upper bound on J over every symmetric scalar design:
   maximise P kappa omega subject to Pbar, kappa <= 2 alpha, the proxy bound of step 8, omega > 0
   (and the torque bound, below). Solved by ``scipy.optimize.differential_evolution`` on log
   variables (bounds from the sampled budget), then SLSQP from the best members.
10. It is a supremum, not a maximum: it is approached as sigma_hat -> 0 with P_hat, K_hat, D_hat,
   Q ~ 1/sigma_hat and nu, zeta ~ sigma_hat (the proxy tends to a first-order filter whose pole
   stays finite; its other pole (K_hat + D_hat)/M_hat is fast, which the exact ZOH proxy takes in
   its stride). In the scale-free variables (sigma, P, mu, kappa, b = sigma_hat W P_hat,
   r = sigma_hat/nu, W, z = zeta/sigma_hat) the finite-sigma_hat problem is smooth down to
   sigma_hat = 0. M_hat enters only through terms that vanish with sigma_hat (Ktil's zeta term
   sigma_hat^2 zeta M_hat^2 (P_hat^2 + P^2) = z M_hat^2 (sigma_hat b^2/W^2 + sigma_hat^3 P^2) and
   sigma_hat psi M_hat/2, both relative to Ktil's scale), so it is free in the limit and is set to
   lambda_1 (z absorbs the rest). Stage 2 solves the problem by SLSQP at fixed sigma_hat
   (continuation: each solve starts from the previous one and from the stage-1 point), scanning
   sigma_hat down by factors of 1000 from 1e4 alpha/P, then bisects log sigma_hat for the
   largest sigma_hat whose optimum is within ``eps`` of the supremum: the best-conditioned gains
   that are optimal to ``eps`` (r_A within about eps/2). Where the delay binds (delta = 2 alpha
   = 4 B) the loss grows like sqrt(sigma_hat), so sigma_hat ends near eps^2 and P_hat, K_hat, Q
   near 1e12: the supremum asks for an infinitely stiff proxy, and ``eps`` is the knob. The gains
   are then re-checked by ``certify()`` (the CLI refuses to write gains it rejects).

Torque limit
------------
``torque_max_nm`` (per joint) is a constraint, not only a scenario entry: for the default start
(V0 = 0) V(t) <= Vbar = tau2/(4 kappa omega) and V >= 1/2 s_i' M_i s_i + 1/2 e_i' P e_i, so at
speeds up to vbar the control torque of either site obeys
    ||tau_i|| <= sqrt(2 Vbar (K(vbar)^2/lambda_1 + P)) + D vbar,   K(vbar) = K0 + sigma c vbar^2
(Cauchy-Schwarz over the two terms). The design requires that bound plus the gravity torque
bound ``gravity_max_nm`` (the caller takes it from the URDF) to stay within ``torque_max_nm``, so
the actuators do not saturate anywhere the certificate speaks about. The bound only involves the
robot-side variables, so it enters stage 1 unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.optimize import NonlinearConstraint, differential_evolution, minimize

from teleop.net.roles import SITES, Site
from teleop.theory.certificate import Certificate, CertificateInputs, certify
from teleop.theory.constants import RobotConstants
from teleop.theory.gains import Gains, SiteGains

Arr = npt.NDArray[np.float64]

#: The free parameters, in the order of ``evaluate``'s rows (scenario [controller] keys).
PARAM_NAMES: tuple[str, ...] = (
    "sigma", "sigma_hat", "P", "P_hat", "D", "D_hat", "K_hat", "M_hat", "Q", "gamma", "mu",
    "nu", "zeta", "omega", "psi",
)
#: Conditions that carry a margin (Kbar holds with equality: K0 is its default minimum).
MARGIN_CONDITIONS: tuple[str, ...] = ("Pbar", "W", "Ktil", "Dbar", "Dtil")

_SAFETY = 1.001  # internal margins are this much above the requested ones (floating point)


@dataclass(frozen=True)
class DesignSpec:
    """What the design needs: the robot, the delay bound, the agents' bounds and the loop."""

    constants: RobotConstants
    dbar_s: float  # delay bound, both directions
    tau_h_max: float  # bound on ||tau_h||
    tau_e_max: float  # bound on ||tau_e||
    rate_hz: float  # control rate
    qdot_max: float  # speed bound vbar of the sampled-loop check (rad/s)
    torque_max_nm: float | None = None  # per-joint actuator limit (a constraint, see module doc)
    gravity_max_nm: float = 0.0  # bound on |g_j(q)| over the joint box (for torque_max_nm)
    margin: float = 1e-3  # relative margin on Pbar, W, Ktil, Dbar, Dtil
    sampled_margin: float = 1e-3  # sampled value <= 2 (1 - sampled_margin)
    eps: float = 1e-4  # accepted relative loss of p' kappa omega against the supremum

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def tau2(self) -> float:
        return self.tau_h_max ** 2 + self.tau_e_max ** 2

    @property
    def sampled_limit(self) -> float:
        return 2.0 * (1.0 - self.sampled_margin)

    def at_rate(self, rate_hz: float) -> DesignSpec:
        return replace(self, rate_hz=rate_hz)


@dataclass(frozen=True)
class Evaluation:
    """The Theorem 2 quantities of symmetric scalar designs (arrays over designs)."""

    margins: dict[str, Arr]  # lhs - rhs of each condition with a margin (absolute)
    scales: dict[str, Arr]  # the certificate's scale of each condition
    K0: Arr
    delta: Arr
    kappa: Arr
    omega: Arr
    p_prime: Arr
    J: Arr  # p' kappa omega
    r_A: Arr
    sampled: Arr  # the sampled-loop value (stable iff < 2)

    def ok(self, spec: DesignSpec) -> npt.NDArray[np.bool_]:
        """Every condition with its margin, kappa and omega positive, the sampled limit."""
        good = np.asarray((self.kappa > 0) & (self.omega > 0) & (self.p_prime > 0)
                          & (self.sampled <= spec.sampled_limit))
        for k in MARGIN_CONDITIONS:
            good &= self.margins[k] >= spec.margin * self.scales[k]
        return good

    def relative_violation(self, spec: DesignSpec) -> Arr:
        """Sum of relative shortfalls (0 where ``ok``; large where anything is not finite): a
        penalty for an independent search."""
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            v = np.maximum(self.sampled - spec.sampled_limit, 0.0)
            for k in MARGIN_CONDITIONS:
                sc = np.maximum(self.scales[k], 1e-300)
                v = v + np.maximum(spec.margin - self.margins[k] / sc, 0.0)
            v = v + np.where(self.kappa > 0, 0.0, 1.0 + np.abs(self.kappa))
            v = v + np.where(self.omega > 0, 0.0, 1.0 + np.abs(self.omega))
            v = v + np.where(self.p_prime > 0, 0.0, 1.0)
        return np.asarray(np.nan_to_num(v, nan=1e6, posinf=1e6), float)


def evaluate(spec: DesignSpec, X: npt.ArrayLike) -> Evaluation:
    """Theorem 2 for symmetric scalar designs, vectorised: ``X`` has rows ``PARAM_NAMES``.

    The same formulas as ``certificate.certify`` (verified against it in the tests), with the
    3x3 Ptil form reduced as in step 7 of the module doc and K0 at its default minimum.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return _evaluate(spec, np.asarray(X, dtype=float))


def _evaluate(spec: DesignSpec, x: Arr) -> Evaluation:
    s, sh, P, Ph, D, Dh, Kh, Mh, Q, g, mu, nu, z, om, psi = x
    k = spec.constants
    lam1, lam2, c = k.lambda1, k.lambda2, k.c
    d, dt, v = spec.dbar_s, spec.dt_s, spec.qdot_max
    K0 = s * lam2 + om + psi * lam2 / 2.0
    W = 1.0 - nu * Dh / 4.0
    Pb = s * P - s / 4.0 * (c + mu * D)
    f = _delay_factor(g, d)
    amp = sh * Kh + 1.0
    zt = sh * z * Mh * (Ph ** 2 + P ** 2) * Mh
    dl = f * amp * Ph * (1.0 / Q) * Ph * amp
    Kt_l, Kt_r = Kh - zt - dl, psi / 2.0 * Mh
    Db_l, Db_r = (1.0 - s / mu) * D, 0.5 * (s * lam2 + sh / z)
    Dt_l = (1.0 - sh / nu) * Dh
    Dt_r = d * Q + (s * lam2 / 2.0 + sh / z + sh / (2.0 * z))
    margins = {"Pbar": Pb, "W": W, "Ktil": Kt_l - Kt_r, "Dbar": Db_l - Db_r, "Dtil": Dt_l - Dt_r}
    scales = {
        "Pbar": np.maximum(np.abs(Pb), np.abs(s * P)),
        "W": np.maximum(np.abs(W), 1.0),
        "Ktil": np.max(np.abs(np.stack(np.broadcast_arrays(Kt_l, Kt_r, Kh, zt, dl))), axis=0),
        "Dbar": np.maximum(np.abs(Db_l), np.abs(Db_r)),
        "Dtil": np.maximum(np.abs(Dt_l), np.abs(Dt_r)),
    }
    delta = _delta(Pb / P, sh * W, P, Ph)
    delta = np.where((P > 0) & (Ph > 0), delta, -np.inf)
    kappa = np.minimum(np.minimum(psi, delta), g)
    p_prime = np.minimum(P, Ph)
    sampled = (K0 + 3.0 * s * c * v * v + D) * dt / lam1 \
        + (P + s * (K0 + s * c * v * v)) * dt * dt / (2.0 * lam1)
    J = p_prime * kappa * om
    r_A = np.where((kappa > 0) & (om > 0) & (p_prime > 0),
                   np.sqrt(1.5 * spec.tau2 / np.where(J > 0, J, 1.0)), np.inf)
    return Evaluation(margins, scales, K0, delta, kappa, om, p_prime, J, r_A, sampled)


# --------------------------------------------------------------------------------------------
# Pieces shared by both stages
# --------------------------------------------------------------------------------------------

def _delay_factor(gamma: Arr | float, dbar: float) -> Arr:
    """(e^{gamma dbar} - 1)/(4 gamma) (erratum 5), with its limit dbar/4 at gamma -> 0."""
    g = np.asarray(gamma, float)
    gd = g * dbar
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(gd < 1e-8, dbar / 4.0 * (1.0 + gd / 2.0),
                       np.expm1(gd) / (4.0 * np.where(g > 0, g, 1.0)))
    return np.asarray(out, float)


def _delta(alpha: Arr, beta: Arr, P: Arr, Ph: Arr) -> Arr:
    """delta of the symmetric 3x3 Ptil (step 7): twice the smaller eigenvalue of the 2x2 block."""
    a = alpha + beta * P
    f = 2.0 * beta * Ph
    return np.asarray((a + f) - np.sqrt((a - f) ** 2 + 8.0 * beta * beta * P * Ph), float)


@dataclass(frozen=True)
class _Robot:
    D: Arr
    alpha: Arr
    K0: Arr
    omega: Arr
    torque: Arr  # the control-torque bound of the module doc (inf where omega <= 0)


def _robot_side(spec: DesignSpec, sigma: Arr, P: Arr, mu: Arr, kappa: Arr,
                inv_z: Arr | float) -> _Robot:
    """D at its Dbar minimum, omega from the sampled budget, alpha and the torque bound.

    ``inv_z`` is sigma_hat/zeta (0 in the relaxation).
    """
    k = spec.constants
    lam1, lam2, c = k.lambda1, k.lambda2, k.c
    dt, v = spec.dt_s, spec.qdot_max
    m = _SAFETY * spec.margin
    D = (sigma * lam2 + inv_z) / (2.0 * (1.0 - m) * (1.0 - sigma / mu))
    alpha = sigma * (1.0 - (c + mu * D) / (4.0 * P))
    h, h2 = dt / lam1, dt * dt / (2.0 * lam1)
    limit = 2.0 * (1.0 - _SAFETY * spec.sampled_margin)
    K0 = (limit - (3.0 * sigma * c * v * v + D) * h - (P + sigma * sigma * c * v * v) * h2) \
        / (h + sigma * h2)
    omega = K0 - sigma * lam2 - kappa * lam2 / 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        Vbar = spec.tau2 / (4.0 * kappa * np.where(omega > 0, omega, 1.0))
        Kv = K0 + sigma * c * v * v
        torque = np.sqrt(2.0 * Vbar * (Kv * Kv / lam1 + P)) + D * v
    torque = np.where(omega > 0, torque, np.inf)
    return _Robot(D, alpha, K0, omega, torque)


def _torque_room(spec: DesignSpec) -> float:
    if spec.torque_max_nm is None:
        return math.inf
    return (1.0 - _SAFETY * spec.margin) * spec.torque_max_nm - spec.gravity_max_nm


def _torque_slack(spec: DesignSpec, torque: Arr, like: Arr) -> Arr:
    """1 - bound/room (>= 0 when the torque bound fits; 1 without an actuator limit)."""
    room = _torque_room(spec)
    if math.isinf(room):
        return np.ones_like(like)
    if room <= 0:
        return np.asarray(-1.0 - torque, float)
    return np.asarray(1.0 - torque / room, float)


def _sigma_max(spec: DesignSpec) -> float:
    """The largest sigma the sampled budget allows at all (K0 >= sigma lambda_2, D, P -> 0)."""
    k = spec.constants
    h = spec.dt_s / k.lambda1
    return spec.sampled_limit / (h * (3.0 * k.c * spec.qdot_max ** 2 + k.lambda2))


def _P_bounds(spec: DesignSpec) -> tuple[float, float]:
    k = spec.constants
    hi = 2.0 * k.lambda1 * spec.sampled_limit / spec.dt_s ** 2
    # Pbar: P > c/4 (a robot with constant M has c = 0: any P > 0)
    lo = max(k.c / (4.0 * (1.0 - _SAFETY * spec.margin)), 1e-15 * hi)
    return lo, hi


def _kappa_proxy_cap(spec: DesignSpec) -> float:
    """kappa <= 4 (1 - m)/sqrt(27 f(kappa) dbar) <= 8 (1 - m)/(dbar sqrt(27)) (f >= dbar/4)."""
    return 8.0 * (1.0 - _SAFETY * spec.margin) / (spec.dbar_s * math.sqrt(27.0))


# --------------------------------------------------------------------------------------------
# Stage 1: the relaxation (a rigorous supremum of p' kappa omega)
# --------------------------------------------------------------------------------------------

_RELAX_CONSTRAINTS = ("Pbar", "kappa<=2alpha", "proxy", "omega>0", "torque")


@dataclass(frozen=True)
class Relaxation:
    feasible: bool
    sigma: float
    P: float
    mu: float
    kappa: float
    omega: float
    J: float  # the supremum of p' kappa omega (nan when infeasible)
    r_A: float  # its r_A: no symmetric scalar design does better
    constraints: dict[str, float]  # relative slack of each constraint at the optimum
    violation: float  # 0 when feasible
    y: Arr | None = None  # the optimum's log variables


def _relax_unpack(spec: DesignSpec, y: Arr) -> tuple[Arr, Arr, Arr, Arr]:
    sigma = np.exp(y[0])
    P = np.exp(y[1])
    mu = sigma * (1.0 + np.exp(y[2]))
    kappa = np.exp(y[3])
    return sigma, P, mu, kappa


def _relax_eval(spec: DesignSpec, y: Arr) -> tuple[Arr, Arr]:
    """(-log J, constraints >= 0) of the relaxation at log variables ``y`` (4, S) or (4,)."""
    sigma, P, mu, kappa = _relax_unpack(spec, y)
    r = _robot_side(spec, sigma, P, mu, kappa, 0.0)
    m = _SAFETY * spec.margin
    f = _delay_factor(kappa, spec.dbar_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        g_pbar = 1.0 - (spec.constants.c + mu * r.D) / (4.0 * P) - m
        g_alpha = 1.0 - kappa / (2.0 * r.alpha)
        g_alpha = np.where(r.alpha > 0, g_alpha, -1.0 - np.abs(r.alpha))
        g_proxy = 1.0 - kappa * np.sqrt(27.0 * f * spec.dbar_s) / (4.0 * (1.0 - m))
        g_omega = r.omega / np.maximum(np.abs(r.K0), 1e-300)
        g_torque = _torque_slack(spec, r.torque, sigma)
        obj = -(np.log(np.where(r.omega > 0, r.omega, 1e-300)) + np.log(P) + np.log(kappa))
    cons = np.stack(np.broadcast_arrays(g_pbar, g_alpha, g_proxy, g_omega, g_torque))
    cons = np.where(np.isfinite(cons), cons, -1e6)
    return np.asarray(obj, float), np.asarray(cons, float)


def _relax_bounds(spec: DesignSpec) -> list[tuple[float, float]]:
    smax = _sigma_max(spec)
    Plo, Phi = _P_bounds(spec)
    kmax = min(2.0 * smax, _kappa_proxy_cap(spec))
    return [(math.log(smax) - 30.0, math.log(smax)),
            (math.log(Plo), math.log(max(Phi, Plo * (1 + 1e-9)))),
            (-12.0, 30.0),
            (math.log(kmax) - 35.0, math.log(kmax))]


def _slsqp(fun: Callable[[Arr], float], cons: Callable[[Arr], Arr], x0: Arr,
           bounds: list[tuple[float, float]], *, maxiter: int = 400) -> Arr:
    r = minimize(fun, x0, method="SLSQP", bounds=bounds,
                 constraints=[{"type": "ineq", "fun": cons}],
                 options={"maxiter": maxiter, "ftol": 1e-13})
    return np.asarray(r.x, float)


def relaxation(spec: DesignSpec, *, seed: int = 0) -> Relaxation:
    """Stage 1 (module doc, step 9): DE on the four log variables, then SLSQP from the best.

    Solved with the requested margins exactly (not the internal ones of stage 2, which are
    ``_SAFETY`` times larger), so its r_A bounds every design meeting the requested margins.
    """
    exact = replace(spec, margin=spec.margin / _SAFETY,
                    sampled_margin=spec.sampled_margin / _SAFETY)
    return _relax_solve(exact, seed=seed)


def _relax_solve(spec: DesignSpec, *, seed: int = 0, y0: Arr | None = None) -> Relaxation:
    """The relaxation at the internal margins of ``spec``; from ``y0`` by SLSQP alone if given
    (the same problem with slightly different margins), else by DE + SLSQP."""
    bounds = _relax_bounds(spec)
    Plo, Phi = _P_bounds(spec)
    if Phi <= Plo:
        return _relax_infeasible(spec, np.array([b[0] for b in bounds]))

    def fobj(y: Arr) -> Arr:
        return _relax_eval(spec, y)[0]

    def fcon(y: Arr) -> Arr:
        return _relax_eval(spec, y)[1]

    starts: list[Arr]
    if y0 is not None:
        starts = [np.clip(y0, [b[0] for b in bounds], [b[1] for b in bounds])]
    else:
        nlc = NonlinearConstraint(fcon, 0.0, np.inf)
        de = differential_evolution(fobj, bounds, constraints=nlc, seed=seed, popsize=25,
                                    maxiter=400, tol=1e-10, atol=0.0, polish=False,
                                    vectorized=True, updating="deferred", init="sobol")
        pop = np.asarray(de.population, float)
        energies = np.asarray(de.population_energies, float)
        viol = np.sum(np.maximum(-fcon(pop.T), 0.0), axis=0)
        order = np.lexsort((energies, viol))
        starts = [pop[i] for i in order[:4]]
    best_y, best_f = None, math.inf
    for st in starts:
        y = _slsqp(lambda t: float(fobj(t)), fcon, st, bounds)
        f, c = _relax_eval(spec, y)
        if float(np.min(c)) >= -1e-12 and float(f) < best_f:
            best_y, best_f = y, float(f)
    if best_y is None:
        if y0 is not None:
            return _relax_solve(spec, seed=seed)
        return _relax_infeasible(spec, starts[0])
    sigma, P, mu, kappa = (float(t) for t in _relax_unpack(spec, best_y))
    r = _robot_side(spec, np.array(sigma), np.array(P), np.array(mu), np.array(kappa), 0.0)
    omega = float(r.omega)
    J = P * kappa * omega
    cons = _relax_eval(spec, best_y)[1]
    return Relaxation(True, sigma, P, mu, kappa, omega, J, math.sqrt(1.5 * spec.tau2 / J),
                      dict(zip(_RELAX_CONSTRAINTS, (float(t) for t in cons), strict=True)), 0.0,
                      best_y)


def _relax_infeasible(spec: DesignSpec, y: Arr) -> Relaxation:
    cons = _relax_eval(spec, y)[1]
    return Relaxation(False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan,
                      math.inf, dict(zip(_RELAX_CONSTRAINTS, (float(t) for t in cons),
                                         strict=True)),
                      float(np.sum(np.maximum(-cons, 0.0))))


# --------------------------------------------------------------------------------------------
# Stage 2: finite proxy gains at a fixed sigma_hat
# --------------------------------------------------------------------------------------------

_REAL_CONSTRAINTS = ("Pbar", "delta>=kappa", "Ktil", "Q>0", "W", "P_hat>=P", "omega>0",
                     "torque")


def _real_params(spec: DesignSpec, sh: float, z: Arr) -> dict[str, Arr]:
    """All 15 parameters from the scale-free variables ``z`` (9, ...) at sigma_hat ``sh``.

    z = [log sigma, log P, log(mu/sigma - 1), log kappa, log b, logit r, logit W, log(zeta/sh)],
    b = sigma_hat W P_hat, r = sigma_hat/nu; M_hat = lambda_1 (module doc, step 10).
    """
    sigma, P = np.exp(z[0]), np.exp(z[1])
    mu = sigma * (1.0 + np.exp(z[2]))
    kappa, b = np.exp(z[3]), np.exp(z[4])
    r = 1.0 / (1.0 + np.exp(-z[5]))
    W = 1.0 / (1.0 + np.exp(-z[6]))
    zr = np.exp(z[7])
    Mh = np.full_like(sigma, spec.constants.lambda1)
    m = _SAFETY * spec.margin
    d = spec.dbar_s
    lam2 = spec.constants.lambda2
    nu = sh / r
    Dh = 4.0 * (1.0 - W) / nu
    Ph = b / (sh * W)
    zeta = zr * sh
    rb = _robot_side(spec, sigma, P, mu, kappa, 1.0 / zr)
    Q = ((1.0 - m) * (1.0 - r) * Dh - sigma * lam2 / 2.0 - 1.5 / zr) / d
    f = _delay_factor(kappa, d)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = (1.0 - m) * Q / (2.0 * f * sh * Ph * Ph)
    Kh = (u - 1.0) / sh
    return {"sigma": sigma, "sigma_hat": np.full_like(sigma, sh), "P": P, "P_hat": Ph,
            "D": rb.D, "D_hat": Dh, "K_hat": Kh, "M_hat": Mh, "Q": Q, "gamma": kappa, "mu": mu,
            "nu": nu, "zeta": zeta, "omega": rb.omega, "psi": kappa,
            # bookkeeping for the constraints
            "_u": u, "_alpha": rb.alpha, "_W": W, "_b": b, "_torque": rb.torque, "_K0": rb.K0,
            "_r": r}


def _real_eval(spec: DesignSpec, sh: float, z: Arr) -> tuple[Arr, Arr]:
    p = _real_params(spec, sh, z)
    m = _SAFETY * spec.margin
    sigma, P, mu, kappa = p["sigma"], p["P"], p["mu"], p["psi"]
    Ph, Mh, zeta = p["P_hat"], p["M_hat"], p["zeta"]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        g_pbar = 1.0 - (spec.constants.c + mu * p["D"]) / (4.0 * P) - m
        delta = _delta(p["_alpha"] / 1.0, sh * p["_W"], P, Ph)
        g_delta = delta / kappa - 1.0
        # Ktil / ((1 - m)/sigma_hat): u/2 - 1 - (zeta term + psi M_hat/2) sigma_hat/(1 - m)
        zt = sh * zeta * Mh * Mh * (Ph * Ph + P * P)
        g_ktil = p["_u"] / 2.0 - 1.0 - (zt + kappa * Mh / 2.0) * sh / (1.0 - m)
        g_q = p["Q"] * spec.dbar_s / np.maximum(p["D_hat"], 1e-300)
        g_w = p["_W"] - m
        g_ph = np.log(Ph / P)
        g_omega = p["omega"] / np.maximum(np.abs(p["_K0"]), 1e-300)
        g_torque = _torque_slack(spec, p["_torque"], sigma)
        obj = -(np.log(np.where(p["omega"] > 0, p["omega"], 1e-300)) + np.log(P)
                + np.log(kappa))
    cons = np.stack(np.broadcast_arrays(g_pbar, g_delta, g_ktil, g_q, g_w, g_ph, g_omega,
                                        g_torque))
    cons = np.where(np.isfinite(cons), cons, -1e6)
    return np.asarray(obj, float), np.asarray(cons, float)


def _real_bounds(spec: DesignSpec) -> list[tuple[float, float]]:
    rb = _relax_bounds(spec)
    return [rb[0], rb[1], rb[2], rb[3],
            (rb[3][0] - 5.0, rb[3][1] + 5.0),  # b ~ kappa/4 ... large
            (-12.0, 12.0), (-12.0, 12.0),
            (-20.0, 60.0)]  # zeta / sigma_hat


def _real_start(spec: DesignSpec, rx: Relaxation) -> Arr:
    """A start for stage 2 from the relaxation's optimum (module doc, steps 7-8)."""
    m = _SAFETY * spec.margin
    W = 2.0 / 3.0
    f = float(_delay_factor(rx.kappa, spec.dbar_s))
    b_cap = (1.0 - m) * W * math.sqrt((1.0 - W) / (4.0 * f * spec.dbar_s))
    b = min(2.0 * rx.kappa, 0.999 * b_cap)
    zr = 1e3 / (rx.sigma * spec.constants.lambda2)
    return np.array([math.log(rx.sigma), math.log(rx.P), math.log(rx.mu / rx.sigma - 1.0),
                     math.log(rx.kappa * (1.0 - 1e-3)), math.log(b), 0.0, math.log(2.0),
                     math.log(zr)])


def _realize(spec: DesignSpec, sh: float, z0: Arr) -> tuple[Arr, float]:
    """SLSQP at fixed sigma_hat; returns (z, J) with J = nan when no feasible point was found."""
    bounds = _real_bounds(spec)
    z0 = np.clip(z0, [b[0] for b in bounds], [b[1] for b in bounds])

    def fobj(z: Arr) -> float:
        return float(_real_eval(spec, sh, z)[0])

    def fcon(z: Arr) -> Arr:
        return _real_eval(spec, sh, z)[1]

    z = _slsqp(fobj, fcon, z0, bounds)
    f, c = _real_eval(spec, sh, z)
    if float(np.min(c)) < -1e-10 or not math.isfinite(float(f)):
        return z, math.nan
    return z, math.exp(-float(f))


# --------------------------------------------------------------------------------------------
# The design
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Design:
    feasible: bool
    spec: DesignSpec
    gains: dict[str, float]  # PARAM_NAMES -> value (empty when infeasible)
    J: float  # p' kappa omega of the gains
    r_A: float
    relaxation: Relaxation
    binding: list[str]  # the constraints that bind at the optimum, or that make it infeasible
    message: str
    sigma_hat_steps: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def gap(self) -> float:
        """r_A / r_A of the supremum - 1 (>= 0; at most about eps/2)."""
        return self.r_A / self.relaxation.r_A - 1.0 if self.feasible else math.nan

    def to_gains(self, n: int) -> Gains:
        return gains_from_scalars(self.gains, n)


def gains_from_scalars(p: dict[str, float], n: int) -> Gains:
    """Symmetric scalar gains as the resolved ``Gains`` (K0 left to its default minimum)."""
    def vec(key: str) -> Arr:
        return np.full(n, float(p[key]))

    sites: dict[Site, SiteGains] = {
        s: SiteGains(P=vec("P"), D=vec("D"), K0=np.zeros(n), K_hat=vec("K_hat"),
                     M_hat=vec("M_hat"), Q=vec("Q"), mu=float(p["mu"]), zeta=float(p["zeta"]),
                     omega=float(p["omega"]))
        for s in SITES
    }
    return Gains(type="didi", n=n, sigma=float(p["sigma"]), sigma_hat=float(p["sigma_hat"]),
                 P_hat=vec("P_hat"), D_hat=vec("D_hat"), gamma=float(p["gamma"]),
                 nu=float(p["nu"]), psi=float(p["psi"]), kappa=float(p["psi"]),
                 master=sites["master"], slave=sites["slave"], K0_given=False)


def certificate_inputs(spec: DesignSpec, n: int) -> CertificateInputs:
    """What ``certify`` needs for the designed scenario (default start: q0 = 0 at both sites)."""
    both: dict[Site, RobotConstants] = {"master": spec.constants, "slave": spec.constants}
    return CertificateInputs(
        constants=both, dbar={"master": spec.dbar_s, "slave": spec.dbar_s},
        tau_h_max=spec.tau_h_max, tau_e_max=spec.tau_e_max,
        q0={"master": np.zeros(n), "slave": np.zeros(n)}, dt_s=spec.dt_s,
        qdot_max={"master": spec.qdot_max, "slave": spec.qdot_max})


def certify_design(d: Design, n: int) -> Certificate:
    return certify(d.to_gains(n), certificate_inputs(d.spec, n))


def design(spec: DesignSpec, *, seed: int = 0) -> Design:
    """Stage 1 (the supremum), then stage 2 (finite gains within ``eps`` of it)."""
    _check_spec(spec)
    rx = relaxation(spec, seed=seed)
    if not rx.feasible:
        binding, msg = _explain_infeasible(spec, rx)
        return Design(False, spec, {}, math.nan, math.inf, rx, binding, msg)
    # the target: eps below the supremum at stage 2's own (internal, _SAFETY times larger)
    # margins, so that the safety factor itself is not counted against eps
    rx_int = _relax_solve(spec, y0=rx.y) if rx.y is not None else rx
    if not rx_int.feasible:
        rx_int = rx
    z_start = _real_start(spec, rx_int)
    target = (1.0 - spec.eps) * min(rx.J, rx_int.J)
    # sigma_hat in units of alpha / P (where sigma_hat W P, which lowers delta, is ~ alpha).
    # Scan log10(sigma_hat/unit) down from 4 in steps of 3 (continuation: each solve starts from
    # the last feasible one, and from the relaxation's point), then bisect the first bracket.
    unit = (rx_int.kappa / 2.0) / rx_int.P
    steps = 0
    found: tuple[float, Arr, float] | None = None  # (log10 sigma_hat/unit, z, J), J >= target
    best: tuple[float, Arr, float] | None = None  # the best feasible one seen
    bad = 7.0
    z_prev = z_start
    for e in np.arange(4.0, -41.0, -3.0):
        cand = [_realize(spec, unit * 10.0 ** e, z0) for z0 in (z_prev, z_start)]
        steps += 2
        z, J = max(cand, key=lambda t: t[1] if math.isfinite(t[1]) else -math.inf)
        if not math.isfinite(J):
            bad = float(e)
            continue
        z_prev = z
        if best is None or J > best[2]:
            best = (float(e), z, J)
        if J >= target:
            found = (float(e), z, J)
            break
        bad = float(e)
    if found is not None:
        lo_e, z_lo, J_lo = found
        hi_e = min(bad, lo_e + 3.0)
        while hi_e - lo_e > 0.05:
            mid = 0.5 * (lo_e + hi_e)
            zm, Jm = _realize(spec, unit * 10.0 ** mid, z_lo)
            steps += 1
            if Jm >= target:
                lo_e, z_lo, J_lo = mid, zm, Jm
            else:
                hi_e = mid
        best = (lo_e, z_lo, J_lo)
    if best is None:
        binding, msg = _explain_infeasible(spec, rx)
        return Design(False, spec, {}, math.nan, math.inf, rx, binding,
                      "no finite proxy gains found near the supremum: " + msg, steps)
    best_sh, best_z = unit * 10.0 ** best[0], best[1]
    p = _real_params(spec, best_sh, best_z)
    gains = {k: float(p[k]) for k in PARAM_NAMES}
    ev = evaluate(spec, np.array([[gains[k]] for k in PARAM_NAMES]))
    notes: list[str] = []
    if found is None:
        notes.append(f"the finite gains stop {1 - best[2] / rx.J:.2e} short of the supremum "
                     f"(eps = {spec.eps:g} was not reached)")
    if not bool(ev.ok(spec)[0]):
        notes.append("internal check: a margin is short (see the certificate)")
    J_final = float(ev.J[0])
    binding = _binding(spec, rx)
    return Design(True, spec, gains, J_final, float(ev.r_A[0]), rx, binding,
                  f"feasible: r_A = {float(ev.r_A[0]):.6g} rad "
                  f"(supremum {rx.r_A:.6g} rad)", steps, notes)


def _check_spec(spec: DesignSpec) -> None:
    bad = []
    for name in ("dbar_s", "rate_hz", "qdot_max"):
        v = getattr(spec, name)
        if not (math.isfinite(v) and v > 0):
            bad.append(f"{name} = {v!r} must be positive")
    for name in ("tau_h_max", "tau_e_max", "gravity_max_nm"):
        v = getattr(spec, name)
        if not (math.isfinite(v) and v >= 0):
            bad.append(f"{name} = {v!r} must be >= 0")
    if spec.tau2 <= 0:
        bad.append("tau_h_max and tau_e_max are both 0: r_A = 0 for any gains")
    if spec.torque_max_nm is not None and not spec.torque_max_nm > 0:
        bad.append(f"torque_max_nm = {spec.torque_max_nm!r} must be positive")
    for name in ("margin", "sampled_margin", "eps"):
        v = getattr(spec, name)
        if not 0 <= v < 0.5:
            bad.append(f"{name} = {v!r} must be in [0, 0.5)")
    if bad:
        raise ValueError("; ".join(bad))


def _binding(spec: DesignSpec, rx: Relaxation) -> list[str]:
    """What limits r_A at the optimum (slack of the relaxation's constraints below 1e-6)."""
    out = ["sampled loop (omega takes what the budget leaves)",
           "Dbar (D at its minimum)", "Dtil (Q at its maximum)", "Kbar (K0 at its minimum)"]
    c = rx.constraints
    if c["kappa<=2alpha"] < 1e-6:
        out.append("kappa = delta <= 2 alpha = 2 Pbar/P (sigma limits kappa)")
    if c["proxy"] < 1e-6:
        out.append("kappa <= 4/sqrt(27 f dbar): Ktil + Dtil + W (the delay limits kappa)")
    if c["Pbar"] < 1e-6:
        out.append("Pbar")
    if c["torque"] < 1e-6:
        out.append("torque (actuator limit)")
    return out


def _explain_infeasible(spec: DesignSpec, rx: Relaxation) -> tuple[list[str], str]:
    k = spec.constants
    dt = spec.dt_s
    m = _SAFETY * spec.margin
    floor = k.c / (4.0 * (1.0 - m)) * dt * dt / (2.0 * k.lambda1)
    if floor >= spec.sampled_limit * (1.0 - 1e-12):
        rate = 1.0 / math.sqrt(spec.sampled_limit * 8.0 * k.lambda1 * (1.0 - m) / k.c)
        return (["Pbar_m", "Pbar_s", "sampled"],
                f"infeasible: Pbar needs P > c/4 = {k.c / 4:.4g} N m/rad, and at "
                f"{spec.rate_hz:.6g} Hz that P alone gives the sampled-loop value "
                f"c dt^2/(8 lambda_1) = {floor:.4g} >= {spec.sampled_limit:.4g}; "
                f"the rate must exceed {rate:.4g} Hz")
    if spec.torque_max_nm is not None:
        if spec.gravity_max_nm >= (1.0 - m) * spec.torque_max_nm:
            return (["torque"], f"infeasible: gravity alone needs {spec.gravity_max_nm:.4g} N m "
                                f"of the {spec.torque_max_nm:.4g} N m actuator limit")
        free = replace(spec, torque_max_nm=None, gravity_max_nm=0.0)
        if relaxation(free).feasible:
            need = min_torque_bound(free)
            return (["torque"],
                    f"infeasible: the control torque the certificate allows (speeds up to "
                    f"qdot_max, V up to its bound) is at least {need:.4g} N m for every design; "
                    f"with gravity {spec.gravity_max_nm:.4g} N m that exceeds the actuator "
                    f"limit {spec.torque_max_nm:.4g} N m")
    worst = min(rx.constraints, key=lambda n: rx.constraints[n])
    return ([worst], f"infeasible: {worst} cannot be met (violation {rx.violation:.3g})")


def min_torque_bound(spec: DesignSpec, *, seed: int = 0) -> float:
    """The smallest control-torque bound (module doc) over designs meeting every other
    constraint: DE + SLSQP on the relaxation's variables (the bound is robot-side only)."""
    bounds = _relax_bounds(spec)
    free = replace(spec, torque_max_nm=None, gravity_max_nm=0.0)

    def torque(y: Arr) -> Arr:
        sigma, P, mu, kappa = _relax_unpack(free, y)
        t = _robot_side(free, sigma, P, mu, kappa, 0.0).torque
        return np.asarray(np.log(np.where(np.isfinite(t), t, 1e300)), float)

    def fcon(y: Arr) -> Arr:
        return _relax_eval(free, y)[1][:4]

    de = differential_evolution(torque, bounds, constraints=NonlinearConstraint(fcon, 0.0, np.inf),
                                seed=seed, popsize=25, maxiter=300, tol=1e-10, polish=False,
                                vectorized=True, updating="deferred", init="sobol")
    y = _slsqp(lambda t: float(torque(t)), fcon, np.asarray(de.x, float), bounds)
    if float(np.min(fcon(y))) < -1e-12 or float(torque(y)) > float(de.fun):
        y = np.asarray(de.x, float)
    return math.exp(float(torque(y)))


def best_r_A(spec: DesignSpec, *, seed: int = 0) -> float:
    """The supremum's r_A at ``spec`` (inf when infeasible): non-increasing in the rate."""
    return relaxation(spec, seed=seed).r_A


def min_rate_for(spec: DesignSpec, target_r_A: float, *, seed: int = 0,
                 rate_max_hz: float = 1e9) -> float:
    """The lowest control rate at which the optimum r_A reaches ``target_r_A`` (inf if none).

    Bisection on log rate over the supremum r_A(rate), monotone non-increasing in the rate
    (a higher rate only loosens the sampled budget), made conservative by ``eps``: the finite
    design is within eps/2 of the supremum, and the target is compared with r_A (1 + eps).
    """
    if not target_r_A > 0:
        raise ValueError(f"target r_A = {target_r_A!r} must be positive")

    def ok(rate: float) -> bool:
        return best_r_A(spec.at_rate(rate), seed=seed) * (1.0 + spec.eps) <= target_r_A

    k = spec.constants
    m = _SAFETY * spec.margin
    feas = math.sqrt(k.c / (spec.sampled_limit * 8.0 * k.lambda1 * (1.0 - m)))
    lo = max(feas * (1.0 + 1e-9), 1e-6)
    hi = max(spec.rate_hz, 2.0 * lo)
    while not ok(hi):
        lo = hi
        hi *= 4.0
        if hi > rate_max_hz:
            return math.inf
    if ok(lo):
        return lo
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
        if hi / lo < 1.0 + 1e-4:
            break
    return hi
