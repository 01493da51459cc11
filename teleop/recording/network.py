"""The middleman's per-message records in a recording: the added delay of each message on its
send tick, release lateness (wall mode), cumulative counts and the delay histogram so far."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from teleop.net.counts import ReleaseCounts
from teleop.recording import entities as ent
from teleop.recording.columns import Columns

_COUNT_COLORS = [(31, 119, 180), (214, 39, 40), (255, 127, 14), (148, 103, 189),
                 (127, 127, 127)]


@dataclass
class _Counts(ReleaseCounts):
    """One direction's counts over the records so far (NET_COUNT_FIELDS): lost, duplicated and
    reordered by the middleman's own rule (``ReleaseCounts.decided``)."""

    received: int = 0
    rejected: int = 0
    # the tick of the last counts row: each row goes strictly later (the reader keeps one row
    # per tick, and the last tick's is the run's cumulative counts), a batch of rejects only too
    last_seq: int = -1
    hist: dict[int, int] = field(default_factory=dict)  # bin (NET_HIST_BIN_S) -> messages


class NetLog:
    """What the recorder keeps of the middleman's records between batches."""

    def __init__(self, cols: Columns) -> None:
        self.cols = cols
        self._counts: dict[str, _Counts] = {}

    def log(self, direction: str, batches: Sequence[Any], dt: float) -> None:
        """Consecutive ``wire.NetRecords`` batches of one direction, one chunk per entity: the
        added delays and release lateness of every record, the cumulative counts after each
        batch (one row per batch, at its last sequence number), the histogram after the last."""
        cols = self.cols
        st = self._counts.setdefault(direction, _Counts())
        d_seq: list[Any] = []
        d_val: list[Any] = []
        l_seq: list[Any] = []
        l_val: list[Any] = []
        c_seq: list[int] = []
        c_val: list[list[int]] = []
        for records in batches:
            seq = np.asarray(records.seq, np.int64)
            if len(seq):
                got, first = self._delays(records, seq, st)
                d_seq.append(seq[got])
                d_val.append(first)
            if records.released_seq and records.lateness_s:
                l_seq.append(np.asarray(records.released_seq, np.int64))
                l_val.append(np.asarray(records.lateness_s, float))
            st.rejected += int(sum(records.rejected.values()))
            at = int(seq.max()) if len(seq) else (
                int(max(records.released_seq)) if records.released_seq else -1)
            st.last_seq = max(st.last_seq + 1, at)
            c_seq.append(st.last_seq)
            c_val.append([st.received, st.lost, st.duplicated, st.reordered, st.rejected])
        if d_seq and sum(len(x) for x in d_seq):
            cols.series(ent.net_added_delay(direction), cols.index(np.concatenate(d_seq), dt),
                        np.concatenate(d_val), [f"added delay {direction}"], [(31, 119, 180)])
        if l_seq:
            rs = np.concatenate(l_seq)
            order = np.argsort(rs, kind="stable")
            cols.series(ent.net_lateness(direction), cols.index(rs[order], dt),
                        np.concatenate(l_val)[order],
                        [f"release lateness {direction}"], [(127, 127, 127)])
        if not c_seq:
            return
        cols.series(ent.net_counts(direction), cols.index(np.array(c_seq, np.int64), dt),
                    np.array(c_val, float), list(ent.NET_COUNT_FIELDS), _COUNT_COLORS)
        if st.hist:
            hi = max(st.hist)
            counts = np.zeros(hi + 1)
            for b, k in st.hist.items():
                if b >= 0:
                    counts[b] = k
            cols.rec.send_columns(
                ent.net_histogram(direction),
                indexes=cols.index(np.array(c_seq[-1:], np.int64), dt),
                columns=rr.BarChart.columns(
                    values=counts[None, :],
                    abscissa=(np.arange(hi + 1) * ent.NET_HIST_BIN_S * 1e3)[None, :]))

    def _delays(self, records: Any, seq: Any, st: _Counts) -> tuple[Any, Any]:
        """The records' counts into ``st``; which records got through and their first copy's
        added delay."""
        delays = records.delays_s
        got = np.array([len(d) > 0 for d in delays], bool)
        first = np.array([d[0] for d, g in zip(delays, got, strict=True) if g], float)
        for d in first:
            b = int(d // ent.NET_HIST_BIN_S)
            st.hist[b] = st.hist.get(b, 0) + 1
        rts = records.release_tick
        for i, d in enumerate(delays):
            st.received += 1
            # a copy leaves at its release tick (lockstep) or at send time + delay (wall, as
            # the middleman schedules it): not at arrival + delay, since the middleman may take
            # a message up to a poll period after it arrived (netem.direction, pull path)
            st.decided([] if not d else [float(x) for x in rts[i]] if rts is not None and rts[i]
                       else [records.t_send_s[i] + x for x in d])
        return got, first
