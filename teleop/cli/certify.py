"""``teleop certify SCENARIO``: check Theorem 2 (or 1) and the sampled loop, print the verdict.

Exit 0 when the scenario is certified (or claims no theorem) and its sampled loop is stable,
1 otherwise. ``teleop design`` prints its result with the same tables.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from teleop.lifecycle import EXIT_FAIL, EXIT_OK


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "NO"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x:.6g}"
    return str(x)


def cmd_certify(a: argparse.Namespace) -> int:
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    plan = make_plan(load_scenario(a.scenario))
    d = certificate_report(plan)
    if a.json:
        print(json.dumps(d, indent=2))
    else:
        print_certificate(plan, d)
    ok = (d["feasible"] or d["theorem"] == "none") and d["sampled_ok"]
    return EXIT_OK if ok else EXIT_FAIL


def certificate_report(plan: Any) -> dict[str, Any]:
    d: dict[str, Any] = plan.cert.to_dict()
    d["robot"] = {s: plan.constants[s].to_dict() for s in ("master", "slave")}
    d["robot"]["urdf"] = plan.robot.urdf_path
    d["robot"]["n"] = plan.n
    d["dbar"] = {"master_to_slave": plan.dbar["master"], "slave_to_master": plan.dbar["slave"]}
    d["controller"] = plan.gains.type
    d["gain_schedule"] = plan.gains.schedule
    d["control_rate_hz"] = plan.scenario.s.run.control_rate_hz
    return d


def print_certificate(plan: Any, d: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    cert = plan.cert
    sched = " (inertia-scheduled gains)" if plan.gains.schedule == "inertia" else ""
    con.print(f"[bold]{plan.scenario.name}[/]: {d['controller']}{sched} on {plan.robot.name} "
              f"(n={plan.n}), dbar m->s {plan.dbar['master']:.4g} s, s->m "
              f"{plan.dbar['slave']:.4g} s, {d['control_rate_hz']:.6g} Hz")
    rt = Table(title="robot constants (after margin)")
    for col in ("site", "lambda1", "lambda2", "c", "c_A", "c_M", "margin", "samples"):
        rt.add_column(col)
    for s in ("master", "slave"):
        k = plan.constants[s]
        rt.add_row(s, _fmt(k.lambda1), _fmt(k.lambda2), _fmt(k.c), _fmt(k.c_A), _fmt(k.c_M),
                   _fmt(k.margin), str(k.n_samples))
    con.print(rt)
    if cert.conditions:
        t = Table(title=f"Theorem {cert.theorem} conditions (margin = min eig of lhs - rhs)")
        for col in ("condition", "equation", "margin", "holds", "paper as printed", "holds"):
            t.add_column(col)
        for name, c in cert.conditions.items():
            cp = cert.conditions_paper.get(name)
            t.add_row(name, c.equation, _fmt(c.margin),
                      "yes" if c.holds else "[red]NO[/]",
                      _fmt(cp.margin) if cp else "-",
                      ("yes" if cp.holds else "[red]NO[/]") if cp else "-")
        con.print(t)
    st = Table(title="sets and rates")
    for col in ("quantity", "corrected", "paper as printed"):
        st.add_column(col)
    for name, a, b in (("delta", d["delta"], d["delta_paper"]),
                       ("kappa", d["kappa"], d["kappa_paper"]),
                       ("omega", d["omega"], d["omega"]), ("p'", d["p_prime"], d["p_prime"]),
                       ("V0", d["V0"], d["V0"]), ("r_I [rad]", d["r_I"], d["r_I_paper"]),
                       ("r_A [rad]", d["r_A"], d["r_A_paper"])):
        st.add_row(name, _fmt(a), _fmt(b))
    con.print(st)
    sm = Table(title="sampled loop (semi-implicit Euler, THEORY.md): value < 2")
    for col in ("site", "b [N m s]", "k [N m]", "lambda1", "qdot_max", "value", "ok"):
        sm.add_column(col)
    for s, c in cert.sampled.items():
        sm.add_row(s, _fmt(c.damping), _fmt(c.stiffness), _fmt(c.mass), _fmt(c.qdot_max),
                   _fmt(c.value), "yes" if c.ok else "[red]NO[/]")
    con.print(sm)
    if cert.speed is not None:
        sp = ", ".join(f"{k} {_fmt(c.v_bound)} vs {_fmt(c.qdot_max)} rad/s"
                       for k, c in cert.speed.items())
        con.print(f"speed premise (V's bound vs qdot_max): {sp}: "
                  + ("implied" if cert.speed_ok else "conditional (the run checks it)"))
        con.print(f"drag {_fmt(d['drag_nms'])} N m s/rad; r_I_tight {_fmt(d['r_I_tight'])}, "
                  f"r_A_tight {_fmt(d['r_A_tight'])}, r_lin {_fmt(d['r_lin'])} rad")
    for note in cert.notes:
        con.print(f"note: {note}")
    if cert.theorem != "none":
        failing = [f"{k} by {-c.margin:.3g}" for k, c in cert.conditions.items() if not c.holds]
        if cert.kappa <= 0:
            failing.append(f"delta = {cert.delta:.3g} (Ptil not positive definite)")
        verdict = "[green]FEASIBLE[/]" if cert.feasible else "[red]INFEASIBLE[/]: " + ", ".join(
            failing)
        con.print(f"Theorem {cert.theorem}: {verdict}")
        con.print("paper's conditions as printed: "
                  + ("accept" if cert.feasible_paper else "reject"))
    bad = [s for s, c in cert.sampled.items() if not c.ok]
    con.print("sampled loop: " + ("[green]stable[/]" if not bad else
                                  "[red]UNSTABLE[/] at " + ", ".join(bad)))


def register(sub: Any) -> None:
    c = sub.add_parser("certify", help="check Theorem 2 (or 1) and the sampled loop")
    c.add_argument("scenario")
    c.add_argument("--json", action="store_true")
    c.set_defaults(fn=cmd_certify)
