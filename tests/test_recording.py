"""Rerun recordings: what a run logs is there, lossless, and enough to recompute its summary.

One short single-process run (demo scenario, 1 s) is logged the way the sites and the launcher
log it (100-tick batches per site, the joined view in ranges, the middleman's records), then
read back with ``rerun.chunk.RrdReader`` (``teleop.recording.writer`` / ``reader``). Also: the
writer thread drops instead of blocking, per-process files merge into one recording, the
dashboards regenerate and load, and the CLI summarizes a recording. The viewer process is in
``test_viewer_server.py``, what a new run takes from a recording in ``test_stored.py``, the real
processes (``teleop run --save/--serve/--spawn``, a browser) in ``test_viewer.py``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import re
import threading
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recorded import BATCH, DEMO, OVERRIDES, ROOT, demo_plan, log_run
from rerun.chunk import RrdReader

from teleop import __version__
from teleop.lab.inproc import run_single
from teleop.net import wire
from teleop.net.roles import direction_in
from teleop.observe.joiner import LiveJoiner
from teleop.observe.summary import summarize
from teleop.observe.telemetry import JointView, SiteTrace
from teleop.plan import Plan
from teleop.recording import entities as ent
from teleop.recording.reader import read_recording, summarize_recording
from teleop.recording.viewer import merge_recordings
from teleop.recording.writer import AsyncRecorder, Recorder


@pytest.fixture(scope="module")
def plan() -> Plan:
    return demo_plan()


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


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory, plan: Plan, view: JointView) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    with Recorder(save=path, run_id="test-run", role="test", out=io.StringIO()) as rec:
        log_run(rec, plan, view)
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


def test_the_recording_passes_rerun_s_own_verify(rrd: Path) -> None:
    """`rerun rrd verify` (the SDK's command line, installed with rerun-sdk) finds nothing wrong
    with a run's recording: its footer, its chunks, every component against its archetype."""
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("rerun")
    p = subprocess.run([str(exe), "rrd", "verify", str(rrd)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, (p.stdout + p.stderr)[-2000:]
    assert "verified without error" in p.stdout + p.stderr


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
        assert _rows(ch[ent.delay_age(direction_in(site))]) == N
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
    assert band[0].as_py() == [0.0, plan.cert.r_I_tight]  # the bands draw the tight radii


def test_summary_from_recording_equals_live(rrd: Path, plan: Plan, view: JointView) -> None:
    live = summarize(view, plan)
    rec = summarize_recording(read_recording(rrd))
    assert rec["trajectory_digest"] == live["trajectory_digest"]
    for k, v in live["error"].items():
        assert (v is None and rec["error"][k] is None) or math.isclose(
            rec["error"][k], v, rel_tol=0, abs_tol=1e-9), k
    for sect in ("violations", "bounds", "V", "delay", "certified_bound_broken",
                 "broken_premises"):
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


def test_wall_net_records_count_reordering_by_release_time(tmp_path: Path) -> None:
    """Wall records: a copy leaves at send time + delay. Two messages taken at one instant
    (the middleman's pull path) whose delay shrinks by less than their send times differ are
    in order; a delay that shrinks by more is a reordering."""
    path = tmp_path / "wall-net.rrd"
    rec = wire.NetRecords(
        direction="master_to_slave", seq=[0, 1, 2, 3], t_send_s=[0.0, 1e-3, 2e-3, 3e-3],
        t_recv_s=[5e-3] * 4, delays_s=[[0.021], [0.0205], [0.025], [0.020]],
        release_tick=None, released_seq=[], lateness_s=[], rejected={})
    with Recorder(save=path, run_id="wall-net", role="test", out=io.StringIO()) as r:
        r.log_net_records("master_to_slave", rec, dt_s=1e-3)
    assert read_recording(path).net_counts["master_to_slave"] == {
        "received": 4, "lost": 0, "duplicated": 0, "reordered": 1, "rejected": 0}


def test_partial_recording_is_reported(tmp_path: Path, plan: Plan, view: JointView) -> None:
    path = tmp_path / "partial.rrd"
    with Recorder(save=path, run_id="partial", out=io.StringIO()) as rec:
        log_run(rec, plan, view, upto=600)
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


def test_no_sink_is_disabled(plan: Plan, view: JointView) -> None:
    rec = Recorder(out=io.StringIO())
    assert not rec.enabled
    rec.log_metadata(plan)
    rec.log_site_batch(view.master)
    rec.log_joint(view, plan)
    rec.close()


def test_async_recorder_drops_when_full(tmp_path: Path, view: JointView) -> None:
    """While the writer is busy, a full queue drops (and counts) instead of blocking the
    caller; what was queued is written at close, and close ends the thread."""
    busy, gate = threading.Event(), threading.Event()

    def block() -> None:
        busy.set()
        gate.wait()

    rec = Recorder(save=tmp_path / "a.rrd", out=io.StringIO())
    arec = AsyncRecorder(rec, maxsize=2)
    assert arec.submit(block)
    # the writer has taken `block` off the queue and waits in it: both places are free
    assert busy.wait(60.0)
    ok = [arec.log_site_batch(view.master.slice(a, a + BATCH), 1e-3) for a in range(0, 500, 100)]
    assert ok == [True, True, False, False, False]
    assert arec.dropped == 3 and arec.submitted == 3
    gate.set()
    arec.close()
    assert not arec.alive and arec.errors == 0
    assert _rows(_chunks(tmp_path / "a.rrd")[ent.site_vector("master", "q")]) == 2 * BATCH


def test_async_recorder_counts_errors(tmp_path: Path) -> None:
    """A failing write is counted and kept, never raised into the caller; later ones go on."""
    done = threading.Event()

    def fail() -> None:
        raise RuntimeError("disk full")

    arec = AsyncRecorder(Recorder(out=io.StringIO()))
    assert arec.submit(fail) and arec.submit(done.set)
    assert done.wait(60.0)
    arec.close()
    assert arec.errors == 1 and isinstance(arec.last_error, RuntimeError)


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


def test_the_command_line_hands_a_dashboard_blueprint_to_the_recorder() -> None:
    """What ``make_recorder`` passes (the core never imports the dashboards: test_imports)."""
    import rerun.blueprint as rrb

    import dashboards

    assert isinstance(dashboards.blueprint(), rrb.Blueprint)
    assert isinstance(dashboards.blueprint("stability"), rrb.Blueprint)


def test_a_recording_that_cannot_be_flushed_is_said_and_keeps_the_teardown(tmp_path: Path,
                                                                          monkeypatch) -> None:
    """The SDK's flush failing at close (a timeout on a slow disk or viewer): one line naming
    the file, and the command no longer leaves by ``fast_exit`` (the interpreter's teardown
    gives the SDK its own last flush)."""
    from teleop import lifecycle
    from teleop.recording.writer import Recorder

    monkeypatch.setattr(lifecycle, "_teardown_needed", [])
    out = io.StringIO()
    rec = Recorder(run_id="r", save=tmp_path / "r.rrd", out=out)

    def fail(timeout_sec: float = 0.0) -> None:
        raise TimeoutError("flush timed out after 10 s")

    monkeypatch.setattr(rec.rec, "flush", fail)
    assert not lifecycle.teardown_needed()
    rec.close()
    said = out.getvalue().strip().splitlines()
    assert len(said) == 1 and "could not be flushed" in said[0] and "r.rrd" in said[0]
    assert lifecycle.teardown_needed()


def _timeline_chunks(path: Path, entity: str) -> int:
    return sum(1 for c in _chunks(path).get(entity, []) if not c.is_static)


def test_a_file_only_recording_coalesces_longer_than_a_live_one(tmp_path: Path, plan: Plan,
                                                                 view: JointView) -> None:
    """The SDK's memory grows with the chunks sent, so a file-only recorder holds batches for
    FILE_COALESCE_TICKS (the chunk rate is its memory growth, bench/README "Soak");
    the middleman's records are held the same way, one chunk per entity for many batches."""
    from teleop.recording.writer import COALESCE_TICKS, FILE_COALESCE_TICKS

    assert FILE_COALESCE_TICKS > COALESCE_TICKS
    q, added, counts = ent.site_vector("master", "q"), ent.net_added_delay("master_to_slave"), \
        ent.net_counts("master_to_slave")
    runs = {}
    for name, kw in (("file", {}), ("short", {"coalesce_ticks": COALESCE_TICKS // 4})):
        path = tmp_path / f"{name}.rrd"
        with Recorder(save=path, run_id="c", out=io.StringIO(), **kw) as rec:
            assert not rec.live
            log_run(rec, plan, view)
            for k in range(8):
                rec.log_net_records("master_to_slave", _netrecs(125 * k, 125))
        runs[name] = path
    n = len(view.t)
    assert _timeline_chunks(runs["file"], q) == 1
    assert _timeline_chunks(runs["short"], q) == math.ceil(n / (COALESCE_TICKS // 4))
    for path in runs.values():  # the same data whichever way it was cut
        assert _rows(_chunks(path)[q]) == n
        assert read_recording(path).net_counts["master_to_slave"]["received"] == 1000
    assert _timeline_chunks(runs["file"], added) == 1
    assert _rows(_chunks(runs["file"])[added]) == 900
    # the cumulative counts keep one row per middleman batch, in one chunk
    assert _timeline_chunks(runs["file"], counts) == 1
    assert _rows(_chunks(runs["file"])[counts]) == 8
    np.testing.assert_array_equal(read_recording(runs["file"]).sites["master"]["q"],
                                  read_recording(runs["short"]).sites["master"]["q"])


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # what the viewer saved, at SIGINT
def test_a_file_beside_a_viewer_gets_the_file_s_coalescing(
        tmp_path: Path, plan: Plan, view: JointView, monkeypatch: pytest.MonkeyPatch) -> None:
    """A viewer fed and a file written (``--serve --save``): the viewer is kept current (its
    batches at ``COALESCE_TICKS``, here a quarter of the run), the file gets its own stream at
    the file's coalescing (one chunk per entity: its footer index, kept in memory until close,
    grows with the chunks), and both get the same rows and metadata. The viewer is a real
    ``rerun`` gRPC server on loopback saving what it receives."""
    import signal
    import subprocess

    import teleop.recording.writer as writer
    from teleop.recording.viewer import free_port, rerun_cli_path, wait_port

    monkeypatch.setattr(writer, "COALESCE_TICKS", 250)
    n_view = len(view.t)
    port = free_port("127.0.0.1")
    got, path = tmp_path / "viewer.rrd", tmp_path / "file.rrd"
    srv = subprocess.Popen([str(rerun_cli_path()), "--bind", "127.0.0.1", "--port", str(port),
                            "--save", str(got)], stdin=subprocess.DEVNULL,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_port("127.0.0.1", port, 30.0, srv)
        with Recorder(viewer=f"rerun+http://127.0.0.1:{port}/proxy", save=path, run_id="both",
                      out=io.StringIO()) as rec:
            assert rec.live and rec.coalesce_ticks == 250
            log_run(rec, plan, view)
            rec.log_event("peer_lost", 7, "a peer lost", dt_s=plan.dt_s)
            for k in range(8):
                rec.log_net_records("master_to_slave", _netrecs(125 * k, 125))
            rec.log_summary({"ticks": n_view, "note": "both"})
    finally:
        srv.send_signal(signal.SIGINT)
        try:
            srv.wait(30)
        except subprocess.TimeoutExpired:
            srv.kill()
            srv.wait()
    q, n = ent.site_vector("master", "q"), len(view.t)
    assert n > 250  # the premise: the viewer's coalescing cuts the run
    assert _timeline_chunks(path, q) == 1
    assert _timeline_chunks(got, q) >= math.ceil(n / 250)
    for p in (path, got):
        assert _rows(_chunks(p)[q]) == n
    a, b = read_recording(path), read_recording(got)
    np.testing.assert_array_equal(a.sites["master"]["q"], b.sites["master"]["q"])
    np.testing.assert_array_equal(a.sites["slave"]["q"], b.sites["slave"]["q"])
    assert a.run == b.run and a.run["run_id"] == "both"
    # what is not telemetry reaches both too, counted once: the records, an event, the summary
    added = ent.net_added_delay("master_to_slave")
    assert _timeline_chunks(path, added) == 1 and _timeline_chunks(got, added) > 1
    assert _rows(_chunks(path)[added]) == _rows(_chunks(got)[added]) == 900
    assert a.net_counts == b.net_counts
    assert a.net_counts["master_to_slave"]["received"] == 1000
    assert a.summary == b.summary == {"ticks": n_view, "note": "both"}
    ev = ent.event("peer_lost")
    assert _rows(_chunks(path)[ev]) == _rows(_chunks(got)[ev]) == 1


def test_a_recorder_that_cannot_open_its_file_leaves_no_viewer_behind(tmp_path: Path) -> None:
    """A served viewer is started before the file's stream; a file that cannot be created (a
    directory) raises, and the viewer it served is stopped with it, not left running."""
    from teleop.procs import alive, descendants

    before = descendants(os.getpid())
    with pytest.raises(RuntimeError, match="Is a directory"):
        Recorder(serve=True, save=tmp_path, out=io.StringIO())
    assert not alive(descendants(os.getpid()) - before)


def _series(path: Path, entity: str) -> np.ndarray:
    """An entity's Scalars on the timeline, in tick order, as written."""
    from teleop.recording.rrd import rows_of

    parts = [(rb.column(ent.SIM_TIME).to_numpy(), rows_of(rb.column("Scalars:scalars")))
             for rb in (c.to_record_batch() for c in _chunks(path)[entity] if not c.is_static)]
    t = np.concatenate([p[0] for p in parts])
    return np.concatenate([p[1] for p in parts])[np.argsort(t, kind="stable")]


def test_a_held_joined_view_logs_what_the_whole_view_gives(tmp_path: Path, plan: Plan,
                                                          view: JointView) -> None:
    """A file-only recorder holds the joined view trimmed to the columns ``log_joint`` reads
    (the view as joined copies every column of both sites): the error norms and V written from
    the held pieces are those of the whole view, bit for bit."""
    from teleop.observe.summary import lyapunov_series

    path = tmp_path / "j.rrd"
    with Recorder(save=path, run_id="j", out=io.StringIO()) as rec:
        log_run(rec, plan, view)
    assert _timeline_chunks(path, ent.STABILITY_V) == 1  # held whole, then written once
    V = lyapunov_series(view, plan)
    assert V is not None
    np.testing.assert_array_equal(_series(path, ent.STABILITY_V)[:, 0], V)
    np.testing.assert_array_equal(_series(path, ent.ERROR_NORM)[:, 0], view.error_norm())
    np.testing.assert_array_equal(
        _series(path, ent.ERROR_PROXY_PROXY)[:, 0],
        np.linalg.norm(view.master["qh"] - view.slave["qh"], axis=1))


def test_a_file_only_hold_is_bounded_in_bytes(tmp_path: Path, plan: Plan,
                                              view: JointView) -> None:
    """Whatever the robot's row size, a key's held telemetry is flushed once it reaches
    ``hold_bytes``: more chunks, the same rows."""
    from teleop.recording.writer import FILE_HOLD_BYTES

    one = sum(v[:BATCH].nbytes for v in view.master.cols.values()) + 8 * BATCH
    assert FILE_HOLD_BYTES > 100 * one  # the default does not cut the planar arm's 30 s
    path = tmp_path / "b.rrd"
    with Recorder(save=path, run_id="b", out=io.StringIO(), hold_bytes=3 * one) as rec:
        log_run(rec, plan, view)
    q = ent.site_vector("master", "q")
    n = len(view.t)
    assert _timeline_chunks(path, q) == math.ceil(n / (3 * BATCH))
    assert _rows(_chunks(path)[q]) == n
    np.testing.assert_array_equal(read_recording(path).sites["master"]["q"],
                                  view.master["q"])


_HEAP_PROBE = """
import ctypes, sys
import numpy as np

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                "usmblks", "fsmblks", "uordblks", "fordblks",
                                                "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2

def mmapped(nbytes):
    m0 = libc.mallinfo2().hblkhd
    a = np.ones(nbytes // 8)
    got = libc.mallinfo2().hblkhd - m0 >= nbytes
    del a
    return got

del_big = np.ones(3 << 20); del del_big  # a 24 MB block freed: glibc's threshold rises to it
before = mmapped(12 << 20)
if sys.argv[1] == "fix":
    from teleop.lifecycle import steady_heap
    assert steady_heap()
print(before, mmapped(20 << 20))
"""


@pytest.mark.parametrize("module, function", [("teleop.site.main", "site_main"),
                                              ("netem.__main__", "main"),
                                              ("teleop.cli.run", "cmd_run")])
def test_every_process_of_a_run_fixes_its_heap_when_it_starts(module: str, function: str) -> None:
    """The sites, the middleman and the launcher each call ``lifecycle.steady_heap`` (the
    middleman kept +25 to +32 MiB after a 1 s stall of the host without it, bench/README
    "Soak, session 8")."""
    import ast
    import importlib
    import inspect

    fn = getattr(importlib.import_module(module), function)
    calls = {n.func.id for n in ast.walk(ast.parse(inspect.getsource(fn)))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert "steady_heap" in calls


def test_a_recording_process_keeps_flush_sized_arrays_off_its_heap(tmp_path: Path) -> None:
    """``steady_heap`` (every enabled Recorder): after glibc has raised its mmap threshold (a
    large block freed), an array of a flush's size still gets its own mapping, returned at its
    free, instead of a piece of a heap that fragments (the launcher's growth, bench/README
    "Soak"). Checked in fresh processes: without the fix the same array comes from the heap."""
    import subprocess
    import sys

    got = {}
    for mode in ("fix", "nofix"):
        p = subprocess.run([sys.executable, "-c", _HEAP_PROBE, mode], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr[-2000:]
        got[mode] = p.stdout.split()
    assert got["nofix"] == ["False", "False"]  # the premise: glibc's dynamic threshold
    assert got["fix"] == ["False", "True"]


def _purge_delays(stderr: str) -> list[str]:
    """The value of mimalloc's ``purge_delay`` that each of its instances read when it loaded,
    from its ``MIMALLOC_VERBOSE`` start-up lines."""
    return re.findall(r"^(?:mimalloc: )?option 'purge_delay': (\S+)", stderr, re.M)


def test_a_recording_launcher_loads_the_sdk_with_its_allocator_returning_freed_pages(
        tmp_path: Path) -> None:
    """``teleop.recording.sdk.SDK_ALLOCATOR``: the launcher of a recorded run loads the Rerun SDK
    with mimalloc's purge delay at 0 (every mimalloc instance in the process read it), and does
    not hand it to its children (the environment is as it was once the SDK is loaded); a value
    the user set wins."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("MIMALLOC_")}
    run = [sys.executable, "-c", "from teleop.cli.main import entry; entry()", "run",
           str(ROOT / "scenarios" / "demo.toml"), "--engine", "inproc", "--duration", "0.05",
           "--save", str(tmp_path / "a.rrd"), "--quiet"]
    p = subprocess.run(run, cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=dict(env, MIMALLOC_VERBOSE="1"))
    assert p.returncode == 0, p.stderr[-2000:]
    got = _purge_delays(p.stderr)
    assert len(got) == 2 and set(got) == {"0"}, p.stderr[-2000:]
    # whichever module of the package is imported first (the writer, the reader), both
    # allocators (the bindings' and pyarrow's) load under the setting
    for first in ("teleop.recording.writer", "teleop.recording.reader", "teleop.recording.sdk"):
        for given, seen, after in ((None, "0", "None"), ("250", "250", "250")):
            e = dict(env, MIMALLOC_VERBOSE="1",
                     **({"MIMALLOC_PURGE_DELAY": given} if given else {}))
            p = subprocess.run(
                [sys.executable, "-c",
                 f"import os, {first}; print(os.environ.get('MIMALLOC_PURGE_DELAY'))"],
                cwd=ROOT, capture_output=True, text=True, timeout=60, env=e)
            assert p.returncode == 0, p.stderr[-2000:]
            got = _purge_delays(p.stderr)
            assert len(got) == 2 and set(got) == {seen}, (first, got)
            assert p.stdout.split() == [after]


def test_a_last_report_of_rejects_only_is_the_count_read_back(tmp_path: Path, plan: Plan) -> None:
    """The counts are cumulative, one row per report, and the reader keeps the last tick's: a
    report with rejects and no records (it has no sequence number of its own) still goes on a
    later tick than the one before, so its rejects are in what is read back."""
    d = "master_to_slave"
    path = tmp_path / "rej.rrd"
    with Recorder(save=path, run_id="rej", out=io.StringIO()) as rec:
        rec.log_metadata(plan)
        rec.log_net_records(d, _netrecs(0, 100))
        rec.log_net_records(d, wire.NetRecords(
            direction=d, seq=[], t_send_s=[], t_recv_s=[], delays_s=[], release_tick=None,
            released_seq=[], lateness_s=[], rejected={"bad_token": 3}))
    assert read_recording(path).net_counts[d]["rejected"] == 2 + 3
