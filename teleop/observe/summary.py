"""The run summary: errors, theoretical bounds, violations, delay, network, timing, digest.

Computed from the joint view (master and slave telemetry joined by tick) and the plan alone, so
the live summary of ``teleop run`` and one recomputed from a recording agree. ``build_summary``
is the one assembly of a run's summary: the launcher feeds it what the sites and the middleman
reported (``teleop.observe.collect``), ``teleop summarize RUN.rrd`` what the recording kept
(``teleop.recording.reader``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from teleop.observe.telemetry import Arr, JointView
from teleop.observe.verdict import broken_premises, certified_bound_broken, with_divergence
from teleop.plan import Plan
from teleop.theory.lyapunov import V_theorem1, V_theorem2

#: slack on V(t) <= bound: V is evaluated at ticks and V2 by a rectangle rule
V_REL_TOL = 1e-6


def lyapunov_series(view: JointView, plan: Plan) -> Arr | None:
    g = plan.gains
    m, s = view.master, view.slave
    if g.type == "didi":
        return V_theorem2(g, q_m=m["q"], qd_m=m["qd"], qh_m=m["qh"], qhd_m=m["qhd"], M_m=m["M"],
                          q_s=s["q"], qd_s=s["qd"], qh_s=s["qh"], qhd_s=s["qhd"], M_s=s["M"],
                          V2_m=m["V2"], V2_s=s["V2"])
    if g.type == "didi-direct":
        return V_theorem1(g, q_m=m["q"], qd_m=m["qd"], M_m=m["M"], q_s=s["q"], qd_s=s["qd"],
                          M_s=s["M"])
    return None


def bound_series(view: JointView, plan: Plan) -> dict[str, Arr]:
    """V's bound (eq. 61) and the error envelope at every tick, with the S_I / S_A radii."""
    cert = plan.cert
    t = view.t
    if cert.theorem == "none":
        inf = np.full(len(t), math.inf)
        return {"V_bound": inf, "envelope": inf}
    V_bound = cert.V_bound_series(t)
    return {"V_bound": V_bound, "envelope": np.sqrt(cert.envelope_factor * V_bound)}


def digest(view: JointView) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(view.master.tick, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(view.master["q"], dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(view.slave["q"], dtype="<f8").tobytes())
    return h.hexdigest()


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _stats(a: Arr) -> dict[str, float | None]:
    if len(a) == 0:
        return {"mean_s": None, "p99_s": None, "max_s": None}
    return {"mean_s": float(np.mean(a)), "p99_s": float(np.percentile(a, 99)),
            "max_s": float(np.max(a))}


def summarize(view: JointView, plan: Plan, *, network: dict[str, Any] | None = None,
              timing: dict[str, Any] | None = None, clock: str | None = None,
              seed: int | None = None) -> dict[str, Any]:
    sc = plan.scenario.s
    cert = plan.cert
    t = view.t
    err = view.error_norm()
    release = sc.operator.release_s
    dt = plan.dt_s
    if release is not None:
        after = err[t >= release - 1e-12]
        before = (t >= release - 1.0 - 1e-12) & (t < release - 1e-12)
    else:
        after = np.zeros(0)
        before = t >= (t[-1] if len(t) else 0) - 1.0 + dt / 2 if len(t) else np.zeros(0, bool)
    steady = err[before] if np.any(before) else err[-1:]
    V = lyapunov_series(view, plan)
    b = bound_series(view, plan)
    tol = 1e-9
    env_ticks = int(np.sum(err > b["envelope"] * (1 + tol) + 1e-12))
    env_tight_ticks = int(np.sum(err ** 2 > cert.w_tight * b["V_bound"] * (1 + tol) + 1e-12))
    outside_SI = int(np.sum(err > cert.r_I * (1 + tol) + 1e-12)) if math.isfinite(cert.r_I) else 0
    V_over = 0 if V is None else int(np.sum(V > b["V_bound"] * (1 + V_REL_TOL) + 1e-12))
    m, s = view.master, view.slave
    out: dict[str, Any] = {
        "scenario": plan.scenario.name,
        "controller": plan.gains.type,
        "clock": clock or sc.run.clock,
        "seed": sc.run.seed if seed is None else seed,
        "duration_s": float(len(t) * dt),
        "control_rate_hz": sc.run.control_rate_hz,
        "ticks": int(len(t)),
        "error": {
            "max": float(np.max(err)) if len(err) else None,
            "rms": float(np.sqrt(np.mean(err ** 2))) if len(err) else None,
            "final": float(err[-1]) if len(err) else None,
            "initial": float(err[0]) if len(err) else None,
            "steady": float(np.max(steady)) if len(steady) else None,
            "max_after_release": float(np.max(after)) if len(after) else None,
        },
        "bounds": {
            "feasible": cert.feasible, "feasible_paper": cert.feasible_paper,
            "sampled_ok": cert.sampled_ok, "kappa": _f(cert.kappa), "V0": _f(cert.V0),
            "r_I": _f(cert.r_I), "r_A": _f(cert.r_A),
            "r_I_paper": _f(cert.r_I_paper), "r_A_paper": _f(cert.r_A_paper),
            "r_I_tight": _f(cert.r_I_tight), "r_A_tight": _f(cert.r_A_tight),
            "r_lin": None if cert.r_lin is None else _f(cert.r_lin),
            "speed_ok": cert.speed_ok,
            "drag_nms": None if cert.drag_nms is None else _f(cert.drag_nms),
        },
        "violations": {
            "envelope_ticks": env_ticks,
            "outside_S_I_ticks": outside_SI,
            "V_over_bound_ticks": V_over,
            "age_over_dbar_ticks": int(np.sum(_age_over(m, plan, "slave"))
                                       + np.sum(_age_over(s, plan, "master"))),
            "tau_h_over_bound_ticks": int(np.sum(m["tau_ext_norm"]
                                                 > sc.operator.tau_max_nm * (1 + 1e-9))),
            "tau_e_over_bound_ticks": int(np.sum(s["tau_ext_norm"]
                                                 > sc.environment.tau_max_nm * (1 + 1e-9))),
            "saturated_ticks": int(np.sum(m["saturated"]) + np.sum(s["saturated"])),
            "speed_over_bound_ticks": int(np.sum(m["speed_over"]) + np.sum(s["speed_over"])),
            "joint_limit_ticks": int(np.sum(m["joint_limit"]) + np.sum(s["joint_limit"])),
            "envelope_tight_ticks": env_tight_ticks,
            # information, not a premise: the URDF's own per-joint limits (PyBullet no longer
            # clamps at them, teleop.robot.arm)
            "velocity_limit_ticks": int(np.sum(_over_urdf_speed(m, plan))
                                        + np.sum(_over_urdf_speed(s, plan))),
        },
        "torque": {
            "tau_h_max_norm": float(np.max(m["tau_ext_norm"])) if len(t) else None,
            "tau_e_max_norm": float(np.max(s["tau_ext_norm"])) if len(t) else None,
            "tau_h_bound": sc.operator.tau_max_nm,
            "tau_e_bound": sc.environment.tau_max_nm,
        },
        "delay": {
            # age at use of what the slave receives is the master-to-slave delay
            "master_to_slave": _stats(s["age_s"]),
            "slave_to_master": _stats(m["age_s"]),
        },
        "network": network or {},
        "timing": timing or {},
        "V": {"max": _f(float(np.max(V))) if V is not None and len(V) else None,
              "max_ratio_to_bound": _f(float(np.max(V / b["V_bound"])))
              if V is not None and len(V) else None},
        "missing_ticks": view.missing_ticks,
        "trajectory_digest": digest(view),
    }
    out["certified_bound_broken"] = certified_bound_broken(view, plan, err, V, b["V_bound"])
    out["broken_premises"] = broken_premises(out["violations"], plan,
                                             int(np.sum(m["hold"]) + np.sum(s["hold"])))
    return out


def _over_urdf_speed(tr: Any, plan: Plan) -> Arr:
    """Ticks where some joint's |q'| exceeds the URDF's velocity limit (a limit of 0: none)."""
    lim = np.asarray(plan.robot.qdot_max, float)
    lim = np.where(lim > 0, lim, np.inf)
    return np.asarray(np.any(np.abs(tr["qd"]) > lim * (1 + 1e-9), axis=1))


def _age_over(recv: Any, plan: Plan, sender: str) -> Arr:
    """Ticks where the held sample's age reaches past dbar before the next tick."""
    dbar = plan.dbar["master" if sender == "master" else "slave"]
    return np.asarray(recv["age_s"] + plan.dt_s > dbar * (1 + 1e-9) + 1e-12)


def build_summary(plan: Plan, view: JointView, *, network: Mapping[str, Any],
                  timing: Mapping[str, Any], safe_hold: Mapping[str, Any] | None,
                  sites_complete: bool | None, missing_fields: Mapping[str, Any] | None = None,
                  clock: str | None = None, seed: int | None = None,
                  divergence: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A run's summary: ``summarize`` and how complete the run and its telemetry are.

    ``divergence``: where the run diverged (``verdict.divergence_of``): it ended after that
    tick, so the ticks expected are those up to it (one site's rows past it are no gap).

    ``sites_complete``: the sites' own word that they ran every tick (None where nobody kept
    it: a recording without the live summary). ``missing_fields``: per site, the fields whose
    samples are missing among the ticks it has (a partial recording).
    """
    out = summarize(view, plan, network=dict(network), timing=dict(timing), clock=clock,
                    seed=seed)
    if safe_hold is not None:
        out["safe_hold"] = dict(safe_hold)
        # a hold the sites report counts even where its ticks' telemetry is missing
        held = sum(int((h or {}).get("ticks") or 0) for h in safe_hold.values())
        if held and "safe_hold" not in out["broken_premises"]:
            out["broken_premises"] = broken_premises(out["violations"], plan, held)
    # the sites ran every tick; the telemetry can still have gaps (a peer frozen past the
    # lease is disconnected, and what it published meanwhile is gone): say so, by how much
    out["sites_complete"] = sites_complete
    n_expected = plan.scenario.s.run.n_ticks
    out["telemetry_missing_ticks"] = max(0, n_expected - len(view.t)) + view.missing_ticks
    with_divergence(out, divergence)
    if divergence is not None:
        out["telemetry_missing_ticks"] = max(0, int(divergence["tick"]) + 1 - len(view.t))
    # a diverged run is whole when its telemetry is, up to the tick it ended after
    out["complete"] = (sites_complete is not False or divergence is not None) \
        and out["telemetry_missing_ticks"] == 0 \
        and not any(missing_fields.values() if missing_fields else ())
    return out
