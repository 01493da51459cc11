"""Robot constants (lambda_1, lambda_2, c) against the closed-form two-link arm, and the cache."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import teleop.robot.constants as rcmod
from teleop.robot.arm import ASSETS_DIR, Robot
from teleop.robot.constants import cache_dir, constants_for
from teleop.theory.constants import (
    RobotConstants,
    christoffel_matrix,
    christoffel_tensor,
    estimate_constants,
    sampling_box,
    trilinear_norm,
)

# planar2.urdf (see tests/test_robot.py): M = [[a + 2 b cos q2, d + b cos q2], [d + b cos q2, d]]
A = 1.0 * 0.5**2 + 0.05 + 1.0 * (1.0**2 + 0.5**2) + 0.05  # 1.6
B = 1.0 * 1.0 * 0.5  # 0.5
D = 1.0 * 0.5**2 + 0.05  # 0.3
Q_LIM = 3.0


def M_of(r: Robot) -> Callable[[np.ndarray], np.ndarray]:
    """The robot's mass matrix as the theory takes it: an array (the robot gives rows)."""
    return lambda q: np.array(r.mass_matrix(q))


def M_closed(q: np.ndarray) -> np.ndarray:
    c2 = np.cos(q[1])
    return np.array([[A + 2 * B * c2, D + B * c2], [D + B * c2, D]])


def eig_closed(q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = np.cos(q2)
    tr = A + 2 * B * c + D
    det = A * D - D**2 - (B * c) ** 2
    disc = np.sqrt(tr**2 - 4 * det)
    return (tr - disc) / 2, (tr + disc) / 2


def _refine_1d(
    f: Callable[[np.ndarray], np.ndarray], lo: float, hi: float, n: int = 200001
) -> float:
    """max of f on [lo, hi]: a dense grid, then a bounded scalar search around the best node."""
    t = np.linspace(lo, hi, n)
    i = int(np.argmax(f(t)))
    a, b = t[max(i - 1, 0)], t[min(i + 1, n - 1)]
    r = minimize_scalar(lambda x: -f(np.array(x)), bounds=(a, b), method="bounded",
                        options={"xatol": 1e-13})
    return max(float(-r.fun), float(f(t).max()))


def exact_planar2() -> tuple[float, float, float]:
    """Exact lambda_1, lambda_2, c of planar2 over q2 in [-3, 3]."""
    lam1 = -_refine_1d(lambda t: -eig_closed(t)[0], -Q_LIM, Q_LIM)
    lam2 = _refine_1d(lambda t: eig_closed(t)[1], -Q_LIM, Q_LIM)

    # C(q, x) = -b sin q2 [[x2, x1 + x2], [-x1, 0]]; |sin q2| reaches 1 inside the limits, so
    # c = b max_theta sigma_max([[sin, cos + sin], [-cos, 0]]) (x = (cos, sin); sign-symmetric).
    def sig(t: np.ndarray) -> np.ndarray:
        s, co = np.sin(t), np.cos(t)
        fro2 = s**2 + (co + s) ** 2 + co**2
        det = co * (co + s)
        return np.sqrt((fro2 + np.sqrt(np.maximum(fro2**2 - 4 * det**2, 0.0))) / 2)

    c = B * _refine_1d(sig, 0.0, np.pi)
    return lam1, lam2, c


@pytest.fixture(scope="module")
def planar_constants() -> RobotConstants:
    with Robot("planar2", gravity=False) as r:
        return estimate_constants(M_of(r), r.joint_lower, r.joint_upper)


# -- pure helpers ---------------------------------------------------------------------------------
def test_closed_form_helpers_are_consistent() -> None:
    # The 2x2 closed forms above, against numpy on a few points.
    for q2 in (-2.5, -0.3, 0.0, 1.0, 2.9):
        lo, hi = eig_closed(np.array(q2))
        ev = np.linalg.eigvalsh(M_closed(np.array([0.0, q2])))
        np.testing.assert_allclose([lo, hi], ev, rtol=1e-13)
    # The extremes of M's eigenvalues sit at q2 = 0 (cos q2 = 1); cos q2 = -1 is outside +-3 rad.
    lam1, lam2, _ = exact_planar2()
    np.testing.assert_allclose([lam1, lam2], eig_closed(np.array(0.0)), rtol=1e-14)


def test_christoffel_tensor_closed_form() -> None:
    q = np.array([0.4, 1.1])
    G = christoffel_tensor(M_closed, q)
    s = B * np.sin(q[1])
    expected = np.zeros((2, 2, 2))  # Gamma[k, j, l]: only dM/dq2 is nonzero
    expected[0, 0, 1] = expected[0, 1, 0] = expected[0, 1, 1] = -s
    expected[1, 0, 0] = s
    np.testing.assert_allclose(G, expected, rtol=0, atol=1e-9)
    x = np.array([0.3, -0.8])
    np.testing.assert_allclose(
        christoffel_matrix(G, x), [[-s * x[1], -s * (x[0] + x[1])], [s * x[0], 0.0]], atol=1e-9
    )


def test_trilinear_norm_rank_one_and_bounds() -> None:
    rng = np.random.default_rng(0)
    a, b, c = rng.standard_normal(4), rng.standard_normal(4), rng.standard_normal(4)
    G = np.einsum("k,j,l->kjl", a, b, c)[None]
    val, x = trilinear_norm(G, rng)
    exact = np.linalg.norm(a) * np.linalg.norm(b) * np.linalg.norm(c)
    np.testing.assert_allclose(val[0], exact, rtol=1e-10)
    np.testing.assert_allclose(abs(x[0] @ c) / np.linalg.norm(c), 1.0, rtol=1e-10)
    # Random tensors: attained (>= any sampled unit x) and below the Frobenius norm.
    G = rng.standard_normal((20, 5, 5, 5))
    val, x = trilinear_norm(G, rng)
    xs = rng.standard_normal((2000, 5))
    xs /= np.linalg.norm(xs, axis=1, keepdims=True)
    for i in range(20):
        sampled = np.linalg.norm(np.einsum("kjl,sl->skj", G[i], xs), ord=2, axis=(1, 2)).max()
        assert val[i] >= sampled - 1e-12
        assert val[i] <= np.linalg.norm(G[i]) + 1e-12
        np.testing.assert_allclose(val[i], np.linalg.norm(G[i] @ x[i], 2), rtol=1e-12)


def test_sampling_box_maps_unlimited_joints_to_pi() -> None:
    lo, hi = sampling_box([-1.0, -np.inf, 0.0], [2.0, np.inf, -1.0])
    np.testing.assert_array_equal(lo, [-1.0, -np.pi, -np.pi])
    np.testing.assert_array_equal(hi, [2.0, np.pi, np.pi])


def test_continuous_joints_are_sampled_over_pi() -> None:
    seen: list[np.ndarray] = []

    def M(q: np.ndarray) -> np.ndarray:
        seen.append(q.copy())
        return M_closed(q)

    rc = estimate_constants(M, [-np.inf, -np.inf], [np.inf, np.inf], n_samples=100, refine=0)
    Q = np.array(seen)
    assert np.all(np.abs(Q) <= np.pi + 1e-5) and np.abs(Q).max() > 3.0
    assert np.isfinite(rc.lambda1) and rc.lambda1 > 0


# -- planar2 against the closed form --------------------------------------------------------------
def test_planar2_raw_constants_match_closed_form(planar_constants: RobotConstants) -> None:
    lam1, lam2, c = exact_planar2()
    k = planar_constants
    assert k.n_samples == 2000 and k.seed == 0 and k.margin == pytest.approx(0.10)
    np.testing.assert_allclose(k.raw_lambda1, lam1, rtol=1e-6)
    np.testing.assert_allclose(k.raw_lambda2, lam2, rtol=1e-6)
    np.testing.assert_allclose(k.raw_c, c, rtol=1e-6)
    # Inner estimates: never beyond the exact extremes (up to finite-difference noise).
    assert k.raw_lambda1 >= lam1 * (1 - 1e-9)
    assert k.raw_lambda2 <= lam2 * (1 + 1e-9)
    assert k.raw_c <= c * (1 + 1e-8)


def test_refinement_is_needed_for_the_exact_extremes() -> None:
    with Robot("planar2", gravity=False) as r:
        k = estimate_constants(M_of(r), r.joint_lower, r.joint_upper, n_samples=50, refine=0)
        k_ref = estimate_constants(M_of(r), r.joint_lower, r.joint_upper, n_samples=50)
    lam1, lam2, c = exact_planar2()
    # 50 samples alone stay visibly inside; the refinement closes the gap.
    assert k.raw_lambda1 > lam1 * (1 + 1e-5) or k.raw_c < c * (1 - 1e-5)
    np.testing.assert_allclose([k_ref.raw_lambda1, k_ref.raw_lambda2, k_ref.raw_c], [lam1, lam2, c],
                               rtol=1e-6)


def test_margin_is_applied_outward(planar_constants: RobotConstants) -> None:
    k = planar_constants
    np.testing.assert_allclose(k.lambda1, k.raw_lambda1 / 1.1, rtol=1e-15)
    np.testing.assert_allclose(k.lambda2, k.raw_lambda2 * 1.1, rtol=1e-15)
    np.testing.assert_allclose(k.c, k.raw_c * 1.1, rtol=1e-15)
    k0 = RobotConstants.from_raw(0.5, 2.0, 1.0, n_samples=1, seed=0, margin=0.0)
    assert (k0.lambda1, k0.lambda2, k0.c) == (0.5, 2.0, 1.0)
    assert RobotConstants.from_dict(k.to_dict()) == k
    assert json.loads(json.dumps(k.to_dict())) == k.to_dict()


def test_estimate_is_deterministic_per_seed() -> None:
    with Robot("planar2", gravity=False) as r:
        a = estimate_constants(M_of(r), r.joint_lower, r.joint_upper, n_samples=100, seed=3)
        b = estimate_constants(M_of(r), r.joint_lower, r.joint_upper, n_samples=100, seed=3)
    assert a == b


# -- 7-DOF arms -----------------------------------------------------------------------------------
def test_iiwa_constants_in_reported_range() -> None:
    """FACTS.md: lambda_min ~8.9e-4, lambda_max ~3.86, c ~2.24 (raw, sampled)."""
    with Robot("kuka_iiwa", gravity=False) as r:
        k = estimate_constants(M_of(r), r.joint_lower, r.joint_upper)
    assert 8.5e-4 < k.raw_lambda1 < 9.3e-4
    assert 3.80 < k.raw_lambda2 < 3.95
    assert 2.20 < k.raw_c < 2.35
    assert k.lambda1 < k.raw_lambda1 and k.lambda2 > k.raw_lambda2 and k.c > k.raw_c


# -- cache ----------------------------------------------------------------------------------------
def test_constants_for_caches_by_content(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TELEOP_CACHE_DIR", str(tmp_path / "cache"))
    assert cache_dir() == tmp_path / "cache" / "constants"
    first = constants_for("planar2", n_samples=200)
    files = list(cache_dir().glob("*.json"))
    assert len(files) == 1
    assert json.loads(files[0].read_text())["constants"] == first.to_dict()

    def boom(*args: object, **kwargs: object) -> RobotConstants:
        raise AssertionError("cache miss")

    monkeypatch.setattr(rcmod, "estimate_constants", boom)
    t = time.perf_counter()
    assert constants_for("planar2", n_samples=200) == first
    assert time.perf_counter() - t < 0.5
    # A copy of the same bytes elsewhere hits; other parameters or other bytes miss.
    copy = tmp_path / "copy.urdf"
    copy.write_bytes((ASSETS_DIR / "planar2.urdf").read_bytes())
    assert constants_for(str(copy), n_samples=200) == first
    with pytest.raises(AssertionError, match="cache miss"):
        constants_for("planar2", n_samples=200, margin=0.2)
    copy.write_text(copy.read_text() + "\n<!-- edited -->\n")
    with pytest.raises(AssertionError, match="cache miss"):
        constants_for(str(copy), n_samples=200)


def test_corrupt_cache_is_recomputed(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TELEOP_CACHE_DIR", str(tmp_path))
    first = constants_for("planar2", n_samples=50, refine=1)
    (f,) = cache_dir().glob("*.json")
    f.write_text("{not json")
    assert constants_for("planar2", n_samples=50, refine=1) == first
    assert json.loads(f.read_text())["constants"] == first.to_dict()


def test_constants_module_does_not_import_pybullet() -> None:
    code = (
        "import sys, teleop.theory.constants\n"
        "assert 'pybullet' not in sys.modules, 'pybullet imported'\n"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)


_SLOW_COMPUTE = """
import pathlib, sys, time
import teleop.robot.constants as rc
real = rc.estimate_constants
log = pathlib.Path(sys.argv[1])

def slow(*a, **k):
    with log.open("a") as f:
        f.write("computed\\n")
    (log.parent / "started").touch()  # the other process may start now
    time.sleep(1.0)  # longer than the other one needs to reach the cache
    return real(*a, **k)

rc.estimate_constants = slow
print(rc.constants_for("planar2", n_samples=50, refine=1).to_dict())
"""


def test_processes_computing_the_same_constants_take_turns(tmp_path: pathlib.Path) -> None:
    """A run's processes plan at once (issue 15's parallel spawn): on a cold cache the first
    computes the constants and the others wait for its file instead of computing them again
    (the iiwa: ~10 s of a core each). The second process starts only once the first is inside
    its computation, so without the lock it would compute them too."""
    env = {**os.environ, "TELEOP_CACHE_DIR": str(tmp_path / "cache")}
    log = tmp_path / "log"
    root = pathlib.Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-c", _SLOW_COMPUTE, str(log)]
    first = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "started").exists():
            assert first.poll() is None and time.monotonic() < deadline, "first never computed"
            time.sleep(0.02)
        second = subprocess.run(cmd, cwd=root, env=env, stdout=subprocess.PIPE, text=True,
                                timeout=60, check=True)
        out_first = first.communicate(timeout=60)[0]
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0
    assert log.read_text().splitlines() == ["computed"]  # once, by the first
    assert second.stdout == out_first  # the second read the first's file


def test_a_lock_held_too_long_is_waited_out(tmp_path: pathlib.Path) -> None:
    """A holder that never finishes (a stopped process) costs a waiter ``wait_s``, then the
    waiter computes anyway; the lock is free again once the holder leaves."""
    f = tmp_path / "x.json"
    with rcmod.computing(f) as held:
        assert held
        t = time.monotonic()
        with rcmod.computing(f, wait_s=0.3) as held2:
            assert not held2
        assert 0.3 <= time.monotonic() - t < 5.0
    with rcmod.computing(f, wait_s=0.0) as held3:
        assert held3


_WAITER = """
import pathlib, sys
import teleop.robot.constants as rc
from teleop.lifecycle import install_signal_handlers

install_signal_handlers()
print("waiting", flush=True)
try:
    with rc.computing(pathlib.Path(sys.argv[1]), wait_s=60.0) as held:
        print("held", held, flush=True)
except KeyboardInterrupt as e:
    print("interrupted:", e, flush=True)
    sys.exit(130)
"""


def test_the_first_ctrl_c_ends_a_wait_for_another_process_s_cache_file(
        tmp_path: pathlib.Path) -> None:
    """A site started by hand while another process computes the same constants waits for its
    file (up to ``LOCK_WAIT_S``); the first SIGINT ends that wait as it ends a loop (the stop
    flag, ``leave_if_stopping``), not only a second one."""
    f = tmp_path / "x.json"
    root = pathlib.Path(__file__).resolve().parents[1]
    with rcmod.computing(f) as held:
        assert held
        p = subprocess.Popen([sys.executable, "-c", _WAITER, str(f)], cwd=root,
                             stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout is not None and p.stdout.readline().strip() == "waiting"
            p.send_signal(signal.SIGINT)
            out = p.communicate(timeout=20)[0]
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert p.returncode == 130
    assert out.strip() == "interrupted: stopped while waiting for x.json"
