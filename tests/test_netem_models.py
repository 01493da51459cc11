"""The `[network]` table and the seeded channel models (pure: no processes, no Zenoh)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from netem.models import Channel, direction_seed, ticks
from teleop.errors import ConfigError
from teleop.net.netconfig import BurstConfig, ChannelSpec, NetworkConfig

DT = 0.001


def spec(clock: str = "lockstep", dt_s: float = DT, **table: Any) -> ChannelSpec:
    return NetworkConfig.model_validate(table).channel("master_to_slave", clock=clock, dt_s=dt_s)


def run(ch: Channel, n: int, dt: float = DT) -> list[list[float]]:
    return [ch.decide(j, j * dt) for j in range(n)]


# --- netconfig -----------------------------------------------------------------------------------


def test_defaults_constant_at_cap() -> None:
    s = spec(clock="wall")
    assert s.model == "constant"
    assert s.margin_s == pytest.approx(DT + 0.002)
    assert s.cap_s == pytest.approx(0.047)
    assert s.params == {"delay_s": pytest.approx(0.047)}
    assert s.loss == 0.0 and s.duplicate == 0.0 and s.burst is None and s.fifo is False
    s = spec(clock="lockstep")
    assert s.margin_s == pytest.approx(DT)
    assert s.cap_s == pytest.approx(0.049)


def test_cap_error_names_the_key() -> None:
    net = NetworkConfig.model_validate({"model": "uniform", "master_to_slave": {"max_s": 0.06}})
    with pytest.raises(ConfigError) as e:
        net.channel("master_to_slave", clock="wall", dt_s=DT)
    assert str(e.value) == (
        "network.master_to_slave.max_s = 0.06 exceeds the cap delay_max_s - margin_s = 0.047"
    )
    # the other direction is fine
    assert net.channel("slave_to_master", clock="wall", dt_s=DT).params["max_s"] == 0.047
    with pytest.raises(ConfigError, match=r"network\.delay_s = 0\.05 exceeds"):
        spec(clock="wall", delay_s=0.05)
    with pytest.raises(ConfigError, match="no room for delay"):
        spec(clock="wall", margin_s=0.06)


def test_lockstep_cap_is_whole_ticks() -> None:
    s = spec(clock="lockstep", delay_max_s=0.0505)
    assert s.cap_s == pytest.approx(0.049)  # 0.0495 rounded down to 49 ticks
    assert ticks(s.cap_s, DT) * DT + DT <= s.dbar_s + 1e-12  # age + hold stays within dbar


def test_overrides_and_per_direction_dbar() -> None:
    net = NetworkConfig.model_validate(
        {
            "delay_max_s": 0.05,
            "model": "walk",
            "min_s": 0.002,
            "loss": 0.1,
            "slave_to_master": {"delay_max_s": 0.03, "model": "constant", "delay_s": 0.01},
        }
    )
    assert net.dbar("master_to_slave") == 0.05
    assert net.dbar("slave_to_master") == 0.03
    m2s = net.channel("master_to_slave", clock="lockstep", dt_s=DT)
    s2m = net.channel("slave_to_master", clock="lockstep", dt_s=DT)
    assert m2s.model == "walk" and m2s.params["step_s"] == 0.0005 and m2s.params["min_s"] == 0.002
    assert s2m.model == "constant" and s2m.params == {"delay_s": 0.01}
    assert s2m.loss == 0.1 and s2m.dbar_s == 0.03 and s2m.cap_s == pytest.approx(0.029)


def test_scenario_errors() -> None:
    with pytest.raises(ValidationError):
        NetworkConfig.model_validate({"delay_max": 0.05})  # extra="forbid"
    with pytest.raises(ValidationError):
        NetworkConfig.model_validate({"loss": 1.5})
    with pytest.raises(ValidationError):
        NetworkConfig.model_validate({"delay_max_s": -1.0})
    with pytest.raises(ValidationError):
        NetworkConfig.model_validate({"model": "gamma"})
    with pytest.raises(ConfigError, match="std_s"):
        spec(model="constant", std_s=0.01)  # a key no model reads
    with pytest.raises(ConfigError, match="needs mean_s"):
        spec(model="normal", std_s=0.01)
    with pytest.raises(ConfigError, match="min_s = 0.03 is above"):
        spec(model="uniform", min_s=0.03, max_s=0.02)
    with pytest.raises(ConfigError, match="almost none"):
        spec(model="normal", mean_s=1.0, std_s=0.001, max_s=0.02)


def test_trace_cap_and_lookup(tmp_path: Path) -> None:
    p = tmp_path / "trace.csv"
    p.write_text("t_send_s,delay_s\n0.0,0.010\n0.005,0.020\n0.010,0.004\n")
    s = NetworkConfig.model_validate({"model": "trace", "path": "trace.csv"}).channel(
        "master_to_slave", clock="lockstep", dt_s=DT, base_dir=tmp_path
    )
    ch = Channel(s, 1)
    assert ch.min_delay_s == 0.004 and ch.min_ticks == 4
    got = [ch.decide(j, t)[0] for j, t in enumerate([0.0, 0.004, 0.005, 0.0099, 0.5])]
    assert got == [0.010, 0.010, 0.020, 0.020, 0.004]
    p.write_text("0.0,0.010\n0.005,0.060\n")
    with pytest.raises(ConfigError, match="largest delay 0.06 exceeds"):
        NetworkConfig.model_validate({"model": "trace", "path": str(p)}).channel(
            "master_to_slave", clock="lockstep", dt_s=DT
        )
    with pytest.raises(ConfigError, match="cannot read"):
        NetworkConfig.model_validate({"model": "trace", "path": str(tmp_path / "no.csv")}).channel(
            "master_to_slave", clock="lockstep", dt_s=DT
        )


# --- models --------------------------------------------------------------------------------------

ALL_MODELS: list[dict[str, Any]] = [
    {"model": "constant", "delay_s": 0.02},
    {"model": "uniform", "min_s": 0.001, "max_s": 0.04},
    {"model": "normal", "mean_s": 0.03, "std_s": 0.02, "min_s": 0.0},
    {"model": "pareto", "min_s": 0.002, "scale_s": 0.005, "alpha": 1.2},
    {"model": "walk", "min_s": 0.0, "step_s": 0.002},
]


@pytest.mark.parametrize("table", ALL_MODELS, ids=lambda t: t["model"])
@pytest.mark.parametrize("fifo", [False, True])
def test_bound_never_exceeded_and_fifo_keeps_order(table: dict[str, Any], fifo: bool) -> None:
    s = spec(**table, fifo=fifo, loss=0.05, duplicate=0.1)
    ch = Channel(s, 7)
    last_release = -math.inf
    reordered = 0
    for j in range(20_000):
        t = j * DT
        copies = ch.decide(j, t)
        assert copies == sorted(copies)
        for d in copies:
            assert 0.0 <= d <= s.cap_s
            assert ticks(d, DT) >= ch.min_ticks
        if copies:
            if t + copies[0] < last_release - 1e-12:
                reordered += 1
            last_release = max(last_release, t + copies[-1])
    if fifo:
        assert reordered == 0
        assert ch.cap_dominated == 0
    elif table["model"] not in ("constant", "walk"):
        assert reordered > 0  # i.i.d. jitter wider than the period does reorder


def test_fifo_in_ticks_never_reorders() -> None:
    ch = Channel(spec(model="uniform", min_s=0.0, max_s=0.03, fifo=True, duplicate=0.2), 3)
    last = -1
    for j in range(10_000):
        for d in ch.decide(j, j * DT):
            rt = j + ticks(d, DT)
            assert rt >= last
            last = rt


def test_loss_matches_p() -> None:
    p, n = 0.1, 40_000
    ch = Channel(spec(model="constant", delay_s=0.01, loss=p), 5)
    lost = sum(not c for c in run(ch, n))
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(lost - n * p) < 4.5 * sigma


def test_gilbert_elliott_mean_loss() -> None:
    b = {"p_good_bad": 0.02, "p_bad_good": 0.2, "loss_good": 0.01, "loss_bad": 0.8}
    burst = BurstConfig.model_validate(b)
    pi_bad = 0.02 / 0.22
    expected = (1 - pi_bad) * 0.01 + pi_bad * 0.8
    assert burst.mean_loss == pytest.approx(expected)
    n = 200_000
    ch = Channel(spec(model="constant", delay_s=0.01, burst=b), 9)
    lost = np.array([not c for c in run(ch, n)], dtype=float)
    # The chain is correlated: the variance of the mean grows by 1 + 2 sum rho^k, rho = 1-p-q.
    rho = 1 - 0.02 - 0.2
    sigma = math.sqrt(expected * (1 - expected) / n * (1 + 2 * rho / (1 - rho)))
    assert abs(lost.mean() - expected) < 5 * sigma
    # Losses come in bursts: P(lost | previous lost) is far above the mean.
    both = float(np.mean(lost[1:] * lost[:-1]))
    assert both / lost.mean() > 3 * expected


def test_duplicate_rate() -> None:
    p, n = 0.05, 40_000
    ch = Channel(spec(model="uniform", min_s=0.0, max_s=0.02, duplicate=p), 2)
    dup = sum(len(c) == 2 for c in run(ch, n))
    assert abs(dup - n * p) < 4.5 * math.sqrt(n * p * (1 - p))


def first_delays(s: ChannelSpec, n: int, seed: int = 1) -> np.ndarray:
    ch = Channel(s, seed)
    return np.array([c[0] for c in run(ch, n)])


def test_uniform_statistics() -> None:
    d = first_delays(spec(model="uniform", min_s=0.005, max_s=0.025), 40_000)
    assert d.min() >= 0.005 and d.max() <= 0.025
    assert d.mean() == pytest.approx(0.015, abs=4 * 0.02 / math.sqrt(12 * 40_000))
    assert np.quantile(d, 0.25) == pytest.approx(0.010, abs=3e-4)


def _phi(x: float) -> float:
    return math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


def _Phi(x: float) -> float:
    return 0.5 * (1 + math.erf(x / math.sqrt(2)))


@pytest.mark.parametrize(
    ("mean", "std", "lo", "hi"), [(0.02, 0.01, 0.0, 0.04), (0.0, 0.01, 0.01, 0.04)]
)
def test_truncated_normal_mean(mean: float, std: float, lo: float, hi: float) -> None:
    d = first_delays(spec(model="normal", mean_s=mean, std_s=std, min_s=lo, max_s=hi), 40_000)
    a, b = (lo - mean) / std, (hi - mean) / std
    z = _Phi(b) - _Phi(a)
    m = mean + std * (_phi(a) - _phi(b)) / z
    var = std**2 * (1 + (a * _phi(a) - b * _phi(b)) / z - ((_phi(a) - _phi(b)) / z) ** 2)
    assert d.min() >= lo and d.max() <= hi
    assert d.mean() == pytest.approx(m, abs=5 * math.sqrt(var / len(d)))
    assert d.std() == pytest.approx(math.sqrt(var), rel=0.03)


def test_pareto_truncated_cdf() -> None:
    lo, hi, scale, alpha = 0.002, 0.045, 0.005, 1.5
    d = first_delays(spec(model="pareto", min_s=lo, max_s=hi, scale_s=scale, alpha=alpha), 40_000)
    assert d.min() >= lo and d.max() <= hi

    def F(x: float) -> float:
        return 1 - (1 + x / scale) ** -alpha

    for x in (0.001, 0.005, 0.02):
        want = F(x) / F(hi - lo)
        assert np.mean(d - lo <= x) == pytest.approx(want, abs=0.01)
    assert np.mean(d > 0.03) > 0.01  # a heavy tail, not a thin one


def test_walk_slew_and_range() -> None:
    s = spec(model="walk", min_s=0.005, max_s=0.03, step_s=0.0005)
    d = first_delays(s, 50_000)
    assert d.min() >= 0.005 and d.max() <= 0.03
    assert np.abs(np.diff(d)).max() <= 0.0005 + 1e-15
    assert d.max() - d.min() > 0.015  # it wanders over the range
    # A slew below the period never reorders, even without fifo.
    assert np.all(np.diff(np.arange(len(d)) * DT + d) > 0)


def test_determinism_per_seed() -> None:
    s = spec(model="uniform", min_s=0.0, max_s=0.04, loss=0.1, duplicate=0.1, fifo=True)
    a = run(Channel(s, 42), 2000)
    b = run(Channel(s, 42), 2000)
    c = run(Channel(s, 43), 2000)
    assert a == b
    assert a != c
    assert direction_seed(42, "master_to_slave") != direction_seed(42, "slave_to_master")
    assert direction_seed(42, "slave_to_master") != direction_seed(43, "master_to_slave")


def test_loss_does_not_change_the_delays_of_survivors() -> None:
    base = {"model": "uniform", "min_s": 0.0, "max_s": 0.04}
    a = run(Channel(spec(**base), 8), 3000)
    b = run(Channel(spec(**base, loss=0.3), 8), 3000)
    assert any(not x for x in b)
    assert all(x == y for x, y in zip(a, b, strict=True) if y)


def test_ticks_quantization() -> None:
    assert ticks(0.0, DT) == 1
    assert ticks(0.0005, DT) == 1
    assert ticks(0.001, DT) == 1
    assert ticks(0.003, DT) == 3  # 0.003 / 0.001 = 2.9999999999999996 in binary
    assert ticks(0.0030001, DT) == 4
    assert ticks(0.049, DT) == 49
    assert Channel(spec(model="uniform", min_s=0.0035, max_s=0.01), 1).min_ticks == 4
    assert Channel(spec(model="constant", delay_s=0.0), 1).min_ticks == 1
    assert Channel(spec(model="constant", delay_s=0.02), 1).min_ticks == 20
