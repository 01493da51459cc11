"""Wall-clock pacing with absolute deadlines (one helper for every fixed-rate loop).

Tick k is due at ``t0 + k dt`` on the monotonic clock. The pacer sleeps until shortly before the
deadline (with the timer slack lowered, FACTS.md), then spins the last stretch, so the loop never
drifts: a late tick does not shift the ones after it. A tick whose work ends after the next
deadline is an overrun; overruns are counted, never hidden.

The spin is as short as the machine allows (``AdaptiveSpin``): a running 95th percentile of the
oversleep of a timed sleep plus a margin, between ``SPIN_MIN_S`` and the pacer's ``spin_s``.
(Not the worst case: a preempted sleep oversleeps by milliseconds, which no spin within budget
absorbs, and tracking those would keep the spin at its maximum on any loaded host.) A fixed 200 us
spin per 1 ms tick is 20 % of a core per loop, which a 2-core host running three processes does
not have to spare; a shorter spin also holds the GIL for less time before a tick, when a receive
callback may be queueing the sample this tick should use. (The spin does not yield the GIL with
``time.sleep(0)``: that call takes tens of microseconds under load.)
"""

from __future__ import annotations

import ctypes
import os
import time

from teleop.errors import ConfigError

SPIN_S = 0.0002  # spin at most the last 200 us before a deadline
SPIN_MIN_S = 30e-6  # ... and at least this long
SPIN_MARGIN_S = 20e-6  # above the oversleep percentile
SPIN_QUANTILE = 0.95  # of the oversleep, tracked by stochastic approximation ...
SPIN_STEP_S = 4e-6  # ... in steps of this size (up q * step, down (1 - q) * step)
PR_SET_TIMERSLACK = 29


def lower_timer_slack(ns: int = 1) -> bool:
    """prctl(PR_SET_TIMERSLACK): finer sleeps for this thread (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


class AdaptiveSpin:
    """How long to spin before a deadline: the `quantile` of the oversleep of a timed sleep
    (a running estimate: up by quantile * step when a sleep oversleeps it, down by
    (1 - quantile) * step otherwise) plus `margin_s`, within [min_s, max_s]."""

    def __init__(self, max_s: float = SPIN_S, *, min_s: float = SPIN_MIN_S,
                 margin_s: float = SPIN_MARGIN_S, quantile: float = SPIN_QUANTILE,
                 step_s: float = SPIN_STEP_S) -> None:
        self.max_ns = round(max_s * 1e9)
        self.min_ns = min(round(min_s * 1e9), self.max_ns)
        self.margin_ns = round(margin_s * 1e9)
        self._up = quantile * step_s * 1e9
        self._down = (1.0 - quantile) * step_s * 1e9
        self._q = float(self.max_ns)  # start cautious: the full spin until measured
        self.ns = self.max_ns

    def observe(self, oversleep_ns: int) -> None:
        """A timed sleep that should have ended `oversleep_ns` earlier than it did."""
        if oversleep_ns > self._q:
            self._q = min(self._q + self._up, float(self.max_ns))
        else:
            self._q = max(self._q - self._down, 0.0)
        self.ns = min(self.max_ns, max(self.min_ns, int(self._q) + self.margin_ns))


class Pacer:
    def __init__(self, t0_ns: int, dt_s: float, *, spin_s: float = SPIN_S,
                 adaptive: bool = True) -> None:
        if dt_s <= 0:
            raise ValueError("dt_s must be positive")
        self.t0_ns = t0_ns
        self.dt_ns = round(dt_s * 1e9)
        self.spin = AdaptiveSpin(spin_s) if adaptive else AdaptiveSpin(spin_s, min_s=spin_s)
        self.overruns = 0
        self.last_start_ns: int | None = None
        lower_timer_slack()

    def deadline_ns(self, k: int) -> int:
        return self.t0_ns + k * self.dt_ns

    def wait(self, k: int) -> tuple[int, float]:
        """Block until tick k is due; returns (start time ns, period since the last start s)."""
        due = self.deadline_ns(k)
        spin = self.spin
        while True:
            now = time.monotonic_ns()
            left = due - now
            if left <= 0:
                break
            if left > spin.ns:
                wake = due - spin.ns
                time.sleep((left - spin.ns) / 1e9)
                spin.observe(time.monotonic_ns() - wake)
        period = 0.0 if self.last_start_ns is None else (now - self.last_start_ns) / 1e9
        self.last_start_ns = now
        return now, period

    def done(self, k: int) -> bool:
        """Call when tick k's work is done: True (and counted) if it ran past the next deadline."""
        late = time.monotonic_ns() > self.deadline_ns(k + 1)
        self.overruns += late
        return late


# Lockstep: a site that must wait for the other's batch first polls its mailbox, yielding the
# CPU (sched_yield) between polls, for up to this long, and only then blocks. A blocked site's
# vCPU halts: it wakes later, and computes its next ticks ~40 % slower (53 against 37 us of CPU
# per tick on the 2-core VM; bench/README.md: 4.4-5.9x -> 5.0-7.4x real time). It only spins
# while it has nothing else to do and gives way to any runnable thread; 0 turns it off (as
# `teleop sweep` does for cells that share the host).
LOCKSTEP_SPIN_ENV = "TELEOP_LOCKSTEP_SPIN_S"
LOCKSTEP_SPIN_S = 0.005


def lockstep_spin_s() -> float:
    """The lockstep poll-before-block time: `TELEOP_LOCKSTEP_SPIN_S` (seconds) or the default."""
    raw = os.environ.get(LOCKSTEP_SPIN_ENV, "")
    try:
        v = float(raw) if raw else LOCKSTEP_SPIN_S
    except ValueError:
        raise ConfigError(f"{LOCKSTEP_SPIN_ENV}={raw!r} is not a number of seconds") from None
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{LOCKSTEP_SPIN_ENV}={raw!r} must be between 0 and 1 s")
    return v
