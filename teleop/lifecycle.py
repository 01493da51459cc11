"""How a process of the testbed starts and ends: stop signals, ready files, exit codes.

Every process (the middleman, both sites, the launcher, an observer) turns SIGTERM and SIGINT
into a stop flag its loop polls, so that it leaves through its `finally` blocks and closes its
Zenoh session (FACTS: a callback subscriber left declared hangs interpreter exit). A child says
it is up by writing a ready file; its parent waits on that file, never on a sleep.

A child never outlives the process that started it: the parent holds the only write end of a
pipe (the *lifeline*), each child the read end (``--lifeline-fd``). However the parent ends -
SIGKILL included, when no handler runs - the kernel closes its write end and the children read
end-of-file: they stop as on SIGTERM, and leave at once if that takes longer than a grace
period. (FACTS: ``PR_SET_PDEATHSIG`` fires when the forking *thread* exits, and ``preexec_fn``
is unsafe in a threaded parent.) A process started by hand has no lifeline and runs as before.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any, Final, NoReturn

from teleop.errors import ConfigError

#: exit codes, the same for every process and the ``teleop`` command (part of the interface)
EXIT_OK: Final = 0
EXIT_FAIL: Final = 1  # a verdict failed (certify, design)
EXIT_CONFIG: Final = 2  # a bad scenario or command line
EXIT_PEER: Final = 3  # a peer lost or a process crashed
EXIT_INT: Final = 130  # interrupted (SIGINT / SIGTERM)

#: a child whose parent is gone gets this long to leave through its `finally` blocks
LIFELINE_GRACE_S: Final = 2.0


def install_signal_handlers(*, second_raises: bool = True) -> threading.Event:
    """Turn SIGTERM and SIGINT into a stop flag (call from the main thread).

    The first signal sets the returned Event; loops poll it and exit cleanly (closing Zenoh).
    A second signal raises KeyboardInterrupt when `second_raises`, for a loop that does not poll.
    """
    global _stop
    stop = threading.Event()

    def handler(signum: int, _frame: FrameType | None) -> None:
        if stop.is_set() and second_raises:
            raise KeyboardInterrupt(f"signal {signum}")
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    _stop = stop
    return stop


#: glibc's mallopt parameters M_TRIM_THRESHOLD and M_MMAP_THRESHOLD, fixed at their defaults
#: (see ``steady_heap``)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 128 << 10
_heap_fixed = False


def steady_heap() -> bool:
    """Keep a process's heap from keeping what a moment needed (issue 14, bench/README "Soak"):
    every process of a run calls it when it starts (a recorder too). Such moments: a
    recording's flush concatenates held batches into arrays of 100 KB-10 MB; after a stall of
    the whole host (a second without CPU) the sites catch up and thousands of messages wait at
    once (the middleman's growth was one glibc arena of a non-main thread: Zenoh's, most
    likely its receive buffers). glibc raises its mmap threshold to the size of the largest mmapped
    block freed so far, and its trim threshold with it, so after one such moment the heap keeps
    what it grew to, fragmented. Both fixed at glibc's default (128 KiB): a recording launcher
    from t = 60 s of a 150 s wall run +9.8 -> +4.7 MiB, flat from 80 s; the middleman after a
    1 s stall of all four processes +25 to +32 MiB -> +3 to +9 MiB (the sites the same either
    way). Once per process; False where the C library is not glibc (nothing done)."""
    global _heap_fixed
    if _heap_fixed:
        return True
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        _heap_fixed = bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
            bool(libc.mallopt(_M_TRIM_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False
    return _heap_fixed


#: the flag ``install_signal_handlers`` made for this process (None before)
_stop: threading.Event | None = None


def leave_if_stopping(doing: str) -> None:
    """For a wait before any loop polls the stop flag (a process planning, waiting for another
    one's cache file): raise KeyboardInterrupt once this process was asked to stop, by a signal
    or its lifeline, so that the first Ctrl-C ends the wait as it ends a loop."""
    if _stop is not None and _stop.is_set():
        raise KeyboardInterrupt(f"stopped while {doing}")


#: set by whatever could not finish its own closing (a recording whose flush failed): the
#: command then leaves through the interpreter's teardown, which gives it one more chance
_teardown_needed: list[str] = []


def need_teardown(why: str) -> None:
    """Something this process owns is not closed and flushed: no ``fast_exit`` for it."""
    _teardown_needed.append(why)


def teardown_needed() -> bool:
    return bool(_teardown_needed)


def fast_exit(code: int) -> NoReturn:
    """Leave at once with `code`: stdout and stderr flushed, then ``os._exit``, without the
    interpreter's teardown (1.2-1.6 s on a loaded 2-core host for a process that loaded Zenoh's
    runtime, PyBullet and scipy: issue 14's launcher exit after a lost peer). Only for a command
    that has closed, flushed and written everything it owns itself (sessions, recordings,
    files): no atexit handler, finalizer or buffered file object runs after this."""
    for f in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            f.flush()
    os._exit(code)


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


class Lifeline:
    """The parent's side: a pipe whose write end only this process holds (it is not inherited:
    ``os.pipe`` makes both ends close-on-exec). Give children ``pass_fds=(lifeline.fd,)`` and
    ``--lifeline-fd <fd>``; ``close()`` (or this process's death) tells them to stop."""

    def __init__(self) -> None:
        self.fd, self._w = os.pipe()
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            for fd in (self._w, self.fd):
                with contextlib.suppress(OSError):
                    os.close(fd)


def watch_lifeline(fd: int, stop: threading.Event, *, grace_s: float = LIFELINE_GRACE_S,
                   exit_code: int = EXIT_PEER, say: Any = None) -> threading.Thread:
    """The child's side: a daemon thread reads `fd` until end-of-file (the parent is gone), then
    sets `stop` (the clean way out) and, if this process is still running `grace_s` later, ends
    it with `exit_code` (``os._exit``: nobody is left to wait for a cleaner one)."""
    os.fstat(fd)  # OSError (EBADF) now, not in the thread

    def watch() -> None:
        while True:
            try:
                if not os.read(fd, 64):
                    break
            except InterruptedError:
                continue
            except OSError:
                break
        if say is not None:
            with contextlib.suppress(Exception):
                say("the process that started this one is gone: stopping")
        stop.set()
        time.sleep(grace_s)
        os._exit(exit_code)

    th = threading.Thread(target=watch, name="lifeline", daemon=True)
    th.start()
    return th


def lifeline_of(fd: int | None, stop: threading.Event, *, say: Any = None) -> None:
    """``--lifeline-fd``: watch it (see `watch_lifeline`); None (started by hand): nothing.
    A descriptor that is not open is a bad command line (ConfigError, exit 2)."""
    if fd is None:
        return
    try:
        watch_lifeline(fd, stop, say=say)
    except OSError as e:
        raise ConfigError(f"--lifeline-fd {fd}: {e.strerror or e}") from None
