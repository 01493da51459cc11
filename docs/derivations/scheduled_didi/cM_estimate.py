"""Estimate the Christoffel bounds used by the inertia-scheduled certificate (derivation.md, Sec. 1).

Gamma_kjl = 1/2 (dM_kj/dq_l + dM_kl/dq_j - dM_jl/dq_k) by central differences of M (eps 1e-6),
C(q, x)_kj = sum_l Gamma_kjl x_l.  For a trilinear form T(z, y, x) = sum Gamma_kjl z_k y_j x_l the
bounds are spectral norms of the transformed tensor (M^{-1/2} on the slots that carry an M-norm):

  c      : |z' C(q,x) y| <= c ||z|| ||x|| ||y||                     (THEORY.md's c, reference)
  c_A    : ||C(q,x) y||_{M^{-1}} <= c_A ||x|| ||y||         (z in M^-1... i.e. s-slot M-weighted)
  c_M    : ||C(q,x) y||_{M^{-1}} <= c_M ||x|| ||y||_M       (dimensionless: the chosen definition)
  c_B    : ||C(q,x) y||_{M^{-1}} <= c_B ||x||_M ||y||_M

Method: uniform samples of q in the joint box; per sample the trilinear spectral norm by the
higher-order power method (alternating maximisation, several starts, the value kept is an exact
SVD norm at the final x so it is attained); then Nelder-Mead refinement over q of the per-q norm
from the worst samples; margin applied outward (x 1.1) like c.  Inner estimates + margin.
Usage: python3 cM_estimate.py  -> prints JSON and writes out/cM.json
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np
from scipy.optimize import minimize

EPS = 1e-6
HERE = os.path.dirname(os.path.abspath(__file__))


def christoffel(Mf, q):
    n = len(q)
    dM = np.empty((n, n, n))
    for l in range(n):
        qp = q.copy(); qp[l] += EPS
        qm = q.copy(); qm[l] -= EPS
        dM[:, :, l] = (Mf(qp) - Mf(qm)) / (2 * EPS)
    # Gamma[k,j,l] = 1/2 (dM_kj/dq_l + dM_kl/dq_j - dM_jl/dq_k), dM[k,j,l] = dM_kj/dq_l
    return 0.5 * (dM + np.swapaxes(dM, 1, 2) - np.einsum("jlk->kjl", dM))


def msqrt_inv(M):
    w, U = np.linalg.eigh(M)
    return (U / np.sqrt(w)) @ U.T


def trinorm(T, rng, starts=8, iters=60):
    """max_{|z|=|y|=|x|=1} sum T_kjl z_k y_j x_l (attained value)."""
    n = T.shape[0]
    best = 0.0
    G = T.reshape(n * n, n)
    x0 = np.linalg.eigh(G.T @ G)[1][:, -1]
    for s in range(starts):
        x = x0 if s == 0 else rng.standard_normal(n)
        x /= np.linalg.norm(x)
        for _ in range(iters):
            A = T @ x
            U, S, Vt = np.linalg.svd(A)
            z, y = U[:, 0], Vt[0]
            x = np.einsum("kjl,k,j->l", T, z, y)
            x /= max(np.linalg.norm(x), 1e-300)
        best = max(best, float(np.linalg.svd(T @ x, compute_uv=False)[0]))
    return best


def transformed(G, M, xM, yM):
    """Tensor of the form with z -> M^{-1/2} z, and x, y -> M^{-1/2} if xM, yM (M-norm slots)."""
    R = msqrt_inv(M)
    T = np.einsum("ak,kjl->ajl", R, G)
    if yM:
        T = np.einsum("ajl,jb->abl", T, R)
    if xM:
        T = np.einsum("abl,lc->abc", T, R)
    return T


VARIANTS = {"c": None, "c_A": (False, False), "c_M": (False, True), "c_B": (True, True)}


def per_q(Mf, q, rng):
    M = Mf(q)
    G = christoffel(Mf, q)
    out = {}
    for name, v in VARIANTS.items():
        T = G if v is None else transformed(G, M, *v)
        out[name] = trinorm(T, rng)
    ev = np.linalg.eigvalsh(M)
    out["lam1"], out["lam2"] = ev[0], ev[-1]
    return out


def estimate(Mf, lo, hi, n_samples=400, refine=4, seed=0, margin=0.10):
    rng = np.random.default_rng(seed)
    Q = rng.uniform(lo, hi, size=(n_samples, len(lo)))
    rows = [per_q(Mf, q, rng) for q in Q]
    res = {}
    for name in list(VARIANTS) + ["lam1", "lam2"]:
        vals = np.array([r[name] for r in rows])
        if name == "lam1":
            res["raw_" + name] = float(vals.min()); continue
        if name == "lam2":
            res["raw_" + name] = float(vals.max()); continue
        best = float(vals.max())
        for i in np.argsort(-vals)[:refine]:
            f = lambda qq: -per_q_one(Mf, np.clip(qq, lo, hi), name, rng)
            r = minimize(f, Q[i], method="Nelder-Mead",
                         options={"maxiter": 300, "xatol": 1e-4, "fatol": 1e-10})
            best = max(best, -f(r.x))
        res["raw_" + name] = best
        res[name] = best * (1 + margin)
        res["sample_median_" + name] = float(np.median(vals))
    res["lam1"] = res["raw_lam1"] / (1 + margin)
    res["lam2"] = res["raw_lam2"] * (1 + margin)
    res["n_samples"], res["refine"], res["seed"], res["margin"] = n_samples, refine, seed, margin
    return res


def per_q_one(Mf, q, name, rng):
    M = Mf(q)
    G = christoffel(Mf, q)
    v = VARIANTS[name]
    T = G if v is None else transformed(G, M, *v)
    return trinorm(T, rng, starts=4, iters=40)


# ---------------------------------------------------------------- robots
def planar2_params():
    # strongly different links: heavy proximal, light distal
    return dict(m1=5.0, l1=0.8, lc1=0.4, I1=0.5, m2=0.5, lc2=0.4, I2=0.005)


def planar2_M(q, p=None):
    p = p or planar2_params()
    a = p["I1"] + p["I2"] + p["m1"] * p["lc1"] ** 2 + p["m2"] * (p["l1"] ** 2 + p["lc2"] ** 2)
    b = p["m2"] * p["l1"] * p["lc2"]
    d = p["I2"] + p["m2"] * p["lc2"] ** 2
    c2 = np.cos(q[1])
    return np.array([[a + 2 * b * c2, d + b * c2], [d + b * c2, d]])


def iiwa_M_fn():
    import pybullet as p
    import pybullet_data
    cid = p.connect(p.DIRECT)
    path = os.path.join(pybullet_data.getDataPath(), "kuka_iiwa/model.urdf")
    b = p.loadURDF(path, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                   physicsClientId=cid)
    n = p.getNumJoints(b, physicsClientId=cid)
    lo = np.array([p.getJointInfo(b, j, physicsClientId=cid)[8] for j in range(n)])
    hi = np.array([p.getJointInfo(b, j, physicsClientId=cid)[9] for j in range(n)])

    def Mf(q):
        return np.array(p.calculateMassMatrix(b, [float(v) for v in q], physicsClientId=cid))
    return Mf, lo, hi


if __name__ == "__main__":
    ns = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    out = {}
    out["planar2"] = estimate(planar2_M, np.array([-np.pi, -np.pi]), np.array([np.pi, np.pi]),
                              n_samples=200, refine=4)
    Mf, lo, hi = iiwa_M_fn()
    out["iiwa"] = estimate(Mf, lo, hi, n_samples=ns, refine=4)
    os.makedirs(os.path.join(HERE, "out"), exist_ok=True)
    with open(os.path.join(HERE, "out", "cM.json"), "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out, indent=1))
