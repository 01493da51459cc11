"""What a new run takes from an old recording (``teleop.recording.stored``): its scenario
(``teleop run --from RUN.rrd``) and its operator's torque (the ``replay`` operator model, which
reproduces the recorded run bit for bit against the same controller)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recorded import DEMO, OVERRIDES, demo_plan, log_run

from master_site.operators import make_operator
from teleop.errors import ConfigError
from teleop.lab.inproc import run_single
from teleop.observe.telemetry import JointView
from teleop.plan import Plan, make_plan
from teleop.recording.stored import operator_trace_of, scenario_text_of, stored_scenario
from teleop.recording.writer import Recorder
from teleop.robot.arm import Robot
from teleop.scenario import load_scenario, parse_scenario


@pytest.fixture(scope="module")
def plan() -> Plan:
    return demo_plan()


@pytest.fixture(scope="module")
def operated(tmp_path_factory: pytest.TempPathFactory, plan: Plan) -> tuple[Path, JointView]:
    """The demo with its operator (a joint-space impedance hand) in the loop, recorded."""
    hand = Robot(plan.scenario.s.robot.urdf, time_step_s=plan.dt_s)
    try:
        view = run_single(plan, agents={"master": make_operator(plan, hand)}).view
    finally:
        hand.close()
    path = tmp_path_factory.mktemp("op") / "operated.rrd"
    with Recorder(save=path, run_id="operated", out=io.StringIO()) as rec:
        log_run(rec, plan, view)
    return path, view


def test_stored_scenario(operated: tuple[Path, JointView], tmp_path: Path) -> None:
    path, _ = operated
    st = stored_scenario(path)
    assert st.text == DEMO.read_text() == scenario_text_of(path)
    assert st.name == "demo" and st.overrides == OVERRIDES and st.path == str(DEMO)
    f = st.write(tmp_path)
    assert f == tmp_path / "demo.toml" and f.read_text() == st.text
    assert load_scenario(f, st.overrides).s == parse_scenario(
        DEMO.read_text(), overrides=OVERRIDES).s


def test_operator_trace_is_the_recorded_tau_h(operated: tuple[Path, JointView],
                                              plan: Plan) -> None:
    path, view = operated
    t, tau = operator_trace_of(path)
    assert np.array_equal(tau, view.master["tau_ext"])  # bit for bit
    assert np.array_equal(t, view.master.tick * plan.dt_s)
    assert float(np.abs(tau).max()) > 0.05  # the hand did pull
    _, tau_e = operator_trace_of(path, site="slave")
    assert np.array_equal(tau_e, view.slave["tau_ext"])


def _replay_plan(trace: Path, **more: Any) -> Plan:
    o = {**OVERRIDES, "operator.model": "replay", "operator.trace": str(trace), **more}
    return make_plan(parse_scenario(DEMO.read_text(), overrides=o, path=DEMO))


def _replay(pl: Plan) -> JointView:
    hand = Robot(pl.scenario.s.robot.urdf, time_step_s=pl.dt_s)
    try:
        return run_single(pl, agents={"master": make_operator(pl, hand)}).view
    finally:
        hand.close()


def test_replay_operator_from_a_recording(operated: tuple[Path, JointView]) -> None:
    """Replayed against the same controller, the recorded input reproduces the run exactly;
    against another controller the input is the same and the motion is not."""
    path, view = operated
    same = _replay(_replay_plan(path))
    assert np.array_equal(same.master["tau_ext"], view.master["tau_ext"])
    for f in ("q", "qd", "qh"):
        assert np.array_equal(same.master[f], view.master[f]), f
        assert np.array_equal(same.slave[f], view.slave[f]), f
    other = _replay(_replay_plan(path, **{"controller.type": "didi-direct"}))
    assert np.array_equal(other.master["tau_ext"], view.master["tau_ext"])
    assert not np.array_equal(other.slave["q"], view.slave["q"])


def test_replay_from_a_recording_errors(operated: tuple[Path, JointView], tmp_path: Path,
                                        plan: Plan) -> None:
    with pytest.raises(ConfigError, match="no such recording"):
        operator_trace_of(tmp_path / "missing.rrd")
    bad = tmp_path / "bad.rrd"
    bad.write_text("not a recording")
    with pytest.raises(ConfigError, match="not a Rerun recording"):
        stored_scenario(bad)
    bare = tmp_path / "bare.rrd"  # a recording without the operator's torque or a scenario
    with Recorder(save=bare, run_id="bare", out=io.StringIO()) as rec:
        rec.log_event("missing", 0, "x", dt_s=1e-3)
    with pytest.raises(ConfigError, match="tau_ext"):
        operator_trace_of(bare)
    with pytest.raises(ConfigError, match="no scenario stored"):
        stored_scenario(bare)
    with pytest.raises(ConfigError, match="operator.trace: .*no such recording"):
        _replay(_replay_plan(tmp_path / "missing.rrd"))
