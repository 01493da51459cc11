"""The Rerun SDK and pyarrow, loaded once for this project under ``SDK_ALLOCATOR``: every
module of the project that uses them imports them from here (``rr``, ``rrb``, ``RrdReader``,
``pa``), never ``rerun`` or ``pyarrow`` itself (tests/test_imports.py), so that whatever loads
them first loads them with these settings.

The SDK's bindings and pyarrow's ``libarrow`` each allocate through their own mimalloc, which
keeps freed pages committed for a delay (1 s in mimalloc 3) before it gives them back. A
recording process's flushes free tens of MiB at a time, and what was kept grew its resident
memory with the run (issue 14: the launcher +10.7 % from t = 60 s in a 10-minute 1 kHz wall
soak with ``--save``, +0.94 MiB/min over the second half). With the delay 0 freed pages go back
at once: +2.4 and +2.7 % in two such soaks, flat over the second half, ~15 MiB less resident at
t = 60 s; the launcher's CPU within noise over a 90 s wall run; reading a recording back ~14 %
more CPU (bench/README "Soak, session 8").

mimalloc reads its options once, when the library loads: they are in the environment for that
moment only, so this process has them and its children (a viewer) keep their own defaults. A
value already in the environment wins. A process that imported ``rerun`` before this module
keeps mimalloc's defaults.
"""

from __future__ import annotations

import os

#: mimalloc's options (environment variables) for the process that loads the SDK
SDK_ALLOCATOR = {"MIMALLOC_PURGE_DELAY": "0"}

_ours = {k: v for k, v in SDK_ALLOCATOR.items() if k not in os.environ}
os.environ.update(_ours)
try:
    import pyarrow as pa  # type: ignore[import-untyped]
    import rerun as rr
    import rerun.blueprint as rrb
    from rerun.chunk import RrdReader
finally:
    for _k in _ours:
        os.environ.pop(_k, None)

__all__ = ["SDK_ALLOCATOR", "RrdReader", "pa", "rr", "rrb"]
