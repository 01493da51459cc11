"""teleop report: the figures and the markdown of a sweep's results (synthetic results
folders, no runs); the console summary's warnings."""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teleop.cli.console import warnings
from teleop.errors import ConfigError
from teleop.lab import report as rc
from teleop.lab import results
from teleop.lab.cells import expand
from teleop.lab.spec import load_spec

DEMO = Path(__file__).resolve().parents[1] / "scenarios" / "demo.toml"
BASE = f'base = "{DEMO}"\n'


def spec(tmp: Path, text: str) -> Any:
    p = tmp / "spec.toml"
    p.write_text(text)
    return load_spec(p)


# --------------------------------------------------------------------------------------------
# figures and markdown of a synthetic results folder
# --------------------------------------------------------------------------------------------

def _png_size(p: Path) -> tuple[int, int]:
    head = p.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def synthetic_results(tmp_path: Path, *, with_series: bool = True) -> Path:
    """A results folder of four finished cells with made-up summaries and series (no runs)."""
    s = spec(tmp_path, BASE + """
[grid]
"network.delay_max_s" = [0.05, 0.1]
[scale]
"controller.omega" = [1, 2]
""")
    cells = expand(s)
    res = results.Results(tmp_path / "res")
    res.write_index(s, cells)
    t = np.linspace(0, 8, 801)
    for i, c in enumerate(cells):
        err = 0.5 * np.exp(-t) + 0.01 * (i + 1)
        V = 2.7 * np.exp(-2 * t)
        env = np.sqrt(0.6 * (2.7 * np.exp(-0.2 * t) + 2.5))
        ser = {"t": t, "err": err, "envelope": env, "envelope_paper": env * 0.8,
               "V": V, "V_bound": 2.7 * np.exp(-0.2 * t) + 2.5, "V_bound_paper": V + 1,
               "tau_m": np.ones((len(t), 2)), "tau_h": np.ones((len(t), 2)) * 0.5,
               "radii": np.array([1.77, 1.22, 1.44, 1.0, 0.2, 0.2])}
        buf = io.BytesIO()
        np.savez(buf, **ser)
        series = {"series": buf.getvalue()} if with_series else {}
        res.write_cell(c, {"key": c.key, "status": "ok", **series,
                           "summary": {"error": {"max": float(err.max()),
                                                 "max_after_release": 0.02 * (i + 1),
                                                 "steady": 0.05},
                                       "bounds": {"r_A": 1.22, "r_A_paper": 1.0, "r_I": 1.77,
                                                  "kappa": 0.2, "feasible": i != 3,
                                                  "feasible_paper": False,
                                                  "sampled_ok": i != 2}},
                           "metrics": {"decay.release_s": 5.0, "decay.V_rate_fit": 2.0,
                                       "decay.V_rate_min": 1.5, "decay.err_rate_fit": 1.0,
                                       "energy.controllers_absorbed_J": 0.1 * i,
                                       "energy.operator_in_J": 0.2,
                                       "ratio.steady_over_r_A": 0.05 / 1.22}})
    res.write_table(cells)
    return res.dir


def test_report_draws_every_figure_kind_from_a_results_folder(tmp_path: Path) -> None:
    rep = results.Report(synthetic_results(tmp_path))
    out = tmp_path / "img"
    figs = [{"kind": k} for k in ("timeseries", "sup_vs_bound", "decay", "bars")] + [
        {"kind": "map", "x": "network.delay_max_s", "y": "scale:controller.omega"},
        {"kind": "line", "x": "scale:controller.omega", "y": ["bounds.r_A", "error.max"]},
        {"kind": "compare", "by": "network.delay_max_s"}]
    drawn = rc.draw_figures(rep, out, "t_", figs)
    for (p, _title, cap), fc in zip(drawn, figs, strict=True):
        assert p is not None, f"{fc['kind']}: {cap}"
        w, h = _png_size(p)
        assert w > 300 and h > 200
    cap = drawn[1][2]  # sup_vs_bound: the largest measured / r_A
    assert f"{0.08 / 1.22:.3g}" in cap
    assert "3 of 4 cells certified" in drawn[4][2]
    md = rc.make_report(rep.dir, tmp_path / "rep")
    text = md.read_text()
    assert text.count("![") == 3  # the default figures: timeseries, sup_vs_bound, map
    assert "| delay_max_s=0.1 omegax2 |" in text  # one seed: the name without it


def test_an_unknown_figure_kind_fails_before_anything_is_drawn(tmp_path: Path) -> None:
    rep = results.Report(synthetic_results(tmp_path))
    with pytest.raises(ConfigError, match="figure 2: unknown kind 'pie'"):
        rc.draw_figures(rep, tmp_path / "img", "x", [{"kind": "bars"}, {"kind": "pie"}])
    assert not (tmp_path / "img").exists()


def test_a_figure_the_results_cannot_draw_says_why_instead_of_a_broken_link(
        tmp_path: Path) -> None:
    folder = synthetic_results(tmp_path, with_series=False)
    drawn = rc.draw_figures(results.Report(folder), tmp_path / "img", "t_",
                            [{"kind": "timeseries"}, {"kind": "bars"}])
    (p0, _, cap0), (p1, _, _) = drawn
    assert p0 is None and "not drawn" in cap0 and "no finished cell with a series" in cap0
    assert p1 is not None and p1.is_file()  # the table's figures need no series
    text = rc.make_report(folder, tmp_path / "rep").read_text()
    assert "](img/)" not in text
    assert "*timeseries: (not drawn: timeseries: no finished cell with a series)*" in text


def test_markdown_table_names_rows_and_formats_values() -> None:
    rows = [{"name": "a|b", "error.max": 0.12345, "bounds.feasible": False, "status": None}]
    lines = rc.markdown_table(rows, ["error.max", "bounds.feasible", "status"]).splitlines()
    assert lines[0] == "| cell | max ‖e‖ [rad] | certified | status |"
    assert lines[2] == "| a/b | 0.1235 | **no** | – |"


# --------------------------------------------------------------------------------------------
# the console summary
# --------------------------------------------------------------------------------------------

def summary(age_over: int = 0, miss_m: float | None = None) -> dict[str, Any]:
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


def test_the_results_page_draws_through_the_report_figures(tmp_path: Path) -> None:
    # experiments/write_results.py is not a package module: load it by path
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    sp = importlib.util.spec_from_file_location("write_results",
                                                root / "experiments" / "write_results.py")
    assert sp is not None and sp.loader is not None
    wr = importlib.util.module_from_spec(sp)
    sp.loader.exec_module(wr)
    folder = synthetic_results(tmp_path)
    doc = wr.Doc(tmp_path / "docs")
    rep = doc.section(folder.parent, folder.name)
    cap = doc.figure(rep, "x_bars", {"kind": "bars", "title": "T", "caption": "C"})
    assert cap == "C"
    assert doc.lines == ["## spec", "", "![T](img/results/x_bars.png)", "", "*C*", ""]
    assert _png_size(tmp_path / "docs" / "img" / "results" / "x_bars.png")[0] > 300
    with pytest.raises(ConfigError, match="x_pie: unknown kind 'pie'"):
        doc.figure(rep, "x_pie", {"kind": "pie"})
