"""PyBullet's silent 100 rad/s joint velocity clamp is lifted (teleop.robot.arm, FACTS.md): a
fast joint keeps its speed, so a runaway loop diverges visibly instead of sitting at 100; and a
loop that reaches the lifted clamp (or goes non-finite) is a divergence, a stop both sites
make together (issue 11, item 5)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
import pytest
from helpers import teleop

from teleop.lab.inproc import run_single
from teleop.plan import make_plan
from teleop.robot.arm import MAX_JOINT_VELOCITY_RAD_S, Robot
from teleop.scenario import load_scenario
from teleop.site.engine import NoAgent, SiteEngine


def _speed_after_one_step(rb: Robot) -> np.ndarray:
    rb.reset([0.0, 0.0], [150.0, -150.0])  # relative speeds of one ms: Coriolis changes little
    rb.apply_torque([0.0, 0.0])
    rb.step()
    return np.abs(np.array(rb.state()[1]))


def test_a_joint_faster_than_100_rad_s_keeps_its_speed() -> None:
    with Robot("planar2", gravity=False, time_step_s=1e-3) as rb:
        assert MAX_JOINT_VELOCITY_RAD_S >= 1e4
        qd = _speed_after_one_step(rb)
        assert np.all(qd > 140.0), qd
        # the same step with PyBullet's default clamp restored pins both joints at 100: what
        # the facade's lifting of it changes
        for j in range(p.getNumJoints(rb.body_id, physicsClientId=rb.client_id)):
            p.changeDynamics(rb.body_id, j, maxJointVelocity=100.0,
                             physicsClientId=rb.client_id)
        assert np.allclose(_speed_after_one_step(rb), 100.0)


# --------------------------------------------------------------------------------------------
# divergence (issue 11, item 5): a joint at the lifted clamp, or a value gone non-finite, is
# the tick the loop diverged at; the run stops there, both sites together
# --------------------------------------------------------------------------------------------

RUNAWAY = Path(__file__).parent / "scenarios" / "runaway_certified.toml"


def _engine(rb: Robot, plan: Any) -> SiteEngine:
    return SiteEngine(plan, "master", rb, NoAgent(plan.n), 16)


def test_the_engine_names_the_first_tick_at_the_clamp() -> None:
    plan = make_plan(load_scenario(RUNAWAY, {}))
    with Robot(plan.scenario.s.robot.urdf, time_step_s=plan.dt_s) as rb:
        eng = _engine(rb, plan)
        held = eng.initial_remote()
        eng.tick(0, held)
        assert eng.diverged is None
        rb.reset(list(plan.q0["master"]), [0.0, -MAX_JOINT_VELOCITY_RAD_S])
        eng.tick(1, held)
        assert eng.diverged is not None and eng.diverged[0] == 1
        assert "velocity clamp" in eng.diverged[1]
        eng.tick(2, held)
        assert eng.diverged[0] == 1  # the first one is kept


def test_the_engine_names_a_non_finite_state() -> None:
    plan = make_plan(load_scenario(RUNAWAY, {}))
    with Robot(plan.scenario.s.robot.urdf, time_step_s=plan.dt_s) as rb:
        eng = _engine(rb, plan)
        rb.reset(list(plan.q0["master"]), [math.nan, 0.0])
        eng.tick(0, eng.initial_remote())
        assert eng.diverged is not None and eng.diverged[0] == 0
        assert eng.diverged[1].startswith("non-finite"), eng.diverged


def test_a_runaway_is_no_divergence_until_a_joint_reaches_the_clamp() -> None:
    """In-process (no network): the first tick the engine would stop at is the first whose
    row has a joint at the clamp; none before it."""
    plan = make_plan(load_scenario(RUNAWAY, {}))
    view = run_single(plan).view
    top = np.maximum(np.abs(view.master["qd"]).max(axis=1), np.abs(view.slave["qd"]).max(axis=1))
    first = int(np.argmax(top >= MAX_JOINT_VELOCITY_RAD_S))
    assert top[first] >= MAX_JOINT_VELOCITY_RAD_S and np.all(top[:first] < 1e4) and first > 0


@pytest.mark.slow
def test_a_diverging_lockstep_run_is_a_stop_both_sites_make(tmp_path: Path) -> None:
    """Three processes: the runaway reaches the clamp; the run ends there with its summary
    (diverged, which site and tick, the bound broken, the speed premise named), exit 0 by
    run_exit_code, no lost peer, no sample rejected as non-finite."""
    plan = make_plan(load_scenario(RUNAWAY, {}))
    view = run_single(plan).view
    top = {s: np.abs(getattr(view, s)["qd"]).max(axis=1) for s in ("master", "slave")}
    # the in-process run stops there too: a site that did not reach the clamp has no entry
    first = {s: int(np.argmax(top[s] >= MAX_JOINT_VELOCITY_RAD_S)) for s in top
             if bool(np.any(top[s] >= MAX_JOINT_VELOCITY_RAD_S))}
    out = tmp_path / "s.json"
    rrd = tmp_path / "run.rrd"
    p = teleop("run", str(RUNAWAY), "--duration", "2", "--quiet", "--summary-json", str(out),
               "--save", str(rrd), check=False, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(out.read_text())
    assert s["diverged"] is True
    d = s["divergence"]
    # lockstep is deterministic: the same tick as in-process, by the site that got there first
    assert d["tick"] == min(first.values()) and first[d["site"]] == d["tick"], (d, first)
    assert "velocity clamp" in d["reason"]
    assert s["ticks"] == d["tick"] + 1 and s["complete"] and s["telemetry_missing_ticks"] == 0
    for site in ("master", "slave"):
        assert s["timing"][site]["ticks"] >= d["tick"] + 1
    assert s["certified_bound_broken"] is True and s["broken_premises"][0] == "speed"
    assert f"diverged: the {d['site']} at tick {d['tick']}" in p.stderr
    assert "lost" not in p.stderr and "stopping the others" not in p.stderr
    for direction in s["network"].values():
        assert "non_finite" not in direction["rejected_by_reason"]
    # the summary made again from the recording says the same
    from teleop.recording.reader import read_recording, summarize_recording

    again = summarize_recording(read_recording(rrd))
    assert again["divergence"] == d and again["telemetry_missing_ticks"] == 0
    assert again["certified_bound_broken"] is True


def test_the_in_process_engine_stops_a_diverging_run_as_the_processes_do(tmp_path: Path) -> None:
    """`teleop run --engine inproc` of the runaway: both sites end after the diverging tick,
    the summary says diverged (which site, which tick), the bound broken, exit 0 by
    run_exit_code with the console's line; no tick after it ran."""
    plan = make_plan(load_scenario(RUNAWAY, {}))
    res = run_single(plan)
    assert res.view is not None
    n = len(res.view.t)
    top = np.maximum(np.abs(res.view.master["qd"]).max(axis=1),
                     np.abs(res.view.slave["qd"]).max(axis=1))
    assert n == int(np.argmax(top >= MAX_JOINT_VELOCITY_RAD_S)) + 1  # the last tick diverged
    out = tmp_path / "s.json"
    p = teleop("run", str(RUNAWAY), "--engine", "inproc", "--duration", "2", "--quiet",
               "--summary-json", str(out), check=False, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(out.read_text())
    assert s["diverged"] is True and "velocity clamp" in s["divergence"]["reason"]
    d = s["divergence"]["tick"]
    assert s["ticks"] == d + 1 and s["complete"] and s["telemetry_missing_ticks"] == 0
    assert s["certified_bound_broken"] is True
    assert f"diverged: the {s['divergence']['site']} at tick {d}" in p.stderr
