"""The viewer as a process (``teleop.recording.viewer``) and the recorder's viewer sinks, without
a display: a served web viewer on loopback answers and is stopped by whoever owns it; a native
viewer is never started headless; ``hold`` serves until Ctrl-C / SIGTERM. The real ``teleop run
--serve/--spawn`` and a browser are in ``test_viewer.py``."""

from __future__ import annotations

import io
import os
import signal
import threading
import urllib.request
from pathlib import Path

import pytest
import rerun as rr
from rerun.chunk import RrdReader

from teleop.recording.viewer import ViewerServer, has_display, reachable
from teleop.recording.writer import COALESCE_TICKS, FILE_COALESCE_TICKS, Recorder


def test_headless_spawn_starts_no_viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a display ``spawn`` says so and starts nothing (``rr.spawn`` would block ~11 s
    and then drop the data); the file sink still gets the recording."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)

    def no_spawn(*_: object, **__: object) -> None:
        raise AssertionError("rr.spawn called without a display")

    monkeypatch.setattr(rr, "spawn", no_spawn)
    assert not has_display()
    out = io.StringIO()
    rec = Recorder(spawn=True, save=tmp_path / "s.rrd", out=out)
    rec.log_event("missing", 0, "hello", dt_s=1e-3)
    rec.close()
    assert rec.spawn_skipped and not rec.spawned
    assert "no display" in out.getvalue() and f"rerun {tmp_path / 's.rrd'}" in out.getvalue()
    assert RrdReader(tmp_path / "s.rrd").recordings()


def test_serve_headless(tmp_path: Path) -> None:
    """A served web viewer on loopback: the page answers, the recorder stops it on close."""
    out = io.StringIO()
    rec = Recorder(serve=True, run_id="served", out=out)
    assert rec.server is not None and rec.web_url and "?url=rerun%2Bhttp" in rec.web_url
    assert rec.live and rec.coalesce_ticks == COALESCE_TICKS  # a viewer is kept current
    assert rec.web_url in out.getvalue()
    with urllib.request.urlopen(rec.web_url.split("?")[0], timeout=10) as r:
        assert r.status == 200
    assert rec.grpc_url is not None and reachable(rec.grpc_url)
    rec.log_event("missing", 0, "hello", dt_s=1e-3)
    proc = rec.server.proc
    rec.close()
    assert proc.poll() is not None


def test_viewer_to_nobody_is_skipped(tmp_path: Path) -> None:
    """A viewer URL where nothing listens is said and left out (a gRPC sink to nobody would
    block set_sinks and close for seconds); the other sinks still work."""
    srv = ViewerServer(log_path=tmp_path / "srv.log")
    url = srv.grpc_url
    srv.stop()
    assert srv.proc.poll() is not None and not reachable(url)
    out = io.StringIO()
    with Recorder(viewer=url, save=tmp_path / "v.rrd", out=out) as rec:
        assert rec.enabled
        # only the file is left: the file's coalescing, not the live one
        assert not rec.live and rec.coalesce_ticks == FILE_COALESCE_TICKS
    assert f"no viewer listening at {url}" in out.getvalue()


class _SignalOnWrite(io.StringIO):
    """An output that sends ``sig`` to this process once the text holds ``marker``: the signal
    arrives right after ``hold`` has said how to stop it."""

    def __init__(self, sig: signal.Signals, marker: str) -> None:
        super().__init__()
        self.sig, self.marker, self.sent = sig, marker, False

    def write(self, s: str) -> int:
        n = super().write(s)
        if not self.sent and self.marker in self.getvalue():
            self.sent = True
            os.kill(os.getpid(), self.sig)
        return n


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_hold_stops_on_a_signal(sig: signal.Signals) -> None:
    """``hold``: what ``teleop run --serve`` does after the run: serve until Ctrl-C / SIGTERM,
    then stop the server (none left behind), with the handlers restored. Without a timeout it
    returns only on the signal or the server's own exit: a watchdog that kills the server
    makes a missed signal a failure (the killed server's exit code), not a hang."""
    srv = ViewerServer()
    out = _SignalOnWrite(sig, "Ctrl-C")
    before = signal.getsignal(sig)
    watchdog = threading.Timer(120.0, srv.proc.kill)
    watchdog.start()
    try:
        rc = srv.hold(out=out)
    finally:
        watchdog.cancel()
        srv.stop()
    assert out.sent and rc == 0
    assert srv.proc.poll() is not None and signal.getsignal(sig) is before
    assert srv.web_url in out.getvalue()


def test_hold_until_timeout_or_server_exit() -> None:
    srv = ViewerServer()
    assert srv.hold(out=io.StringIO(), timeout_s=0.3) == 0 and srv.proc.poll() is not None
    srv = ViewerServer()
    srv.proc.kill()  # the server ends by itself: hold says how
    assert srv.hold(out=io.StringIO()) == -signal.SIGKILL


def test_viewer_server_stops(tmp_path: Path) -> None:
    srv = ViewerServer(log_path=tmp_path / "srv.log")
    assert srv.grpc_url.startswith("rerun+http://127.0.0.1:")
    srv.stop()
    assert srv.proc.poll() is not None
