"""5c: a constructed counterexample for 'Dbar dropped' (D = D_M = 0, P = 1, every other condition
holds, claimed kappa = 1): robot i has eps along the heavy eigenvector u of M(q), s = a eps
(a = -sigma^2 m/(2 (omega + (psi - kappa) m/2)), the maximiser of the robot part of F),
proxies at rest with zero history, no inputs.  F > 0 there.  Same state with the certified gains:
F <= 0."""
import math, os, sys
import numpy as np
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import planar_sys as ps, sched, dissipation_check as dc
con = ps.constants("A"); g0 = ps.default_gains(con)
for name, g in (("Dbar dropped (D = D_M = 0, P = 1)", dict(g0, D=0.0, DM=0.0, P=1.0)),
                ("certified gains", g0),
                ("Dbar restored, P = 1 (Pbar fails)", dict(g0, P=1.0))):
    S = ps.System(g, con, dc.DBAR)
    I0, I1 = dc.gl_weights(g["gamma"], dc.DBAR, dc.KP)
    best = -np.inf
    for q2 in np.linspace(-math.pi, math.pi, 13):
        q = np.array([0.3, q2]); Mq = ps.M(q); w, U = np.linalg.eigh(Mq); u = U[:, -1]; m = w[-1]
        for amp in (1e-3, 1e-2, 1e-1):
            for a in np.linspace(-6, 0, 61):
                eps = amp * u; s = a * eps; v = s - g["sigma"] * eps
                z = np.zeros(16 + 4 * dc.KP + 6)
                z[0:2] = q; z[2:4] = q  # both robots same configuration
                z[4:6] = v; z[6:8] = v  # both moving the same way
                z[8:10] = eps; z[10:12] = eps  # proxy errors (qh = q - eps), proxies at rest
                z[-6:-4] = -50.0  # delays ~ 0
                r = dc.F_ratio(z, S, 1.0, g["omega"], I0, I1, dc.DBAR)
                best = max(best, r)
    c = sched.certify(g, con, dc.DBAR, 2.0, 1e-3, 2.0, sched=True)
    print(f"{name:40s} max R over the constructed family = {best:+.4f}   failing={[k for k, x in c['margins'].items() if x < 0]}")
