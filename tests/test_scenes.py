"""Scenes that keep their declared bound (issue 14): the shipped wall scenarios' compliant contact
keeps tau_e within tau_max_nm on every tick, in the loop the digests are pinned on (the sites'
engines, operator and scene, the middleman's seeded decisions); the rigid wall is still there and
its impacts are counted and reported as a broken premise, never capped."""

from __future__ import annotations

import re

import pytest

from teleop.errors import ConfigError
from teleop.lab.inproc import run_inproc
from teleop.observe.summary import summarize
from teleop.plan import make_plan
from teleop.scenario import load_scenario
from tests.helpers import SCENARIOS, teleop

RIGID = {"environment.wall_stiffness_n_per_m": None, "environment.wall_damping_n_s_per_m": None}


def _summary(name: str, over: dict[str, object] | None = None) -> dict[str, object]:
    plan = make_plan(load_scenario(SCENARIOS / name, over))
    res = run_inproc(plan)
    assert res.view is not None
    return summarize(res.view, plan)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["planar2_wall.toml", "iiwa_wall.toml"])
def test_shipped_walls_keep_tau_e_within_its_bound(name: str) -> None:
    s = _summary(name)
    v, tq = s["violations"], s["torque"]
    assert isinstance(v, dict) and isinstance(tq, dict)
    assert tq["tau_e_max_norm"] > 0.05  # the wall is touched, and pushes back
    assert v["tau_e_over_bound_ticks"] == 0
    assert tq["tau_e_max_norm"] <= tq["tau_e_bound"]
    assert "tau_e" not in s["broken_premises"]  # type: ignore[operator]


@pytest.mark.slow
def test_a_rigid_wall_is_a_broken_premise_not_a_capped_one() -> None:
    s = _summary("planar2_wall.toml", RIGID)
    v, tq = s["violations"], s["torque"]
    assert isinstance(v, dict) and isinstance(tq, dict)
    assert v["tau_e_over_bound_ticks"] > 0
    assert tq["tau_e_max_norm"] > 10 * tq["tau_e_bound"]  # measured as it is: not clipped
    assert "tau_e" in s["broken_premises"]  # type: ignore[operator]


def test_wall_stiffness_and_damping_go_together(tmp_path) -> None:
    with pytest.raises(ConfigError, match="wall_stiffness_n_per_m and wall_damping_n_s_per_m"):
        load_scenario(SCENARIOS / "planar2_wall.toml", {"environment.wall_damping_n_s_per_m": None})
    with pytest.raises(ConfigError, match="environment.wall_stiffness_n_per_m"):
        load_scenario(SCENARIOS / "planar2_wall.toml", {"environment.wall_stiffness_n_per_m": -1.0})
    bad = tmp_path / "bad.toml"
    text = (SCENARIOS / "planar2_wall.toml").read_text()
    cut = re.sub(r"(?m)^wall_damping_n_s_per_m = .*$", "", text)
    assert cut != text  # the line was there to cut
    bad.write_text(cut)
    p = teleop("certify", str(bad), check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "wall_stiffness_n_per_m" in p.stderr
