"""Issue 11 in the summary: the tight envelope and radii, the certificate's verdict on a run
(``certified_bound_broken``, ``broken_premises``) and the exit-code rule, on synthetic telemetry
(``teleop.observe.summary``, ``teleop.observe.verdict``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import synthetic
from helpers import ROOT, teleop
from recorded import OVERRIDES, demo_plan

from teleop.cli.console import verdict
from teleop.cli.run import run_exit_code
from teleop.lab.inproc import run_single
from teleop.lab.runner import cell_status
from teleop.observe.summary import build_summary, summarize
from teleop.observe.telemetry import JointView
from teleop.observe.verdict import certificate_failed, certified_bound_broken
from teleop.plan import Plan, make_plan
from teleop.scenario import load_scenario, parse_scenario


@pytest.fixture(scope="module")
def plan() -> Plan:
    # didi, Theorem 2, certified, its sampled verdict conditional on speed; hand-picked gains
    # with P_hat != P, so that the tight envelope lies strictly inside the loose one (the
    # designed demo has P_hat = P: w_tight = 6/p', the two envelopes equal)
    hand = ROOT / "tests" / "scenarios" / "planar2_hand_gains.toml"
    return make_plan(parse_scenario(hand.read_text(), overrides=dict(OVERRIDES), path=hand))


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


# --------------------------------------------------------------------------------------------
# the verdict: certified_bound_broken, broken_premises, the exit-code rule
# --------------------------------------------------------------------------------------------

def _over_tight(plan: Plan, N: int, at: int) -> np.ndarray:
    """An error just over the tight envelope at one tick (inside the loose one and S_I)."""
    c = plan.cert
    e = np.zeros(N)
    e[at] = (1 + 1e-4) * math.sqrt(c.w_tight * c.V_bound(at * plan.dt_s))
    return e


def test_a_clean_certified_run_kept_its_promise(plan: Plan) -> None:
    s = summarize(synthetic.view(100), plan)
    assert s["certified_bound_broken"] is False and s["broken_premises"] == []
    assert not certificate_failed(s) and run_exit_code(s) == 0


def test_a_bound_broken_with_every_premise_held_is_the_certificates_failure(plan: Plan) -> None:
    N = 100
    s = summarize(_err_view(N, _over_tight(plan, N, 40)), plan)
    assert s["violations"]["envelope_ticks"] == 0  # the tight envelope (and V's bound) broke
    assert s["certified_bound_broken"] is True and s["broken_premises"] == []
    assert certificate_failed(s) and run_exit_code(s) == 1
    assert "every premise held" in verdict(s)[0] and "the envelope on 1 ticks" in verdict(s)[0]


def test_within_the_tolerance_is_not_broken(plan: Plan) -> None:
    """1e-6 relative: the envelope alone (V left out: an error on synthetic proxies at rest
    breaks V's bound first, V's bound implying the envelope)."""
    N = 100
    c = plan.cert
    v = synthetic.view(N)
    Vb = c.V_bound_series(v.t)
    env = np.sqrt(c.w_tight * Vb)
    e = np.zeros(N)
    e[40] = (1 + 1e-8) * env[40]  # 2e-8 over in e^2
    assert certified_bound_broken(v, plan, e, None, Vb) is False
    assert summarize(_err_view(N, e), plan)["violations"]["envelope_tight_ticks"] == 1  # 1e-9
    e[40] = (1 + 1e-6) * env[40]  # 2e-6 over in e^2
    assert certified_bound_broken(v, plan, e, None, Vb) is True


def test_a_state_gone_non_finite_breaks_the_bounds(plan: Plan) -> None:
    """NaN compares false with everything: counted as within a bound it would hide a run
    that diverged to NaN (PyBullet goes on stepping NaN states without a word)."""
    N = 50
    q = np.zeros((N, 2))
    q[30:, 0] = np.nan
    s = summarize(synthetic.view(N, master={"q": q}), plan)
    assert s["certified_bound_broken"] is True


def _over_tight_with_tau_h_over(plan: Plan, N: int) -> JointView:
    """A view whose error breaks the tight envelope from tick 40 on while tau_h broke its bound
    (a premise) at tick 5."""
    tau_h = np.zeros(N)
    tau_h[5] = 2 * plan.scenario.s.operator.tau_max_nm
    e = _over_tight(plan, N, 40)
    return synthetic.view(N, master={"q": np.stack([e, np.zeros(N)], axis=1),
                                     "tau_ext_norm": tau_h})


def test_the_console_fits_80_columns_whole(plan: Plan) -> None:
    """What a pipe gets (rich's 80 columns): every cell whole, the verdict in words."""
    import io

    from rich.console import Console

    from teleop.cli.console import print_summary

    N = 100
    v = _over_tight_with_tau_h_over(plan, N)
    s = build_summary(plan, v, network={}, timing={}, safe_hold=None, sites_complete=True)
    buf = io.StringIO()
    print_summary(s, Console(file=buf, width=80, color_system=None))
    text = buf.getvalue()
    assert "…" not in text.replace(s["trajectory_digest"][:16] + "…", "")
    assert "velocity limit" in text and "envelope tight" in text and "premise tau_h" in text
    words = " ".join(text.split())  # the sentence may wrap
    assert "a certified bound broke" in words and "||tau_h|| over its bound (tau_h)" in words


def test_a_broken_premise_excuses_the_bound(plan: Plan) -> None:
    N = 100
    v = _over_tight_with_tau_h_over(plan, N)
    s = summarize(v, plan)
    assert s["certified_bound_broken"] is True and s["broken_premises"] == ["tau_h"]
    assert not certificate_failed(s) and run_exit_code(s) == 0
    assert "outside the certificate" in verdict(s)[0] and "tau_h" in verdict(s)[0]


def test_each_premise_by_name(plan: Plan) -> None:
    N = 50
    one = np.zeros(N)
    one[3] = 1.0
    sc = plan.scenario.s
    age = np.full(N, 0.01)
    age[7] = plan.dbar["slave"]
    cases = {
        "age": {"master": {"age_s": age}},
        "tau_e": {"slave": {"tau_ext_norm": one * 2 * sc.environment.tau_max_nm}},
        "saturation": {"slave": {"saturated": one}},
        "speed": {"master": {"speed_over": one}},  # the demo's sampled verdict is conditional
        "joint_limit": {"master": {"joint_limit": one}},
        "safe_hold": {"slave": {"hold": one}},
    }
    assert plan.cert.sampled_conditional
    for name, cols in cases.items():
        s = summarize(synthetic.view(N, **cols), plan)  # type: ignore[arg-type]
        assert s["broken_premises"] == [name], name
    both = synthetic.view(N, master={"joint_limit": one}, slave={"saturated": one})
    assert summarize(both, plan)["broken_premises"] == ["saturation", "joint_limit"]


def test_a_safe_hold_the_sites_report_is_a_premise_broken(plan: Plan) -> None:
    """Its ticks' telemetry may be gone (a peer frozen past the lease): the sites' count says."""
    hold = {"master": {"ticks": 12, "events": []}, "slave": {"ticks": 0, "events": []}}
    s = build_summary(plan, synthetic.view(20), network={}, timing={}, safe_hold=hold,
                      sites_complete=True)
    assert s["broken_premises"] == ["safe_hold"]
    quiet = {k: {"ticks": 0, "events": []} for k in hold}
    assert build_summary(plan, synthetic.view(20), network={}, timing={}, safe_hold=quiet,
                         sites_complete=True)["broken_premises"] == []


def test_speed_is_a_bound_when_V_implies_the_premise() -> None:
    """At 5 kHz with qdot_max 16 rad/s the demo's V bound (~15.3 rad/s) implies the sampled
    check's speed premise: a speed over qdot_max then breaks a certified bound."""
    p = demo_plan(**{"robot.qdot_max_rad_s": 16.0, "run.control_rate_hz": 5000})
    assert p.cert.speed_ok is True and p.cert.feasible and p.cert.sampled_ok
    N = 50
    qd = np.zeros((N, 2))
    qd[9] = [17.0, 0.0]
    s = summarize(synthetic.view(N, dt_s=p.dt_s, slave={"qd": qd, "speed_over": qd[:, 0] > 16}),
                  p)
    assert s["violations"]["speed_over_bound_ticks"] == 1
    assert s["certified_bound_broken"] is True and s["broken_premises"] == []
    assert run_exit_code(s) == 1 and "the speed bound on 1 ticks" in verdict(s)[0]


def test_an_uncertified_run_promised_nothing() -> None:
    N = 30
    for p in (demo_plan(**{"network.delay_max_s": 2.0}),  # Theorem 2 fails: --allow-uncertified
              demo_plan(**{"controller.type": "p+d"})):  # a baseline: no certificate at all
        s = summarize(_err_view(N, np.full(N, 10.0)), p)
        assert s["certified_bound_broken"] is None
        assert not certificate_failed(s) and run_exit_code(s) == 0
        assert any("not certified" in w for w in verdict(s))


def test_the_sweep_records_a_failed_certificate_as_a_result() -> None:
    """teleop sweep's judgement of a cell's exit: 1 with a summary that says the certificate
    failed is a finished cell, 1 otherwise a failure (teleop.lab.runner)."""
    failed = {"certified_bound_broken": True, "broken_premises": [], "complete": True}
    excused = {"certified_bound_broken": True, "broken_premises": ["age"], "complete": True}
    assert cell_status(1, "", failed) == "ok"
    assert cell_status(1, "", {**failed, "complete": False}) == "incomplete"
    assert cell_status(1, "", excused) == "failed"  # teleop run never exits 1 for that
    assert cell_status(1, "", None) == "failed"
    assert cell_status(0, "", excused) == "ok" and cell_status(3, "", failed) == "incomplete"
    assert cell_status(2, "... --allow-uncertified runs it anyway", None) == "refused"


# --------------------------------------------------------------------------------------------
# real loops (in-process: teleop.lab.inproc.run_single), and one three-process run (slow)
# --------------------------------------------------------------------------------------------

RUNAWAY = ROOT / "tests" / "scenarios" / "runaway_certified.toml"


def test_a_delay_over_dbar_is_the_age_premise_broken() -> None:
    """The demo's loop with both channels held one tick past dbar: every bound it breaks is
    excused, and the age premise is named."""
    p = demo_plan(**{"run.duration_s": 0.3})
    over = {s: p.dbar[s] + p.dt_s for s in ("master", "slave")}
    s = summarize(run_single(p, delay_s=over).view, p)
    assert s["violations"]["age_over_dbar_ticks"] > 0
    assert "age" in s["broken_premises"] and run_exit_code(s) == 0
    at_cap = summarize(run_single(p).view, p)  # the default: each channel at its cap
    assert at_cap["broken_premises"] == [] and at_cap["certified_bound_broken"] is False


def test_a_certified_runaway_breaks_its_bound_with_the_speed_premise_broken() -> None:
    p = make_plan(load_scenario(RUNAWAY, {}))
    assert p.cert.feasible and p.cert.sampled_ok and p.cert.speed_ok is False
    view = run_single(p).view
    s = summarize(view, p)
    assert s["certified_bound_broken"] is True
    assert s["violations"]["V_over_bound_ticks"] > 0
    # PyBullet's 100 rad/s clamp is lifted: the runaway is seen as one
    assert float(np.max(np.abs(view.master["qd"]))) > 100.0
    assert s["broken_premises"][0] == "speed"  # the sampled check's premise, broken first
    assert run_exit_code(s) == 0  # the run's fault, not the certificate's
    assert s["violations"]["velocity_limit_ticks"] > 0


@pytest.mark.slow
def test_teleop_run_says_a_broken_bound_and_its_premises(tmp_path: Path) -> None:
    """Three processes: the summary carries the verdict, the console says it in words (whole
    through a pipe), and the exit is 0 because a premise broke."""
    out = tmp_path / "s.json"
    p = teleop("run", str(RUNAWAY), "--summary-json", str(out))
    s = json.loads(out.read_text())
    assert s["certified_bound_broken"] is True and s["broken_premises"][0] == "speed"
    assert "a certified bound broke" in p.stdout and "outside the certificate" in p.stdout
    assert "…" not in p.stdout.replace(s["trajectory_digest"][:16] + "…", "")
