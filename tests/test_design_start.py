"""The start error (``--start-error-max``, ``robot.start_error_max_rad``): V0 of the worst start,
the scenario key, and speed_ok as a design constraint (issue 11, item 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teleop.cli.main import main
from teleop.plan import make_plan
from teleop.robot.constants import constants_for
from teleop.scenario import load_scenario, parse_scenario
from teleop.theory.certificate import certify, initial_V_theorem2, worst_V0_theorem2
from teleop.theory.design import (
    PARAM_NAMES,
    DesignSpec,
    certificate_inputs,
    design,
    gains_from_scalars,
)
from teleop.theory.design.problem import V0_symmetric

ARGS = ["design", "--robot", "planar2", "--delay-max", "0.1", "--tau-h", "1", "--tau-e", "1",
        "--rate", "1000", "--qdot-max", "1", "--drag-max", "10"]


@pytest.fixture(scope="module")
def designed(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("start") / "designed.toml"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main([*ARGS, "--json", "--out", str(out)]) == 0
    return json.loads(buf.getvalue()), out


def _gains(rng: np.random.Generator, n: int) -> Any:
    g = dict(zip(PARAM_NAMES, np.exp(rng.uniform(-3, 3, len(PARAM_NAMES))), strict=True))
    return gains_from_scalars({k: float(v) for k, v in g.items()}, n)


def test_worst_V0_is_the_max_over_the_ball() -> None:
    """No start with ||d|| <= R has a larger V0; one along a joint reaches it; the design's
    scalar form is the same number; R = ||d|| of one start bounds that start's V0."""
    from dataclasses import replace

    rng = np.random.default_rng(2)
    for _ in range(20):
        g = _gains(rng, 3)
        # diagonal gains with distinct entries: the worst joint is the largest a_k
        g = replace(g, P_hat=g.P_hat * np.array([1.0, 2.5, 0.7]))
        R = float(rng.uniform(0.1, 2.0))
        worst = worst_V0_theorem2(g, R)
        d = rng.normal(size=(2000, 3))
        d *= (R * rng.random((2000, 1)) ** (1 / 3)) / np.linalg.norm(d, axis=1, keepdims=True)
        vals = [initial_V_theorem2(g, di, np.zeros(3)) for di in d]
        assert max(vals) <= worst * (1 + 1e-12)
        axis = [initial_V_theorem2(g, R * e, np.zeros(3)) for e in np.eye(3)]
        assert max(axis) == pytest.approx(worst, rel=1e-12)
    g = _gains(rng, 2)
    want = float(V0_symmetric(0.7, np.array(g.sigma_hat), g.P_hat[0], g.master.M_hat[0]))
    assert worst_V0_theorem2(g, 0.7) == pytest.approx(want, rel=1e-12)
    # the default start's formula (THEORY.md): (sigma_hat^2 M_hat P_hat^2 + P_hat/2) ||d||^2
    d = np.array([0.3, -0.4])
    Ph, Mh = g.P_hat[0], g.master.M_hat[0]
    assert initial_V_theorem2(g, d, np.zeros(2)) == pytest.approx(
        (g.sigma_hat ** 2 * Mh * Ph ** 2 + Ph / 2) * float(d @ d), rel=1e-12)


def test_designed_scenario_carries_the_start_error(designed: tuple[dict[str, Any], Path]
                                                   ) -> None:
    d, path = designed
    text = path.read_text()
    assert "start_error_max_rad = 0.5" in text
    plan = make_plan(load_scenario(path))
    assert plan.inputs.start_error_max == 0.5
    assert plan.cert.V0 == pytest.approx(worst_V0_theorem2(plan.gains, 0.5), rel=1e-12)
    assert plan.cert.V0 > 0  # q0 are equal: without the key V0 would be 0
    assert d["certificate"]["V0"] == pytest.approx(plan.cert.V0, rel=1e-12)
    # the design's default sampled margin: 2 (1 - 0.02)
    assert d["sampled_limit"] == pytest.approx(1.96)
    for s in d["sampled"].values():
        assert s["value"] <= 1.96
    # qdot_max 1 rad/s cannot be implied at this drag: the design says the verdict is
    # conditional, and certify agrees
    assert d["speed_constraint"] is False
    assert any("conditional" in n for n in d["notes"])
    assert plan.cert.speed_ok is False and plan.cert.sampled_conditional


def test_start_outside_the_key_is_a_scenario_error(designed: tuple[dict[str, Any], Path],
                                                   tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    _, path = designed
    text = path.read_text().replace("[robot]\n", "[robot]\nq0_master = [0.3, -0.4]\n"
                                    "q0_slave = [-0.2, 0.5]\n")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    capsys.readouterr()
    assert main(["certify", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot.start_error_max_rad" in err[0]
    # within it: certified, with V0 of the worst start (not of this one)
    inside = tmp_path / "inside.toml"
    inside.write_text(path.read_text().replace("[robot]\n", "[robot]\nq0_master = [0.1, 0.2]\n"
                                               "q0_slave = [-0.1, 0.0]\n"))
    plan = make_plan(load_scenario(inside))
    assert plan.cert.V0 == pytest.approx(worst_V0_theorem2(plan.gains, 0.5), rel=1e-12)
    assert plan.cert.V0 > initial_V_theorem2(plan.gains, plan.q0["master"], plan.q0["slave"])


def test_start_error_over_the_box_diagonal_exits_2(designed: tuple[dict[str, Any], Path],
                                                   tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    _, path = designed
    far = tmp_path / "far.toml"
    far.write_text(path.read_text().replace("start_error_max_rad = 0.5",
                                            "start_error_max_rad = 100.0"))
    capsys.readouterr()
    assert main(["certify", str(far)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "diagonal" in err[0] and "start_error_max_rad" in err[0]


@pytest.mark.parametrize("value", ["-0.1", "nan", "100"])
def test_cli_bad_start_error(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*ARGS, f"--start-error-max={value}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--start-error-max" in err[0]


def test_scenario_key_must_be_positive() -> None:
    from teleop.errors import ConfigError

    with pytest.raises(ConfigError, match="start_error_max_rad"):
        parse_scenario("[robot]\nstart_error_max_rad = -1.0\n")


def test_speed_ok_as_a_constraint() -> None:
    """Where it can be met the design makes V's speed bound imply qdot_max: certify's
    speed_ok is then true, the sampled verdict unconditional."""
    spec = DesignSpec(constants_for("planar2"), 0.1, 1.0, 1.0, 1000.0, 15.0, drag_max_nms=20.0,
                      start_error_max_rad=0.5, require_speed_ok=True)
    d = design(spec, explain=False)
    assert d.feasible
    cert = certify(d.to_gains(2), certificate_inputs(d.spec, 2))
    assert cert.feasible and cert.sampled_ok
    assert cert.speed_ok is True and not cert.sampled_conditional
    assert cert.speed is not None and all(c.v_bound <= 15.0 for c in cert.speed.values())
    assert cert.drag_nms is not None and cert.drag_nms <= 20.0 * (1 + 1e-9)
    assert math.isfinite(cert.r_A)
