"""The viewer side of a real run: what a user of ``teleop run --serve/--spawn/--save`` sees.

- A live ``teleop run`` streaming into a served web viewer, opened in a real headless browser
  (Debian's Chromium driven by Playwright, ``scripts/webshot.py``), draws the tracking
  dashboard's error plot with its S_I / S_A bands: checked on the screenshot's pixels (a band
  edge is a horizontal line of its colour across the plot), against a screenshot of the same
  page before any data. Skipped, saying why, only where no browser is installed
  (``scripts/install_browser.sh`` installs one).
- ``teleop run --serve`` prints the page's URL early and in a parseable form; where the
  launcher keeps serving after the run (``ViewerServer.hold``), its own page draws the bands
  too and SIGTERM leaves no server behind.
- A headless ``--spawn`` (DISPLAY unset) does not hang: the run finishes in bounded time and
  says there is no display.
- The file of a real ``teleop run --save`` reads back with ``rerun.chunk.RrdReader``: every
  stream, the stored scenario, and the summary recomputed from it equals the live one.

Every wait is bounded; every process started here is stopped by its id (the ``teleop``
launcher with its site processes and the ``rerun`` server).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from rerun.chunk import RrdReader

from teleop.net.roles import direction_in
from teleop.recording import entities as ent

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenarios" / "demo.toml"
sys.path.insert(0, str(ROOT / "scripts"))
import webshot  # noqa: E402

pytestmark = pytest.mark.slow

RUN_TIMEOUT_S = 180.0
URL_RE = re.compile(r"web viewer at (http://\S+)")
HOLD_RE = re.compile(r"web viewer stays at ")


# ------------------------------------------------------------------------------------------------
# processes


class Teleop:
    """``teleop ARGS`` in the background; output to files; always stopped by ``stop``."""

    def __init__(self, tmp: Path, *args: str, env: dict[str, str] | None = None,
                 name: str = "teleop") -> None:
        self.out_path = tmp / f"{name}.out"
        self.err_path = tmp / f"{name}.err"
        self._out = self.out_path.open("wb")
        self._err = self.err_path.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "teleop.cli", *args], cwd=ROOT, stdin=subprocess.DEVNULL,
            stdout=self._out, stderr=self._err, env=env or dict(os.environ),
            start_new_session=True)

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    @property
    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise AssertionError(f"teleop did not finish within {timeout_s:.0f} s\n"
                                 f"{self.stderr[-2000:]}") from None

    def wait_for(self, pattern: re.Pattern[str], timeout_s: float) -> re.Match[str] | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = pattern.search(self.stderr)
            if m or self.proc.poll() is not None:
                return m or pattern.search(self.stderr)
            time.sleep(0.1)
        return None

    def stop(self) -> None:
        """SIGTERM (the launcher stops its site processes), then SIGKILL what is left of it
        and of the descendants it had."""
        import psutil

        try:
            kids = psutil.Process(self.proc.pid).children(recursive=True)
        except psutil.Error:
            kids = []
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        for k in kids:
            try:
                k.wait(5.0)
            except psutil.TimeoutExpired:
                k.kill()
            except psutil.Error:
                pass
        self._out.close()
        self._err.close()


@pytest.fixture
def spawned(tmp_path: Path) -> Iterator[list[Teleop]]:
    procs: list[Teleop] = []
    yield procs
    for p in procs:
        p.stop()


def _teleop(procs: list[Teleop], tmp: Path, *args: str, env: dict[str, str] | None = None,
            name: str = "teleop") -> Teleop:
    p = Teleop(tmp, *args, env=env, name=name)
    procs.append(p)
    return p


def _env(**kw: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_FLUSH_TICK_SECS="0.1")
    env.update(kw)
    return env


def _kill_server_on(url: str) -> bool:
    """Stop a ``rerun`` server left listening on the gRPC port of ``url`` (found by its own
    command line, stopped by its pid). True if there was one."""
    import psutil

    m = re.search(r"127\.0\.0\.1%3A(\d+)%2Fproxy", url)
    if not m:
        return False
    port = m.group(1)
    found = False
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = p.info.get("cmdline") or []
        if "--serve-web" in cmd and "--port" in cmd and \
                cmd[cmd.index("--port") + 1:cmd.index("--port") + 2] == [port]:
            found = True
            p.terminate()
            try:
                p.wait(5.0)
            except psutil.TimeoutExpired:
                p.kill()
    return found


# ------------------------------------------------------------------------------------------------
# (a) a live run in a real browser


def test_live_run_draws_error_bands_in_a_browser(tmp_path: Path, spawned: list[Teleop]) -> None:
    reason = webshot.unavailable()
    if reason:
        pytest.skip(f"no headless browser here: {reason}")
    import rerun as rr

    import dashboards
    from teleop.recording.viewer import ViewerServer

    srv = ViewerServer(log_path=tmp_path / "server.log")
    bp: Any = None
    try:
        rid = f"viewer-test-{uuid.uuid4().hex[:8]}"
        # the tracking dashboard as the default blueprint of the application (`teleop run`
        # does not send one itself), from a stream of the same recording
        bp = rr.RecordingStream(ent.APPLICATION_ID, recording_id=rid)
        bp.set_sinks(rr.GrpcSink(srv.grpc_url), default_blueprint=dashboards.tracking())

        def start_run() -> None:
            _teleop(spawned, tmp_path, "run", str(DEMO), "--duration", "3", "--quiet",
                    "--viewer", srv.grpc_url, "--recording-id", rid,
                    "--summary-json", str(tmp_path / "summary.json"), env=_env())

        with webshot.browser() as b:
            shot = webshot.shoot(b, srv.web_url, check=lambda im: webshot.bands_of(im).drawn(),
                                 timeout_s=150.0, poll_s=2.0, before_data=start_run)
        (tmp_path / "live.png").write_bytes(shot.png)
        assert shot.first_png is not None
        (tmp_path / "before_data.png").write_bytes(shot.first_png)
        blank = webshot.bands_of(webshot.decode_png(shot.first_png))
        got = webshot.bands_of(shot.image)
        print(f"\nweb viewer: canvas after {shot.seconds_to_canvas} s; bands drawn "
              f"{shot.seconds_to_ok} s after `teleop run` started ({shot.tries} screenshots); "
              f"before data: {blank}; drawn: {got}")
        assert not blank.drawn(), f"the page showed bands before any data: {blank}"
        assert shot.ok, (f"no error plot with S_I / S_A bands within 150 s: {got}; "
                         f"screenshot {tmp_path / 'live.png'}; console: {shot.log[-5:]}")
        run = spawned[-1]
        assert run.wait(RUN_TIMEOUT_S) == 0, run.stderr[-2000:]
        assert json.loads((tmp_path / "summary.json").read_text())["complete"]
    finally:
        if bp is not None:
            bp.disconnect()
        srv.stop()
    assert srv.proc.poll() is not None


def test_serve_prints_the_url_early(tmp_path: Path, spawned: list[Teleop]) -> None:
    """``teleop run --serve``: the URL is printed before the run ends, parseable, with the data
    address in it, and the page answers while the run goes on. Once the run is over the
    launcher either keeps serving until SIGTERM and then stops the server (``hold``), or exits
    and leaves the server behind (the behaviour without ``hold``: stopped here, and said)."""
    run = _teleop(spawned, tmp_path, "run", str(DEMO), "--duration", "2", "--quiet", "--serve",
                  "--summary-json", str(tmp_path / "summary.json"), env=_env())
    url = ""
    try:
        m = run.wait_for(URL_RE, 60.0)
        assert m, f"no 'web viewer at URL' line within 60 s:\n{run.stderr[-2000:]}"
        url = m.group(1)
        assert url.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp%3A%2F%2F127.0.0.1" \
            in url, url
        with urllib.request.urlopen(url.split("?")[0], timeout=10) as r:
            assert r.status == 200
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while not (tmp_path / "summary.json").exists() and run.proc.poll() is None:
            assert time.monotonic() < deadline, "the run did not finish"
            time.sleep(0.2)
        assert json.loads((tmp_path / "summary.json").read_text())["complete"]
        # once the run is over the launcher either says it keeps serving (and then its
        # handlers are in place: ViewerServer.hold) or exits
        held = run.wait_for(HOLD_RE, 60.0) is not None and run.proc.poll() is None
        if held:
            with urllib.request.urlopen(url.split("?")[0], timeout=10) as r:
                assert r.status == 200
            if webshot.unavailable() is None:  # the launcher's own page, after the run
                with webshot.browser() as b:
                    shot = webshot.shoot(b, url, timeout_s=150.0,
                                         check=lambda im: webshot.bands_of(im).drawn())
                (tmp_path / "served.png").write_bytes(shot.png)
                print(f"\nteleop run --serve page: bands drawn {shot.seconds_to_ok} s after "
                      f"it opened: {webshot.bands_of(shot.image)}")
                assert shot.ok, f"no bands on the served page: {webshot.bands_of(shot.image)}"
    finally:
        run.stop()
        leaked = bool(url) and _kill_server_on(url)
    if held:
        assert not leaked, "teleop run --serve stopped by SIGTERM left its server running"
    elif leaked:
        print("\nteleop run --serve exited and left its rerun server running (stopped here)")


# ------------------------------------------------------------------------------------------------
# (b) headless spawn


def test_headless_spawn_does_not_hang(tmp_path: Path, spawned: list[Teleop]) -> None:
    env = _env()
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    rrd = tmp_path / "spawn.rrd"
    t0 = time.monotonic()
    run = _teleop(spawned, tmp_path, "run", str(DEMO), "--duration", "1", "--quiet", "--spawn",
                  "--save", str(rrd), env=env)
    rc = run.wait(120.0)
    took = time.monotonic() - t0
    err = run.stderr
    assert rc == 0, err[-2000:]
    assert "no display" in err and "DISPLAY" in err and str(rrd) in err, err[-2000:]
    # the run itself takes ~2-5 s here; a viewer that tried to start would block ~11 s
    assert took < 60.0
    assert RrdReader(rrd).recordings()


# ------------------------------------------------------------------------------------------------
# (c) the file of a real run


def test_saved_recording_of_a_real_run(tmp_path: Path, spawned: list[Teleop]) -> None:
    from teleop.recording.reader import read_recording, summarize_recording
    from teleop.recording.stored import operator_trace_of, scenario_text_of

    rrd = tmp_path / "run.rrd"
    run = _teleop(spawned, tmp_path, "run", str(DEMO), "--duration", "2", "--quiet",
                  "--save", str(rrd), "--summary-json", str(tmp_path / "summary.json"),
                  env=_env())
    assert run.wait(RUN_TIMEOUT_S) == 0, run.stderr[-2000:]
    live = json.loads((tmp_path / "summary.json").read_text())

    reader = RrdReader(rrd)
    recs = reader.recordings()
    assert len(recs) == 1 and recs[0].application_id == ent.APPLICATION_ID
    rows: dict[str, int] = {}
    static: set[str] = set()
    for ch in reader.stream():
        if ch.is_static:
            static.add(ch.entity_path)
        else:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    n = 2000
    for site in ent.SITES:
        for f in ent.SITE_VECTORS:
            assert rows.get(ent.site_vector(site, f)) == n, (site, f)
        assert rows.get(ent.site_flags(site)) == n
        assert rows.get(ent.delay_age(direction_in(site))) == n
        assert rows.get(ent.world_joint(site, "joint1"), 0) >= n // 20
    for p in (ent.ERROR_NORM, ent.ERROR_ENVELOPE, ent.STABILITY_V, ent.STABILITY_V_BOUND):
        assert rows.get(p) == n, p
    for p in (ent.BAND_S_I, ent.BAND_S_A):
        assert rows.get(p, 0) >= 2, p
    for d in ent.DIRECTIONS:
        assert rows.get(ent.net_added_delay(d), 0) > 0, d
    assert {ent.META_SCENARIO, ent.META_RUN, ent.META_CERTIFICATE} <= static
    assert any(p.startswith(ent.world_robot("master") + "/visual_geometries") for p in static)

    assert scenario_text_of(rrd) == DEMO.read_text()
    data = read_recording(rrd)
    assert data.run["overrides"] == {"run.duration_s": 2.0}
    assert data.run["scenario_name"] == "demo"
    again = summarize_recording(data)
    assert again["trajectory_digest"] == live["trajectory_digest"]
    assert again["complete"] and again["ticks"] == n
    t, tau = operator_trace_of(rrd)
    assert len(t) == n and tau.shape == (n, 2) and float(abs(tau).max()) > 0


# ------------------------------------------------------------------------------------------------
# a new run from an old recording: `teleop run --from`, the operator `replay` model


def test_rerun_from_a_recording_and_replay_its_operator(tmp_path: Path,
                                                        spawned: list[Teleop]) -> None:
    """In lockstep a run is deterministic: ``teleop run --from RUN.rrd`` (the stored scenario
    and its ``--duration``) and a scenario whose operator replays RUN.rrd's recorded tau_h
    against the same controller both give the recorded trajectory, bit for bit."""
    rrd = tmp_path / "orig.rrd"
    runs = {
        "orig": ("run", str(DEMO), "--duration", "1.5", "--save", str(rrd)),
        "from": ("run", "--from", str(rrd), "--save", str(tmp_path / "again.rrd")),
    }
    replay = tmp_path / "demo_replay.toml"
    text = DEMO.read_text()
    assert text.count('model = "impedance"') == 1
    replay.write_text(text.replace('model = "impedance"',
                                   f'model = "replay"\ntrace = "{rrd}"'))
    runs["replay"] = ("run", str(replay), "--duration", "1.5")
    out: dict[str, dict[str, Any]] = {}
    for name, args in runs.items():
        p = _teleop(spawned, tmp_path, *args, "--quiet", "--summary-json",
                    str(tmp_path / f"{name}.json"), env=_env(), name=name)
        assert p.wait(RUN_TIMEOUT_S) == 0, f"{name}: {p.stderr[-2000:]}"
        out[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert out["orig"]["ticks"] == out["from"]["ticks"] == out["replay"]["ticks"] == 1500
    assert out["from"]["trajectory_digest"] == out["orig"]["trajectory_digest"]
    assert out["replay"]["trajectory_digest"] == out["orig"]["trajectory_digest"]
    from teleop.recording.stored import stored_scenario

    again = stored_scenario(tmp_path / "again.rrd")
    assert again.text == text and again.name == "demo"
    assert again.overrides == {"run.duration_s": 1.5}


def test_run_from_errors(tmp_path: Path) -> None:
    from helpers import teleop

    p = teleop("run", "--quiet", check=False, timeout=60)
    assert p.returncode == 2 and "give a scenario file or --from" in p.stderr
    p = teleop("run", str(DEMO), "--from", str(tmp_path / "x.rrd"), check=False, timeout=60)
    assert p.returncode == 2 and "not both" in p.stderr
    p = teleop("run", "--from", str(tmp_path / "x.rrd"), check=False, timeout=60)
    assert p.returncode == 2 and "no such recording" in p.stderr
