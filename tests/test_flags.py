"""The flags every process shares (teleop.flags), in one process: what a child is handed is
what the launcher was given, and usage errors end like a bad scenario."""

from __future__ import annotations

import argparse
import os

import pytest

from teleop.errors import ConfigError
from teleop.flags import (
    Parser,
    add_network_args,
    add_scenario_args,
    apply_zenoh_config,
    overrides_of,
    scenario_args_of,
    token_of,
)


def parser() -> Parser:
    p = Parser(prog="probe")
    add_scenario_args(p)
    add_network_args(p)
    return p


def test_a_child_gets_the_scenario_flags_it_was_given():
    a = parser().parse_args(["s.toml", "--duration", "2.5", "--clock", "wall", "--seed", "7"])
    assert overrides_of(a) == {"run.duration_s": 2.5, "run.clock": "wall", "run.seed": 7}
    child = parser().parse_args(scenario_args_of(a))  # as a child process parses them
    assert child.scenario == "s.toml" and overrides_of(child) == overrides_of(a)


def test_no_flag_no_override():
    a = parser().parse_args(["s.toml"])
    assert overrides_of(a) == {} and scenario_args_of(a) == ["s.toml"]


def test_usage_error_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        parser().parse_args(["s.toml", "--clock", "sundial"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("teleop: error: argument --clock")
    assert "Traceback" not in "\n".join(err)


def test_token_from_file_flag_or_open(tmp_path):
    f = tmp_path / "token"
    f.write_text("s3cret\n")
    p = parser()
    assert token_of(p.parse_args(["s.toml", "--token-file", str(f)])) == "s3cret"
    assert token_of(p.parse_args(["s.toml", "--token", "t"])) == "t"
    assert token_of(p.parse_args(["s.toml"])) == "open"
    with pytest.raises(ConfigError, match="--token-file"):
        token_of(p.parse_args(["s.toml", "--token-file", str(tmp_path / "none")]))


def test_zenoh_config_must_exist_and_reaches_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("TELEOP_ZENOH_CONFIG", raising=False)
    with pytest.raises(ConfigError, match="no such file"):
        apply_zenoh_config(argparse.Namespace(zenoh_config=str(tmp_path / "none.json5")))
    conf = tmp_path / "z.json5"
    conf.write_text("{}")
    apply_zenoh_config(argparse.Namespace(zenoh_config=str(conf)))
    assert os.environ["TELEOP_ZENOH_CONFIG"] == str(conf.resolve())
