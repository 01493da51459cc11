"""Machine-readable output stays machine-readable (issue 14): PyBullet's C code prints on file
descriptor 1 (a URDF whose base link has no ``<inertial>`` makes ``loadURDF`` warn there), so
every ``--json`` is checked through real subprocesses with such a URDF; and the ``pybullet build
time`` banner appears only where a robot is loaded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT, SCENARIOS, teleop

_LINK = """  <link name="{name}">
    <inertial><origin xyz="0.5 0 0"/><mass value="1.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <collision><origin xyz="0.5 0 0"/><geometry><box size="1 0.05 0.05"/></geometry></collision>
  </link>
"""
_JOINT = """  <joint name="{name}" type="revolute"><parent link="{a}"/><child link="{b}"/>
    <origin xyz="{x} 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
"""


def no_inertial_urdf(d: Path) -> Path:
    """A planar 2-link arm whose base link has no <inertial> (common in users' files)."""
    body = ('<?xml version="1.0"?>\n<robot name="bare_base">\n  <link name="base"/>\n'
            + _LINK.format(name="l1") + _LINK.format(name="l2")
            + _JOINT.format(name="j1", a="base", b="l1", x=0)
            + _JOINT.format(name="j2", a="l1", b="l2", x=1) + "</robot>\n")
    f = d / "bare_base.urdf"
    f.write_text(body)
    return f


@pytest.fixture
def env(tmp_path: Path) -> dict[str, str]:
    # a fresh constants cache: the robot is loaded (and warns) in the command under test
    return {"TELEOP_CACHE_DIR": str(tmp_path / "cache")}


def scenario_with(tmp_path: Path, urdf: Path) -> Path:
    text = (SCENARIOS / "demo.toml").read_text()
    assert 'urdf = "planar2"' in text
    f = tmp_path / "bare.toml"
    f.write_text(text.replace('urdf = "planar2"', f'urdf = "{urdf}"'))
    return f


def test_loading_this_urdf_does_print_on_fd1(tmp_path: Path) -> None:
    """The premise of this file, so that the tests below can fail: without the redirection,
    PyBullet itself writes the warning on descriptor 1."""
    urdf = no_inertial_urdf(tmp_path)
    code = ("import pybullet as p\nc = p.connect(p.DIRECT)\n"
            f"p.loadURDF({str(urdf)!r}, useFixedBase=True, physicsClientId=c)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60).stdout
    assert "No inertial data" in out


def test_certify_json_parses(tmp_path: Path, env: dict[str, str]) -> None:
    scen = scenario_with(tmp_path, no_inertial_urdf(tmp_path))
    p = teleop("certify", str(scen), "--json", check=False, env=env)
    assert p.returncode in (0, 1), p.stderr[-2000:]
    d = json.loads(p.stdout)
    assert "feasible" in d
    assert "No inertial data" in p.stderr and "pybullet build time" in p.stderr


def test_design_json_parses(tmp_path: Path, env: dict[str, str]) -> None:
    urdf = no_inertial_urdf(tmp_path)
    # infeasible at 1 Hz (the sampled loop): a JSON verdict, exit 1
    p = teleop("design", "--robot", str(urdf), "--delay-max", "2", "--tau-h", "1", "--tau-e", "1",
               "--rate", "1", "--qdot-max", "2", "--json", check=False, env=env)
    assert p.returncode == 1, p.stderr[-2000:]
    assert json.loads(p.stdout)["feasible"] is False
    assert "No inertial data" in p.stderr


@pytest.mark.parametrize("args", [["--help"], ["certify", "BAD"]])
def test_no_banner_where_no_robot_is_loaded(tmp_path: Path, args: list[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("x = [\n")
    p = teleop(*[str(bad) if a == "BAD" else a for a in args], check=False)
    assert p.returncode == (0 if args == ["--help"] else 2)
    assert "pybullet build time" not in p.stderr + p.stdout
    assert "Traceback" not in p.stderr


@pytest.mark.slow
def test_run_and_summarize_json_parse(tmp_path: Path, env: dict[str, str]) -> None:
    scen = scenario_with(tmp_path, no_inertial_urdf(tmp_path))
    rrd, js = tmp_path / "r.rrd", tmp_path / "s.json"
    p = teleop("run", str(scen), "--duration", "0.3", "--allow-uncertified", "--quiet",
               "--save", str(rrd), "--summary-json", str(js), check=False, env=env)
    assert p.returncode in (0, 1), p.stderr[-3000:]
    assert "No inertial data" not in p.stdout
    live = json.loads(js.read_text())
    p = teleop("summarize", str(rrd), "--json", env=env)
    assert json.loads(p.stdout)["trajectory_digest"] == live["trajectory_digest"]


def test_python_stdout_still_works_after_a_robot(tmp_path: Path) -> None:
    """The redirection is undone: what Python prints after a load reaches the real stdout."""
    urdf = no_inertial_urdf(tmp_path)
    code = ("from teleop.robot.arm import Robot\nprint('before', flush=True)\n"
            f"r = Robot({str(urdf)!r})\nprint('after')\nr.close()\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=ROOT, env=dict(os.environ))
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["before", "after"]
    assert "No inertial data" in p.stderr
