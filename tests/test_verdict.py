"""Issue 11 in the summary: the tight envelope and radii, the certificate's verdict on a run
(``certified_bound_broken``, ``broken_premises``) and the exit-code rule, on synthetic telemetry
(``teleop.observe.summary``, ``teleop.observe.verdict``)."""

from __future__ import annotations

import numpy as np
import pytest
import synthetic
from recorded import demo_plan

from teleop.observe.summary import summarize
from teleop.plan import Plan


@pytest.fixture(scope="module")
def plan() -> Plan:
    return demo_plan()  # didi, Theorem 2, certified, its sampled verdict conditional on speed


def _err_view(N: int, e: np.ndarray) -> object:
    return synthetic.view(N, master={"q": np.stack([e, np.zeros(N)], axis=1)})


def test_bounds_carry_the_tight_radii_r_lin_speed_and_drag(plan: Plan) -> None:
    b = summarize(synthetic.view(10), plan)["bounds"]
    c = plan.cert
    assert b["r_I_tight"] == pytest.approx(c.r_I_tight) and b["r_A_tight"] == c.r_A_tight
    assert b["r_I_tight"] < b["r_I"] and b["r_A_tight"] < b["r_A"]
    assert b["r_lin"] == pytest.approx(c.r_lin) and 0 < b["r_lin"] < b["r_A_tight"]
    assert b["speed_ok"] is c.speed_ok and b["drag_nms"] == pytest.approx(c.drag_nms)
    base = summarize(synthetic.view(10), demo_plan(**{"controller.type": "p+d"}))["bounds"]
    assert base["r_lin"] is None and base["speed_ok"] is None and base["drag_nms"] is None
    assert base["r_I_tight"] is None


def test_envelope_tight_ticks_count_the_tight_envelope_alone(plan: Plan) -> None:
    """An error between the tight and the loose envelope counts in envelope_tight_ticks only."""
    N = 200
    c = plan.cert
    t = np.arange(N) * plan.dt_s
    tight = np.sqrt(c.w_tight * c.V_bound_series(t))
    loose = np.sqrt(c.envelope_factor * c.V_bound_series(t))
    assert np.all(tight < loose)
    e = np.zeros(N)
    e[50:57] = 0.5 * (tight[50:57] + loose[50:57])
    e[100] = 1.01 * loose[100]
    v = summarize(_err_view(N, e), plan)["violations"]
    assert v["envelope_tight_ticks"] == 8 and v["envelope_ticks"] == 1


def test_velocity_limit_ticks_count_joints_over_the_urdf_limit(plan: Plan) -> None:
    N = 100
    lim = plan.robot.qdot_max  # 5 rad/s per joint for the planar arm
    qd = np.zeros((N, 2))
    qd[10:13, 1] = -1.5 * lim[1]  # a negative speed counts by magnitude
    qd[20, :] = 0.99 * lim  # the norm is over, no joint is: not counted
    v = summarize(synthetic.view(N, slave={"qd": qd}), plan)["violations"]
    assert v["velocity_limit_ticks"] == 3
