"""c_A and c_M (issue 12, docs/theory.md section 8): the M-weighted Christoffel bounds, estimated
with c's sampling, refinement and margin, against a dense closed-form search on planar2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleop.robot.arm import Robot
from teleop.robot.constants import METHOD_VERSION
from teleop.theory.constants import (
    RobotConstants,
    christoffel_matrix,
    christoffel_tensor,
    estimate_constants,
    inv_sqrt,
    weighted_christoffel,
)
from tests.test_constants import Q_LIM, B, M_closed, M_of


def exact_weighted(both: bool) -> float:
    """max over q2 in [-3, 3] and unit x of ||M^-1/2 C(q, x) [M^-1/2]|| by a dense grid
    (C(q, x) = -b sin q2 [[x2, x1 + x2], [-x1, 0]])."""
    q2 = np.linspace(-Q_LIM, Q_LIM, 1201)
    t = np.linspace(0.0, np.pi, 721)
    R = inv_sqrt(np.array([M_closed(np.array([0.0, v])) for v in q2]))[:, None]  # (Q, 1, 2, 2)
    x1, x2 = np.cos(t), np.sin(t)
    C = np.stack([np.stack([x2, x1 + x2], -1), np.stack([-x1, 0 * x1], -1)], -2)  # (T, 2, 2)
    C = -B * np.sin(q2)[:, None, None, None] * C[None]
    W = R @ C @ R if both else R @ C
    return float(np.linalg.svd(W, compute_uv=False)[..., 0].max())


@pytest.fixture(scope="module")
def planar() -> RobotConstants:
    with Robot("planar2", gravity=False) as r:
        return estimate_constants(M_of(r), r.joint_lower, r.joint_upper, n_samples=400)


def test_weighted_tensor_is_the_weighted_christoffel_matrix() -> None:
    with Robot("planar2", gravity=False) as r:
        q = np.array([0.2, 1.1])
        G = christoffel_tensor(M_of(r), q)
        M = np.array(r.mass_matrix(q))
    R = inv_sqrt(M)
    np.testing.assert_allclose(R @ R @ M, np.eye(2), atol=1e-12)
    x = np.array([0.6, -0.8])
    np.testing.assert_allclose(christoffel_matrix(weighted_christoffel(G, M, both=False), x),
                               R @ christoffel_matrix(G, x), atol=1e-12)
    np.testing.assert_allclose(christoffel_matrix(weighted_christoffel(G, M, both=True), x),
                               R @ christoffel_matrix(G, x) @ R, atol=1e-12)


def test_planar2_c_A_c_M_match_dense_search(planar: RobotConstants) -> None:
    for raw, both in ((planar.raw_c_A, False), (planar.raw_c_M, True)):
        exact = exact_weighted(both)
        # attained values (inner estimates): never above the true sup, and close to it
        assert raw <= exact * (1 + 1e-4)  # the grid's own resolution
        assert raw >= exact * (1 - 2e-3), (raw, exact)
    # margin outward, like c
    assert planar.c_A == pytest.approx(planar.raw_c_A * 1.1, rel=1e-12)
    assert planar.c_M == pytest.approx(planar.raw_c_M * 1.1, rel=1e-12)
    # c_A <= sqrt(lambda_2) c_M and c_M <= c / lambda_1 (docs/theory.md, 8.1)
    assert planar.raw_c_A <= math.sqrt(planar.raw_lambda2) * planar.raw_c_M * (1 + 1e-9)
    assert planar.raw_c_M <= planar.raw_c / planar.raw_lambda1 * (1 + 1e-9)


def test_old_cache_entries_are_not_reused_and_read_without_c_A() -> None:
    assert METHOD_VERSION >= 2  # c_A, c_M added: version-1 files lack them
    d = RobotConstants.from_raw(0.1, 2.0, 1.0, n_samples=1, seed=0, margin=0.0).to_dict()
    for k in ("c_A", "c_M", "raw_c_A", "raw_c_M"):
        d.pop(k)
    assert math.isnan(RobotConstants.from_dict(d).c_A)
