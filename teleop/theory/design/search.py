"""The public design: stage 1, then stage 2 scanned and bisected over sigma_hat, the infeasibility
explanations, and the searches built on it (the torque floor, the minimal rate)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import NonlinearConstraint, differential_evolution, minimize

from teleop.net.roles import SITES, Site
from teleop.theory.certificate import CertificateInputs
from teleop.theory.constants import RobotConstants
from teleop.theory.design.problem import (
    _SAFETY,
    PARAM_NAMES,
    Arr,
    DesignSpec,
    _robot_side,
    drag_symmetric,
    evaluate,
)
from teleop.theory.design.realize import (
    _REAL_CONSTRAINTS,
    _free_eval,
    _free_params,
    _real_bounds,
    _real_params,
    _real_start,
    _realize,
)
from teleop.theory.design.relax import (
    Relaxation,
    _relax_bounds,
    _relax_eval,
    _relax_solve,
    _relax_unpack,
    _slsqp,
    relaxation,
)
from teleop.theory.gains import Gains, SiteGains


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
    """What ``certify`` needs for the designed scenario (default start: q0 = 0 at both sites;
    V0 of the worst start within ``start_error_max_rad`` when it is positive)."""
    both: dict[Site, RobotConstants] = {"master": spec.constants, "slave": spec.constants}
    return CertificateInputs(
        constants=both, dbar={"master": spec.dbar_s, "slave": spec.dbar_s},
        tau_h_max=spec.tau_h_max, tau_e_max=spec.tau_e_max,
        q0={"master": np.zeros(n), "slave": np.zeros(n)}, dt_s=spec.dt_s,
        qdot_max={"master": spec.qdot_max, "slave": spec.qdot_max},
        start_error_max=spec.start_error_max_rad if spec.start_error_max_rad > 0 else None)


def design(spec: DesignSpec, *, seed: int = 0, explain: bool = True) -> Design:
    """Stage 1 (the supremum), then stage 2 (finite gains within ``eps`` of it); the free
    search (``_design_drag``) where the constraints need it. ``explain=False`` skips the
    search for the floor of an infeasible drag limit."""
    _check_spec(spec)
    rx = relaxation(spec, seed=seed)
    if not rx.feasible:
        binding, msg = _explain_infeasible(spec, rx)
        return Design(False, spec, {}, math.nan, math.inf, rx, binding, msg)
    if spec.free_search:
        return _design_drag(spec, rx, seed, explain)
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


def _free_bounds(spec: DesignSpec, rx: Relaxation) -> list[tuple[float, float]]:
    """Stage 2's bounds, then log sigma_hat (from 1e4 down to 1e-20 of the unit alpha/P of
    the drag-free optimum), the logit of the omega fraction, log M_hat/lambda_1 and log of
    K_hat over its Ktil maximiser."""
    unit = math.log((rx.kappa / 2.0) / rx.P)
    return [*_real_bounds(spec), (unit - 46.0, unit + 9.3), (-12.0, 12.0), (-13.8, 5.0),
            (-12.0, 3.0)]


def _de_slsqp(ev: Callable[[Arr], tuple[Arr, Arr]], bounds: list[tuple[float, float]],
              seed: int) -> Arr | None:
    """DE on ``bounds`` with the constraints of ``ev`` (vectorised: (obj, cons >= 0)), then
    SLSQP from its four best members; the best feasible point (None if none is)."""
    def fobj(w: Arr) -> Arr:
        return ev(w)[0]

    def fcon(w: Arr) -> Arr:
        return ev(w)[1]

    de = differential_evolution(fobj, bounds, constraints=NonlinearConstraint(fcon, 0.0, np.inf),
                                seed=seed, popsize=20, maxiter=600, tol=1e-10, atol=0.0,
                                polish=False, vectorized=True, updating="deferred", init="sobol")
    pop = np.asarray(de.population, float)
    viol = np.sum(np.maximum(-fcon(pop.T), 0.0), axis=0)
    order = np.lexsort((np.asarray(de.population_energies, float), viol))
    best: tuple[float, Arr] | None = None
    for i in order[:4]:
        for w in (_slsqp_vec(ev, pop[i], bounds), pop[i]):
            f, c = ev(w)
            if float(np.min(c)) >= -1e-10 and math.isfinite(float(f)) \
                    and (best is None or float(f) < best[0]):
                best = (float(f), w)
    return None if best is None else best[1]


def _slsqp_vec(ev: Callable[[Arr], tuple[Arr, Arr]], x0: Arr,
               bounds: list[tuple[float, float]]) -> Arr:
    """SLSQP whose forward-difference gradients take one vectorised call of ``ev`` each
    (the point and its n neighbours as columns), not n + 1 scalar ones."""
    n = len(x0)
    cache: dict[bytes, tuple[Arr, Arr]] = {}

    def jac(x: Arr) -> tuple[Arr, Arr]:
        key = np.asarray(x, float).tobytes()
        if key not in cache:
            h = 1e-7 * np.maximum(1.0, np.abs(x))
            X = x[:, None] + np.concatenate([np.zeros((n, 1)), np.diag(h)], axis=1)
            f, c = ev(X)
            cache.clear()
            cache[key] = ((f[1:] - f[0]) / h, ((c[:, 1:] - c[:, :1]) / h[None, :]))
        return cache[key]

    r = minimize(lambda x: float(ev(x)[0]), x0, jac=lambda x: jac(x)[0], method="SLSQP",
                 bounds=bounds, constraints=[{"type": "ineq", "fun": lambda x: ev(x)[1],
                                              "jac": lambda x: jac(x)[1]}],
                 options={"maxiter": 800, "ftol": 1e-13})
    return np.asarray(r.x, float)


def _design_drag(spec: DesignSpec, rx: Relaxation, seed: int, explain: bool = True) -> Design:
    """Minimise r_A subject to Theorem 2, the sampled loop, the torque limit (V0 of the worst
    start included), ``drag_nms <= drag_max_nms`` and, if required, the speed bound V
    implies within qdot_max (speed_ok).

    The drag-free optimum asks for an infinitely stiff proxy (sigma_hat -> 0, step 10 of the
    problem's doc), whose drag is infinite, and for the whole sampled budget in K0, which the
    operator feels as K0 + D. So sigma_hat and the share of the budget taken become variables
    of stage 2, with M_hat and K_hat (which the drag-free limit fixes), and one search (DE,
    then SLSQP) runs over all twelve. ``rx`` (the drag-free
    supremum) still bounds the result.
    """
    bounds = _free_bounds(spec, rx)
    drag_i = _REAL_CONSTRAINTS.index("drag")

    def ev(w: Arr) -> tuple[Arr, Arr]:
        return _free_eval(spec, w)

    w = _de_slsqp(ev, bounds, seed)
    if w is None and not explain:
        return Design(False, spec, {}, math.nan, math.inf, rx, [], "infeasible")
    if w is None and spec.drag_max_nms is None:
        return Design(False, spec, {}, math.nan, math.inf, rx, ["speed"],
                      "infeasible: no design meets the speed bound with the other conditions")
    if w is None:
        least, w_least = _min_drag_point(spec, seed=seed)
        if w_least is not None and spec.drag_max_nms is not None \
                and least <= spec.drag_max_nms and float(np.min(ev(w_least)[1])) >= -1e-10:
            # a limit just above the floor leaves a sliver the r_A search can miss; the
            # least-drag design meets every condition, so it is the answer there
            w = w_least
    if w is None:
        if not math.isfinite(least):  # the others fail without the drag: name them
            binding, msg = _explain_infeasible(replace(spec, drag_max_nms=None), rx)
            return Design(False, spec, {}, math.nan, math.inf, rx, binding, msg)
        msg = (f"infeasible: drag_nms <= {spec.drag_max_nms:g} N m s/rad cannot be met; "
               f"the least drag of designs meeting every other condition is "
               f"{least:.4g} N m s/rad")
        return Design(False, spec, {}, math.nan, math.inf, rx, ["drag"], msg)
    p = _free_params(spec, w)
    gains = {k: float(p[k]) for k in PARAM_NAMES}
    e = evaluate(spec, np.array([[gains[k]] for k in PARAM_NAMES]))
    notes = [f"r_A_supremum is the drag-free supremum: the drag limit costs "
             f"{float(e.r_A[0]) / rx.r_A - 1.0:.3g} of it"]
    if not bool(e.ok(spec)[0]):
        notes.append("internal check: a margin is short (see the certificate)")
    cons = ev(w)[1]
    binding = [n for n, c in zip(_REAL_CONSTRAINTS, cons, strict=True) if c < 1e-6]
    binding = [f"drag (drag_nms <= {spec.drag_max_nms:g} N m s/rad)" if n == "drag" else n
               for n in binding]
    if spec.drag_max_nms is not None and cons[drag_i] >= 1e-6:
        notes.append("the drag limit does not bind")
    return Design(True, spec, gains, float(e.J[0]), float(e.r_A[0]), rx, binding,
                  f"feasible: r_A = {float(e.r_A[0]):.6g} rad with drag "
                  f"{float(e.drag[0]):.4g} N m s/rad", 0, notes)


def min_drag(spec: DesignSpec, *, seed: int = 0) -> float:
    """The least drag_nms over designs meeting every condition but the drag limit (inf if
    there is none): the floor that an infeasible ``drag_max_nms`` is reported against."""
    return _min_drag_point(spec, seed=seed)[0]


def _min_drag_point(spec: DesignSpec, *, seed: int = 0) -> tuple[float, Arr | None]:
    """``min_drag`` and the search variables of the design reaching it (None if none)."""
    free = replace(spec, drag_max_nms=None, require_speed_ok=False)
    rx = relaxation(free, seed=seed)
    if not rx.feasible:
        return math.inf, None
    bounds = _free_bounds(free, rx)

    def ev(w: Arr) -> tuple[Arr, Arr]:
        p = _free_params(free, w)
        d = drag_symmetric(p["sigma"], p["sigma_hat"], p["P"], p["P_hat"], p["D"], p["D_hat"],
                           p["K_hat"], p["_K0"], free.dbar_s)
        obj = np.log(np.where(np.isfinite(d) & (d > 0), d, 1e300))
        return np.asarray(obj, float), _free_eval(free, w)[1]

    w = _de_slsqp(ev, bounds, seed)
    return (math.inf, None) if w is None else (math.exp(float(ev(w)[0])), w)


def _check_spec(spec: DesignSpec) -> None:
    bad = []
    for name in ("dbar_s", "rate_hz", "qdot_max"):
        v = getattr(spec, name)
        if not (math.isfinite(v) and v > 0):
            bad.append(f"{name} = {v!r} must be positive")
    for name in ("tau_h_max", "tau_e_max", "gravity_max_nm", "start_error_max_rad"):
        v = getattr(spec, name)
        if not (math.isfinite(v) and v >= 0):
            bad.append(f"{name} = {v!r} must be >= 0")
    if spec.tau2 <= 0:
        bad.append("tau_h_max and tau_e_max are both 0: r_A = 0 for any gains")
    if spec.drag_max_nms is not None and not (math.isfinite(spec.drag_max_nms)
                                              and spec.drag_max_nms > 0):
        bad.append(f"drag_max_nms = {spec.drag_max_nms!r} must be a finite number > 0")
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
