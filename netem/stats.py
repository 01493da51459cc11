"""The middleman's bookkeeping of one direction: totals (the final `netstats` body) and the
per-message records sent every batch period (`netrec`)."""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from teleop.net import wire
from teleop.net.counts import ReleaseCounts
from teleop.net.roles import Direction
from teleop.observe.running import Running


def _quantiles(r: Running) -> dict[str, float | int]:
    """Count, min, mean and max exact; p50, p99, p999 nearest-rank, within the histogram's
    resolution (``teleop.observe.running``: exact where a bucket holds one value)."""
    if not r.n:
        return {"n": 0}
    return {
        "n": r.n,
        "min": r.min,
        "mean": r.mean,
        "p50": r.nearest_rank(0.5),
        "p99": r.nearest_rank(0.99),
        "p999": r.nearest_rank(0.999),
        "max": r.max,
    }


@dataclass
class DirectionStats(ReleaseCounts):
    """Totals of one direction (pure bookkeeping; `summary()` is the final netstats body). Lost,
    delivered, copies, duplicated, reordered: `ReleaseCounts.decided`, the one rule."""

    received: int = 0  # valid samples from the sending site
    rejected: Counter[str] = field(default_factory=Counter)
    released: int = 0  # copies actually published
    late_on_arrival: int = 0  # wall: the release time had passed when the sample arrived
    undelivered_at_stop: int = 0
    # running statistics, not lists: memory bounded whatever the run's length (issue 14)
    delays_s: Running = field(default_factory=Running)  # scheduled added delay per copy
    lateness_s: Running = field(default_factory=Running)  # wall: actual - scheduled release
    # wall: actual release - max(scheduled release, arrival): the release thread's own lateness
    release_jitter_s: Running = field(default_factory=Running)

    def summary(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "rejected": dict(self.rejected),
            "rejected_total": sum(self.rejected.values()),
            "lost": self.lost,
            "delivered": self.delivered,
            "copies": self.copies,
            "released": self.released,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "late_on_arrival": self.late_on_arrival,
            "undelivered_at_stop": self.undelivered_at_stop,
            "delay_s": _quantiles(self.delays_s),
            "lateness_s": _quantiles(self.lateness_s),
            "release_jitter_s": _quantiles(self.release_jitter_s),
        }


class RecordBatch:
    """Columns of one `netrec` batch; the release thread appends `released` rows concurrently."""

    def __init__(self, direction: Direction, lockstep: bool) -> None:
        self.direction = direction
        self.lockstep = lockstep
        self._lock = threading.Lock()
        self._reset()

    def _reset(self) -> None:
        self.seq: list[int] = []
        self.t_send_s: list[float] = []
        self.t_recv_s: list[float] = []
        self.delays_s: list[list[float]] = []
        self.release_tick: list[list[int]] = []
        self.released_seq: list[int] = []
        self.lateness_s: list[float] = []
        self.rejected: Counter[str] = Counter()

    def add_many(self, recs: list[tuple[int, float, list[float], list[int]]],
                 t_recv: float) -> None:
        """The decisions on the rows of one message: (seq, t_send, delays, rts) each."""
        with self._lock:
            for seq, t_send, delays, rts in recs:
                self.seq.append(seq)
                self.t_send_s.append(t_send)
                self.t_recv_s.append(t_recv)
                self.delays_s.append(delays)
                self.release_tick.append(rts)

    def add_release(self, seq: int, lateness: float) -> None:
        with self._lock:
            self.released_seq.append(seq)
            self.lateness_s.append(lateness)

    def add_reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] += 1

    def __len__(self) -> int:
        return len(self.seq) + len(self.released_seq) + sum(self.rejected.values())

    def take(self) -> wire.NetRecords | None:
        with self._lock:
            if not (self.seq or self.released_seq or self.rejected):
                return None
            rec = wire.NetRecords(
                direction=self.direction,
                seq=self.seq,
                t_send_s=self.t_send_s,
                t_recv_s=self.t_recv_s,
                delays_s=self.delays_s,
                release_tick=self.release_tick if self.lockstep else None,
                released_seq=self.released_seq,
                lateness_s=self.lateness_s,
                rejected=dict(self.rejected),
            )
            self._reset()
        return rec
