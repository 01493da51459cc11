"""``teleop design``: gains that minimise r_A for a robot, a delay bound, the agents and a rate.

The search itself is ``teleop.theory.design`` (pure numpy / scipy); this module reads the robot
(constants, the default speed bound, the gravity bound for ``--torque-max``), writes the scenario,
rebuilds its ``Plan`` exactly as ``teleop certify`` does and prints that certificate.

Exit codes: 0 a design was found and its scenario certifies (feasible and sampled loop stable);
1 no design meets the conditions (the message names the binding condition); 2 bad arguments.
With ``--target-r-a`` the lowest rate reaching the target is reported as well; not reaching it at
``--rate`` is reported, not an error (the best design at ``--rate`` is still written).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from teleop.errors import ConfigError, TeleopError

if TYPE_CHECKING:
    from teleop.theory.design import Design, DesignSpec
    from teleop.theory.design.scheduled import ScheduledDesign
# teleop.theory.design (scipy.optimize: ~0.3-1.3 s) is imported where it is used: every other
# command parses this one's flags too (issue 15, start-up)

#: the scenario loader's limit on control_rate_hz
RATE_MAX_HZ = 20000.0
#: samples of the joint box for the gravity bound of --torque-max, and its outward margin
GRAVITY_SAMPLES = 4000
GRAVITY_MARGIN = 0.10


def register(sub: Any) -> None:
    p = sub.add_parser(
        "design", help="search the didi gains that minimise r_A (Theorem 2 + sampled loop)",
        description="Minimise r_A = sqrt(3 tau2 / (2 p' kappa omega)) over the didi gains "
                    "subject to Theorem 2 (corrected) with margins and the sampled-loop check; "
                    "print the certificate and write a scenario that `teleop certify` accepts.")
    p.add_argument("--robot", required=True, metavar="URDF",
                   help="shipped name (planar2, kuka_iiwa, franka_panda) or URDF path")
    p.add_argument("--delay-max", required=True, type=float, metavar="S",
                   help="delay bound dbar (s), both directions")
    p.add_argument("--tau-h", required=True, type=float, metavar="NM",
                   help="bound on ||tau_h|| (operator, N m)")
    p.add_argument("--tau-e", required=True, type=float, metavar="NM",
                   help="bound on ||tau_e|| (environment, N m)")
    p.add_argument("--rate", required=True, type=float, metavar="HZ", help="control rate (Hz)")
    p.add_argument("--qdot-max", type=float, metavar="RAD_S", default=None,
                   help="speed bound ||q'|| of the sampled-loop check "
                        "(default: the norm of the URDF joint velocity limits)")
    p.add_argument("--torque-max", type=float, metavar="NM", default=None,
                   help="per-joint actuator limit: the certified torque bound plus gravity "
                        "must stay within it (also written to robot.torque_max_nm)")
    p.add_argument("--drag-max", type=float, metavar="NMS", default=None,
                   help="bound on drag_nms, the free-motion drag the operator feels "
                        "(N m s/rad; docs/theory.md, section 2): r_A is minimised subject "
                        "to it (default: no bound, the stiffest proxy)")
    p.add_argument("--start-error-max", type=float, metavar="RAD", default=0.5,
                   help="certify every start at rest in the joint box with "
                        "||q_m(0) - q_s(0)|| <= RAD (V0 of the worst; written to "
                        "robot.start_error_max_rad; default 0.5, 0: equal starts only)")
    p.add_argument("--gain-schedule", choices=("none", "inertia"), default="none",
                   help='"inertia": design the inertia-scheduled didi (docs/theory.md, '
                        "section 8; K and D scale with M(q)); default none, the paper's gains")
    p.add_argument("--target-r-a", type=float, metavar="RAD", default=None,
                   help="also report the lowest control rate at which r_A reaches this")
    p.add_argument("--eps", type=float, default=1e-4,
                   help="accepted relative loss of p' kappa omega against the supremum "
                        "(larger: milder proxy gains; default 1e-4)")
    p.add_argument("--margin", type=float, default=1e-3,
                   help="relative margin on every Theorem 2 condition (default 1e-3)")
    p.add_argument("--sampled-margin", type=float, default=0.02,
                   help="sampled-loop value <= 2 (1 - this), relative (default 0.02: "
                        "value <= 1.96)")
    p.add_argument("--seed", type=int, default=0, help="seed of the global search")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", metavar="SCENARIO.toml", default=None,
                   help="write the scenario here (default: print it, or put it in the JSON)")
    p.set_defaults(fn=cmd_design)


def _positive(name: str, v: float | None, *, allow_zero: bool = False) -> None:
    if v is None:
        return
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ConfigError(f"{name} = {v!r}: must be a finite number "
                          + (">= 0" if allow_zero else "> 0"))


def _check_args(a: argparse.Namespace) -> None:
    _positive("--delay-max", a.delay_max)
    _positive("--tau-h", a.tau_h, allow_zero=True)
    _positive("--tau-e", a.tau_e, allow_zero=True)
    _positive("--rate", a.rate)
    _positive("--qdot-max", a.qdot_max)
    _positive("--torque-max", a.torque_max)
    _positive("--target-r-a", a.target_r_a)
    _positive("--drag-max", a.drag_max)
    _positive("--start-error-max", a.start_error_max, allow_zero=True)
    if a.tau_h == 0 and a.tau_e == 0:
        raise ConfigError("--tau-h and --tau-e are both 0: r_A = 0 for any gains; "
                          "give the bounds of the operator and environment torques")
    if a.rate > RATE_MAX_HZ:
        raise ConfigError(f"--rate = {a.rate:g}: the scenario allows at most {RATE_MAX_HZ:g} Hz")
    if a.delay_max < 1.0 / a.rate - 1e-12:
        raise ConfigError(f"--delay-max = {a.delay_max:g} s is below one control period "
                          f"({1.0 / a.rate:g} s at {a.rate:g} Hz): the held sample's age alone "
                          f"reaches one period")
    for name, v in (("--eps", a.eps), ("--margin", a.margin),
                    ("--sampled-margin", a.sampled_margin)):
        if not (math.isfinite(v) and 0 <= v < 0.5):
            raise ConfigError(f"{name} = {v!r}: must be in [0, 0.5)")


def _robot_facts(urdf: str, need_gravity: bool) -> tuple[int, float, float, str, float]:
    """(n, default speed bound, gravity bound, robot name, the joint box's diagonal) from the
    URDF."""
    from teleop.robot.arm import Robot
    from teleop.theory.constants import sampling_box

    with Robot(urdf, gravity=True) as rb:
        n = rb.n
        vbar = float(np.linalg.norm(rb.qdot_max))
        g_max = 0.0
        if need_gravity:
            lo, hi = sampling_box(rb.joint_lower, rb.joint_upper)
            rng = np.random.default_rng(0)
            for q in rng.uniform(lo, hi, size=(GRAVITY_SAMPLES, n)):
                g_max = max(g_max, float(np.max(np.abs(rb.gravity(q)))))
            g_max *= 1.0 + GRAVITY_MARGIN
        diag = float(np.linalg.norm(np.asarray(rb.joint_upper) - np.asarray(rb.joint_lower)))
        return n, vbar, g_max, rb.name, diag


def scenario_text(d: Design, urdf: str, *, note: str = "") -> str:
    from teleop.theory.design import PARAM_NAMES

    """The designed scenario (gains in full precision; K0 left to its default minimum)."""
    s = d.spec
    lines = [
        "# Designed by `teleop design`: symmetric scalar didi gains (both sites, every joint)",
        f"# minimising r_A = {d.r_A!r} rad (supremum {d.relaxation.r_A!r} rad).",
        "# K0 is left out: its default sigma lambda2 + omega + psi lambda2/2 is what was designed.",
    ]
    if s.drag_max_nms is not None:
        lines.append(f"# subject to drag_nms <= {float(s.drag_max_nms)!r} N m s/rad.")
    if note:
        lines.append(f"# {note}")
    lines += ["", "[run]", f"control_rate_hz = {float(s.rate_hz)!r}", "", "[robot]",
              f"urdf = {json.dumps(urdf)}", f"qdot_max_rad_s = {float(s.qdot_max)!r}"]
    if s.start_error_max_rad > 0:
        lines.append(f"start_error_max_rad = {float(s.start_error_max_rad)!r}")
    if s.torque_max_nm is not None:
        lines.append(f"torque_max_nm = {float(s.torque_max_nm)!r}")
    lines += ["", "[controller]", 'type = "didi"']
    lines += [f"{k} = {float(d.gains[k])!r}" for k in PARAM_NAMES]
    lines += ["", "[network]", f"delay_max_s = {float(s.dbar_s)!r}", "",
              "[operator]", f"tau_max_nm = {float(s.tau_h_max)!r}", "",
              "[environment]", f"tau_max_nm = {float(s.tau_e_max)!r}", ""]
    return "\n".join(lines)


def _urdf_for_scenario(spec: str) -> str:
    """A shipped name stays a name; a file becomes an absolute path (valid from any folder)."""
    from teleop.robot.arm import SHIPPED, resolve_urdf

    return spec if spec in SHIPPED else str(resolve_urdf(spec))


def cmd_design(a: argparse.Namespace) -> int:
    from teleop.cli.certify import certificate_report, print_certificate
    from teleop.robot.constants import constants_for
    from teleop.theory.design import DesignSpec, min_rate_for

    _check_args(a)
    t0 = time.perf_counter()
    urdf = _urdf_for_scenario(a.robot)
    n, vbar_default, g_max, robot_name, diag = _robot_facts(urdf, a.torque_max is not None)
    if math.isfinite(diag) and a.start_error_max > diag:
        raise ConfigError(f"--start-error-max = {a.start_error_max:g} rad exceeds the joint "
                          f"box's diagonal ({diag:.6g} rad)")
    vbar = vbar_default if a.qdot_max is None else float(a.qdot_max)
    k = constants_for(urdf)
    if a.gain_schedule == "inertia":
        if a.target_r_a is not None or a.torque_max is not None:
            raise ConfigError("--target-r-a and --torque-max are not supported with "
                              "--gain-schedule inertia")
        return _cmd_design_scheduled(a, urdf, robot_name, n, vbar, k, t0)
    spec = DesignSpec(constants=k, dbar_s=a.delay_max, tau_h_max=a.tau_h, tau_e_max=a.tau_e,
                      rate_hz=a.rate, qdot_max=vbar, torque_max_nm=a.torque_max,
                      gravity_max_nm=g_max, margin=a.margin, sampled_margin=a.sampled_margin,
                      eps=a.eps, drag_max_nms=a.drag_max,
                      start_error_max_rad=a.start_error_max)
    try:
        d, speed_note = _design_with_speed(spec, a.seed)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    t_design = time.perf_counter() - t0
    out: dict[str, Any] = {
        "feasible": d.feasible, "robot": robot_name, "urdf": urdf, "n": n,
        "rate_hz": a.rate, "dbar_s": a.delay_max, "tau_h_max_nm": a.tau_h,
        "tau_e_max_nm": a.tau_e, "qdot_max_rad_s": vbar, "torque_max_nm": a.torque_max,
        "drag_max_nms": a.drag_max,
        "gravity_max_nm": g_max if a.torque_max is not None else None,
        "constants": k.to_dict(), "margin": a.margin, "sampled_limit": spec.sampled_limit,
        "eps": a.eps, "message": d.message, "binding": d.binding,
        "r_A_supremum": d.relaxation.r_A if d.feasible else None,
        "design_time_s": t_design, "notes": list(d.notes) + ([speed_note] if speed_note else []),
        "start_error_max_rad": a.start_error_max,
        "speed_constraint": speed_note is None and d.feasible,
    }
    if not d.feasible:
        out.update({"r_A": None, "r_I": None, "kappa": None, "omega": None,
                    "p_prime": None, "gains": None})
        if a.target_r_a is not None:
            out["target_r_a"] = a.target_r_a
            out["min_rate_hz"] = _fin(min_rate_for(spec, a.target_r_a, seed=a.seed))
        if a.json:
            print(json.dumps(out, indent=2))
        else:
            print(f"teleop design: {d.message}")
            print("binding: " + ", ".join(d.binding))
            if a.target_r_a is not None:
                print(f"target r_A = {a.target_r_a:g} rad needs at least "
                      f"{_rate_text(out['min_rate_hz'])}")
        return 1

    text = scenario_text(d, urdf)
    path = Path(a.out) if a.out else None
    plan = _certified_plan(text, path, k)
    cert = plan.cert
    report = certificate_report(plan)
    out.update({
        "r_A": cert.r_A, "r_I": cert.r_I, "kappa": cert.kappa, "delta": cert.delta,
        "omega": cert.omega, "p_prime": cert.p_prime, "V0": cert.V0, "tau2": cert.tau2,
        "gap_to_supremum": d.gap, "gains": dict(d.gains),
        "K0": cert.K0["master"][0],
        "sampled": {s: {"value": c.value, "limit": spec.sampled_limit, "ok": c.ok,
                        "damping": c.damping, "stiffness": c.stiffness, "mass": c.mass}
                    for s, c in cert.sampled.items()},
        "condition_margins": {kk: c.margin for kk, c in cert.conditions.items()},
        "condition_relative_margins": {kk: c.margin / c.scale if c.scale > 0 else None
                                       for kk, c in cert.conditions.items()},
        "out": str(path) if path else None,
    })
    if a.target_r_a is not None:
        rate = min_rate_for(spec, a.target_r_a, seed=a.seed)
        out["target_r_a"] = a.target_r_a
        out["target_met"] = bool(cert.r_A <= a.target_r_a)
        out["min_rate_hz"] = _fin(rate)
        out["min_rate_within_scenario_limit"] = bool(rate <= RATE_MAX_HZ)
    out["total_time_s"] = time.perf_counter() - t0
    if a.json:
        out["scenario_toml"] = text
        out["certificate"] = report
        print(json.dumps(out, indent=2))
        return 0
    print_certificate(plan, report)
    _print_design(out)
    _print_scenario(text, path)
    return 0



def _certified_plan(text: str, path: Path | None, k: Any) -> Any:
    """The designed scenario's plan, certified exactly as ``teleop certify`` computes it (the
    design's closed forms and the certificate must agree), written to ``path`` if given."""
    from teleop.plan import make_plan
    from teleop.scenario import parse_scenario

    plan = make_plan(parse_scenario(text, source=str(path or "designed scenario"), path=path),
                     constants={"master": k, "slave": k})
    cert = plan.cert
    if not (cert.feasible and cert.sampled_ok):
        raise TeleopError("internal: the designed gains do not pass the certificate "
                          f"(feasible {cert.feasible}, sampled {cert.sampled_ok})")
    if path is not None:
        try:
            path.write_text(text)
        except OSError as e:
            raise ConfigError(f"--out {path}: cannot write: {e}") from None
    return plan

def _design_with_speed(spec: DesignSpec, seed: int) -> tuple[Design, str | None]:
    """The design with speed_ok as a constraint, jointly with the others, where it can be met;
    else the design without it and a note that the sampled verdict is conditional."""
    from teleop.theory.design import design

    d = design(replace(spec, require_speed_ok=True), seed=seed, explain=False)
    if d.feasible:
        return d, None
    return design(spec, seed=seed), (
        "speed_ok cannot be met jointly with the other constraints: the speed bound V implies "
        f"exceeds qdot_max = {spec.qdot_max:g} rad/s for every design found, so the sampled "
        "verdict is conditional (stable while ||q'|| <= qdot_max, which the run checks)")


def _fin(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _rate_text(r: float | None) -> str:
    if r is None:
        return "no rate up to 1e9 Hz"
    extra = "" if r <= RATE_MAX_HZ else f" (above the scenario limit {RATE_MAX_HZ:g} Hz)"
    return f"{r:.6g} Hz{extra}"


def _print_design(o: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    from teleop.theory.design import PARAM_NAMES

    con = Console()
    t = Table(title="designed gains (symmetric: both sites, every joint)")
    t.add_column("gain")
    t.add_column("value")
    for k in PARAM_NAMES:
        t.add_row(k, f"{o['gains'][k]!r}")
    t.add_row("K0 (default)", f"{o['K0']!r}")
    con.print(t)
    con.print(f"r_A = {o['r_A']:.6g} rad (supremum {o['r_A_supremum']:.6g} rad, "
              f"gap {o['gap_to_supremum']:.2e}); r_I = {o['r_I']:.6g} rad; kappa = "
              f"{o['kappa']:.6g}, omega = {o['omega']:.6g}, p' = {o['p_prime']:.6g}")
    con.print("binding: " + "; ".join(o["binding"]))
    for note in o["notes"]:
        con.print(f"note: {note}")
    if "target_r_a" in o:
        met = "met" if o["target_met"] else "NOT met"
        con.print(f"target r_A = {o['target_r_a']:g} rad: {met} at {o['rate_hz']:g} Hz "
                  f"(best {o['r_A']:.6g} rad); lowest rate reaching it: "
                  f"{_rate_text(o['min_rate_hz'])}")
    con.print(f"design time {o['design_time_s']:.2f} s")


def scheduled_scenario_text(d: ScheduledDesign, urdf: str) -> str:
    """The designed inertia-scheduled scenario (gains in full precision)."""
    from teleop.theory.design import PARAM_NAMES
    from teleop.theory.design.scheduled import SCHED_NAMES

    s = d.spec
    lines = [
        "# Designed by `teleop design --gain-schedule inertia`: symmetric scalar didi gains",
        "# scheduled with each robot's M(q) (docs/theory.md, section 8), both sites, every joint,",
        f"# minimising r_A = {d.r_A!r} rad.",
    ]
    if s.drag_max_nms is not None:
        lines.append(f"# subject to drag_nms <= {float(s.drag_max_nms)!r} N m s/rad.")
    lines += ["", "[run]", f"control_rate_hz = {float(s.rate_hz)!r}", "", "[robot]",
              f"urdf = {json.dumps(urdf)}", f"qdot_max_rad_s = {float(s.qdot_max)!r}"]
    if s.start_error_max_rad > 0:
        lines.append(f"start_error_max_rad = {float(s.start_error_max_rad)!r}")
    lines += ["", "[controller]", 'type = "didi"', 'gain_schedule = "inertia"']
    lines += [f"{k} = {float(d.gains[k])!r}" for k in (*PARAM_NAMES, *SCHED_NAMES)]
    lines += ["", "[network]", f"delay_max_s = {float(s.dbar_s)!r}", "",
              "[operator]", f"tau_max_nm = {float(s.tau_h_max)!r}", "",
              "[environment]", f"tau_max_nm = {float(s.tau_e_max)!r}", ""]
    return "\n".join(lines)


def _cmd_design_scheduled(a: argparse.Namespace, urdf: str, robot_name: str, n: int,
                          vbar: float, k: Any, t0: float) -> int:
    """``teleop design --gain-schedule inertia``: the search of ``design.scheduled``, then the
    scenario's certificate, exactly as ``teleop certify`` computes it."""
    from teleop.cli.certify import certificate_report, print_certificate
    from teleop.theory.design import DesignSpec
    from teleop.theory.design.scheduled import design_scheduled

    spec = DesignSpec(constants=k, dbar_s=a.delay_max, tau_h_max=a.tau_h, tau_e_max=a.tau_e,
                      rate_hz=a.rate, qdot_max=vbar, margin=a.margin,
                      sampled_margin=a.sampled_margin, eps=a.eps, drag_max_nms=a.drag_max,
                      start_error_max_rad=a.start_error_max)
    try:
        d = design_scheduled(spec, seed=a.seed)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    out: dict[str, Any] = {
        "feasible": d.feasible, "gain_schedule": "inertia", "robot": robot_name, "urdf": urdf,
        "n": n, "rate_hz": a.rate, "dbar_s": a.delay_max, "tau_h_max_nm": a.tau_h,
        "tau_e_max_nm": a.tau_e, "qdot_max_rad_s": vbar, "drag_max_nms": a.drag_max,
        "constants": k.to_dict(), "margin": a.margin, "sampled_limit": spec.sampled_limit,
        "message": d.message, "binding": d.binding, "notes": list(d.notes),
        "start_error_max_rad": a.start_error_max,
        "design_time_s": time.perf_counter() - t0,
    }
    if not d.feasible:
        out.update({"r_A": None, "gains": None})
        if a.json:
            print(json.dumps(out, indent=2))
        else:
            print(f"teleop design: {d.message}")
        return 1
    text = scheduled_scenario_text(d, urdf)
    path = Path(a.out) if a.out else None
    plan = _certified_plan(text, path, k)
    cert = plan.cert
    if not cert.speed_ok:
        out["notes"].append(
            "the speed bound V implies exceeds qdot_max: the sampled verdict is conditional "
            "(stable while ||q'|| <= qdot_max, which the run checks)")
    out.update({
        "r_A": cert.r_A, "r_I": cert.r_I, "kappa": cert.kappa, "delta": cert.delta,
        "omega": cert.omega, "p_prime": cert.p_prime, "V0": cert.V0, "tau2": cert.tau2,
        "r_A_tight": cert.r_A_tight, "drag_nms": cert.drag_nms, "speed_ok": cert.speed_ok,
        "gains": dict(d.gains),
        "condition_margins": {kk: c.margin for kk, c in cert.conditions.items()},
        "out": str(path) if path else None, "total_time_s": time.perf_counter() - t0,
    })
    if a.json:
        out["scenario_toml"] = text
        out["certificate"] = certificate_report(plan)
        print(json.dumps(out, indent=2))
        return 0
    print_certificate(plan, certificate_report(plan))
    print(f"r_A = {cert.r_A:.6g} rad; kappa = {cert.kappa:.6g}, omega = {cert.omega:.6g}, "
          f"p' = {cert.p_prime:.6g}; drag {cert.drag_nms:.6g} N m s/rad")
    for note in out["notes"]:
        print(f"note: {note}")
    _print_scenario(text, path)
    return 0


def _print_scenario(text: str, path: Path | None) -> None:
    """The designed scenario on the console, or where ``--out`` wrote it."""
    if path is None:
        print("\n# ---- scenario (use --out FILE to write it) ----")
        print(text)
    else:
        print(f"scenario written to {path}")
