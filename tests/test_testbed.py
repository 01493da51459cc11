"""The three-process testbed end to end: real PyBullet sites and the middleman over Zenoh on
loopback (multicast off, free ports), launched by ``teleop run``."""

from __future__ import annotations

import math

import pytest
from helpers import SCENARIOS, run_summary

pytestmark = pytest.mark.slow

DEMO = SCENARIOS / "demo.toml"


#: the drag the demo was designed for (`teleop design --drag-max 10`, see its header)
DEMO_DRAG_MAX_NMS = 10.0


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    return run_summary(d, DEMO, "--save", str(d / "demo.rrd")), d / "demo.rrd"


@pytest.fixture(scope="module")
def demo(demo_run):
    return demo_run[0]


def test_certified_lockstep_run_stays_inside_the_envelope_and_returns(demo):
    assert demo["complete"] and demo["clock"] == "lockstep"
    b, e, v = demo["bounds"], demo["error"], demo["violations"]
    assert b["feasible"] and b["sampled_ok"]
    assert demo["ticks"] == 8000
    assert v["envelope_ticks"] == 0 and v["outside_S_I_ticks"] == 0
    assert v["V_over_bound_ticks"] == 0
    assert e["max"] <= b["r_I"]
    assert e["initial"] == pytest.approx(0.5, abs=1e-9)  # ||[0.4, 0.3]||
    # released at 4 s, back below 2 % of the initial error by the end (measured 1.2 %)
    assert e["final"] < 0.02 * e["initial"]


def test_demo_is_certified_movable_and_tracks_within_the_tight_radius(demo_run):
    """The out-of-the-box show: a certified design with a drag a hand can push, whose error
    stays under the tight radii, and a slave that visibly travels to the master (read back
    from the run's Rerun recording)."""
    import numpy as np

    from teleop.recording.reader import read_recording

    s, rrd = demo_run
    b, e, v = s["bounds"], s["error"], s["violations"]
    assert s["certified_bound_broken"] is False and s["broken_premises"] == []
    assert 0.0 < b["drag_nms"] <= DEMO_DRAG_MAX_NMS * (1 + 1e-6)
    # the proof's slack within 2x of the linearized worst case (1.95x when designed)
    assert b["r_lin"] <= b["r_A_tight"] <= 2.0 * b["r_lin"]
    assert v["envelope_tight_ticks"] == 0
    assert e["max"] <= b["r_I_tight"]
    # held (the last second before the release) and after the release: inside S_A, tight
    assert e["steady"] <= b["r_A_tight"] and e["max_after_release"] <= b["r_A_tight"]
    view = read_recording(rrd).view()
    qs = view.slave["q"]
    assert len(qs) == s["ticks"]
    path = float(np.sum(np.linalg.norm(np.diff(qs, axis=0), axis=1)))
    peak = float(np.max(np.linalg.norm(view.slave["qd"], axis=1)))
    moved = float(np.linalg.norm(qs[-1] - qs[0]))
    # measured 0.60 rad of path, 0.34 rad/s peak; a locked arm (drag ~1e8) moves ~1e-4 rad
    assert path > 0.3 and peak > 0.15 and moved > 0.2


def test_ages_never_exceed_the_delay_bound(demo):
    v = demo["violations"]
    assert v["age_over_dbar_ticks"] == 0
    for d in ("master_to_slave", "slave_to_master"):
        assert demo["delay"][d]["max_s"] <= 0.05 + 1e-12
        assert demo["delay"][d]["mean_s"] > 0.005  # the walk starts at min_s = 5 ms
        net = demo["network"][d]
        assert net["sent"] == 8000 and net["delivered"] == 8000 and net["lost"] == 0


def test_same_seed_same_digest_other_seed_differs(tmp_path):
    a = run_summary(tmp_path, DEMO, "--duration", "2", name="a")
    b = run_summary(tmp_path, DEMO, "--duration", "2", name="b")
    c = run_summary(tmp_path, DEMO, "--duration", "2", "--seed", "2", name="c")
    assert a["trajectory_digest"] == b["trajectory_digest"]
    assert a["error"] == b["error"]
    assert c["trajectory_digest"] != a["trajectory_digest"]


def test_middleman_delay_statistics_match_the_model(tmp_path):
    """uniform(10, 40) ms, reordering, 5 % loss: the middleman's added delays and loss."""
    s = run_summary(tmp_path, SCENARIOS / "planar2_wall.toml", "--duration", "3",
                    "--allow-uncertified")
    for d in ("master_to_slave", "slave_to_master"):
        net = s["network"][d]
        dl = net["added_delay_s"]
        n = dl["n"]
        assert n == 3000
        mean, se = 0.025, (0.03 / math.sqrt(12)) / math.sqrt(n)
        assert abs(dl["mean"] - mean) < 5 * se
        assert dl["min"] >= 0.01 and dl["max"] <= 0.04
        assert net["reordered"] > 100  # jitter (up to 30 ms) far exceeds the 1 ms packet gap
        # the newest sample wins: older ones released later are discarded at the site
        assert net["rejected_by_reason"]["stale_seq"] > 100


def test_wall_contact_measures_tau_e_and_error_stays_bounded(tmp_path):
    s = run_summary(tmp_path, SCENARIOS / "planar2_wall.toml")
    assert s["complete"]
    assert s["torque"]["tau_e_max_norm"] > 0.3  # the slave pressed on the wall
    assert s["torque"]["tau_h_max_norm"] <= 1.0 + 1e-9
    assert s["error"]["max"] < s["bounds"]["r_I"]
    assert s["violations"]["envelope_ticks"] == 0


def test_wall_clock_run_completes_with_timing(tmp_path):
    s = run_summary(tmp_path, DEMO, "--clock", "wall", "--duration", "2")
    assert s["clock"] == "wall" and s["ticks"] == 2000
    for site in ("master", "slave"):
        t = s["timing"][site]
        # the figures exist and are sane; their quality depends on the host's load and is the
        # benchmark's (bench/wall.py): a site catching up runs ticks back to back
        assert 0.0 < t["period_p50_s"] < 0.05
        assert 0.0 <= t["deadline_miss_fraction"] <= 1.0
    assert s["timing"]["wall_time_s"] >= 2.0
    for d in ("master_to_slave", "slave_to_master"):
        assert s["delay"][d]["mean_s"] > 0.005
