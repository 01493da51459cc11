"""Extra cases for 5c: more starts on 'all conditions', and Dbar dropped with P lowered to what the
remaining conditions allow (so that the dropped condition is the only thing that protects)."""
import json, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import planar_sys as ps, sched
import dissipation_check as dc
con = ps.constants("A"); g0 = ps.default_gains(con)
out = {}
cases = {
    "Dbar dropped: D = D_M = 0, P = 1 (all other conditions hold)": (dict(g0, D=0.0, DM=0.0, P=1.0), 4),
    "same gains but Dbar restored (D, D_M as certified), P = 1": (dict(g0, P=1.0), 4),
    "all conditions (more starts)": (g0, 8),
}
for name, (g, n) in cases.items():
    c = sched.certify(g, con, dc.DBAR, 2.0, 1e-3, 2.0, sched=True)
    S = ps.System(g, con, dc.DBAR)
    kappa = c["kappa"] if c["kappa"] > 0 else g0["gamma"]
    best, _ = dc.search(S, kappa, g["omega"], n, 11)
    out[name] = dict(max_R=best, feasible=c["feasible"], kappa=kappa, delta=c["delta"],
                     failing=[k for k, v in c["margins"].items() if v < 0])
    print(f"{name:60s} max R = {best:+.4g}  feasible={c['feasible']} kappa={kappa:.4g} delta={c['delta']:.4g} failing={out[name]['failing']}", flush=True)
json.dump(out, open(os.path.join(ps.HERE, "out", "dissipation_extra.json"), "w"), indent=1, default=float)
