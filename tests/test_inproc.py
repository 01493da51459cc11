"""The in-process engine (``teleop.lab.inproc``, ``teleop run --engine inproc``): the same run as
the three processes, in one process.

The pinned digests of every shipped scenario run through it (``tests/test_digests.py``); here:
the summary key for key against the three processes on a walk, a lossy duplicating and a
reordering channel (slow), the recording it writes, the delay of a constant channel rounded as
the middleman rounds it, and the flags it refuses."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from helpers import ROOT, run_summary, teleop

from teleop.lab.inproc import constant_channels, run_inproc, run_single
from teleop.net.roles import SITES
from teleop.plan import make_plan
from teleop.scenario import load_scenario

#: what only the three processes have (the issue's list): compared apart below
PROCESS_ONLY_TIMING = ("wall_time_s", "lockstep_wait_s", "t0_monotonic_ns", "clock_offset_ns",
                       "clock_offset_uncertainty_ns")
PROCESS_ONLY_NETWORK = ("rejected", "rejected_by_reason", "release_lateness_s")


def _plan(scenario: str, **over: Any) -> Any:
    return make_plan(load_scenario(ROOT / scenario, {"run.duration_s": 1.0, **over}))


def _diff(a: Any, b: Any, where: str = "") -> list[str]:
    """Where two summaries differ (recursively; floats exactly)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}.{k}: only in one" for k in set(a) ^ set(b)]
        for k in sorted(set(a) & set(b)):
            out += _diff(a[k], b[k], f"{where}.{k}")
        return out
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def _strip(s: dict[str, Any]) -> dict[str, Any]:
    """The summary less what only processes have and what is measured (wall time)."""
    s = json.loads(json.dumps(s))
    t = s.pop("timing")
    for site in SITES:
        for k in PROCESS_ONLY_TIMING:
            t[site].pop(k)
    s["timing_sites"] = {site: t[site] for site in SITES}
    for d in s["network"].values():
        for k in PROCESS_ONLY_NETWORK:
            d.pop(k)
    return s


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["scenarios/demo.toml",  # walk delay, FIFO
                                      "scenarios/planar2_jitter_loss.toml",  # loss, dup, bursts
                                      "scenarios/planar2_wall.toml"])  # non-FIFO jitter
def test_the_summary_is_the_three_processes_one_key_for_key(tmp_path: Path,
                                                             scenario: str) -> None:
    args = ("--duration", "1.5", "--clock", "lockstep", "--seed", "3")
    procs = run_summary(tmp_path, ROOT / scenario, *args, name="procs")
    inproc = run_summary(tmp_path, ROOT / scenario, *args, "--engine", "inproc", name="inproc")
    assert inproc["trajectory_digest"] == procs["trajectory_digest"]
    assert _diff(_strip(inproc), _strip(procs)) == []
    # what only processes have: null or nothing in-process
    for site in SITES:
        assert all(inproc["timing"][site][k] is None for k in PROCESS_ONLY_TIMING)
        assert procs["timing"][site]["wall_time_s"] > 0
    for d in inproc["network"].values():
        assert d["rejected"] == 0 and d["rejected_by_reason"] == {}
        assert d["release_lateness_s"] is None
    t = inproc["timing"]
    assert t["wall_time_s"] > 0 and t["realtime_factor"] == pytest.approx(1.5 / t["wall_time_s"])
    if "jitter_loss" in scenario:  # the channel did lose and duplicate
        net = inproc["network"]["master_to_slave"]
        assert net["lost"] > 0 and net["duplicated"] > 0
    if "planar2_wall" in scenario:
        assert sum(n["reordered"] for n in inproc["network"].values()) > 0


def test_inproc_run_records_what_it_summarizes(tmp_path: Path) -> None:
    """``teleop run --engine inproc --save``: the recording gives back the live summary."""
    out, rrd = tmp_path / "s.json", tmp_path / "r.rrd"
    teleop("run", "scenarios/planar2_jitter_loss.toml", "--engine", "inproc", "--duration",
           "0.6", "--quiet", "--summary-json", str(out), "--save", str(rrd))
    live = json.loads(out.read_text())
    p = teleop("summarize", str(rrd), "--json")
    again = json.loads(p.stdout)
    assert again["trajectory_digest"] == live["trajectory_digest"]
    assert again["ticks"] == live["ticks"] == 600 and again["complete"] is True
    for k in ("error", "violations", "delay", "V", "bounds"):
        assert _diff(again[k], live[k], k) == []
    net = live["network"]["master_to_slave"]
    assert net["sent"] == 600 and net["delivered"] + net["lost"] == 600


def test_the_engine_digest_does_not_depend_on_the_recording_or_progress(tmp_path: Path) -> None:
    from teleop.recording.writer import Recorder

    plan = _plan("scenarios/demo.toml", **{"run.duration_s": 0.5})
    seen: list[int] = []
    with Recorder(save=tmp_path / "x.rrd", run_id="x") as rec:
        a = run_inproc(plan, recorder=rec, progress=seen.append)
    b = run_inproc(plan)
    assert a.digest == b.digest and len(a.view.t) == 500
    assert seen == list(range(100, 501, 100))
    assert (tmp_path / "x.rrd").stat().st_size > 10_000
    assert a.finals["master"]["complete"] and a.netstats["master_to_slave"]["received"] == 500


def test_a_stopped_run_says_it_is_incomplete() -> None:
    plan = _plan("scenarios/demo.toml", **{"run.duration_s": 0.5})
    calls = iter(range(100))
    r = run_inproc(plan, stop=lambda: next(calls) >= 2)
    assert r.n_ticks == 200 and not r.finals["slave"]["complete"]


@pytest.mark.parametrize("dbar", [0.025, 0.0255, 0.0259])
def test_a_constant_channel_at_its_cap_stays_within_dbar(dbar: float) -> None:
    """The default of the design tests' loop: each channel at its cap, in whole ticks as the
    middleman rounds it (the old loop's ceil((dbar - dt)/dt) went one tick over dbar when dbar
    was not a whole number of periods)."""
    plan = _plan("bench/scenarios/planar2_const20ms.toml",
                 **{"network.delay_max_s": dbar, "run.duration_s": 0.2})
    specs = constant_channels(plan)
    assert all(s.params["delay_s"] == s.cap_s for s in specs.values())
    r = run_single(plan)
    assert r.min_ticks == {"master": 24, "slave": 24}  # floor((dbar - dt) / dt), dt = 1 ms
    assert all(c["age_over_dbar"] == 0 for c in r.counts.values())
    # the age at use reaches the cap: the delay is the cap's, not less
    assert max(r.view.slave["age_s"]) == pytest.approx(0.024)


def test_a_delay_over_the_cap_is_kept() -> None:
    plan = _plan("scenarios/demo.toml", **{"run.duration_s": 0.2})
    over = {s: plan.dbar[s] + plan.dt_s for s in SITES}
    r = run_single(plan, delay_s=over)
    assert r.counts["slave"]["age_over_dbar"] > 0


@pytest.mark.parametrize("argv, says", [
    (["--clock", "wall"], "--clock wall needs the three processes"),
    (["--listen", "tcp/127.0.0.1:7999"], "--listen needs the three processes"),
    (["--clock", "lockstep", "--gui"], "--gui needs the three processes"),
])
def test_inproc_refuses_what_only_processes_do(argv: list[str], says: str) -> None:
    p = teleop("run", "scenarios/demo.toml", "--engine", "inproc", *argv, check=False,
               timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    err = [ln for ln in lines if "pybullet build time" not in ln]
    assert len(err) == 1 and says in err[0] and "Traceback" not in p.stderr


def test_a_wall_clock_scenario_is_refused_inproc() -> None:
    p = teleop("run", "bench/scenarios/planar2_walk_wall.toml", "--engine", "inproc",
               check=False, timeout=60)
    assert p.returncode == 2 and "run.clock = 'wall' needs the three processes" in p.stderr
    assert "Traceback" not in p.stderr


# --------------------------------------------------------------------------------------------
# teleop sweep: the in-process engine by default
# --------------------------------------------------------------------------------------------

def _sweep_spec(tmp: Path, body: str) -> Any:
    from teleop.lab import spec as sp

    p = tmp / "spec.toml"
    p.write_text(f'base = "{ROOT / "scenarios" / "demo.toml"}"\n' + body)
    return sp.load_spec(p)


@pytest.mark.parametrize("engine", [None, "inproc", "processes"])
def test_a_sweep_runs_its_cells_with_the_engine_asked(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      engine: str | None) -> None:
    from teleop.lab import runner

    s = _sweep_spec(tmp_path, "seeds = [1, 2]\nduration_s = 0.5\n[cells.a]\n")
    seen: list[dict[str, Any]] = []
    monkeypatch.setattr(runner, "_run_local", lambda payloads, j, on_result: seen.extend(payloads))
    kw = {} if engine is None else {"engine": engine}
    runner.run_sweep(s, tmp_path / "out", quiet=True, **kw)
    assert [p["engine"] for p in seen] == [engine or "inproc"] * 2


def test_a_sweep_refuses_an_unknown_engine(tmp_path: Path) -> None:
    from teleop.errors import ConfigError
    from teleop.lab import runner

    s = _sweep_spec(tmp_path, "duration_s = 0.5\n[cells.a]\n")
    with pytest.raises(ConfigError, match="engine 'threads'"):
        runner.run_sweep(s, tmp_path / "out", quiet=True, engine="threads")


def test_a_sweep_cell_in_process_is_the_cell_of_the_processes_payload(tmp_path: Path) -> None:
    """One real cell through ``run_cell`` in-process: its result carries the summary, the metrics
    of its recording and the digest that the same scenario has through the engine directly."""
    from teleop.lab import runner
    from teleop.lab.cells import expand

    s = _sweep_spec(tmp_path, 'duration_s = 0.4\n[set]\n"operator.release_s" = 0.2\n[cells.a]\n')
    (cell,) = expand(s)
    res = runner.run_cell({**runner.payload_of(cell), "engine": "inproc"})
    assert res["status"] == "ok", res.get("stderr_tail")
    assert res["summary"]["timing"]["master"]["wall_time_s"] is None  # it ran in-process
    assert "metrics" in res and res["summary"]["ticks"] == 400
    from teleop.lab.dotted import to_toml
    from teleop.plan import make_plan
    from teleop.scenario import parse_scenario

    plan = make_plan(parse_scenario(to_toml(cell.scenario)))
    assert run_inproc(plan).digest == res["summary"]["trajectory_digest"]
