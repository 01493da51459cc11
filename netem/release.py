"""Wall clock: the thread that publishes each delayed copy at its release time."""

from __future__ import annotations

import ctypes
import heapq
import itertools
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from teleop.net.roles import DIRECTIONS, Direction
from teleop.site.clock import AdaptiveSpin

_PR_SET_TIMERSLACK = 29


def lower_timer_slack(ns: int = 1) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


@dataclass(order=True)
class _Due:
    release_ns: int
    order: int
    direction: Direction = field(compare=False)
    seq: int = field(compare=False)
    payload: bytes = field(compare=False, repr=False)
    enqueued_ns: int = field(compare=False, default=0)


class ReleaseThread(threading.Thread):
    """Publishes scheduled deliver messages at their release time (wall mode).

    Waits on a Condition until a spin before the earliest release (with the thread's timer
    slack lowered to 1 ns), then spins on `time.monotonic_ns()`. The spin adapts
    (`teleop.site.clock.AdaptiveSpin`): a running 95th percentile of the wait's oversleep, at most
    `spin_s`; a fixed 200 us per release at 2 kHz is ~40 % of a core. A message scheduled for
    the past is published at once.
    """

    def __init__(
        self,
        publish: Callable[[Direction, bytes], None],
        on_release: Callable[[Direction, int, float, float], None],
        *,
        spin_s: float = 200e-6,
        poll: Callable[[], None] | None = None,
        poll_s: float = 1e-3,
    ) -> None:
        super().__init__(name="netem-release", daemon=True)
        self._publish = publish
        self._on_release = on_release
        # `poll`: called by this thread after every wake-up and at least every `poll_s`; it
        # takes the samples that arrived (the middleman's pull path) and schedules their copies
        self._poll = poll
        self.poll_s = poll_s
        self.spin = AdaptiveSpin(spin_s)
        self._heap: list[_Due] = []
        self._cond = threading.Condition()
        self._stopping = False
        self._order = itertools.count()
        # copies of each direction scheduled and not yet published (in the heap or in flight)
        self._queued: Counter[Direction] = Counter()
        self.timer_slack_lowered = False
        self.error: BaseException | None = None
        self.cpu_s = 0.0  # this thread's CPU time, set when it ends
        self.inline = 0  # copies published by `schedule` itself (due, nothing queued before)

    def schedule(self, release_ns: int, direction: Direction, seq: int, payload: bytes) -> None:
        """Queue one copy; a copy already due is published at once by the caller's thread when
        nothing of its direction is queued or in flight (same order, one thread hop less)."""
        now = time.monotonic_ns()
        item = _Due(release_ns, next(self._order), direction, seq, payload, now)
        with self._cond:
            inline = release_ns <= now and not self._queued[direction] and not self._stopping
            if not inline:
                self._queued[direction] += 1
                heapq.heappush(self._heap, item)
                if self._heap[0] is item:  # a new earliest release: shorten the current wait
                    self._cond.notify()
        if inline:
            self.inline += 1
            self._release(item)

    def _release(self, item: _Due) -> None:
        self._publish(item.direction, item.payload)
        t_pub = time.monotonic_ns()
        late_s = (t_pub - item.release_ns) / 1e9
        # The thread's own share: a copy that arrived after its release time cannot be
        # released before it arrived.
        own_s = (t_pub - max(item.release_ns, item.enqueued_ns)) / 1e9
        self._on_release(item.direction, item.seq, late_s, own_s)

    def pending(self) -> dict[Direction, int]:
        with self._cond:
            c: Counter[Direction] = Counter(d.direction for d in self._heap)
        return {d: c.get(d, 0) for d in DIRECTIONS}

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()

    def run(self) -> None:
        self.timer_slack_lowered = lower_timer_slack(1)
        try:
            self._loop()
        except BaseException as exc:  # surfaced by the main loop
            self.error = exc
        finally:
            self.cpu_s = time.thread_time()

    def _loop(self) -> None:
        spin = self.spin
        poll = self._poll
        poll_ns = round(self.poll_s * 1e9)
        idle_s = 0.1 if poll is None else self.poll_s
        next_poll = 0
        while True:
            if poll is not None:
                poll()
                next_poll = time.monotonic_ns() + poll_ns
            with self._cond:
                while not self._stopping:
                    if not self._heap:
                        self._cond.wait(idle_s)
                        if poll is None:
                            continue
                        break  # time to poll
                    now = time.monotonic_ns()
                    left = self._heap[0].release_ns - now
                    if left <= spin.ns:
                        break
                    wake = self._heap[0].release_ns - spin.ns
                    if poll is not None and next_poll < wake:
                        # the next poll comes before the next release: wait for that only
                        # (no oversleep to learn from: the spin is tuned on release waits)
                        self._cond.wait(max(next_poll - now, 0) / 1e9)
                        if time.monotonic_ns() >= next_poll:
                            break
                        continue
                    # woken early by a new earliest release: no oversleep to learn from
                    if not self._cond.wait((left - spin.ns) / 1e9):
                        spin.observe(time.monotonic_ns() - wake)
                if self._stopping:
                    return
                if not self._heap or self._heap[0].release_ns - time.monotonic_ns() > spin.ns:
                    continue  # woken to poll, nothing due yet
                due_ns = self._heap[0].release_ns
            while time.monotonic_ns() < due_ns:
                pass
            with self._cond:
                now = time.monotonic_ns()
                ready = []
                while self._heap and self._heap[0].release_ns <= now:
                    ready.append(heapq.heappop(self._heap))
            for item in ready:
                self._release(item)
                with self._cond:
                    self._queued[item.direction] -= 1
