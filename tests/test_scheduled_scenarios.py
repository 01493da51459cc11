"""The shipped inertia-scheduled iiwa and panda scenarios (issue 12): certified, the Goal's
comparison with the paper's scalar gains designed under the same constraints, and a
three-process lockstep run (real PyBullet, Zenoh, Rerun) with no tick over its envelope or its
V bound."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from helpers import ROOT, run_summary

from teleop.plan import make_plan
from teleop.robot.constants import constants_for
from teleop.scenario import load_scenario
from teleop.theory.design import DesignSpec, design
from teleop.theory.design.scheduled import design_scheduled

SCENARIOS = ["scenarios/iiwa_free_scheduled.toml", "scenarios/iiwa_wall_scheduled.toml",
             "scenarios/panda_free_scheduled.toml", "scenarios/panda_wall_scheduled.toml"]


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_scheduled_scenarios_certify(scenario: str) -> None:
    plan = make_plan(load_scenario(ROOT / scenario))
    c = plan.cert
    assert plan.gains.schedule == "inertia" and c.feasible and c.sampled_ok
    assert c.drag_nms is not None and c.drag_nms <= 30.0  # a drag a hand can push
    # far below the shipped scalar iiwa scenarios' r_A (8 and 18 rad) and the box's diagonal
    assert c.r_A < 0.6


@pytest.mark.slow
def test_goal_scheduled_r_A_at_least_3x_below_scalar() -> None:
    """iiwa, dbar 50 ms, 1 N m bounds, 1 kHz, drag <= 30: both designed under the same spec."""
    k = constants_for("kuka_iiwa")
    spec = DesignSpec(constants=k, dbar_s=0.05, tau_h_max=1.0, tau_e_max=1.0, rate_hz=1000.0,
                      qdot_max=math.sqrt(7 * 10.0 ** 2), drag_max_nms=30.0,
                      start_error_max_rad=0.5)
    scalar = design(spec)
    sched = design_scheduled(spec)
    assert scalar.feasible and sched.feasible
    assert sched.r_A * 3.0 <= scalar.r_A, (sched.r_A, scalar.r_A)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_lockstep_run_keeps_the_certified_bounds(tmp_path: Path, scenario: str) -> None:
    rrd = tmp_path / "run.rrd"
    s = run_summary(tmp_path, ROOT / scenario, "--clock", "lockstep", "--save", str(rrd))
    v = s["violations"]
    assert s["complete"] and not s["broken_premises"]
    assert v["envelope_ticks"] == 0 and v["V_over_bound_ticks"] == 0
    assert v["envelope_tight_ticks"] == 0 and v["outside_S_I_ticks"] == 0
    assert not s["certified_bound_broken"]
    assert s["V"]["max_ratio_to_bound"] < 1.0
    assert rrd.stat().st_size > 0
    if "wall" in scenario:  # the slave does reach the wall, within tau_e's bound
        assert 0 < s["torque"]["tau_e_max_norm"] <= s["torque"]["tau_e_bound"]
