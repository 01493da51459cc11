"""Running statistics (teleop.observe.running): exact counts, min, max and sums; quantiles from
the fixed log histogram within its stated resolution, exact on discrete data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from netem.stats import DirectionStats
from teleop.observe.running import RESOLUTION, ExactSum, Running


def _nearest(s: list[float], p: float) -> float:
    s = sorted(s)
    return s[min(len(s) - 1, max(0, math.ceil(p * len(s)) - 1))]


@pytest.mark.parametrize("seed", range(6))
def test_quantiles_within_resolution_on_random_data(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # delays, lateness (both signs), periods: lognormal spreads over decades
    x = rng.lognormal(-6, 1.5, 20000) * rng.choice([-1.0, 1.0], 20000, p=[0.1, 0.9])
    r = Running()
    r.add_array(x[:7000])
    for v in x[7000:9000].tolist():
        r.add(v)
    r.extend(x[9000:].tolist())
    assert r.n == len(x) and r.min == x.min() and r.max == x.max()  # exact
    assert r.mean == math.fsum(x.tolist()) / len(x)  # exact: fsum's value
    for pct in (0.1, 1, 25, 50, 90, 99, 99.9, 100):
        exact = float(np.percentile(x, pct))
        assert abs(r.percentile(pct) - exact) <= RESOLUTION * abs(exact) + 1e-300, pct
    for p in (0.5, 0.99, 0.999):
        exact = _nearest(x.tolist(), p)
        assert abs(r.nearest_rank(p) - exact) <= RESOLUTION * abs(exact), p


def test_a_coarser_answer_would_fail() -> None:
    """The tolerance above is tight enough to matter: a bucket's midpoint is not an answer."""
    x = np.linspace(1.0, 1.0 + 0.9 * RESOLUTION, 1001)  # one bucket, 1001 distinct values
    r = Running()
    r.add_array(x)
    assert len(r.buckets) == 1
    assert abs(r.percentile(30) - np.percentile(x, 30)) < 1e-12  # interpolated inside it


def test_exact_on_discrete_data_and_order_free() -> None:
    rng = np.random.default_rng(1)
    x = rng.integers(1, 45, 5000) * 1e-3  # lockstep delays: whole ticks
    a, b = Running(), Running()
    a.add_array(x)
    b.add_array(x[::-1][:2500])
    b.add_array(x[::-1][2500:])
    for pct in (50, 99, 99.9):
        assert a.percentile(pct) == float(np.percentile(x, pct))
        assert b.percentile(pct) == a.percentile(pct)
    assert a.mean == b.mean and a.buckets == b.buckets


def test_nan_and_empty() -> None:
    r = Running()
    assert r.n == 0 and math.isnan(r.mean)
    r.add_array(np.array([1.0, math.nan, 2.0]))
    assert r.n == 3 and math.isnan(r.max) and math.isnan(r.percentile(50))
    assert math.isnan(float(np.max([1.0, math.nan])))  # numpy's way, which the summary had


def test_exact_sum_is_fsum() -> None:
    rng = np.random.default_rng(3)
    xs = [1e16, 1.0, -1e16, 1e-10] * 100 + (rng.standard_normal(5000)
                                            * 10.0 ** rng.integers(-300, 300, 5000)).tolist()
    s, t = ExactSum(), ExactSum()
    s.add_all(np.array(xs))
    for x in xs[::-1]:
        t.add(x)
    assert s.value() == t.value() == math.fsum(xs)
    assert s.value() != sum(xs)  # naive summation would not do


def test_middleman_stats_body_unchanged_in_form() -> None:
    st = DirectionStats()
    st.delays_s.extend([0.01, 0.02, 0.03])
    body = st.summary()
    assert body["delay_s"] == {"n": 3, "min": 0.01, "mean": math.fsum([0.01, 0.02, 0.03]) / 3,
                               "p50": 0.02, "p99": 0.03, "p999": 0.03, "max": 0.03}
    assert body["lateness_s"] == {"n": 0}


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_exact_sum_of_an_array_with_non_finite_values_is_numpys() -> None:
    """A diverged state's squared error is inf or NaN: the array path keeps numpy's answer
    (and casts no non-finite mantissa to an integer)."""
    for xs in ([1.0, math.inf, 2.0], [1.0, -math.inf], [math.nan, 3.0], [math.inf, -math.inf]):
        s = ExactSum()
        s.add_all(np.array(xs))
        with np.errstate(invalid="ignore"):
            want = float(np.sum(xs))
        got = s.value()
        assert (math.isnan(got) and math.isnan(want)) or got == want
    s = ExactSum()
    s.add_all(np.array([0.1, 0.2, 0.3]))
    assert s.value() == math.fsum([0.1, 0.2, 0.3])


def test_exact_sum_past_the_largest_float_is_inf() -> None:
    s = ExactSum()
    s.add_all(np.array([1e308, 1e308]))
    assert s.value() == math.inf
    s = ExactSum()
    s.add_all(np.array([-1e308, -1e308]))
    assert s.value() == -math.inf
