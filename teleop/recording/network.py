"""The middleman's per-message records in a recording: the added delay of each message on its
send tick, release lateness (wall mode), cumulative counts and the delay histogram so far."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from teleop.net.counts import ReleaseCounts
from teleop.recording import entities as ent
from teleop.recording.columns import Columns
from teleop.recording.sdk import rr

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


class NetPiece(NamedTuple):
    """One ``wire.NetRecords`` batch as a recorder holds it until the flush: numpy columns,
    its counts already taken. The batch itself is Python lists, ~10 objects per message: held,
    they were ~11 000 objects a second at 1 kHz, freed at each flush, and the recording
    process's heap fragmented around them (bench/README "Soak")."""

    records: int  # messages in the batch (what the hold counts)
    d_seq: Any  # sequence numbers of the messages that got through
    d_val: Any  # their first copy's added delay
    l_seq: Any  # released sequence numbers with a lateness (wall), or None
    l_val: Any
    c_seq: int  # the tick of this batch's cumulative counts row
    c_val: list[int]


class NetLog:
    """What the recorder keeps of the middleman's records between batches."""

    def __init__(self, cols: Columns, counts: dict[str, Any] | None = None) -> None:
        """``counts``: a tally to share with the NetLogs of the other streams of one recorder
        (what ``take`` counts, once per batch, their ``log`` reads)."""
        self.cols = cols
        self._counts: dict[str, _Counts] = {} if counts is None else counts

    def take(self, direction: str, records: Any) -> NetPiece:
        """One ``wire.NetRecords`` batch counted (in arrival order) and made columns."""
        st = self._counts.setdefault(direction, _Counts())
        seq = np.asarray(records.seq, np.int64)
        d_seq = d_val = l_seq = l_val = None
        if len(seq):
            got, d_val = self._delays(records, seq, st)
            d_seq = seq[got]
        if records.released_seq and records.lateness_s:
            l_seq = np.asarray(records.released_seq, np.int64)
            l_val = np.asarray(records.lateness_s, float)
        st.rejected += int(sum(records.rejected.values()))
        at = int(seq.max()) if len(seq) else (
            int(max(records.released_seq)) if records.released_seq else -1)
        st.last_seq = max(st.last_seq + 1, at)
        return NetPiece(len(seq), d_seq, d_val, l_seq, l_val, st.last_seq,
                      [st.received, st.lost, st.duplicated, st.reordered, st.rejected])

    def log(self, direction: str, pieces: Sequence[NetPiece], dt: float) -> None:
        """Consecutive batches of one direction (``take``), one chunk per entity: the added
        delays and release lateness of every record, the cumulative counts after each batch
        (one row per batch, at its last sequence number), the histogram after the last."""
        if not pieces:
            return
        cols = self.cols
        st = self._counts[direction]
        d_seq = [p.d_seq for p in pieces if p.d_seq is not None]
        if d_seq and sum(len(x) for x in d_seq):
            cols.series(ent.net_added_delay(direction), cols.index(np.concatenate(d_seq), dt),
                        np.concatenate([p.d_val for p in pieces if p.d_seq is not None]),
                        [f"added delay {direction}"], [(31, 119, 180)])
        l_seq = [p.l_seq for p in pieces if p.l_seq is not None]
        if l_seq:
            rs = np.concatenate(l_seq)
            order = np.argsort(rs, kind="stable")
            cols.series(ent.net_lateness(direction), cols.index(rs[order], dt),
                        np.concatenate([p.l_val for p in pieces if p.l_seq is not None])[order],
                        [f"release lateness {direction}"], [(127, 127, 127)])
        c_seq = [p.c_seq for p in pieces]
        cols.series(ent.net_counts(direction), cols.index(np.array(c_seq, np.int64), dt),
                    np.array([p.c_val for p in pieces], float), list(ent.NET_COUNT_FIELDS),
                    _COUNT_COLORS)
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
