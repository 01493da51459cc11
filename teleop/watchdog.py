"""``python -m teleop.watchdog --lifeline-fd FD -- PROGRAM ARGS...``: run a program that cannot
watch a lifeline itself (the Rerun viewer binary) and end it when the lifeline closes.

The watchdog starts PROGRAM as its child and waits. It stops it (SIGTERM, then SIGKILL) when
the read end ``FD`` of its parent's lifeline pipe reads end-of-file (the parent is gone, however
it ended: ``teleop.lifecycle``), or on SIGTERM / SIGINT; it exits with PROGRAM's exit code when
PROGRAM ends by itself. The child also gets ``PR_SET_PDEATHSIG`` = SIGKILL: this process is
single-threaded when it forks, so the signal is tied to its life, and a SIGKILL of the watchdog
takes PROGRAM along.
"""

from __future__ import annotations

import argparse
import ctypes
import signal
import subprocess
import sys
import threading
from typing import Final

from teleop.lifecycle import watch_lifeline

PR_SET_PDEATHSIG: Final = 1
STOP_GRACE_S: Final = 3.0


def _die_with_parent() -> None:  # in the child, between fork and exec
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m teleop.watchdog")
    ap.add_argument("--lifeline-fd", type=int, required=True)
    ap.add_argument("program", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    cmd = a.program[1:] if a.program[:1] == ["--"] else a.program
    if not cmd:
        ap.error("no program to run")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # single-threaded here: preexec_fn is safe (the lifeline thread starts after the fork)
    child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
    try:
        # the grace after end-of-file covers the child's own stop below
        watch_lifeline(a.lifeline_fd, stop, grace_s=2 * STOP_GRACE_S + 1.0)
    except OSError as e:
        child.kill()
        child.wait()
        print(f"teleop.watchdog: --lifeline-fd {a.lifeline_fd}: {e.strerror or e}",
              file=sys.stderr)
        return 2
    while child.poll() is None and not stop.is_set():
        stop.wait(0.1)
    if child.poll() is None:
        child.terminate()
        try:
            child.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait(STOP_GRACE_S)
        return 0
    return int(child.returncode)


if __name__ == "__main__":
    raise SystemExit(main())
