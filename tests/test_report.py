"""The console summary's warnings: what a user must not overlook."""

from __future__ import annotations

from teleop.cli.console import warnings


def summary(age_over: int = 0, miss_m: float | None = None) -> dict:
    return {"violations": {"age_over_dbar_ticks": age_over}, "control_rate_hz": 1000.0,
            "timing": {"master": {"deadline_miss_fraction": miss_m},
                       "slave": {"deadline_miss_fraction": 0.0}}}


def test_a_clean_run_has_no_warning() -> None:
    assert warnings(summary()) == []
    assert warnings(summary(miss_m=0.005)) == []  # a few misses are not a host too small


def test_broken_delay_bound_and_missed_deadlines_are_said() -> None:
    w = warnings(summary(age_over=12, miss_m=0.25))
    assert len(w) == 2
    assert "12 ticks" in w[0] and "does not cover" in w[0]
    assert "master 25.0%" in w[1] and "1000 Hz" in w[1] and "slave" not in w[1]


def test_lockstep_summaries_without_timing_are_fine() -> None:
    s = summary()
    s["timing"] = {}
    assert warnings(s) == []
    assert len(warnings({**s, "violations": {"age_over_dbar_ticks": 1}})) == 1
