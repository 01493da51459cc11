"""Keep what C libraries print off the process's standard output.

PyBullet's C code writes on file descriptor 1 itself, not through ``sys.stdout`` (FACTS.md): a
URDF whose base link has no ``<inertial>`` makes ``loadURDF`` print ``b3Warning ... No inertial
data for link`` there, in the middle of a ``--json`` output. ``native_stdout_to_stderr`` points
descriptor 1 at descriptor 2 around such calls, and flushes C's own ``stdout`` buffer before it
points it back (a pipe's ``stdout`` is fully buffered in C: without the flush the text would come
out later, on the real standard output).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from collections.abc import Iterator

_lock = threading.Lock()
_depth = 0
_saved = -1


def _flush_c_stdio() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)  # fflush(NULL): every C stream of the process


@contextlib.contextmanager
def native_stdout_to_stderr() -> Iterator[None]:
    """Descriptor 1 is descriptor 2 inside the block (re-entrant; Python's own ``sys.stdout``
    is flushed first, so nothing already written changes place)."""
    global _depth, _saved
    with _lock:
        if _depth == 0:
            with contextlib.suppress(Exception):
                sys.stdout.flush()
            _flush_c_stdio()
            try:
                _saved = os.dup(1)
                os.dup2(2, 1)
            except OSError:  # no descriptor 1 or 2 (a daemon): nothing to protect
                _saved = -1
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved >= 0:
                _flush_c_stdio()
                os.dup2(_saved, 1)
                os.close(_saved)
                _saved = -1
