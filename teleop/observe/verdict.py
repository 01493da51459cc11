"""Whether a run kept the certificate's promise (issue 11, item 6: a broken promise is loud).

Two answers, kept apart because they mean different things:

- ``certified_bound_broken``: a bound the certificate proves (the error envelope, V under eq. 61,
  the invariant set S_I, and the speed bound when V's bound implies the sampled check's speed
  premise) was exceeded by more than ``BROKEN_REL_TOL``. ``None`` when the run was not certified
  (a baseline, or a failing certificate run with ``--allow-uncertified``): nothing was promised.
- ``broken_premises``: which of the certificate's premises did not hold in the run. A bound that
  breaks while a premise is broken is the premise's fault; one that breaks with every premise
  held is the certificate's (``certificate_failed``: ``teleop run`` exits 1).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from teleop.observe.telemetry import Arr, JointView
from teleop.plan import Plan

#: relative slack before a certified bound counts as broken: V is evaluated at ticks, V2 by a
#: rectangle rule, and the radii come from floating-point algebra
BROKEN_REL_TOL = 1e-6
#: the premises, in the order the summary lists them (interface: the names never change)
PREMISES = ("age", "tau_h", "tau_e", "saturation", "speed", "joint_limit", "safe_hold")


def is_certified(plan: Plan) -> bool:
    """What a run must have to be refused without ``--allow-uncertified`` (flags.check_certified):
    a theorem whose conditions hold and a sampled check that passes."""
    cert = plan.cert
    return cert.theorem != "none" and cert.feasible and cert.sampled_ok


def _over(x: Arr, bound: Arr | float) -> Arr:
    """Over the bound beyond the tolerance; a value that is not a number (a state gone
    non-finite) is over every bound, where ``x > bound`` would say it holds."""
    return np.asarray(~(x <= np.asarray(bound) * (1 + BROKEN_REL_TOL) + 1e-12))


def certified_bound_broken(view: JointView, plan: Plan, err: Arr, V: Arr | None,
                           V_bound: Arr) -> bool | None:
    """Any certified bound over its value beyond the tolerance on any tick (None: uncertified).
    The envelope is the tight one (``w_tight``, docs/theory.md 4): it lies inside the loose one,
    so it breaks first."""
    if not is_certified(plan):
        return None
    cert = plan.cert
    broken = bool(np.any(_over(err ** 2, cert.w_tight * V_bound)))
    if V is not None:
        broken |= bool(np.any(_over(V, V_bound)))
    if np.isfinite(cert.r_I):
        broken |= bool(np.any(_over(err, cert.r_I)))
    if cert.speed_ok is True:
        # V's bound implies ||q_i'|| <= v_bound_i <= qdot_max: going over qdot_max breaks it
        for tr in (view.master, view.slave):
            broken |= bool(np.any(_over(np.linalg.norm(tr["qd"], axis=1),
                                        plan.vbar[tr.site])))
    return broken


def broken_premises(violations: Mapping[str, int], plan: Plan, hold_ticks: int) -> list[str]:
    """The premises that broke, from the summary's violation counts and the safe-hold ticks.
    Speed is a premise only while the sampled verdict is conditional on it; otherwise it is a
    bound (``certified_bound_broken``)."""
    v = violations
    hit = {
        "age": v["age_over_dbar_ticks"],
        "tau_h": v["tau_h_over_bound_ticks"],
        "tau_e": v["tau_e_over_bound_ticks"],
        "saturation": v["saturated_ticks"],
        "speed": v["speed_over_bound_ticks"] if plan.cert.sampled_conditional else 0,
        "joint_limit": v["joint_limit_ticks"],
        "safe_hold": hold_ticks,
    }
    return [p for p in PREMISES if hit[p]]


def divergence_of(finals: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
    """The earliest divergence the sites' final reports name (``{site, tick, reason}``), or
    None: a diverging run ends after that tick, both sites together (teleop.site.process)."""
    found = [f["diverged"] for f in finals.values()
             if isinstance(f, Mapping) and isinstance(f.get("diverged"), Mapping)]
    if not found:
        return None
    d = min(found, key=lambda x: (int(x.get("tick", 0)), str(x.get("site", ""))))
    return {"site": d.get("site"), "tick": int(d.get("tick", 0)), "reason": d.get("reason")}


def with_divergence(summary: dict[str, Any], divergence: Mapping[str, Any] | None) -> None:
    """The summary's ``diverged`` (bool) and ``divergence`` (which site, which tick, why). The
    diverging tick counts as a broken certified bound: a certified run that diverged broke
    its bound, whatever the telemetry of that tick shows (issue 11, item 5); the exit code
    then follows ``certificate_failed``."""
    summary["diverged"] = divergence is not None
    summary["divergence"] = dict(divergence) if divergence is not None else None
    if divergence is not None and summary.get("certified_bound_broken") is False:
        summary["certified_bound_broken"] = True


def certificate_failed(summary: Mapping[str, Any]) -> bool:
    """A certified bound broke while every premise held: the certificate itself was wrong
    (``teleop run`` exits 1; ``teleop sweep`` records the run as a result)."""
    return summary.get("certified_bound_broken") is True and not summary.get("broken_premises")
