"""Robot constants of the certificate (THEORY.md, "Plant"): lambda_1, lambda_2, c, c_A, c_M.

- `lambda1`, `lambda2`: min / max eigenvalue of `M(q)` over the joint box (P.1).
- `c`: a bound with `||C(q, x) y|| <= c ||x|| ||y||` (P.3), where `C(q, x)_kj = sum_l Gamma_kjl x_l`
  is the Christoffel matrix (the one with `M' - 2C` skew, P.2), so
  `c = sup_q sup_{||x||=1} ||C(q, x)||_2 = sup_q max_{|x|=|y|=|z|=1} sum_kjl Gamma_kjl z_k y_j x_l`:
  the spectral norm of the 3-tensor `Gamma(q)` as a trilinear form.
- `c_A`, `c_M` (the inertia-scheduled certificate, docs/theory.md section 8): bounds of the
  Christoffel term in the M-weighted norms, `||C(q, x) y||_{M^-1} <= c_A ||x|| ||y||` and
  `||C(q, x) y||_{M^-1} <= c_M ||x|| ||y||_M`, i.e. the same trilinear norm of
  `M^-1/2 Gamma` (z slot transformed; units sqrt(kg m^2)) and of `M^-1/2 Gamma M^-1/2` (z and y
  slots; dimensionless, per radian). The schedule and its certificate use `c_A`; `c_M` is
  reported as the dimensionless diagnostic (`c_A <= sqrt(lambda_2) c_M`).

Method (pure numpy + scipy; no simulator here, `M` comes in as a callable):
1. Sample `q` uniformly in the joint box (`np.random.default_rng(seed)`; joints without a finite
   limit are sampled over [-pi, pi]). At each sample compute `eig M(q)` and `Gamma(q)` by central
   differences of `M` (eps 1e-6, `2 n` evaluations of `M`).
2. `c(q)`: alternating maximisation of the trilinear form (higher-order power method): with `x`
   fixed, power steps on `C(q, x)` give its top singular pair `(z, y)`; then
   `x <- normalise(sum_kj Gamma_kjl z_k y_j)`. Each step can only increase the form, so it climbs
   to a local maximum; `N_STARTS` starts per sample (one HOSVD, the rest random), vectorised
   over samples. The value kept is the exact `||C(q, x)||_2` (an SVD) at the final `x`, so it
   is always attained.
3. Local refinement: from the `refine` worst samples for each of lambda_1 (min), lambda_2 (max)
   and c (max), L-BFGS-B within the joint box (for c jointly over `q` and `x`); for c_A and
   c_M, Nelder-Mead jointly over `q` (clipped to the box) and `x` from their `refine` worst
   samples (the value is an exact SVD norm at the point reached, so it is attained).
Every number is attained at some `q` in the box, so the raw values are inner estimates of the true
extremes: `lambda1 = raw_lambda1 / (1 + margin)`, `lambda2 = raw_lambda2 (1 + margin)`,
`c = raw_c (1 + margin)` (and `c_A`, `c_M` likewise) are what the certificate uses.

For serial arms `M` does not depend on `q_1`; the sampler still varies it (it costs nothing
and needs no assumption about the chain).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
MassMatrixFn = Callable[[FloatArray], FloatArray]

FD_EPS = 1e-6  # central-difference step of M for the Christoffel symbols (FACTS.md: skew to 2e-16)
# Starts and steps of the trilinear maximisation per sample. Against 64 starts x 400 steps on 300
# iiwa / panda samples, 8 x 40 fell short by > 1e-3 (relative) at no sample and by 3.5e-2 at
# most; 4 starts missed the best local maximum by > 1e-3 at 2-3 % of samples. The refinement
# then climbs from the worst samples.
N_STARTS = 8
N_ITERS = 40
_TINY = 1e-300


@dataclass(frozen=True)
class RobotConstants:
    """Constants of one robot over its joint box. The un-prefixed fields include the margin."""

    lambda1: float
    lambda2: float
    c: float
    n_samples: int
    seed: int
    margin: float
    raw_lambda1: float
    raw_lambda2: float
    raw_c: float
    # the inertia schedule's constants (module doc); nan where not estimated
    c_A: float = math.nan
    c_M: float = math.nan
    raw_c_A: float = math.nan
    raw_c_M: float = math.nan

    def to_dict(self) -> dict[str, float | int]:
        return dict(asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotConstants:
        return cls(
            lambda1=float(d["lambda1"]),
            lambda2=float(d["lambda2"]),
            c=float(d["c"]),
            n_samples=int(d["n_samples"]),
            seed=int(d["seed"]),
            margin=float(d["margin"]),
            raw_lambda1=float(d["raw_lambda1"]),
            raw_lambda2=float(d["raw_lambda2"]),
            raw_c=float(d["raw_c"]),
            c_A=float(d.get("c_A", math.nan)),
            c_M=float(d.get("c_M", math.nan)),
            raw_c_A=float(d.get("raw_c_A", math.nan)),
            raw_c_M=float(d.get("raw_c_M", math.nan)),
        )

    @classmethod
    def from_raw(
        cls,
        raw_lambda1: float,
        raw_lambda2: float,
        raw_c: float,
        *,
        n_samples: int,
        seed: int,
        margin: float,
        raw_c_A: float = math.nan,
        raw_c_M: float = math.nan,
    ) -> RobotConstants:
        """Apply the margin: lambda_1 shrinks, lambda_2, c, c_A and c_M grow (all outward)."""
        return cls(
            lambda1=raw_lambda1 / (1.0 + margin),
            lambda2=raw_lambda2 * (1.0 + margin),
            c=raw_c * (1.0 + margin),
            n_samples=n_samples,
            seed=seed,
            margin=margin,
            raw_lambda1=raw_lambda1,
            raw_lambda2=raw_lambda2,
            raw_c=raw_c,
            c_A=raw_c_A * (1.0 + margin),
            c_M=raw_c_M * (1.0 + margin),
            raw_c_A=raw_c_A,
            raw_c_M=raw_c_M,
        )


def inv_sqrt(M: FloatArray) -> FloatArray:
    """`M^-1/2` of a symmetric positive definite matrix (or a stack of them), by `eigh`."""
    w, V = np.linalg.eigh(M)
    return np.asarray((V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2), np.float64)


def weighted_christoffel(Gamma: FloatArray, M: FloatArray, *, both: bool) -> FloatArray:
    """`Gt_ajl = sum_k (M^-1/2)_ak Gamma_kjl` (``both=False``: the tensor of c_A), and with
    ``both=True`` also the y slot: `sum_kj (M^-1/2)_ak Gamma_kjl (M^-1/2)_jb` (c_M). Stacks
    (..., n, n, n) with (..., n, n)."""
    R = inv_sqrt(M)
    G = np.einsum("...ak,...kjl->...ajl", R, Gamma)
    if both:
        G = np.einsum("...ajl,...jb->...abl", G, R)
    return np.asarray(G, np.float64)


def weighted_c_at(mass_matrix: MassMatrixFn, q: FloatArray, x: FloatArray, *,
                  both: bool) -> float:
    """`||M^-1/2 C(q, x/|x|) [M^-1/2]||_2` at one point: the value c_A (c_M) maximises."""
    nx = float(np.linalg.norm(x))
    if nx < 1e-12:
        return 0.0
    G = weighted_christoffel(christoffel_tensor(mass_matrix, q), mass_matrix(q), both=both)
    return float(np.linalg.norm(christoffel_matrix(G, x / nx), 2))


def mass_matrix_derivatives(
    mass_matrix: MassMatrixFn, q: FloatArray, eps: float = FD_EPS
) -> FloatArray:
    """`dM[k, j, l] = dM_kj / dq_l` by central differences (2 n evaluations of M)."""
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[0]
    dM = np.empty((n, n, n))
    qp = q.copy()
    for l in range(n):
        qp[l] = q[l] + eps
        Mp = mass_matrix(qp)
        qp[l] = q[l] - eps
        Mm = mass_matrix(qp)
        qp[l] = q[l]
        dM[:, :, l] = (Mp - Mm) / (2.0 * eps)
    return dM


def christoffel_from_derivatives(dM: FloatArray) -> FloatArray:
    """`Gamma_kjl = 1/2 (dM_kj/dq_l + dM_kl/dq_j - dM_jl/dq_k)` from `dM[k, j, l] = dM_kj/dq_l`.

    Works on a single tensor (n, n, n) or a stack (..., n, n, n).
    """
    # dM_kl/dq_j is dM[k, l, j]; dM_jl/dq_k is dM[j, l, k].
    return 0.5 * (dM + np.swapaxes(dM, -1, -2) - np.moveaxis(dM, -1, -3))


def christoffel_tensor(mass_matrix: MassMatrixFn, q: FloatArray, eps: float = FD_EPS) -> FloatArray:
    """Christoffel symbols `Gamma[k, j, l]` of the first kind at `q` (THEORY.md, "Plant")."""
    return christoffel_from_derivatives(mass_matrix_derivatives(mass_matrix, q, eps))


def christoffel_matrix(Gamma: FloatArray, x: FloatArray) -> FloatArray:
    """`C(q, x)_kj = sum_l Gamma_kjl x_l`; with `x = q'` this is the C of `M' - 2C` skew (P.2)."""
    return np.asarray(Gamma @ np.asarray(x, dtype=np.float64), dtype=np.float64)


def sampling_box(lower: npt.ArrayLike, upper: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The joint box to sample: limits that are not finite (continuous joints) become [-pi, pi]."""
    lo = np.asarray(lower, dtype=np.float64).copy()
    hi = np.asarray(upper, dtype=np.float64).copy()
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError(f"joint limits must be two equal-length vectors: {lo.shape}, {hi.shape}")
    free = ~(np.isfinite(lo) & np.isfinite(hi)) | (lo >= hi)
    lo[free] = -math.pi
    hi[free] = math.pi
    return lo, hi


def _normalise(v: FloatArray, axis: int) -> FloatArray:
    return np.asarray(v / np.maximum(np.linalg.norm(v, axis=axis, keepdims=True), _TINY))


def trilinear_norm(
    Gamma: FloatArray,
    rng: np.random.Generator,
    *,
    n_starts: int = N_STARTS,
    n_iters: int = N_ITERS,
) -> tuple[FloatArray, FloatArray]:
    """`max_{|x|=1} ||C(q, x)||_2` for a stack of tensors `Gamma[N, k, j, l]`.

    Higher-order power method, vectorised over the stack, from `n_starts` starts: the top
    eigenvector of the mode-x Gram matrix `sum_kj Gamma_kjl Gamma_kjm` (the HOSVD start), the
    rest random. Returns the value per tensor (the exact spectral norm of `C(q, x)` at the best
    `x` found: attained, so a lower bound of the true maximum) and that unit `x` (N, n).
    """
    G = np.asarray(Gamma, dtype=np.float64)
    N, n = G.shape[0], G.shape[-1]
    S = max(1, n_starts)
    Gflat = G.reshape(N, n * n, n)  # rows (k, j), columns l
    x = rng.standard_normal((N, n, S))
    x[:, :, 0] = np.linalg.eigh(np.swapaxes(Gflat, 1, 2) @ Gflat)[1][:, :, -1]
    x = _normalise(x, axis=1)
    y = _normalise(rng.standard_normal((N, n, S)), axis=1)
    for _ in range(n_iters):
        A = (Gflat @ x).reshape(N, n, n, S)  # A[:, k, j, s] = C(q, x_s)_kj
        z = _normalise(np.einsum("nkjs,njs->nks", A, y), axis=1)  # z = C y / |C y|
        y = _normalise(np.einsum("nkjs,nks->njs", A, z), axis=1)  # y = C' z / |C' z|
        x = _normalise(np.einsum("nkjl,nks,njs->nls", G, z, y, optimize=True), axis=1)
    A = (Gflat @ x).reshape(N, n, n, S)
    sig = np.linalg.svd(np.moveaxis(A, -1, 1), compute_uv=False)[..., 0]  # (N, S)
    best = np.argmax(sig, axis=1)
    idx = np.arange(N)
    return sig[idx, best], np.asarray(x[idx, :, best])


def _trilinear_at(
    mass_matrix: MassMatrixFn, q: FloatArray, z: FloatArray, y: FloatArray, x: FloatArray
) -> float:
    """`sum_kjl Gamma_kjl(q) z_k y_j x_l` from three directional derivatives of M (6 calls):
    `1/2 [z' (D_x M) y + z' (D_y M) x - y' (D_z M) x]`, `D_v M = sum_l dM/dq_l v_l`."""
    e = FD_EPS

    def D(v: FloatArray) -> FloatArray:
        return (mass_matrix(q + e * v) - mass_matrix(q - e * v)) / (2.0 * e)

    return float(0.5 * (z @ D(x) @ y + z @ D(y) @ x - y @ D(z) @ x))


def _neg_c_and_grad(
    mass_matrix: MassMatrixFn, v: FloatArray, n: int, h: float = 1e-4
) -> tuple[float, FloatArray]:
    """`-||C(q, x/|x|)||_2` and its gradient in `v = (q, x)`, for the c refinement.

    The x part is exact (`sigma = z' C y` with the top singular pair); the q part uses the
    envelope theorem (`d sigma/dq = d/dq [z' C(q, x) y]` at fixed `z, y, x`) by central
    differences of the trilinear form, step `h`: Gamma is itself a difference quotient, so a
    difference of it needs a step far above its noise (~1e-10).
    """
    q, x = v[:n], v[n:]
    nx = float(np.linalg.norm(x))
    if nx < 1e-12:
        return 0.0, np.zeros_like(v)
    xh = x / nx
    G = christoffel_tensor(mass_matrix, q)
    U, S, Vt = np.linalg.svd(christoffel_matrix(G, xh))
    z, y, sigma = U[:, 0], Vt[0], float(S[0])
    g_xh = np.einsum("kjl,k,j->l", G, z, y)
    g_x = (g_xh - xh * float(xh @ g_xh)) / nx
    g_q = np.empty(n)
    qp = q.copy()
    for m in range(n):
        qp[m] = q[m] + h
        tp = _trilinear_at(mass_matrix, qp, z, y, xh)
        qp[m] = q[m] - h
        tm = _trilinear_at(mass_matrix, qp, z, y, xh)
        qp[m] = q[m]
        g_q[m] = (tp - tm) / (2.0 * h)
    return -sigma, -np.concatenate([g_q, g_x])


def _worst(values: FloatArray, k: int, *, largest: bool) -> npt.NDArray[np.intp]:
    order = np.argsort(-values if largest else values, kind="stable")
    return np.asarray(order[: min(k, values.shape[0])])


def estimate_constants(
    mass_matrix: MassMatrixFn,
    lower: npt.ArrayLike,
    upper: npt.ArrayLike,
    *,
    n_samples: int = 2000,
    seed: int = 0,
    margin: float = 0.10,
    refine: int = 8,
) -> RobotConstants:
    """Sample the joint box, refine the worst samples, apply the margin (see the module doc)."""
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if margin < 0.0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    lo, hi = sampling_box(lower, upper)
    n = lo.shape[0]
    rng = np.random.default_rng(seed)
    Q = rng.uniform(lo, hi, size=(n_samples, n))

    eig_min = np.empty(n_samples)
    eig_max = np.empty(n_samples)
    dM = np.empty((n_samples, n, n, n))
    Ms = np.empty((n_samples, n, n))
    for i in range(n_samples):
        Ms[i] = mass_matrix(Q[i])
        ev = np.linalg.eigvalsh(Ms[i])
        eig_min[i], eig_max[i] = ev[0], ev[-1]
        dM[i] = mass_matrix_derivatives(mass_matrix, Q[i])
    Gam = christoffel_from_derivatives(dM)
    c_val, c_x = trilinear_norm(Gam, rng)
    # c_A, c_M: the same sampling and power method on the M-weighted tensors (module doc),
    # with a generator of their own so that c's numbers stay those of METHOD_VERSION 1
    rng_w = np.random.default_rng([seed, 1])
    cA_val, cA_x = trilinear_norm(weighted_christoffel(Gam, Ms, both=False), rng_w)
    cM_val, cM_x = trilinear_norm(weighted_christoffel(Gam, Ms, both=True), rng_w)

    raw_l1 = float(eig_min.min())
    raw_l2 = float(eig_max.max())
    raw_c = float(c_val.max())
    bounds_q = list(zip(lo.tolist(), hi.tolist(), strict=True))

    def lam_min(qv: FloatArray) -> float:
        return float(np.linalg.eigvalsh(mass_matrix(np.clip(qv, lo, hi)))[0])

    def neg_lam_max(qv: FloatArray) -> float:
        return -float(np.linalg.eigvalsh(mass_matrix(np.clip(qv, lo, hi)))[-1])

    def neg_c(v: FloatArray) -> tuple[float, FloatArray]:
        return _neg_c_and_grad(mass_matrix, v, n)

    # imported here: only a cache miss optimises, and scipy.optimize is ~0.2 s of every site's
    # start-up (the site processes load the constants from the cache)
    from scipy.optimize import minimize

    opts = {"maxiter": 200, "ftol": 1e-15, "gtol": 1e-12}
    for i in _worst(eig_min, refine, largest=False):
        r = minimize(lam_min, Q[i], method="L-BFGS-B", bounds=bounds_q, options=opts)
        raw_l1 = min(raw_l1, lam_min(np.asarray(r.x)))
    for i in _worst(eig_max, refine, largest=True):
        r = minimize(neg_lam_max, Q[i], method="L-BFGS-B", bounds=bounds_q, options=opts)
        raw_l2 = max(raw_l2, -neg_lam_max(np.asarray(r.x)))
    # c: jointly over (q, x), x unbounded (normalised inside), analytic-envelope gradient.
    c_opts = {"maxiter": 100, "ftol": 1e-13, "gtol": 1e-9}
    for i in _worst(c_val, refine, largest=True):
        v0 = np.concatenate([Q[i], c_x[i]])
        r = minimize(
            neg_c, v0, jac=True, method="L-BFGS-B", bounds=bounds_q + [(None, None)] * n,
            options=c_opts,
        )
        raw_c = max(raw_c, -neg_c(np.asarray(r.x))[0])

    raw_w: dict[bool, float] = {}
    for both, val, xs in ((False, cA_val, cA_x), (True, cM_val, cM_x)):
        best = float(val.max())

        def neg_w(v: FloatArray, both: bool = both) -> float:
            return -weighted_c_at(mass_matrix, np.clip(v[:n], lo, hi), v[n:], both=both)

        for i in _worst(val, refine, largest=True):
            r = minimize(neg_w, np.concatenate([Q[i], xs[i]]), method="Nelder-Mead",
                         options={"maxfev": 60 * n, "xatol": 1e-6, "fatol": 1e-9})
            best = max(best, -neg_w(np.asarray(r.x)))
        raw_w[both] = best

    return RobotConstants.from_raw(
        raw_l1, raw_l2, raw_c, n_samples=n_samples, seed=seed, margin=margin,
        raw_c_A=raw_w[False], raw_c_M=raw_w[True],
    )
