"""Designed sweep cells (teleop/lab/design.py): ``[design]`` and ``design.*`` axes of a SPEC, the
``teleop design`` command a cell gets, and (slow) real designed cells through ``run_cell``."""

from __future__ import annotations

from pathlib import Path

import pytest

from teleop.errors import ConfigError
from teleop.lab import design as ld
from teleop.lab import spec as sp
from teleop.lab.cells import _files_of, cell_key, expand
from teleop.lab.runner import payload_of, run_cell

ROOT = Path(__file__).resolve().parents[1]
HAND = ROOT / "tests" / "scenarios" / "planar2_hand_gains.toml"  # known gains: P = 10, D = 1.5
BASE = f'base = "{HAND}"\n'


def spec(tmp: Path, text: str) -> sp.SweepSpec:
    p = tmp / "spec.toml"
    p.write_text(text)
    return sp.load_spec(p)


def test_design_axis_sets_constraints_not_scenario_keys(tmp_path: Path) -> None:
    s = spec(tmp_path, BASE + """
[design]
start_error_max_rad = 0.5
[grid]
"network.delay_max_s" = [0.05, 0.1]
"design.drag_max_nms" = [1.0, 10.0]
""")
    cells = expand(s)
    assert len(cells) == 4
    for c in cells:
        assert c.design == {"start_error_max_rad": 0.5,
                            "drag_max_nms": c.params["design.drag_max_nms"]}
        assert "design" not in c.scenario  # never a scenario table
        assert c.scenario["controller"]["P"] == 10.0  # the base's, until the worker designs
        assert payload_of(c)["design"] == c.design
    assert [c.params["design.drag_max_nms"] for c in cells] == [1.0, 10.0, 1.0, 10.0]
    assert len({c.key for c in cells}) == 4  # the constraint is part of the key
    # same scenario and a different drag bound: different keys
    assert cells[0].scenario == cells[1].scenario and cells[0].key != cells[1].key


def test_undesigned_cells_keep_their_keys(tmp_path: Path) -> None:
    """Results written before designed cells existed stay valid: no design, the same key."""
    (c,) = expand(spec(tmp_path, BASE))
    assert c.design is None
    assert c.key == cell_key(c.scenario, _files_of(c.scenario), None)
    assert c.key != cell_key(c.scenario, _files_of(c.scenario), None, {"drag_max_nms": 10.0})


def test_a_variant_can_set_a_constraint(tmp_path: Path) -> None:
    s = spec(tmp_path, BASE + '[cells.soft]\n"design.drag_max_nms" = 2.0\n[cells.hand]\n')
    soft, hand = expand(s)
    assert soft.design == {"drag_max_nms": 2.0} and hand.design is None


def test_design_command_takes_the_cell_scenario(tmp_path: Path) -> None:
    s = spec(tmp_path, BASE + """
[set]
"environment.tau_max_nm" = 2.0
"robot.qdot_max_rad_s" = 3.0
"network.slave_to_master" = { delay_max_s = 0.08 }
[design]
drag_max_nms = 10.0
seed = 4
""")
    (c,) = expand(s)
    cmd = ld.design_command(c.scenario, c.design or {}, tmp_path / "d.toml")
    args = dict(zip(cmd[4::2], cmd[5::2], strict=False))
    assert cmd[2:4] == ["teleop.cli", "design"]
    assert args["--robot"] == "planar2"
    assert float(args["--delay-max"]) == 0.08  # the larger of the two directions (0.05 base)
    assert float(args["--tau-h"]) == 1.0 and float(args["--tau-e"]) == 2.0
    assert float(args["--rate"]) == 1000.0 and float(args["--qdot-max"]) == 3.0
    assert float(args["--drag-max"]) == 10.0 and args["--seed"] == "4"
    assert cmd[-3:] == ["--json", "--out", str(tmp_path / "d.toml")]


def test_apply_design_replaces_the_controller_and_the_robot_keys() -> None:
    scen = {"robot": {"urdf": "planar2", "q0_master": [0.0, 0.0], "torque_max_nm": 9.0},
            "controller": {"type": "didi", "P": 10.0, "K0": 3.0}}
    designed = {"robot": {"urdf": "planar2", "start_error_max_rad": 0.5},
                "controller": {"type": "didi", "P": 17.0}}
    out = ld.apply_design(scen, designed)
    assert out["controller"] == {"type": "didi", "P": 17.0}  # the base's K0 went with it
    assert out["robot"] == {"urdf": "planar2", "q0_master": [0.0, 0.0],
                            "start_error_max_rad": 0.5}
    assert scen["controller"]["P"] == 10.0  # the input is not changed


@pytest.mark.parametrize("text, needle", [
    ('[design]\nbogus = 1.0\n', "design.bogus: unknown design constraint"),
    ('[design]\ndrag_max_nms = "ten"\n', "design.drag_max_nms: expected a finite number"),
    ('[design]\nseed = 1.5\n', "design.seed: expected an integer"),
    ('[grid]\n"design.drag_max_nms" = [1.0, nan]\n', "[grid]: design.drag_max_nms"),
    ('[grid]\n"design.nope" = [1.0]\n', "design.nope: unknown"),
    ('[scale]\n"design.drag_max_nms" = [2.0]\n', "a design constraint is not scaled"),
    ('[set]\n"design.eps" = true\n', "[set]: design.eps: expected a finite number"),
    ('[cells.a]\n"design.margin" = "x"\n', "[cells.a]: design.margin"),
])
def test_bad_design_constraints_name_the_key(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(ConfigError) as e:
        spec(tmp_path, BASE + text)
    assert needle in str(e.value) and "\n" not in str(e.value)


# --------------------------------------------------------------------------------------------
# real designs through the worker (teleop design, then teleop run: slow)
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_a_designed_cell_runs_with_the_designed_gains(tmp_path: Path) -> None:
    (c,) = expand(spec(tmp_path, BASE + """
duration_s = 1.0
[design]
drag_max_nms = 10.0
start_error_max_rad = 0.5
"""))
    payload = payload_of(c)
    payload["timeout_s"] = 900.0  # the design is CPU-bound; a loaded host needs time
    r = run_cell(payload)
    assert r["status"] == "ok", r.get("stderr_tail")
    d, b = r["design"], r["summary"]["bounds"]
    assert d["status"] == "ok" and d["feasible"] is True
    # the run's certificate is the design's: its r_A, and the drag it was bounded by
    assert b["r_A"] == pytest.approx(d["r_A"], rel=1e-9)
    assert b["drag_nms"] <= 10.0 * (1 + 1e-6)
    assert b["feasible"] and b["sampled_ok"]
    assert d["gains"]["P"] != 10.0  # not the base's hand-picked gains


@pytest.mark.slow
def test_an_infeasible_design_is_a_refused_cell_with_its_message(tmp_path: Path) -> None:
    (c,) = expand(spec(tmp_path, BASE + "duration_s = 1.0\n[design]\ndrag_max_nms = 0.01\n"))
    payload = payload_of(c)
    payload["timeout_s"] = 900.0
    r = run_cell(payload)
    assert r["status"] == "refused" and "summary" not in r
    assert r["design"]["feasible"] is False and "drag" in r["design"]["binding"]
    assert r["stderr_tail"].startswith("design: infeasible: drag_nms <= 0.01")


def test_line_figure_names_its_groups_with_the_group_format(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """e8's figure: one set of lines per delay bound, named by ``group_format``."""
    from test_report import synthetic_results

    from teleop.lab import charts, results

    legends: list[list[str]] = []
    real = charts.finish

    def spy(fig, path, cfg, caption):  # type: ignore[no-untyped-def]
        legends.append([t.get_text() for t in fig.axes[0].get_legend().get_texts()])
        return real(fig, path, cfg, caption)

    monkeypatch.setattr(charts, "finish", spy)
    rep = results.Report(synthetic_results(tmp_path))
    charts.fig_line(rep, {"x": "scale:controller.omega", "y": ["bounds.r_A", "error.max"],
                          "group": "dbar_m2s_s", "group_format": "dbar {} s"},
                    tmp_path / "f.png")
    assert (tmp_path / "f.png").is_file()
    (names,) = legends
    for g in ("0.05", "0.1"):
        assert f"r_A [rad] (dbar {g} s)" in names and f"max ‖e‖ [rad] (dbar {g} s)" in names
