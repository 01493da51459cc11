"""Stage 1 of the design: the relaxation, a rigorous supremum of p' kappa omega (steps 1-9 of
``teleop.theory.design.problem``'s doc)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import NonlinearConstraint, differential_evolution, minimize

from teleop.theory.design.problem import (
    _SAFETY,
    Arr,
    DesignSpec,
    _delay_factor,
    _kappa_proxy_cap,
    _P_bounds,
    _robot_side,
    _sigma_max,
    _torque_slack,
)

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
