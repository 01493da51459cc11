"""How a process of the testbed starts and ends: stop signals, ready files, exit codes.

Every process (the middleman, both sites, the launcher, an observer) turns SIGTERM and SIGINT
into a stop flag its loop polls, so that it leaves through its `finally` blocks and closes its
Zenoh session (FACTS: a callback subscriber left declared hangs interpreter exit). A child says
it is up by writing a ready file; its parent waits on that file, never on a sleep.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any, Final

#: exit codes, the same for every process and the ``teleop`` command (part of the interface)
EXIT_OK: Final = 0
EXIT_FAIL: Final = 1  # a verdict failed (certify, design)
EXIT_CONFIG: Final = 2  # a bad scenario or command line
EXIT_PEER: Final = 3  # a peer lost or a process crashed
EXIT_INT: Final = 130  # interrupted (SIGINT / SIGTERM)


def install_signal_handlers(*, second_raises: bool = True) -> threading.Event:
    """Turn SIGTERM and SIGINT into a stop flag (call from the main thread).

    The first signal sets the returned Event; loops poll it and exit cleanly (closing Zenoh).
    A second signal raises KeyboardInterrupt when `second_raises`, for a loop that does not poll.
    """
    stop = threading.Event()

    def handler(signum: int, _frame: FrameType | None) -> None:
        if stop.is_set() and second_raises:
            raise KeyboardInterrupt(f"signal {signum}")
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def write_ready_file(path: str | os.PathLike[str], info: dict[str, Any]) -> None:
    """Atomically write `info` as JSON (readers never see a half-written file)."""
    p = Path(path)
    tmp = p.with_name(p.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(info))
    os.replace(tmp, p)


def wait_ready_file(
    path: str | os.PathLike[str],
    timeout_s: float,
    *,
    alive: Any = None,
    poll_s: float = 0.01,
) -> dict[str, Any]:
    """Wait for a ready file written by `write_ready_file`; raise TimeoutError when it does not
    come, or RuntimeError when `alive` (e.g. a `subprocess.Popen`) has exited meanwhile."""
    p = Path(path)
    deadline = time.monotonic() + timeout_s
    while True:
        if p.exists():
            with contextlib.suppress(ValueError, OSError):
                data = json.loads(p.read_text())
                if isinstance(data, dict):
                    return data
        if alive is not None and alive.poll() is not None:
            raise RuntimeError(f"process exited with {alive.returncode} before {p} appeared")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{p} did not appear within {timeout_s} s")
        time.sleep(poll_s)
