"""The middleman's per-message records in a recording: the added delay of each message on its
send tick, release lateness (wall mode), cumulative counts and the delay histogram so far."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from teleop.recording import entities as ent
from teleop.recording.columns import Columns

_COUNT_COLORS = [(31, 119, 180), (214, 39, 40), (255, 127, 14), (148, 103, 189),
                 (127, 127, 127)]


@dataclass
class _Counts:
    """One direction's counts over the records so far (NET_COUNT_FIELDS)."""

    received: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    rejected: int = 0
    max_release: float = -math.inf  # a copy released before this one was reordered
    hist: dict[int, int] = field(default_factory=dict)  # bin (NET_HIST_BIN_S) -> messages


class NetLog:
    """What the recorder keeps of the middleman's records between batches."""

    def __init__(self, cols: Columns) -> None:
        self.cols = cols
        self._counts: dict[str, _Counts] = {}

    def log(self, direction: str, records: Any, dt: float) -> None:
        """One ``wire.NetRecords`` batch."""
        cols = self.cols
        st = self._counts.setdefault(direction, _Counts())
        seq = np.asarray(records.seq, np.int64)
        if len(seq):
            self._delays(direction, records, seq, dt, st)
        if records.released_seq and records.lateness_s:
            rs = np.asarray(records.released_seq, np.int64)
            order = np.argsort(rs, kind="stable")
            cols.series(ent.net_lateness(direction), cols.index(rs[order], dt),
                        np.asarray(records.lateness_s, float)[order],
                        [f"release lateness {direction}"], [(127, 127, 127)])
        st.rejected += int(sum(records.rejected.values()))
        last = int(seq.max()) if len(seq) else (
            int(max(records.released_seq)) if records.released_seq else 0)
        idx = cols.index(np.array([last], np.int64), dt)
        cols.series(ent.net_counts(direction), idx,
                    np.array([[st.received, st.lost, st.duplicated, st.reordered, st.rejected]],
                             float), list(ent.NET_COUNT_FIELDS), _COUNT_COLORS)
        if st.hist:
            hi = max(st.hist)
            counts = np.zeros(hi + 1)
            for b, k in st.hist.items():
                if b >= 0:
                    counts[b] = k
            cols.rec.send_columns(
                ent.net_histogram(direction), indexes=idx,
                columns=rr.BarChart.columns(
                    values=counts[None, :],
                    abscissa=(np.arange(hi + 1) * ent.NET_HIST_BIN_S * 1e3)[None, :]))

    def _delays(self, direction: str, records: Any, seq: Any, dt: float, st: _Counts) -> None:
        delays = records.delays_s
        got = np.array([len(d) > 0 for d in delays], bool)
        if np.any(got):
            first = np.array([d[0] for d, g in zip(delays, got, strict=True) if g])
            self.cols.series(ent.net_added_delay(direction), self.cols.index(seq[got], dt),
                             first, [f"added delay {direction}"], [(31, 119, 180)])
            for d in first:
                b = int(d // ent.NET_HIST_BIN_S)
                st.hist[b] = st.hist.get(b, 0) + 1
        rts = records.release_tick
        for i, d in enumerate(delays):
            st.received += 1
            if not d:
                st.lost += 1
                continue
            if len(d) > 1:
                st.duplicated += 1
            # a copy leaves at its release tick (lockstep) or at send time + delay (wall, as
            # the middleman schedules it): not at arrival + delay, since the middleman may take
            # a message up to a poll period after it arrived (netem.direction, pull path)
            pts = [float(x) for x in rts[i]] if rts is not None and rts[i] else \
                [records.t_send_s[i] + x for x in d]
            if min(pts) < st.max_release:
                st.reordered += 1
            st.max_release = max(st.max_release, max(pts))
