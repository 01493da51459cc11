"""The sampled robot loop with physics substeps (teleop.theory.sampled)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from teleop.theory.certificate import certify
from teleop.theory.sampled import period_map, spectral_radius
from tests.test_certificate import gains, inputs


def substep_by_hand(m: float, b: float, k: float, dt: float, S: int, x: float,
                    v: float) -> tuple[float, float]:
    """What the site and PyBullet do: the torque from the tick's state, held over S
    semi-implicit Euler steps (velocity first, then position)."""
    u = -(b * v + k * x) / m
    h = dt / S
    for _ in range(S):
        v = v + h * u
        x = x + h * v
    return x, v


def test_period_map_is_the_substepped_scheme() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        m, b, k = rng.uniform(0.01, 2.0), rng.uniform(0.0, 50.0), rng.uniform(0.0, 3e4)
        dt, S = rng.uniform(1e-4, 1e-2), int(rng.integers(1, 12))
        Phi = period_map(m, b, k, dt, S)
        for x0, v0 in ((1.0, 0.0), (0.0, 1.0)):
            x, v = substep_by_hand(m, b, k, dt, S, x0, v0)
            assert Phi @ np.array([x0, v0]) == pytest.approx(np.array([x, v]), rel=1e-10,
                                                              abs=1e-12)


def test_one_substep_is_todays_closed_form() -> None:
    """S = 1: THEORY.md's step matrix, and rho < 1 exactly where b > 0 and value < 2 (the two
    verdicts never disagree, away from a 1e-9 band around the boundary)."""
    rng = np.random.default_rng(1)
    m, dt = 0.05, 1e-3
    agree = 0
    for _ in range(2000):
        b, k = rng.uniform(-5.0, 150.0), rng.uniform(1e-3, 4e5)
        Phi = period_map(m, b, k, dt, 1)
        h = dt
        want = np.array([[1 - k * h * h / m, h * (1 - b * h / m)], [-k * h / m, 1 - b * h / m]])
        assert Phi == pytest.approx(want, rel=1e-12, abs=1e-15)
        value = b * dt / m + k * dt * dt / (2 * m)
        if abs(value - 2) < 1e-9 or abs(b) < 1e-9:
            continue
        assert (spectral_radius(Phi) < 1.0) == (b > 0 and value < 2.0)
        agree += 1
    assert agree > 1900


def test_substeps_jury_conditions() -> None:
    """S > 1: stable iff kap (S-1)/(2S) < bet and bet + kap/(2S) < 2 (docs/theory.md, 5)."""
    rng = np.random.default_rng(2)
    m, dt = 0.05, 1e-3
    for _ in range(3000):
        S = int(rng.integers(2, 20))
        b, k = rng.uniform(0.0, 150.0), rng.uniform(1e-3, 4e5)
        bet, kap = b * dt / m, k * dt * dt / m
        c1, c2 = bet - kap * (S - 1) / (2 * S), 2 - bet - kap / (2 * S)
        if min(abs(c1), abs(c2)) < 1e-9:
            continue
        assert (spectral_radius(period_map(m, b, k, dt, S)) < 1.0) == (c1 > 0 and c2 > 0)


def test_certificate_uses_rho_with_substeps() -> None:
    """Stiff P with little damping: today's value passes at 1 kHz, but with 4 substeps the
    torque held over the period destabilizes (b < k dt (S-1)/(2S))."""
    g = gains(P=3e4, mu=2.0)
    one = certify(g, inputs())
    four = certify(g, replace(inputs(), physics_substeps=4))
    assert one.sampled_ok and one.sampled["master"].value < 2
    assert four.sampled["master"].value == one.sampled["master"].value
    assert four.sampled["master"].rho > 1.0 and not four.sampled_ok
    d = four.to_dict()["sampled"]["master"]
    assert d["substeps"] == 4 and d["rho"] > 1.0
    # the margin is on rho
    ok4 = certify(gains(), replace(inputs(), physics_substeps=4))
    rho = ok4.sampled["master"].rho
    assert ok4.sampled_ok
    tight = certify(gains(), replace(inputs(), physics_substeps=4,
                                     sampled_rho_margin=(1 - rho) * 1.01))
    assert not tight.sampled_ok
