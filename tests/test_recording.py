"""Rerun recordings: what a run logs is there, lossless, and enough to recompute its summary.

One short single-process run (demo scenario, 1 s) is logged the way the sites and the launcher
will log it (100-tick batches per site, the joined view in ranges, the middleman's records),
then read back with ``rerun.chunk.RrdReader``. Also: a headless ``spawn`` returns at once, the
dashboards regenerate and load, the writer thread drops instead of blocking, per-process files
merge into one recording, and the CLI summarizes a recording. What a new run takes from a
recording: its scenario (``teleop run --from``) and its operator torque (the ``replay`` model,
which reproduces the recorded run bit for bit against the same controller). The real processes
(``teleop run --save/--serve/--spawn``, a browser) are in ``test_viewer.py``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import threading
import time
import urllib.request
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from teleop import __version__
from teleop.net import wire
from teleop.observe.summary import summarize
from teleop.observe.telemetry import JointView, SiteTrace
from teleop.plan import Plan, make_plan
from teleop.recording import entities as ent
from teleop.recording.recorder import (
    AsyncRecorder,
    LiveJoiner,
    Recorder,
    ViewerServer,
    merge_recordings,
    read_recording,
    summarize_recording,
)
from teleop.scenario import parse_scenario
from teleop.site.loop import run_single

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenarios" / "demo.toml"
OVERRIDES = {"run.duration_s": 1.0}
BATCH = 100  # ticks per telemetry batch, as the sites send them


@pytest.fixture(scope="module")
def plan() -> Plan:
    return make_plan(parse_scenario(DEMO.read_text(), overrides=OVERRIDES, path=DEMO))


@pytest.fixture(scope="module")
def view(plan: Plan) -> JointView:
    return run_single(plan).view


def _netrecs(start: int, n: int) -> wire.NetRecords:
    """A middleman batch: every 10th message lost, every 25th duplicated, delay 20-29 ms,
    released in order (the release tick of k is k + 30)."""
    seq = list(range(start, start + n))
    delays = [[] if k % 10 == 9 else ([0.02 + 0.001 * (k % 10)] * (2 if k % 25 == 0 else 1))
              for k in seq]
    return wire.NetRecords(
        direction="master_to_slave", seq=seq, t_send_s=[k * 1e-3 for k in seq],
        t_recv_s=[k * 1e-3 + 1e-4 for k in seq], delays_s=delays,
        release_tick=[[k + 30] * len(d) for k, d in zip(seq, delays, strict=True)],
        released_seq=[], lateness_s=[], rejected={"bad_token": 2})


def _log_run(rec: Recorder, plan: Plan, view: JointView, *, upto: int | None = None) -> None:
    rec.log_metadata(plan, overrides=OVERRIDES)
    rec.log_world(plan)
    n = len(view.t) if upto is None else upto
    for tr in (view.master, view.slave):
        for a in range(0, n, BATCH):
            rec.log_site_batch(tr.slice(a, min(a + BATCH, n)))
    for a in range(0, n, BATCH):
        b = min(a + BATCH, n)
        rec.log_joint(JointView(view.master.slice(a, b), view.slave.slice(a, b), view.dt_s, 0),
                      plan)


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory, plan: Plan, view: JointView) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    with Recorder(save=path, run_id="test-run", role="test", out=io.StringIO()) as rec:
        _log_run(rec, plan, view)
        rec.log_net_records("master_to_slave", _netrecs(0, 500))
        rec.log_net_records("master_to_slave", _netrecs(500, 1000))  # counts accumulate
    return path


def _chunks(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for ch in RrdReader(path).stream():
        out.setdefault(ch.entity_path, []).append(ch)
    return out


def _rows(chunks: list[Any]) -> int:
    """Rows on the timeline (the static styling chunk of an entity left out)."""
    return sum(c.num_rows for c in chunks if not c.is_static)


def test_streams_exist_with_lengths(rrd: Path, view: JointView) -> None:
    recs = RrdReader(rrd).recordings()
    assert [(r.application_id, r.recording_id) for r in recs] == [("teleop", "test-run")]
    ch = _chunks(rrd)
    N = len(view.t)
    for site in ent.SITES:
        for f in ent.SITE_VECTORS:
            assert _rows(ch[ent.site_vector(site, f)]) == N, f
        assert _rows(ch[ent.site_flags(site)]) == N
        assert _rows(ch[ent.timing_period(site)]) == N
        assert _rows(ch[ent.delay_age(ent.direction_into(site))]) == N
        assert _rows(ch[ent.data(site, "M")]) == N
        for j in ("joint1", "joint2"):  # 3D at 50 Hz
            assert _rows(ch[ent.world_joint(site, j)]) == N // 20
    for p in (ent.ERROR_NORM, ent.ERROR_PROXY_PROXY, ent.ERROR_ENVELOPE, ent.STABILITY_V,
              ent.STABILITY_V_BOUND, ent.TAU_H_NORM, ent.TAU_E_NORM,
              ent.error_robot_proxy("master"), ent.error_robot_proxy("slave")):
        assert _rows(ch[p]) == N, p
    for p in (ent.BAND_S_I, ent.BAND_S_A, ent.BAND_S_I_PAPER, ent.BAND_S_A_PAPER,
              ent.delay_dbar("master_to_slave"), ent.TAU_H_MAX):
        assert _rows(ch[p]) >= 2, p  # block edges
    # robots: visual geometry of both, under distinct prefixes, no collision shapes
    geo = [p for p in ch if p.startswith(ent.WORLD)]
    assert any(p.startswith(ent.world_robot("master") + "/visual_geometries") for p in geo)
    assert any(p.startswith(ent.world_robot("slave") + "/visual_geometries") for p in geo)
    assert not any("collision" in p for p in geo)
    # one vector entity carries n float64 series per row
    rb = next(c for c in ch[ent.site_vector("master", "q")] if not c.is_static).to_record_batch()
    assert str(rb.schema.field("Scalars:scalars").type) == "list<item: double>"
    assert len(rb.column("Scalars:scalars")[0]) == 2


def test_values_and_metadata_round_trip(rrd: Path, plan: Plan, view: JointView) -> None:
    d = read_recording(rrd)
    assert d.scenario_text == DEMO.read_text()
    assert d.certificate == json.loads(json.dumps(plan.cert.to_dict()))
    assert d.version == __version__
    assert d.run["run_id"] == "test-run" and d.run["overrides"] == OVERRIDES
    assert d.processes["test"]["role"] == "test"
    assert d.missing == {"master": {}, "slave": {}}
    for site, tr in (("master", view.master), ("slave", view.slave)):
        got = d.sites[site]
        assert np.array_equal(got.tick, tr.tick)
        for k, v in tr.cols.items():
            assert got[k].dtype == np.float64
            assert np.array_equal(got[k], v), (site, k)  # bit for bit: float64 survives
    band = next(c for c in _chunks(rrd)[ent.BAND_S_I] if not c.is_static).to_record_batch(
    ).column("Scalars:scalars")
    assert band[0].as_py() == [0.0, plan.cert.r_I]


def test_summary_from_recording_equals_live(rrd: Path, plan: Plan, view: JointView) -> None:
    live = summarize(view, plan)
    rec = summarize_recording(read_recording(rrd))
    assert rec["trajectory_digest"] == live["trajectory_digest"]
    for k, v in live["error"].items():
        assert (v is None and rec["error"][k] is None) or math.isclose(
            rec["error"][k], v, rel_tol=0, abs_tol=1e-9), k
    for sect in ("violations", "bounds", "V", "delay"):
        assert rec[sect] == live[sect], sect
    assert rec["scenario"] == "demo" and rec["ticks"] == len(view.t)
    assert rec["complete"] and rec["recording"]["missing_ticks"] == 0
    net = rec["network"]["master_to_slave"]
    assert net["lost"] == 150 and net["duplicated"] == 60 and net["rejected"] == 4


def test_net_records(rrd: Path) -> None:
    ch = _chunks(rrd)
    delay = ch[ent.net_added_delay("master_to_slave")]
    assert _rows(delay) == 450 + 900  # lost messages have no delay
    first = next(c for c in delay if not c.is_static).to_record_batch().column(
        "Scalars:scalars")[0].as_py()
    assert first == [0.02]
    assert ent.net_histogram("master_to_slave") in ch
    assert read_recording(rrd).net_counts["master_to_slave"] == {
        "received": 1500, "lost": 150, "duplicated": 60, "reordered": 0, "rejected": 4}


def test_partial_recording_is_reported(tmp_path: Path, plan: Plan, view: JointView) -> None:
    path = tmp_path / "partial.rrd"
    with Recorder(save=path, run_id="partial", out=io.StringIO()) as rec:
        _log_run(rec, plan, view, upto=600)
    s = summarize_recording(read_recording(path))
    assert not s["complete"]
    assert s["recording"]["missing_ticks"] == 400 and s["ticks"] == 600
    assert math.isclose(s["recording"]["missing_fraction"], 0.4)


def test_violation_events(tmp_path: Path, plan: Plan, view: JointView) -> None:
    path = tmp_path / "events.rrd"
    tr = view.master.slice(0, 300)
    cols = {k: v.copy() for k, v in tr.cols.items()}
    cols["saturated"][50:60] = 1.0
    cols["saturated"][150:160] = 1.0
    cols["tau_ext_norm"][200] = 10 * plan.scenario.s.operator.tau_max_nm
    with Recorder(save=path, run_id="events", out=io.StringIO()) as rec:
        rec.log_metadata(plan)
        bad = SiteTrace("master", tr.n, tr.tick, cols)
        rec.log_site_batch(bad.slice(0, 155))  # a violation that spans two batches counts once
        rec.log_site_batch(bad.slice(155, 300))
    ev = read_recording(path).events
    assert [k for k, _ in ev["saturated"]] == [50, 150]
    assert [k for k, _ in ev["tau_over_bound"]] == [200]


def test_live_joiner_and_asymmetric_M(tmp_path: Path, plan: Plan, view: JointView) -> None:
    """A launcher logs batches as they come (the master runs ahead) and joins them live; an M
    that is not exactly symmetric is stored whole (a symmetric one as its upper triangle)."""
    m = view.master
    cols = {k: v.copy() for k, v in m.cols.items()}
    cols["M"][:, 0, 1] += 1e-13
    master = SiteTrace("master", m.n, m.tick, cols)
    path = tmp_path / "live.rrd"
    joiner = LiveJoiner(view.dt_s)
    joined = 0
    with Recorder(save=path, run_id="live", out=io.StringIO()) as rec:
        rec.log_metadata(plan, overrides=OVERRIDES)
        order = [(master, a) for a in range(0, 300, BATCH)]  # the master 300 ticks ahead
        for a in range(0, 1000, BATCH):
            order.append((view.slave, a))
            if a + 300 < 1000:
                order.append((master, a + 300))
        for tr, a in order:
            b = tr.slice(a, a + BATCH)
            rec.log_site_batch(b)
            v = joiner.add(b)
            if v is not None:
                joined += len(v.t)
                rec.log_joint(v, plan)
    assert joined == 1000 and joiner.unmatched == 0
    d = read_recording(path)
    assert np.array_equal(d.sites["master"]["M"], cols["M"])
    assert d.entities[ent.ERROR_NORM] == 1000
    live = summarize(JointView.join(master, view.slave, view.dt_s), plan)
    assert summarize_recording(d)["error"] == live["error"]


def test_headless_spawn_does_not_hang(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = io.StringIO()
    t0 = time.monotonic()
    rec = Recorder(spawn=True, save=tmp_path / "s.rrd", out=out)
    rec.log_event("missing", 0, "hello", dt_s=1e-3)
    rec.close()
    assert time.monotonic() - t0 < 3.0
    assert rec.spawn_skipped and not rec.spawned
    assert "no display" in out.getvalue() and "rerun" in out.getvalue()
    assert RrdReader(tmp_path / "s.rrd").recordings()


def test_serve_headless(tmp_path: Path) -> None:
    """A served web viewer on loopback: the page answers, the recorder stops it on close."""
    out = io.StringIO()
    rec = Recorder(serve=True, run_id="served", out=out)
    assert rec.server is not None and rec.web_url and "?url=rerun%2Bhttp" in rec.web_url
    assert rec.web_url in out.getvalue()
    with urllib.request.urlopen(rec.web_url.split("?")[0], timeout=10) as r:
        assert r.status == 200
    rec.log_event("missing", 0, "hello", dt_s=1e-3)
    proc = rec.server.proc
    rec.close()
    assert proc.poll() is not None


def test_no_sink_is_disabled(plan: Plan, view: JointView) -> None:
    rec = Recorder(out=io.StringIO())
    assert not rec.enabled
    rec.log_metadata(plan)
    rec.log_site_batch(view.master)
    rec.log_joint(view, plan)
    rec.close()


def test_async_recorder_drops_when_full(tmp_path: Path, view: JointView) -> None:
    gate = threading.Event()
    rec = Recorder(save=tmp_path / "a.rrd", out=io.StringIO())
    arec = AsyncRecorder(rec, maxsize=2)
    assert arec.submit(gate.wait, 5.0)  # the writer blocks on this one
    time.sleep(0.05)
    ok = [arec.log_site_batch(view.master.slice(a, a + BATCH), 1e-3) for a in range(0, 500, 100)]
    assert ok[:2] == [True, True] and not any(ok[2:])
    assert arec.dropped == 3
    t0 = time.monotonic()
    gate.set()
    arec.close()
    assert time.monotonic() - t0 < 5.0 and arec.errors == 0
    assert _rows(_chunks(tmp_path / "a.rrd")[ent.site_vector("master", "q")]) == 2 * BATCH


def test_per_process_files_merge(tmp_path: Path, plan: Plan, view: JointView) -> None:
    """Master and slave log into the same recording id from two recorders (two processes in
    the testbed); the merged file reads back as one run."""
    files = []
    for site, tr in (("master", view.master), ("slave", view.slave)):
        f = tmp_path / f"{site}.rrd"
        with Recorder(save=f, run_id="multi", role=site, out=io.StringIO()) as rec:
            rec.log_metadata(plan, overrides=OVERRIDES)
            rec.log_world(plan, sites=(site,))
            for a in range(0, len(tr), BATCH):
                rec.log_site_batch(tr.slice(a, a + BATCH))
        files.append(f)
    merged = merge_recordings(files, tmp_path / "all.rrd")
    d = read_recording(merged)
    assert d.recording_id == "multi" and set(d.processes) == {"master", "slave"}
    s = summarize_recording(d)
    assert s["trajectory_digest"] == summarize(view, plan)["trajectory_digest"]


def test_blueprints_regenerate_and_load(tmp_path: Path) -> None:
    import dashboards
    from dashboards.__main__ import main as dash_main

    assert tuple(dashboards.DASHBOARDS) == ent.DASHBOARD_NAMES
    with redirect_stdout(io.StringIO()):
        assert dash_main(["--out", str(tmp_path)]) == 0
    for name in ent.DASHBOARD_NAMES:
        f = tmp_path / f"{name}.rbl"
        assert f.is_file() and f.stat().st_size > 1000
        bps = RrdReader(f).blueprints()
        assert [b.application_id for b in bps] == [ent.APPLICATION_ID]
        assert sum(1 for _ in RrdReader(f).stream(store=bps[0])) > 0


def test_recorder_embeds_a_blueprint_file(tmp_path: Path) -> None:
    import dashboards

    rbl = dashboards.save_all(tmp_path, ["tracking"])[0]
    path = tmp_path / "bp.rrd"
    with Recorder(save=path, blueprint=rbl, out=io.StringIO()) as rec:
        rec.log_event("missing", 0, "x", dt_s=1e-3)
    assert RrdReader(path).blueprints()


def _cli(*argv: str) -> tuple[int, str]:
    from teleop.cli.replay import register
    from teleop.flags import Parser as _Parser

    p = _Parser(prog="teleop")
    register(p.add_subparsers(dest="cmd", required=True, parser_class=_Parser))
    a: argparse.Namespace = p.parse_args(list(argv))
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = a.fn(a)
    return rc, buf.getvalue()


def test_cli_summarize_and_replay(rrd: Path, plan: Plan, view: JointView, tmp_path: Path,
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    rc, out = _cli("summarize", str(rrd), "--json")
    assert rc == 0
    assert json.loads(out)["trajectory_digest"] == summarize(view, plan)["trajectory_digest"]
    rc, out = _cli("summarize", str(rrd))
    assert rc == 0 and "complete" in out
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # the regenerated .rbl goes there
    rc, out = _cli("replay", str(rrd), "--dashboard", "stability")
    assert rc == 0 and "no display" in out and "stability.rbl" in out and "?url=" in out
    assert (tmp_path / "teleop" / "dashboards" / "stability.rbl").is_file() or \
        (ROOT / "dashboards" / "stability.rbl").is_file()


def test_viewer_server_stops(tmp_path: Path) -> None:
    srv = ViewerServer(log_path=tmp_path / "srv.log")
    assert srv.grpc_url.startswith("rerun+http://127.0.0.1:")
    srv.stop()
    assert srv.proc.poll() is not None


# ------------------------------------------------------------------------------------------------
# what a new run takes from a recording: the scenario (`teleop run --from`), the operator's
# torque (the `replay` operator model)


@pytest.fixture(scope="module")
def operated(tmp_path_factory: pytest.TempPathFactory, plan: Plan) -> tuple[Path, JointView]:
    """The demo with its operator (a joint-space impedance hand) in the loop, recorded."""
    from master_site.operators import make_operator
    from teleop.robot.arm import Robot

    hand = Robot(plan.scenario.s.robot.urdf, time_step_s=plan.dt_s)
    try:
        view = run_single(plan, agents={"master": make_operator(plan, hand)}).view
    finally:
        hand.close()
    path = tmp_path_factory.mktemp("op") / "operated.rrd"
    with Recorder(save=path, run_id="operated", out=io.StringIO()) as rec:
        _log_run(rec, plan, view)
    return path, view


def test_stored_scenario(operated: tuple[Path, JointView], tmp_path: Path) -> None:
    from teleop.recording.recorder import scenario_text_of, stored_scenario

    path, _ = operated
    st = stored_scenario(path)
    assert st.text == DEMO.read_text() == scenario_text_of(path)
    assert st.name == "demo" and st.overrides == OVERRIDES and st.path == str(DEMO)
    f = st.write(tmp_path)
    assert f == tmp_path / "demo.toml" and f.read_text() == st.text
    from teleop.scenario import load_scenario

    assert load_scenario(f, st.overrides).s == parse_scenario(
        DEMO.read_text(), overrides=OVERRIDES).s


def test_operator_trace_is_the_recorded_tau_h(operated: tuple[Path, JointView],
                                              plan: Plan) -> None:
    from teleop.recording.recorder import operator_trace_of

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
    from master_site.operators import make_operator
    from teleop.robot.arm import Robot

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
    from teleop.errors import ConfigError
    from teleop.recording.recorder import operator_trace_of, stored_scenario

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


def test_viewer_server_hold_stops_on_sigint_or_timeout() -> None:
    """``hold``: what ``teleop run --serve`` does after the run: serve until Ctrl-C / SIGTERM,
    then stop the server (none left behind), with the handlers restored."""
    import os
    import signal

    srv = ViewerServer()
    out = io.StringIO()
    before = signal.getsignal(signal.SIGINT)
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    t0 = time.monotonic()
    try:
        assert srv.hold(out=out, timeout_s=20.0) == 0
    finally:
        timer.cancel()
        srv.stop()
    assert time.monotonic() - t0 < 10.0
    assert srv.proc.poll() is not None and signal.getsignal(signal.SIGINT) is before
    assert srv.web_url in out.getvalue() and "Ctrl-C" in out.getvalue()
    srv = ViewerServer()
    assert srv.hold(out=io.StringIO(), timeout_s=0.3) == 0 and srv.proc.poll() is not None


def test_dashboard_blueprint() -> None:
    import rerun.blueprint as rrb

    from teleop.recording.recorder import dashboard_blueprint

    assert isinstance(dashboard_blueprint(), rrb.Blueprint)
    assert isinstance(dashboard_blueprint("stability"), rrb.Blueprint)
