"""Wall-clock pacing with absolute deadlines (one helper for every fixed-rate loop).

Tick k is due at ``t0 + k dt`` on the monotonic clock. The pacer sleeps until shortly before the
deadline (with the timer slack lowered, FACTS.md), then spins the last stretch, so the loop never
drifts: a late tick does not shift the ones after it. A tick whose work ends after the next
deadline is an overrun; overruns are counted, never hidden.
"""

from __future__ import annotations

import ctypes
import time

SPIN_S = 0.0002  # spin the last 200 us before a deadline
PR_SET_TIMERSLACK = 29


def lower_timer_slack(ns: int = 1) -> bool:
    """prctl(PR_SET_TIMERSLACK): finer sleeps for this thread (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


class Pacer:
    def __init__(self, t0_ns: int, dt_s: float, *, spin_s: float = SPIN_S) -> None:
        if dt_s <= 0:
            raise ValueError("dt_s must be positive")
        self.t0_ns = t0_ns
        self.dt_ns = round(dt_s * 1e9)
        self.spin_ns = round(spin_s * 1e9)
        self.overruns = 0
        self.last_start_ns: int | None = None
        lower_timer_slack()

    def deadline_ns(self, k: int) -> int:
        return self.t0_ns + k * self.dt_ns

    def wait(self, k: int) -> tuple[int, float]:
        """Block until tick k is due; returns (start time ns, period since the last start s)."""
        due = self.deadline_ns(k)
        while True:
            now = time.monotonic_ns()
            left = due - now
            if left <= 0:
                break
            if left > self.spin_ns:
                time.sleep((left - self.spin_ns) / 1e9)
        period = 0.0 if self.last_start_ns is None else (now - self.last_start_ns) / 1e9
        self.last_start_ns = now
        return now, period

    def done(self, k: int) -> bool:
        """Call when tick k's work is done: True (and counted) if it ran past the next deadline."""
        late = time.monotonic_ns() > self.deadline_ns(k + 1)
        self.overruns += late
        return late
