"""Stage 2 of the design: finite proxy gains at a fixed sigma_hat (step 10 of the doc of
``teleop.theory.design.problem``), in scale-free variables that stay smooth as sigma_hat -> 0."""

from __future__ import annotations

import math

import numpy as np

from teleop.theory.design.problem import (
    _SAFETY,
    Arr,
    DesignSpec,
    V_bar_symmetric,
    _delay_factor,
    _delta,
    _robot_side,
    _torque_slack,
    drag_symmetric,
    speed_symmetric,
    torque_symmetric,
)
from teleop.theory.design.relax import Relaxation, _relax_bounds, _slsqp

_REAL_CONSTRAINTS = ("Pbar", "delta>=kappa", "Ktil", "Q>0", "W", "P_hat>=P", "omega>0",
                     "torque", "drag", "speed")


def _real_params(spec: DesignSpec, sh: float | Arr, z: Arr, omega_frac: Arr | float = 1.0,
                 Mh_scale: Arr | float = 1.0, Kh_scale: Arr | float = 1.0) -> dict[str, Arr]:
    """All 15 parameters from the scale-free variables ``z`` (9, ...) at sigma_hat ``sh``.

    z = [log sigma, log P, log(mu/sigma - 1), log kappa, log b, logit r, logit W, log(zeta/sh)],
    b = sigma_hat W P_hat, r = sigma_hat/nu; M_hat = lambda_1 (module doc, step 10).
    ``omega_frac``: the fraction of the sampled budget's omega taken (``_robot_side``).
    The drag-limited design frees what only the sigma_hat -> 0 limit fixes: M_hat =
    ``Mh_scale`` lambda_1 and K_hat = ``Kh_scale`` times its Ktil maximiser (the drag's
    A = (K_hat + D_hat)/(sigma_hat K_hat + 1) depends on K_hat).
    """
    sigma, P = np.exp(z[0]), np.exp(z[1])
    mu = sigma * (1.0 + np.exp(z[2]))
    kappa, b = np.exp(z[3]), np.exp(z[4])
    r = 1.0 / (1.0 + np.exp(-z[5]))
    W = 1.0 / (1.0 + np.exp(-z[6]))
    zr = np.exp(z[7])
    Mh = np.full_like(sigma, spec.constants.lambda1) * Mh_scale
    m = _SAFETY * spec.margin
    d = spec.dbar_s
    lam2 = spec.constants.lambda2
    nu = sh / r
    Dh = 4.0 * (1.0 - W) / nu
    Ph = b / (sh * W)
    zeta = zr * sh
    rb = _robot_side(spec, sigma, P, mu, kappa, 1.0 / zr, omega_frac)
    Q = ((1.0 - m) * (1.0 - r) * Dh - sigma * lam2 / 2.0 - 1.5 / zr) / d
    f = _delay_factor(kappa, d)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = (1.0 - m) * Q / (2.0 * f * sh * Ph * Ph)
    Kh = (u - 1.0) / sh * Kh_scale
    return {"sigma": sigma, "sigma_hat": np.full_like(sigma, sh), "P": P, "P_hat": Ph,
            "D": rb.D, "D_hat": Dh, "K_hat": Kh, "M_hat": Mh, "Q": Q, "gamma": kappa, "mu": mu,
            "nu": nu, "zeta": zeta, "omega": rb.omega, "psi": kappa,
            # bookkeeping for the constraints
            "_u": u, "_alpha": rb.alpha, "_W": W, "_b": b, "_torque": rb.torque, "_K0": rb.K0,
            "_r": r, "_Kh_free": np.asarray(not (isinstance(Kh_scale, float)
                                                  and Kh_scale == 1.0))}


def _real_eval(spec: DesignSpec, sh: float, z: Arr) -> tuple[Arr, Arr]:
    return _real_cons(spec, sh, _real_params(spec, sh, z))


def _free_eval(spec: DesignSpec, w: Arr) -> tuple[Arr, Arr]:
    """``_real_eval`` with sigma_hat and the omega fraction free (the drag-limited design):
    w = [z (8), log sigma_hat, logit omega_frac, log Mh_scale, log Kh_scale]."""
    return _real_cons(spec, np.exp(w[8]), _free_params(spec, w))


def _free_params(spec: DesignSpec, w: Arr) -> dict[str, Arr]:
    return _real_params(spec, np.exp(w[8]), w[:8], 1.0 / (1.0 + np.exp(-w[9])),
                        np.exp(w[10]), np.exp(w[11]))


def _real_cons(spec: DesignSpec, sh: float | Arr, p: dict[str, Arr]) -> tuple[Arr, Arr]:
    """(-log J, constraints >= 0) of the parameters ``p`` (``_real_params``)."""
    m = _SAFETY * spec.margin
    sigma, P, mu, kappa = p["sigma"], p["P"], p["mu"], p["psi"]
    Ph, Mh, zeta = p["P_hat"], p["M_hat"], p["zeta"]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        g_pbar = 1.0 - (spec.constants.c + mu * p["D"]) / (4.0 * P) - m
        delta = _delta(p["_alpha"] / 1.0, sh * p["_W"], P, Ph)
        g_delta = delta / kappa - 1.0
        # Ktil / ((1 - m)/sigma_hat): u/2 - 1 - (zeta term + psi M_hat/2) sigma_hat/(1 - m)
        zt = sh * zeta * Mh * Mh * (Ph * Ph + P * P)
        if bool(p["_Kh_free"]):
            # Ktil as certify has it, relative to (1 - m)/sigma_hat like the closed form below:
            # (1 - m) K_hat - zeta term - delay term - psi M_hat/2 >= 0 puts the margin on
            # K_hat, the largest of Ktil's terms wherever it holds
            Kh = p["K_hat"]
            amp = sh * Kh + 1.0
            dl = _delay_factor(kappa, spec.dbar_s) * amp * amp * Ph * Ph / p["Q"]
            g_ktil = ((1.0 - m) * Kh - zt - dl - kappa * Mh / 2.0) * sh / (1.0 - m)
        else:  # K_hat at its Ktil maximiser (step 6)
            g_ktil = p["_u"] / 2.0 - 1.0 - (zt + kappa * Mh / 2.0) * sh / (1.0 - m)
        g_q = p["Q"] * spec.dbar_s / np.maximum(p["D_hat"], 1e-300)
        g_w = p["_W"] - m
        g_ph = np.log(Ph / P)
        g_omega = p["omega"] / np.maximum(np.abs(p["_K0"]), 1e-300)
        if spec.start_error_max_rad > 0 or spec.require_speed_ok:
            # V0 of the worst start raises V's bound, which the torque and speed bounds use
            Vb = V_bar_symmetric(spec, p["sigma_hat"], Ph, Mh, kappa, p["omega"])
            torque = torque_symmetric(spec, Vb, p["_K0"], sigma, P, p["D"])
            g_torque = _torque_slack(spec, np.where(np.isfinite(torque), torque, 1e300),
                                     sigma)
            v_b = speed_symmetric(spec, Vb, sigma, P)
            g_speed = np.log(spec.qdot_max * (1.0 - 1e-6) / np.where(v_b > 0, v_b, 1e-300)) \
                if spec.require_speed_ok else np.ones_like(sigma)
        else:
            g_torque = _torque_slack(spec, p["_torque"], sigma)
            g_speed = np.ones_like(sigma)
        if spec.drag_max_nms is None:
            g_drag = np.ones_like(sigma)
        else:
            drag = drag_symmetric(sigma, p["sigma_hat"], P, Ph, p["D"], p["D_hat"], p["K_hat"],
                                  p["_K0"], spec.dbar_s)
            # in logs: a drag of 1e10 times the limit must not drown the other violations
            # (1e-6 inside the limit, so that SLSQP's tolerance cannot cross it)
            g_drag = np.log(spec.drag_max_nms * (1.0 - 1e-6) / np.where(drag > 0, drag, 1e-300))
        obj = -(np.log(np.where(p["omega"] > 0, p["omega"], 1e-300)) + np.log(P)
                + np.log(kappa))
    cons = np.stack(np.broadcast_arrays(g_pbar, g_delta, g_ktil, g_q, g_w, g_ph, g_omega,
                                        g_torque, g_drag, g_speed))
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
