"""Spectral radius of the exact step matrix for the 5d scheduled iiwa design itself (its own eta),
at random q in the box and random v with ||v|| = vbar and ||v|| = 0 (sampled_check.step_matrix)."""
import json, sys, os
import numpy as np
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cM_estimate import iiwa_M_fn
from sampled_check import step_matrix
d = json.load(open(sys.argv[1])); g = d["scheduled"]["gains"]; cK = d["constants"]["cK"]; vbar = d["vbar"]
Mf, lo, hi = iiwa_M_fn(); rng = np.random.default_rng(3)
r0 = []; rv = []
for i in range(200):
    q = rng.uniform(lo, hi); M = Mf(q)
    r0.append(max(abs(np.linalg.eigvals(step_matrix(M, g, cK, np.zeros(7), 1e-3)))))
    v = rng.standard_normal(7); v *= vbar / np.linalg.norm(v)
    rv.append(max(abs(np.linalg.eigvals(step_matrix(M, g, cK, v, 1e-3)))))
print("max spectral radius v=0: %.6f   ||v||=vbar: %.6f  (S(vbar) = %.4f)" % (max(r0), max(rv), d["scheduled"]["cert"]["sampled"]))
