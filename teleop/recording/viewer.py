"""The Rerun viewer as a process: the real ``rerun`` binary, a web viewer served on loopback
(``ViewerServer``), whether a native viewer can open here, and the merge of per-process files.

Headless-safe: nothing here opens a window; a native viewer is only ever started by ``Recorder``
where ``has_display()`` (FACTS: without a display ``rr.spawn`` blocks ~11 s, then drops data).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from teleop.lifecycle import Lifeline

SERVER_MEMORY_LIMIT = "256MiB"  # what a served viewer keeps for late viewers (FACTS)
SERVER_START_TIMEOUT_S = 15.0
SPAWN_PORT = 9876  # rerun's default viewer port


def has_display() -> bool:
    """A native viewer can open here (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_cli_path() -> Path:
    """The real ``rerun`` binary of the rerun_cli package (the ``rerun`` on PATH is a Python
    wrapper that starts it as a child, FACTS)."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return Path(env)
    try:
        import rerun_cli  # type: ignore[import-untyped]

        p = Path(rerun_cli.__file__).parent / "rerun"
        if p.is_file():
            return p
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found:
        return Path(found)
    raise FileNotFoundError("the rerun CLI binary (package rerun-cli / rerun-sdk) is not installed")


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def reachable(url: str, timeout_s: float = 0.5) -> bool:
    """Something accepts TCP connections at a ``rerun+http://host:port/proxy`` URL."""
    u = urllib.parse.urlparse(url)
    port = u.port or (443 if u.scheme.endswith("https") else SPAWN_PORT)
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", port), timeout=timeout_s):
            return True
    except OSError:
        return False


def wait_port(host: str, port: int, timeout_s: float, proc: subprocess.Popen[bytes]) -> None:
    """Until ``proc`` listens on ``host:port``; raises if it exits first or takes too long."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the rerun viewer server exited with {proc.returncode}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"the rerun viewer server did not listen on {host}:{port} "
                       f"within {timeout_s:.0f} s")


class ViewerServer:
    """``rerun --serve-web`` bound to one address (loopback by default): a gRPC proxy that
    loggers connect to and a web viewer page. Headless-safe; stop it with ``stop()``."""

    def __init__(self, *, bind: str = "127.0.0.1", grpc_port: int | None = None,
                 web_port: int | None = None, memory_limit: str = SERVER_MEMORY_LIMIT,
                 log_path: Path | None = None) -> None:
        self.bind = bind
        host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
        self.host = host
        self.grpc_port = grpc_port or free_port(host)
        self.web_port = web_port or free_port(host)
        argv = [str(rerun_cli_path()), "--serve-web", "--bind", bind,
                "--port", str(self.grpc_port), "--web-viewer-port", str(self.web_port),
                "--server-memory-limit", memory_limit]
        out: Any = log_path.open("wb") if log_path else subprocess.DEVNULL
        self._log = out if log_path else None
        # behind a watchdog holding our lifeline: the server never outlives this process, even
        # SIGKILLed (issue 14); `proc` is the watchdog, which stops the server with itself
        self._lifeline = Lifeline()
        watched = [sys.executable, "-m", "teleop.watchdog", "--lifeline-fd",
                   str(self._lifeline.fd), "--", *argv]
        self.proc = subprocess.Popen(watched, stdin=subprocess.DEVNULL, stdout=out,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     pass_fds=(self._lifeline.fd,))
        try:
            # both: loggers connect to the gRPC port, and the URL we print is the page's
            wait_port(host, self.grpc_port, SERVER_START_TIMEOUT_S, self.proc)
            wait_port(host, self.web_port, SERVER_START_TIMEOUT_S, self.proc)
        except BaseException:
            self.stop()
            raise

    @property
    def grpc_url(self) -> str:
        """What loggers pass to ``Recorder(viewer=...)`` / ``rr.connect_grpc``."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        """The page to open: it must carry the data address itself (FACTS)."""
        q = urllib.parse.quote(self.grpc_url, safe="")
        return f"http://{self.host}:{self.web_port}/?url={q}"

    def wait(self) -> int:
        return self.proc.wait()

    def hold(self, *, out: Any = None, timeout_s: float | None = None) -> int:
        """Keep serving until Ctrl-C or SIGTERM (or ``timeout_s``, or the server's own exit),
        then stop the server: what ``teleop run --serve`` does once the run is over, so that
        the page keeps its data and no server outlives the command. Returns 0, or the
        server's exit code if it ended by itself."""
        stop = threading.Event()
        old: dict[signal.Signals, Any] = {}
        # the handlers first, then the line that tells the user to press Ctrl-C: a Ctrl-C
        # that follows the line is always ours
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda *_: stop.set())
        rc = 0
        try:
            print(f"rerun: the web viewer stays at {self.web_url} (Ctrl-C to stop)",
                  file=out if out is not None else sys.stderr, flush=True)
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not stop.is_set():
                if self.proc.poll() is not None:
                    rc = int(self.proc.returncode)
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop.wait(0.2)
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            self.stop()
        return rc

    def stop(self, timeout_s: float = 3.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(2.0)
        if self._log is not None:
            self._log.close()
            self._log = None
        self._lifeline.close()


def merge_recordings(paths: Sequence[str | Path], out: str | Path) -> Path:
    """One file of the per-process files of a run (same application and recording id):
    ``rerun rrd merge a.rrd b.rrd -o out.rrd``."""
    if not paths:
        raise ValueError("merge_recordings: no input files")
    out = Path(out)
    argv = [str(rerun_cli_path()), "rrd", "merge", *[str(p) for p in paths], "-o", str(out)]
    r = subprocess.run(argv, stdin=subprocess.DEVNULL, capture_output=True, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed ({r.returncode}): "
                           f"{r.stderr.decode(errors='replace').strip()[-500:]}")
    return out
