"""Designed cells: the gains of a cell from ``teleop design`` instead of the base scenario.

A SPEC's ``[design]`` table (and ``design.KEY`` on a grid axis or in a variant) names the design
constraints; the rest of the design's input is the cell's own scenario, so a grid over
``network.delay_max_s`` designs for each delay bound::

    [design]
    start_error_max_rad = 0.5          # --start-error-max
    [grid]
    "design.drag_max_nms" = [1, 10, 100]   # --drag-max, one design per value

robot (``robot.urdf``), dbar (the larger of the two directions' ``delay_max_s``), the input
bounds (``operator.tau_max_nm``, ``environment.tau_max_nm``), the rate (``run.control_rate_hz``)
and the speed bound (``robot.qdot_max_rad_s``, when set) come from the cell. The worker runs the
design before the run and puts its ``[controller]`` and its ``robot`` keys
(``start_error_max_rad``, ``torque_max_nm``) into the cell's scenario; an infeasible design is
a result (the cell is ``refused``, with the design's message), not a failure.
"""

from __future__ import annotations

import contextlib
import json
import math
import subprocess
import sys
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from teleop.errors import ConfigError
from teleop.lab.dotted import copy_data, get_dotted

PREFIX = "design."
#: design constraint -> the `teleop design` flag that takes it
FLAGS = {"drag_max_nms": "--drag-max", "start_error_max_rad": "--start-error-max",
         "torque_max_nm": "--torque-max", "margin": "--margin",
         "sampled_margin": "--sampled-margin", "eps": "--eps", "seed": "--seed"}
#: keys the design writes into [robot] besides what the cell already has
ROBOT_KEYS = ("start_error_max_rad", "torque_max_nm")


def is_design_key(key: str) -> bool:
    return key.startswith(PREFIX)


def check_constraint(key: str, value: Any, where: str) -> None:
    """One design constraint (``key`` without the prefix): known, and a finite number (an
    integer for the seed)."""
    if key not in FLAGS:
        raise ConfigError(f"{where}: design.{key}: unknown design constraint "
                          f"(known: {', '.join(FLAGS)})")
    num = isinstance(value, int | float) and not isinstance(value, bool)
    if key == "seed":
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
            raise ConfigError(f"{where}: design.seed: expected an integer >= 0, got {value!r}")
    elif not (num and math.isfinite(float(value))):
        raise ConfigError(f"{where}: design.{key}: expected a finite number, got {value!r}")


def design_inputs(scenario: Mapping[str, Any]) -> dict[str, Any]:
    """What the design takes from a validated cell scenario (every key has a default there)."""
    net = scenario.get("network") or {}
    dbars = [net.get("delay_max_s")] + [(net.get(d) or {}).get("delay_max_s")
                                        for d in ("master_to_slave", "slave_to_master")]
    inputs = {
        "robot": get_dotted(scenario, "robot.urdf"),
        "delay_max_s": max(float(x) for x in dbars if x is not None),
        "tau_h": get_dotted(scenario, "operator.tau_max_nm"),
        "tau_e": get_dotted(scenario, "environment.tau_max_nm"),
        "rate_hz": get_dotted(scenario, "run.control_rate_hz"),
        "qdot_max": get_dotted(scenario, "robot.qdot_max_rad_s"),
    }
    return inputs


def design_command(scenario: Mapping[str, Any], constraints: Mapping[str, Any],
                   out: Path) -> list[str]:
    """``teleop design`` for a cell: its scenario's robot, dbar, bounds and rate, the
    constraints; the designed scenario written to ``out``, the report as JSON on stdout."""
    i = design_inputs(scenario)
    cmd = [sys.executable, "-m", "teleop.cli", "design", "--robot", str(i["robot"]),
           "--delay-max", repr(float(i["delay_max_s"])), "--tau-h", repr(float(i["tau_h"])),
           "--tau-e", repr(float(i["tau_e"])), "--rate", repr(float(i["rate_hz"]))]
    if i["qdot_max"] is not None:
        cmd += ["--qdot-max", repr(float(i["qdot_max"]))]
    for k, v in constraints.items():
        cmd += [FLAGS[k], str(v) if k == "seed" else repr(float(v))]
    return cmd + ["--json", "--out", str(out)]


def apply_design(scenario: Mapping[str, Any], designed: Mapping[str, Any]) -> dict[str, Any]:
    """The cell's scenario with the designed [controller] (all of it) and robot keys."""
    s: dict[str, Any] = copy_data(dict(scenario))
    s["controller"] = copy_data(dict(designed["controller"]))
    robot = dict(s.get("robot") or {})
    for k in ROBOT_KEYS:
        robot.pop(k, None)
        if k in (designed.get("robot") or {}):
            robot[k] = designed["robot"][k]
    s["robot"] = robot
    return s


#: what a cell's result keeps of the design's report
KEEP = ("feasible", "message", "binding", "notes", "r_A", "r_I", "r_A_supremum", "drag_max_nms",
        "speed_constraint", "design_time_s", "gains")


def run_design(scenario: Mapping[str, Any], constraints: Mapping[str, Any], work: Path,
               timeout_s: float) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """Design a cell's gains in ``work``: (the scenario with them or None, the design's
    report: ``status`` ok / refused (infeasible) / failed, and what KEEP names)."""
    out = work / "designed.toml"
    cmd = design_command(scenario, constraints, out)
    try:
        p = subprocess.run(cmd, cwd=work, capture_output=True, text=True, timeout=timeout_s,
                           stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return None, {"status": "failed", "message": f"design timed out after {timeout_s} s"}
    report: dict[str, Any] = {}
    with contextlib.suppress(json.JSONDecodeError):
        report = json.loads(p.stdout) if p.stdout.strip() else {}
    info: dict[str, Any] = {k: report.get(k) for k in KEEP if k in report}
    err = [ln for ln in p.stderr.strip().splitlines() if "pybullet build time" not in ln]
    if p.returncode == 1 and report.get("feasible") is False:
        info.update(status="refused", message=f"design: {report.get('message')}")
        return None, info
    if p.returncode != 0 or not out.is_file():
        info.update(status="failed", message=f"design exited {p.returncode}: "
                    f"{err[-1] if err else 'no message'}")
        return None, info
    info["status"] = "ok"
    return apply_design(scenario, tomllib.loads(out.read_text())), info
