"""Column writes into one ``rr.RecordingStream``: the time index of a batch, float64 series,
raw rows, series styles (once per entity), and violation events at their rising edges.

Every time-varying write goes through ``Columns.index``: ``sim_time`` is integer nanoseconds
``tick * dt_ns`` (exact, so the reader gets the tick back by division).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from teleop.observe.telemetry import Arr, SiteTrace
from teleop.recording import entities as ent
from teleop.recording.sdk import pa, rr

Rgb = tuple[int, int, int]

#: joint colours per site (a robot with more joints cycles them)
COLORS: dict[str, list[Rgb]] = {
    "master": [(31, 119, 180), (174, 199, 232), (23, 190, 207), (158, 218, 229),
               (44, 160, 44), (152, 223, 138), (188, 189, 34)],
    "slave": [(255, 127, 14), (255, 187, 120), (214, 39, 40), (255, 152, 150),
              (148, 103, 189), (197, 176, 213), (140, 86, 75)],
}
BOUND: Rgb = (200, 60, 60)  # every bound and reference line (scripts/webshot.py looks for it)
PAPER: Rgb = (150, 150, 150)  # the paper's radii as printed
BAND_I: Rgb = (60, 160, 60)  # S_I
BAND_A: Rgb = (40, 110, 200)  # S_A


def ns(dt_s: float) -> int:
    return int(round(dt_s * 1e9))


def edges(n: int) -> npt.NDArray[np.intp]:
    """The first and last row of a batch of ``n``: where bands and constant lines are logged."""
    return np.array([0] if n == 1 else [0, n - 1], dtype=np.intp)


def rising(flag: Arr, prev: float) -> npt.NDArray[np.intp]:
    """Indices where ``flag`` turns on (a violation starts), given the value before the batch."""
    on = np.asarray(flag, float) > 0.5
    before = np.concatenate([[prev > 0.5], on[:-1]])
    return np.flatnonzero(on & ~before)


def finite(x: float) -> bool:
    return x is not None and math.isfinite(x)


def json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


def concat(parts: list[SiteTrace], walls: list[Arr | None]) -> tuple[SiteTrace, Arr | None]:
    """Held batches of one site -> one trace by tick (a re-sent tick once), with their wall
    times where every batch has them."""
    if len(parts) == 1:
        return parts[0], walls[0]
    tick = np.concatenate([p.tick for p in parts])
    _, first = np.unique(tick, return_index=True)
    keys = parts[0].cols.keys()
    cols = {k: np.concatenate([p.cols[k] for p in parts])[first] for k in keys}
    wall = None
    if all(w is not None for w in walls):
        wall = np.concatenate([np.asarray(w) for w in walls])[first]
    return SiteTrace(parts[0].site, parts[0].n, tick[first], cols), wall


class Columns:
    """Batched writes of one recording stream, and what they remember between batches: which
    entities are styled, and each check's last value (a violation that spans two batches is one
    event)."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self._styled: set[str] = set()
        self._prev: dict[tuple[str, str], float] = {}

    def index(self, tick: npt.NDArray[np.int64], dt_s: float,
              wall_time_s: Arr | None = None) -> list[Any]:
        tick = np.asarray(tick, np.int64)
        # integer nanoseconds tick * dt_ns: exact, so the reader gets the tick back by division
        # (a separate tick timeline would cost ~15% of the file)
        idx = [rr.TimeColumn(ent.SIM_TIME, duration=(tick * ns(dt_s)).astype("timedelta64[ns]"))]
        if wall_time_s is not None:
            idx.append(rr.TimeColumn(ent.WALL_TIME, timestamp=np.asarray(wall_time_s, float)))
        return idx

    def scalars(self, path: str, idx: list[Any], values: Arr) -> None:
        self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(
            scalars=np.ascontiguousarray(values, dtype=np.float64)))

    def series(self, path: str, idx: list[Any], values: Arr, names: Sequence[str],
               colors: Sequence[Rgb], width: float | None = None) -> None:
        """``scalars`` with the entity's style (sent once, static)."""
        self.style(path, names, colors, width)
        self.scalars(path, idx, values)

    def any_rows(self, path: str, idx: list[Any], name: str, flat: Arr, width: int) -> None:
        """Raw float64 rows of ``width`` values as an AnyValues component (not plotted)."""
        col = next(iter(rr.AnyValues.columns(**{name: pa.array(np.ascontiguousarray(
            flat, np.float64))})))
        rows = len(flat) // width
        offsets = np.arange(0, rows * width + 1, width, dtype=np.int32)
        self.rec.send_columns(path, indexes=idx, columns=[rr.ComponentColumn(
            col.descriptor, col.component_batch, offsets=offsets)])

    def style(self, path: str, names: Sequence[str], colors: Sequence[Rgb],
              width: float | None = None) -> None:
        if path in self._styled:
            return
        self._styled.add(path)
        widths = None if width is None else [width] * len(names)
        self.rec.log(path, rr.SeriesLines(names=list(names), colors=list(colors),
                                          widths=widths), static=True)

    def events(self, kind: str, tick: npt.NDArray[np.int64], dt_s: float, texts: list[str],
               level: str = "WARN") -> None:
        if not texts:
            return
        self.rec.send_columns(ent.event(kind), indexes=self.index(tick, dt_s),
                              columns=rr.TextLog.columns(text=texts, level=[level] * len(texts)))

    def violations(self, owner: str, checks: Sequence[tuple[str, Arr, str]],
                   tick: npt.NDArray[np.int64], dt_s: float) -> None:
        """One event where each check's flag turns on: ``checks`` are (kind, 0/1 flag per tick,
        what is violated); ``owner`` (a site, or "joint") keeps the edges apart."""
        for kind, flag, what in checks:
            key = (owner, kind)
            f = np.asarray(flag, float)
            on = rising(f, self._prev.get(key, 0.0))
            self._prev[key] = float(f[-1])
            if len(on):
                prefix = f"{owner}: " if owner != "joint" else ""
                self.events(kind, tick[on], dt_s,
                            [f"{prefix}{what} from tick {int(tick[i])}" for i in on])

    def once(self, owner: str, kind: str) -> bool:
        """True the first time only (an event said once per recording)."""
        if (owner, kind) in self._prev:
            return False
        self._prev[(owner, kind)] = 1.0
        return True
