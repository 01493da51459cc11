"""A per-process event timeline for the lockstep critical path (benchmarks only).

With ``TELEOP_TIMELINE_DIR`` set, a site records when it takes deliveries, flushes a batch and
starts waiting, and the middleman when a message arrives and when its answer is published
(``time.monotonic_ns``: one clock for every process on a host). Each process writes
``<dir>/<name>.json`` at exit; ``bench/lockstep_timeline.py`` joins them into the segments of one
lockstep cycle (compute, site -> middleman, middleman, middleman -> site). Unset, ``record`` is a
no-op and nothing is written. One event per message, never per tick.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

ENV = "TELEOP_TIMELINE_DIR"

Event = tuple[int, str, str, int]  # (t_ns, kind, tag, value)


class Timeline:
    def __init__(self, name: str, directory: str | None) -> None:
        self.name = name
        self.path = Path(directory) / f"{name}.json" if directory else None
        self.events: list[Event] = []
        self._lock = threading.Lock()  # the middleman records from two receive threads

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def record(self, kind: str, tag: str = "", value: int = 0) -> None:
        if self.path is not None:
            with self._lock:
                self.events.append((time.monotonic_ns(), kind, tag, value))

    def write(self) -> None:
        if self.path is not None:
            with self._lock:
                self.path.write_text(json.dumps(self.events))


def timeline(name: str) -> Timeline:
    """The timeline of this process, enabled when ``TELEOP_TIMELINE_DIR`` is set."""
    return Timeline(name, os.environ.get(ENV) or None)


def load(directory: str | Path, name: str) -> list[Event]:
    raw = json.loads((Path(directory) / f"{name}.json").read_text())
    return [(int(t), str(kind), str(tag), int(v)) for t, kind, tag, v in raw]
