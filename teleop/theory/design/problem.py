"""The design problem: its variables, the spec, the vectorised Theorem 2 of symmetric scalar gains
and the closed-form pieces both stages share.

Gain design for ``didi``: minimise r_A subject to Theorem 2 (corrected) and the sampled loop.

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
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from teleop.theory.constants import RobotConstants

Arr = npt.NDArray[np.float64]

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
    # sampled value <= 2 (1 - sampled_margin): relative, 2 % off the edge (issue 11, item 5;
    # THEORY.md saw divergence set in between 1.996 and 2.026 on the 2-link arm)
    sampled_margin: float = 0.02
    eps: float = 1e-4  # accepted relative loss of p' kappa omega against the supremum
    drag_max_nms: float | None = None  # drag_nms <= this (``drag_symmetric``); None: free
    # V0 for the worst start at rest with ||q_m(0) - q_s(0)|| <= this (``V0_symmetric``): it
    # enters the torque bound and the speed bound
    start_error_max_rad: float = 0.0
    require_speed_ok: bool = False  # the speed bound V implies within qdot_max (speed_ok)

    @property
    def free_search(self) -> bool:
        """The constraints the two-stage reduction cannot carry (a drag limit, the speed
        bound, a torque bound with V0 > 0) need the free search of ``search``."""
        return self.drag_max_nms is not None or self.require_speed_ok or (
            self.torque_max_nm is not None and self.start_error_max_rad > 0)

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
    drag: Arr  # drag_nms, both delays at dbar (``drag_symmetric``)
    v_bound: Arr  # the speed bound V implies (``speed_symmetric``, V0 of start_error_max_rad)

    def ok(self, spec: DesignSpec) -> npt.NDArray[np.bool_]:
        """Every condition with its margin, kappa and omega positive, the sampled limit and
        the drag limit when there is one."""
        good = np.asarray((self.kappa > 0) & (self.omega > 0) & (self.p_prime > 0)
                          & (self.sampled <= spec.sampled_limit))
        if spec.drag_max_nms is not None:
            good &= self.drag <= spec.drag_max_nms
        if spec.require_speed_ok:
            good &= self.v_bound <= spec.qdot_max
        for k in MARGIN_CONDITIONS:
            good &= self.margins[k] >= spec.margin * self.scales[k]
        return good

    def relative_violation(self, spec: DesignSpec) -> Arr:
        """Sum of relative shortfalls (0 where ``ok``; large where anything is not finite): a
        penalty for an independent search."""
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            v = np.maximum(self.sampled - spec.sampled_limit, 0.0)
            if spec.drag_max_nms is not None:
                v = v + np.maximum(self.drag / spec.drag_max_nms - 1.0, 0.0)
            if spec.require_speed_ok:
                v = v + np.maximum(self.v_bound / spec.qdot_max - 1.0, 0.0)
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
    drag = drag_symmetric(s, sh, P, Ph, D, Dh, Kh, K0, d)
    Vb = V_bar_symmetric(spec, sh, Ph, Mh, kappa, om)
    v_b = speed_symmetric(spec, Vb, s, P)
    return Evaluation(margins, scales, K0, delta, kappa, om, p_prime, J, r_A, sampled, drag,
                      v_b)


def V0_symmetric(R: float, sigma_hat: Arr, P_hat: Arr, M_hat: Arr) -> Arr:
    """``certificate.worst_V0_theorem2`` for symmetric scalar gains: the worst V0 of a start at
    rest with ||q_m(0) - q_s(0)|| <= R, R^2 (sigma_hat^2 M_hat P_hat^2 + P_hat/2)."""
    return np.asarray(R * R * (sigma_hat * sigma_hat * M_hat * P_hat * P_hat + P_hat / 2.0),
                      float)


def V_bar_symmetric(spec: DesignSpec, sigma_hat: Arr, P_hat: Arr, M_hat: Arr, kappa: Arr,
                    omega: Arr) -> Arr:
    """``bounds.V_bar``: V0 (worst start of ``start_error_max_rad``) + tau2/(4 kappa omega),
    inf where kappa or omega is not positive."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        ok = (kappa > 0) & (omega > 0)
        out = V0_symmetric(spec.start_error_max_rad, sigma_hat, P_hat, M_hat) \
            + spec.tau2 / (4.0 * np.where(ok, kappa * omega, 1.0))
    return np.asarray(np.where(ok, out, np.inf), float)


def speed_symmetric(spec: DesignSpec, Vbar: Arr, sigma: Arr, P: Arr) -> Arr:
    """``bounds.speed_bound`` of either site: sqrt(2 Vbar (1/lambda_1 + sigma^2/P))."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        out = np.sqrt(2.0 * Vbar * (1.0 / spec.constants.lambda1 + sigma * sigma / P))
    return np.asarray(np.where(P > 0, out, np.inf), float)


def torque_symmetric(spec: DesignSpec, Vbar: Arr, K0: Arr, sigma: Arr, P: Arr, D: Arr) -> Arr:
    """The control-torque bound of the module doc with V up to ``Vbar``:
    sqrt(2 Vbar (K(vbar)^2/lambda_1 + P)) + D vbar."""
    v, k = spec.qdot_max, spec.constants
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        Kv = K0 + sigma * k.c * v * v
        return np.asarray(np.sqrt(2.0 * Vbar * (Kv * Kv / k.lambda1 + P)) + D * v, float)


def drag_symmetric(sigma: Arr, sigma_hat: Arr, P: Arr, P_hat: Arr, D: Arr, D_hat: Arr,
                   K_hat: Arr, K0: Arr, dbar: float) -> Arr:
    """``linear.drag_per_joint`` for symmetric scalar gains with both delays at ``dbar``,
    vectorised over designs (the tests check that the two agree):

        (K0 + D) + (1 + sigma K0/P) [2 A + 2 Ph dbar + P (K0 + D)/(sigma K0 + P)],
        A = (K_hat + D_hat)/(sigma_hat K_hat + 1)   (docs/theory.md, section 2).
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        A = (K_hat + D_hat) / (sigma_hat * K_hat + 1.0)
        slave = P * (K0 + D) / (sigma * K0 + P)
        return np.asarray(K0 + D + (1.0 + sigma * K0 / P) * (2.0 * A + 2.0 * P_hat * dbar
                                                             + slave), float)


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
                inv_z: Arr | float, omega_frac: Arr | float = 1.0) -> _Robot:
    """D at its Dbar minimum, omega from the sampled budget, alpha and the torque bound.

    ``inv_z`` is sigma_hat/zeta (0 in the relaxation). ``omega_frac`` in (0, 1] takes that
    fraction of the budget's omega: without a drag limit the whole budget is best (J is linear
    in omega), with one K0 (so omega) is traded against the drag. The sampled value is linear
    in K0, so any fraction keeps it within the limit.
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
    if not (isinstance(omega_frac, float) and omega_frac == 1.0):
        omega = omega * omega_frac
        K0 = sigma * lam2 + omega + kappa * lam2 / 2.0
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
