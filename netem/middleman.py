"""The middleman: receives each site's samples, delays/drops/duplicates/reorders them with a
seeded `Channel` per direction, and delivers them to the other site.

Protocol (keys in `teleop.net.link.Keys`):
1. Declare everything, then write the ready file (JSON: pid, endpoints, run_id).
2. Wait for `hello` from master and slave and for their liveliness tokens (bounded).
3. Publish `start` (t0 = now + `start_lead_s`, monotonic ns of this host; dt; clock; seed;
   n_ticks; min_ticks per direction), repeated every 50 ms until both sites' first samples came
   (a subscription can reach us after the hello that followed it; sites ignore repeats).
4. Per direction, every sample on `*/tx` is validated (`teleop.net.wire`), decided (`Channel`) and
   recorded, then delivered on `*/rx`. This happens on Zenoh's receive thread as the sample
   arrives (`link.Listener`): no queue and no hand-over to the main thread per message.
   - wall: each copy at `t0 + t_send + d` by the release thread (a Condition wait with the
     timer slack lowered to 1 ns, then a short adaptive spin of at most `spin_s`; FACTS:
     asyncio timers are ~1 ms coarse). A copy already late is counted (`late_on_arrival`) and
     released at once, by the receiving thread itself when nothing of its direction is queued.
   - lockstep: at once, one deliver message per sample with every copy's
     `release_tick = seq + ticks(d)` and `horizon = seq + min_ticks`. Samples of one stream come
     in seq order over one reliable link, so every later sample j' > seq has
     `release_tick >= j' + min_ticks > horizon`: the horizon never lies. A lost sample still
     sends a deliver message (no copies) so that the horizon advances. Before any sample a site
     may assume `horizon = min_ticks - 1`. The send time used is `seq * dt_s`. A `samples`
     batch (consecutive samples of one site) is decided row by row the same way and answered
     with one `delivers` message whose horizon is that of its last row.
5. Record batches go out on `net/<dir>` every `batch_period_s`; at the end, a final `netstats`.
6. Exit on a valid `ctl/stop`, on the stop flag (SIGTERM), or when the sites' tokens are gone:
   0 when both sites sent all `n_ticks` samples (or stop came), 3 (peer lost) when a site
   vanished before its last sample; then a `stop` with reason "peer_lost:<role>" is published
   so that the other site does not wait for samples that will never come.
"""

from __future__ import annotations

import contextlib
import ctypes
import heapq
import itertools
import logging
import math
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from netem.models import Channel, direction_seed, ticks
from teleop.errors import ConfigError, PeerLost
from teleop.lifecycle import write_ready_file
from teleop.net import clocksync, link, wire
from teleop.net.netconfig import ChannelSpec
from teleop.net.roles import DIRECTIONS, Direction
from teleop.net.timeline import Timeline, timeline
from teleop.site.clock import AdaptiveSpin

log = logging.getLogger("netem")

EXIT_OK = 0
EXIT_PEER_LOST = PeerLost.exit_code

_SRC: dict[Direction, wire.Role] = {"master_to_slave": "master", "slave_to_master": "slave"}
_PR_SET_TIMERSLACK = 29


def lower_timer_slack(ns: int = 1) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _quantiles(xs: list[float]) -> dict[str, float | int]:
    if not xs:
        return {"n": 0}
    s = sorted(xs)
    n = len(s)

    def q(p: float) -> float:
        return s[min(n - 1, max(0, math.ceil(p * n) - 1))]

    return {
        "n": n,
        "min": s[0],
        "mean": math.fsum(s) / n,
        "p50": q(0.5),
        "p99": q(0.99),
        "p999": q(0.999),
        "max": s[-1],
    }


@dataclass
class DirectionStats:
    """Totals of one direction (pure bookkeeping; `summary()` is the final netstats body)."""

    received: int = 0  # valid samples from the sending site
    rejected: Counter[str] = field(default_factory=Counter)
    lost: int = 0
    delivered: int = 0  # messages with at least one copy
    copies: int = 0  # copies scheduled
    released: int = 0  # copies actually published
    duplicated: int = 0
    reordered: int = 0  # messages released before an earlier one
    late_on_arrival: int = 0  # wall: the release time had passed when the sample arrived
    undelivered_at_stop: int = 0
    delays_s: list[float] = field(default_factory=list)  # scheduled added delay per copy
    lateness_s: list[float] = field(default_factory=list)  # wall: actual - scheduled release
    # wall: actual release - max(scheduled release, arrival): the release thread's own lateness
    release_jitter_s: list[float] = field(default_factory=list)
    _max_release: float = -math.inf

    def decided(self, release_points: list[float]) -> None:
        """Account one message whose copies are released at `release_points` (s or ticks)."""
        if not release_points:
            self.lost += 1
            return
        self.delivered += 1
        self.copies += len(release_points)
        if len(release_points) > 1:
            self.duplicated += 1
        if min(release_points) < self._max_release:
            self.reordered += 1
        self._max_release = max(self._max_release, max(release_points))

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

    def add(
        self, seq: int, t_send: float, t_recv: float, delays: list[float], rts: list[int]
    ) -> None:
        with self._lock:
            self.seq.append(seq)
            self.t_send_s.append(t_send)
            self.t_recv_s.append(t_recv)
            self.delays_s.append(delays)
            self.release_tick.append(rts)

    def add_many(self, recs: list[tuple[int, float, list[float], list[int]]],
                 t_recv: float) -> None:
        """`add` for several samples received together: (seq, t_send, delays, rts) each."""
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
    ) -> None:
        super().__init__(name="netem-release", daemon=True)
        self._publish = publish
        self._on_release = on_release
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
        while True:
            with self._cond:
                while not self._stopping:
                    if not self._heap:
                        self._cond.wait(0.1)
                        continue
                    left = self._heap[0].release_ns - time.monotonic_ns()
                    if left <= spin.ns:
                        break
                    wake = self._heap[0].release_ns - spin.ns
                    # woken early by a new earliest release: no oversleep to learn from
                    if not self._cond.wait((left - spin.ns) / 1e9):
                        spin.observe(time.monotonic_ns() - wake)
                if self._stopping:
                    return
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


class _Dir:
    """Everything of one direction."""

    def __init__(
        self,
        direction: Direction,
        spec: ChannelSpec,
        seed: int,
        *,
        session: Any,
        keys: link.Keys,
        run_id: str,
        token: str,
        n_dof: int | None,
        lockstep: bool,
        on_sample: Callable[[_Dir, bytes], None],
    ) -> None:
        self.direction = direction
        self.src = _SRC[direction]
        self.spec = spec
        self.channel = Channel(spec, direction_seed(seed, direction))
        self.inbox = wire.Inbox(run=run_id, token=token, n=n_dof, src=self.src)
        self.stats = DirectionStats()
        self.batch = RecordBatch(direction, lockstep)
        self.pub_rx = link.Publisher(session, keys.rx(direction), priority=link.PRIORITY_SAMPLES)
        self.pub_net = link.Publisher(
            session, keys.net(direction), priority=link.PRIORITY_TELEMETRY
        )
        # Samples are handled on Zenoh's receive thread as they arrive (decided, then published
        # or scheduled): no queue and no wakeup of the main thread per message. Before the run
        # starts they are held, and handled in arrival order once it has (`begin`).
        self._on_sample = on_sample
        self.timeline: Timeline | None = None  # set by the middleman when benchmarking
        self._lock = threading.Lock()
        self._started = False
        self._early: list[bytes] = []
        self.listener = link.Listener(session, keys.tx(direction), self._handle)

    def _handle(self, buf: bytes) -> None:
        tl = self.timeline
        if tl is not None:
            tl.record("in", self.direction)
        with self._lock:
            if self._started:
                self._on_sample(self, buf)
                if tl is not None:
                    tl.record("out", self.direction)
            else:
                self._early.append(buf)

    def begin(self) -> None:
        with self._lock:
            self._started = True
            early, self._early = self._early, []
            for buf in early:
                self._on_sample(self, buf)

    def stop_receiving(self) -> None:
        self.listener.close()
        with self._lock:  # a sample being handled finishes first; later ones are dropped
            self._started = False

    @property
    def newest_seq(self) -> int:
        return self.inbox.newest.get(self.src, -1)

    def close(self) -> None:
        self.listener.close()
        self.pub_rx.close()
        self.pub_net.close()


def run_middleman(
    spec_m2s: ChannelSpec,
    spec_s2m: ChannelSpec,
    *,
    keys: link.Keys,
    session: Any,
    run_id: str,
    token: str,
    seed: int,
    clock: str,
    dt_s: float,
    n_ticks: int,
    n_dof: int | None = None,
    ready_file: str | os.PathLike[str] | None = None,
    stop_flag: threading.Event | None = None,
    hello_timeout_s: float = 30.0,
    start_lead_s: float = 0.2,
    grace_s: float = 0.5,
    batch_period_s: float = 0.1,
    future_tolerance_s: float = wire.DEFAULT_FUTURE_TOLERANCE_S,
    spin_s: float = 200e-6,
    observers: int = 0,
) -> int:
    """Run the middleman on an open session until the run ends; return the exit code.

    `observers`: how many observers (hello roles `observer*`, e.g. the launcher's telemetry
    collector) must have said hello before the start, so that no telemetry precedes them.

    `n_dof`: the length of q and qd (None: the first valid sample of each stream fixes it).
    Returns 0 (ok) or 3 (a site was lost). See the module docstring for the protocol.
    """
    if clock not in ("wall", "lockstep"):
        raise ConfigError(f"clock {clock!r}: expected wall or lockstep")
    for name, spec, want in (
        ("spec_m2s", spec_m2s, "master_to_slave"),
        ("spec_s2m", spec_s2m, "slave_to_master"),
    ):
        if spec.direction != want:
            raise ConfigError(f"{name} is the {spec.direction} channel, expected {want}")
        if spec.clock != clock or abs(spec.dt_s - dt_s) > 1e-12:
            raise ConfigError(
                f"{name} was resolved for clock={spec.clock} dt_s={spec.dt_s}, "
                f"the run has clock={clock} dt_s={dt_s}"
            )
    if n_ticks <= 0:
        raise ConfigError(f"n_ticks = {n_ticks} must be positive")
    mm = _Middleman(
        {"master_to_slave": spec_m2s, "slave_to_master": spec_s2m},
        keys=keys,
        session=session,
        run_id=run_id,
        token=token,
        seed=seed,
        lockstep=clock == "lockstep",
        dt_s=dt_s,
        n_ticks=n_ticks,
        n_dof=n_dof,
        stop_flag=stop_flag or threading.Event(),
        future_tolerance_s=future_tolerance_s,
        spin_s=spin_s,
    )
    mm.observers = observers
    try:
        return mm.run(
            ready_file=ready_file,
            hello_timeout_s=hello_timeout_s,
            start_lead_s=start_lead_s,
            grace_s=grace_s,
            batch_period_s=batch_period_s,
        )
    finally:
        mm.close()


class _Middleman:
    def __init__(
        self,
        specs: dict[Direction, ChannelSpec],
        *,
        keys: link.Keys,
        session: Any,
        run_id: str,
        token: str,
        seed: int,
        lockstep: bool,
        dt_s: float,
        n_ticks: int,
        n_dof: int | None,
        stop_flag: threading.Event,
        future_tolerance_s: float,
        spin_s: float,
    ) -> None:
        self.keys = keys
        self.session = session
        self.observers = 0  # observers that must say hello before the start
        self.run_id = run_id
        self.token = token
        self.seed = seed
        self.lockstep = lockstep
        self.dt_s = dt_s
        self.n_ticks = n_ticks
        self.stop_flag = stop_flag
        self.future_tolerance_s = future_tolerance_s
        self.wakeup = threading.Event()
        self.t0_ns = 0
        self._cpu0 = time.process_time()
        self.last_stats: dict[str, dict[str, Any]] = {}
        self._closers: list[Callable[[], None]] = []

        self.ctl_hello = self._own(link.Mailbox(session, keys.hello_any, wakeup=self.wakeup))
        self.ctl_stop = self._own(link.Mailbox(session, keys.stop, wakeup=self.wakeup))
        self.peers = self._own(link.PeerWatch(session, keys.alive_any, wakeup=self.wakeup))
        self.sync = self._own(clocksync.SyncServer(session, keys, run=run_id, token=token))
        self.pub_start = self._own(
            link.Publisher(session, keys.start, priority=link.PRIORITY_CONTROL)
        )
        self.pub_stop = self._own(
            link.Publisher(session, keys.stop, priority=link.PRIORITY_CONTROL)
        )
        self.dirs: dict[Direction, _Dir] = {}
        for d in DIRECTIONS:
            self.dirs[d] = self._own(
                _Dir(
                    d,
                    specs[d],
                    seed,
                    session=session,
                    keys=keys,
                    run_id=run_id,
                    token=token,
                    n_dof=n_dof,
                    lockstep=lockstep,
                    on_sample=self._on_sample,
                )
            )
        self.timeline = timeline("netem")  # bench/lockstep_timeline.py (off by default)
        if self.timeline.enabled:
            for dd in self.dirs.values():
                dd.timeline = self.timeline
        self.token_alive = self._own(link.Token(session, keys.alive("netem")))
        self.release: ReleaseThread | None = None
        if not lockstep:
            self.release = ReleaseThread(self._publish_rx, self._on_release, spin_s=spin_s)

    def _own(self, obj: Any) -> Any:
        self._closers.append(obj.close)
        return obj

    def close(self) -> None:
        if self.release is not None and self.release.is_alive():
            self.release.stop()
            self.release.join(timeout=2.0)
        for c in reversed(self._closers):
            with contextlib.suppress(Exception):
                c()
        self._closers.clear()

    # -- plumbing used by the release thread --------------------------------------------------

    def _publish_rx(self, direction: Direction, payload: bytes) -> None:
        self.dirs[direction].pub_rx.put(payload)

    def _on_release(self, direction: Direction, seq: int, late_s: float, own_s: float) -> None:
        d = self.dirs[direction]
        d.stats.released += 1
        d.stats.lateness_s.append(late_s)
        d.stats.release_jitter_s.append(own_s)
        d.batch.add_release(seq, late_s)

    # -- phases -------------------------------------------------------------------------------

    def run(
        self,
        *,
        ready_file: str | os.PathLike[str] | None,
        hello_timeout_s: float,
        start_lead_s: float,
        grace_s: float,
        batch_period_s: float,
    ) -> int:
        if ready_file is not None:
            write_ready_file(
                ready_file,
                {
                    "pid": os.getpid(),
                    "run_id": self.run_id,
                    "endpoints": link.bound_endpoints(self.session),
                },
            )
        if not self._wait_for_sites(hello_timeout_s):
            if self.stop_flag.is_set():
                return EXIT_OK
            return EXIT_PEER_LOST
        self.t0_ns = time.monotonic_ns() + int(start_lead_s * 1e9)
        start_msg = wire.encode_start(
            run=self.run_id,
            token=self.token,
            t0_ns=self.t0_ns,
            dt_s=self.dt_s,
            clock="lockstep" if self.lockstep else "wall",
            seed=self.seed,
            n_ticks=self.n_ticks,
            min_ticks={d: self.dirs[d].channel.min_ticks for d in DIRECTIONS},
        )
        self.pub_start.put(start_msg)
        self._cpu0 = time.process_time()
        log.info("start published: t0_ns=%d clock=%s", self.t0_ns, self._clock_name)
        if self.release is not None:
            self.release.start()
        try:
            code = self._loop(start_msg, grace_s=grace_s, batch_period_s=batch_period_s)
        finally:
            self._finish()
        return code

    @property
    def _clock_name(self) -> str:
        return "lockstep" if self.lockstep else "wall"

    def _wait_for_sites(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        hellos: dict[str, wire.Hello] = {}
        seen_observers: set[str] = set()
        want_alive = [self.keys.alive(r) for r in wire.ROLES]
        while True:
            for buf in self.ctl_hello.drain():
                msg = wire.decode_control(buf, run=self.run_id, token=self.token)
                if isinstance(msg, wire.Hello) and msg.role in wire.ROLES:
                    if msg.role not in hellos:
                        log.info("hello from %s (pid %d on %s)", msg.role, msg.pid, msg.host)
                    hellos[msg.role] = msg
                elif isinstance(msg, wire.Hello) and msg.role.startswith("observer"):
                    seen_observers.add(msg.role)
            if (set(hellos) == set(wire.ROLES) and len(seen_observers) >= self.observers
                    and all(self.peers.is_alive(k) for k in want_alive)):
                return True
            if self._stop_requested():
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [r for r in wire.ROLES if r not in hellos]
                dead = [k for k in want_alive if not self.peers.is_alive(k)]
                log.error(
                    "sites did not arrive in %.1f s: no hello %s, no token %s",
                    timeout_s,
                    missing,
                    dead,
                )
                return False
            self.wakeup.wait(min(left, 0.05))
            self.wakeup.clear()

    def _stop_requested(self) -> bool:
        if self.stop_flag.is_set():
            return True
        for buf in self.ctl_stop.drain():
            msg = wire.decode_control(buf, run=self.run_id, token=self.token)
            if isinstance(msg, wire.Stop):
                log.info("stop received: %s", msg.reason)
                self.stop_flag.set()
                return True
        return False

    def _loop(self, start_msg: bytes, *, grace_s: float, batch_period_s: float) -> int:
        gone_since: dict[str, float] = {}
        last_seq: dict[str, int] = {}
        next_batch = time.monotonic() + batch_period_s
        next_start = time.monotonic() + 0.05
        start_repeats = True
        for d in self.dirs.values():
            d.begin()
        while True:
            self.wakeup.wait(0.02)
            self.wakeup.clear()
            if self.release is not None and self.release.error is not None:
                raise RuntimeError("release thread failed") from self.release.error
            for d in self.dirs.values():
                if d.listener.error is not None:
                    raise RuntimeError(f"{d.direction}: handling a sample failed "
                                       f"({d.listener.errors} times)") from d.listener.error
            now = time.monotonic()
            if start_repeats:
                if all(d.newest_seq >= 0 for d in self.dirs.values()):
                    start_repeats = False
                elif now >= next_start:
                    self.pub_start.put(start_msg)
                    next_start = now + 0.05
            if now >= next_batch:
                self._flush_batches()
                next_batch = now + batch_period_s
            if self._stop_requested():
                return EXIT_OK
            # Liveliness: judge a vanished site after a grace period, so that samples still in
            # flight when its token went away are counted first. While its samples are still
            # being taken in (a site that finished ahead in lockstep leaves a queue behind), the
            # grace starts again: only a silent vanished site is lost.
            for role in wire.ROLES:
                key = self.keys.alive(role)
                seq = self._dir_from(role).newest_seq
                if self.peers.is_alive(key):
                    gone_since.pop(role, None)
                elif role not in gone_since or seq != last_seq.get(role):
                    gone_since[role] = now
                last_seq[role] = seq
            judged = {r: t for r, t in gone_since.items() if now - t >= grace_s}
            for lost_role in judged:
                # lockstep cannot go on without a site; in wall time the survivor holds safely
                # and re-couples if the peer comes back, so the middleman keeps forwarding
                if self.lockstep and not self._site_complete(lost_role):
                    log.error(
                        "site %s vanished after seq %d of %d",
                        lost_role,
                        self._dir_from(lost_role).newest_seq,
                        self.n_ticks,
                    )
                    with contextlib.suppress(Exception):
                        self.pub_stop.put(
                            wire.encode_stop(
                                run=self.run_id, token=self.token, reason=f"peer_lost:{lost_role}"
                            )
                        )
                    return EXIT_PEER_LOST
            if len(judged) == len(wire.ROLES):
                log.info("both sites finished")
                return EXIT_OK

    def _dir_from(self, role: str) -> _Dir:
        return self.dirs["master_to_slave" if role == "master" else "slave_to_master"]

    def _site_complete(self, role: str) -> bool:
        return self._dir_from(role).newest_seq >= self.n_ticks - 1

    def _on_sample(self, d: _Dir, buf: bytes) -> None:
        t_recv = (time.monotonic_ns() - self.t0_ns) / 1e9
        msg = wire.decode_uplink(
            buf, run=self.run_id, token=self.token, n=d.inbox.n, src=d.src,
            now_s=None if self.lockstep else t_recv, future_tolerance_s=self.future_tolerance_s,
        )
        if isinstance(msg, wire.SampleBatch):
            self._on_batch(d, msg, t_recv)
            return
        s = d.inbox.admit(msg)
        if isinstance(s, wire.Reject):
            _count_reject(d, s.reason)
            return
        d.stats.received += 1
        if self.lockstep:
            t_send, delays, rts = self._decide_lockstep(d, s.seq)
            d.batch.add(s.seq, t_send, t_recv, delays, rts)
            horizon = s.seq + d.channel.min_ticks
            d.pub_rx.put(
                wire.encode_deliver(
                    run=self.run_id,
                    token=self.token,
                    samples=[(buf, rt, x) for rt, x in zip(rts, delays, strict=True)],
                    horizon=horizon,
                )
            )
            d.stats.released += len(delays)
            return
        self._schedule_wall(d, s, buf, t_recv)

    def _decide_lockstep(self, d: _Dir, seq: int) -> tuple[float, list[float], list[int]]:
        """Lockstep: the copies of admitted sample `seq` (send time, added delays, release
        ticks), counted in the direction's stats; single samples and batch rows alike."""
        dt = self.dt_s
        t_send = seq * dt
        delays = d.channel.decide(seq, t_send)
        rts = [seq + ticks(x, dt) for x in delays]
        d.stats.decided([float(r) for r in rts])
        d.stats.delays_s.extend(delays)
        return t_send, delays, rts

    def _schedule_wall(self, d: _Dir, s: wire.Sample, buf: bytes, t_recv: float) -> None:
        """Wall clock: decide the copies of one sample and hand them to the release thread."""
        assert self.release is not None
        t_send = s.t
        delays = d.channel.decide(s.seq, t_send)
        d.stats.decided([t_send + x for x in delays])
        d.stats.delays_s.extend(delays)
        d.batch.add(s.seq, t_send, t_recv, delays, [])
        now_ns = time.monotonic_ns()
        for x in delays:
            release_ns = self.t0_ns + round((t_send + x) * 1e9)
            if release_ns <= now_ns:
                d.stats.late_on_arrival += 1
            payload = wire.encode_deliver(
                run=self.run_id, token=self.token, samples=[(buf, None, x)], horizon=None
            )
            self.release.schedule(release_ns, d.direction, s.seq, payload)

    def _on_batch(self, d: _Dir, b: wire.SampleBatch, t_recv: float) -> None:
        """A site's batch of consecutive samples: each row is decided as a single sample would
        be; in lockstep one `delivers` answers the whole batch (horizon: the last row's)."""
        if self.lockstep:
            self._on_batch_lockstep(d, b, t_recv)
            return
        rows = b.samples(now_s=t_recv, future_tolerance_s=self.future_tolerance_s)
        for row in rows:
            s = d.inbox.admit(row)
            if isinstance(s, wire.Reject):
                _count_reject(d, s.reason)
                continue
            d.stats.received += 1
            self._schedule_wall(d, s, wire.encode_sample(s, run=self.run_id, token=self.token),
                                t_recv)

    def _on_batch_lockstep(self, d: _Dir, b: wire.SampleBatch, t_recv: float) -> None:
        """The lockstep hot path of `_on_batch`: the same checks, decisions and records as
        `Inbox.admit` and `_on_sample` per row, without a `Sample` object per row, and the
        records appended under one lock (on the 2-core VM this runs on the critical path of
        both sites: bench/README.md)."""
        finite: list[bool] = np.asarray(np.isfinite(b.q).all(axis=1)
                                        & np.isfinite(b.qd).all(axis=1)).tolist()
        inbox, stats = d.inbox, d.stats
        width = b.q.shape[1]
        newest = -1
        idx: list[int] = []
        rts_out: list[int] = []
        delays_out: list[float] = []
        recs: list[tuple[int, float, list[float], list[int]]] = []
        for i in range(len(b)):
            seq = b.seq0 + i
            reason: wire.RejectReason | None
            if not finite[i]:
                reason = "non_finite"
                inbox.rejects[reason] += 1  # as Inbox.admit counts a rejected row
            else:
                reason = inbox.admit_seq(b.src, seq, width)
            if reason is not None:
                _count_reject(d, reason)
                continue
            newest = seq
            stats.received += 1
            t_send, delays, rts = self._decide_lockstep(d, seq)
            recs.append((seq, t_send, delays, rts))
            idx.extend([i] * len(rts))
            rts_out.extend(rts)
            delays_out.extend(delays)
        if not recs:
            return
        d.batch.add_many(recs, t_recv)
        if idx == list(range(len(b))):  # every row once: forward the columns as they came
            q_raw, qd_raw = b.q_raw, b.qd_raw
        else:
            q_raw = b.q[idx].astype("<f8").tobytes()
            qd_raw = b.qd[idx].astype("<f8").tobytes()
        d.pub_rx.put(
            wire.encode_delivers(
                run=self.run_id, token=self.token, src=d.src,
                seq=[b.seq0 + i for i in idx], t=[b.t[i] for i in idx],
                release_tick=rts_out, delay_s=delays_out, q=q_raw, qd=qd_raw,
                horizon=newest + d.channel.min_ticks,
            )
        )
        stats.released += len(idx)

    def _flush_batches(self) -> None:
        for d in self.dirs.values():
            rec = d.batch.take()
            if rec is not None:
                with contextlib.suppress(Exception):
                    d.pub_net.put(wire.encode_netrec(run=self.run_id, token=self.token, rec=rec))

    def _finish(self) -> None:
        for d in self.dirs.values():
            d.stop_receiving()
        self.timeline.write()
        cpu_s = time.process_time() - self._cpu0
        pending: dict[Direction, int] = {d: 0 for d in DIRECTIONS}
        if self.release is not None:
            self.release.stop()
            self.release.join(timeout=2.0)
            pending = self.release.pending()
        self._flush_batches()
        for name, d in self.dirs.items():
            d.stats.undelivered_at_stop = pending[name]
            body = d.stats.summary()
            body.update(
                direction=name,
                clock=self._clock_name,
                model=d.spec.model,
                cap_s=d.spec.cap_s,
                dbar_s=d.spec.dbar_s,
                margin_s=d.spec.margin_s,
                min_ticks=d.channel.min_ticks,
                fifo_raised=d.channel.fifo_raised,
                cap_dominated=d.channel.cap_dominated,
                timer_slack_lowered=bool(self.release and self.release.timer_slack_lowered),
                # CPU of the whole process from the start (both directions) and of the release
                # thread; copies published at once by the receiving thread (already due)
                cpu_s=cpu_s,
                release_thread_cpu_s=self.release.cpu_s if self.release else 0.0,
                released_inline=self.release.inline if self.release else 0,
            )
            with contextlib.suppress(Exception):
                d.pub_net.put(
                    wire.encode_netstats(
                        run=self.run_id, token=self.token, direction=name, stats=body
                    )
                )
            lat = body["lateness_s"]
            own = body["release_jitter_s"]
            log.info(
                "%s: received %d, lost %d, duplicated %d, reordered %d, rejected %d, "
                "late on arrival %d, lateness p50 %s p99 %s (release thread p50 %s p99 %s)",
                name,
                body["received"],
                body["lost"],
                body["duplicated"],
                body["reordered"],
                body["rejected_total"],
                body["late_on_arrival"],
                _us(lat.get("p50")),
                _us(lat.get("p99")),
                _us(own.get("p50")),
                _us(own.get("p99")),
            )
            self.last_stats[name] = body


def _count_reject(d: _Dir, reason: wire.RejectReason) -> None:
    d.stats.rejected[reason] += 1
    d.batch.add_reject(reason)


def _us(x: object) -> str:
    return f"{float(x) * 1e6:.0f} us" if isinstance(x, int | float) else "-"
