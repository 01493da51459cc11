"""One direction of the middleman: the sending site's `samples` in, the other site's
`delivers` out, through a seeded `Channel`.

One receive path for every message and both clocks: decode (`teleop.net.samples`), admit each
row (`Inbox`: newest seq), decide each admitted row's copies (`Channel.decide`), record, then
hand the rows to the clock's way out:
- lockstep (`LockstepOut`): at once, one `delivers` per message with every copy's
  `release_tick = seq + ticks(d)` and `horizon = newest seq + min_ticks`. Samples of one stream
  come in seq order over one reliable link, so every later sample j' has
  `release_tick >= j' + min_ticks > horizon`: the horizon never lies. The send time used is
  `seq * dt_s`.
- wall (`WallOut`): each copy as a one-row `delivers` at `t0 + t_send + d`, by the release
  thread; a copy already late is counted (`late_on_arrival`) and released at once.

Where the receive path runs: on Zenoh's receive thread as each message arrives (`Listener`),
or, in wall time when every delay of the direction is at least the middleman's
`PULL_MIN_DELAY_S`, on the release thread, which takes what waits in Zenoh's channel (`poll`).
The same path either way, in arrival order: the seeded decisions do not depend on it. On the
pull path `t_recv` (records, `future_time`, `late_on_arrival`) is when the release thread took
the message, at most a poll period and a release after it arrived.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Protocol

from netem.models import Channel, Decision, decide_lockstep, direction_seed
from netem.release import ReleaseThread
from netem.stats import DirectionStats, RecordBatch
from teleop.net import link, samples, wire
from teleop.net.netconfig import ChannelSpec
from teleop.net.roles import Direction, sender
from teleop.net.timeline import Timeline

log = logging.getLogger("netem")


class Way(Protocol):
    """How the admitted rows of one message are decided and leave the middleman (the clock's
    part): each row's copies from the channel, counted in the stats and the records."""

    def forward(self, d: DirectionLink, b: samples.SampleBatch, rows: list[int],
                t_recv: float) -> None: ...


class DirectionLink:
    """Everything of one direction: channel, inbox, stats, records, publishers, listener."""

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
        future_tolerance_s: float,
        pull_min_delay_s: float | None = None,
    ) -> None:
        self.direction = direction
        self.src = sender(direction)
        self.spec = spec
        self.run_id, self.token = run_id, token
        self.lockstep = lockstep
        self.future_tolerance_s = future_tolerance_s
        self.channel = Channel(spec, direction_seed(seed, direction))
        self.inbox = samples.Inbox(run=run_id, token=token, n=n_dof, src=self.src)
        self.stats = DirectionStats()
        self.records = RecordBatch(direction, lockstep)
        self.way: Way | None = None  # set by the middleman before `begin`
        self.t0_ns = 0
        self.pub_rx = link.Publisher(session, keys.rx(direction), priority=link.PRIORITY_SAMPLES)
        self.pub_net = link.Publisher(
            session, keys.net(direction), priority=link.PRIORITY_TELEMETRY
        )
        # Samples are handled on Zenoh's receive thread as they arrive (decided, then published
        # or scheduled): no queue and no wakeup of the main thread per message. Before the run
        # starts they are held, and handled in arrival order once it has (`begin`).
        # Pull (wall, when every copy's delay is at least `pull_min_delay_s`, which leaves time
        # to decide later): they wait in Zenoh's channel instead and the release thread takes
        # them (`poll`) between its releases: no Python on Zenoh's receive thread, no GIL
        # hand-off per message.
        self.timeline: Timeline | None = None  # set by the middleman when benchmarking
        self._lock = threading.Lock()
        self._started = False
        self._early: list[bytes] = []
        pull = (not lockstep and pull_min_delay_s is not None
                and self.channel.min_delay_s >= pull_min_delay_s)
        self.pull = pull
        self.listener: link.Listener | None = None
        self.mailbox: link.Mailbox | None = None
        if pull:
            self.mailbox = link.Mailbox(session, keys.tx(direction), pull=True)
        else:
            self.listener = link.Listener(session, keys.tx(direction), self._handle)

    def _handle(self, buf: bytes) -> None:
        tl = self.timeline
        if tl is not None:
            tl.record("in", self.direction)
        with self._lock:
            if self._started:
                self.receive(buf)
                if tl is not None:
                    tl.record("out", self.direction)
            else:
                self._early.append(buf)

    def begin(self, t0_ns: int, way: Way) -> None:
        with self._lock:
            self.t0_ns, self.way = t0_ns, way
            self._started = True
            early, self._early = self._early, []
            for buf in early:
                self.receive(buf)
        # pull: what came before the start waits in the channel; the first poll takes it

    def poll(self) -> None:
        """Pull path: handle every sample waiting in the channel, in arrival order."""
        with self._lock:
            self._take_pulled()

    def _take_pulled(self) -> None:
        """`poll`'s work, the caller holding `_lock`: nothing before the start or once stopped."""
        if self._started and self.mailbox is not None:
            for buf in self.mailbox.drain():
                self.receive(buf)

    def receive(self, buf: bytes) -> None:
        """The one receive path: decode, admit, decide and forward one `samples` message."""
        way = self.way
        assert way is not None
        t_recv = (time.monotonic_ns() - self.t0_ns) / 1e9
        b = samples.decode_samples(
            buf, run=self.run_id, token=self.token, n=self.inbox.n, src=self.src,
            now_s=None if self.lockstep else t_recv, future_tolerance_s=self.future_tolerance_s,
        )
        if isinstance(b, wire.Reject):
            self.count_reject(self.inbox.reject(b.reason))
            return
        rows: list[int] = []
        for i, reason in enumerate(self.inbox.admit(b)):
            if reason is None:
                rows.append(i)
            else:
                self.count_reject(reason)
        if rows:
            self.stats.received += len(rows)
            way.forward(self, b, rows, t_recv)

    def count_reject(self, reason: wire.RejectReason) -> None:
        self.stats.rejected[reason] += 1
        self.records.add_reject(reason)

    def stop_receiving(self) -> None:
        if self.listener is not None:
            self.listener.close()
        with self._lock:  # a sample being handled finishes first; later ones are dropped
            if self.mailbox is not None:
                try:  # what had arrived is counted, as on the callback path
                    self._take_pulled()
                except Exception:  # the release thread's own failure, said already:
                    log.exception("%s: the samples left at stop could not be handled",
                                  self.direction)  # the final netstats still go out
                self.mailbox.close()
            self._started = False

    @property
    def newest_seq(self) -> int:
        return self.inbox.newest.get(self.src, -1)

    def close(self) -> None:
        if self.listener is not None:
            self.listener.close()
        if self.mailbox is not None:
            with self._lock:
                self.mailbox.close()
        self.pub_rx.close()
        self.pub_net.close()


def _delivers(d: DirectionLink, b: samples.SampleBatch, idx: list[int], seqs: list[int],
              release_tick: list[int] | None, delays: list[float], horizon: int | None) -> bytes:
    """The copies of rows `idx` of a batch (their values forwarded as float64 LE bytes)."""
    n = len(b)
    return samples.encode_delivers(
        run=d.run_id, token=d.token, src=d.src, seq=seqs, t=[b.t[i] for i in idx],
        release_tick=release_tick, delay_s=delays, q=samples.take_rows(b.q_raw, n, idx),
        qd=samples.take_rows(b.qd_raw, n, idx), horizon=horizon,
        x={k: samples.take_rows(v, n, idx) for k, v in b.x_raw.items()} if b.x_raw else {},
    )


class LockstepOut:
    """Lockstep: one `delivers` per message at once, with release ticks and the horizon."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s

    def forward(self, d: DirectionLink, b: samples.SampleBatch, rows: list[int],
                t_recv: float) -> None:
        dt, channel, stats = self.dt_s, d.channel, d.stats
        recs: list[Decision] = []
        idx: list[int] = []
        seqs: list[int] = []
        rts: list[int] = []
        delays: list[float] = []
        for i in rows:
            seq = b.seq0 + i
            rec = decide_lockstep(channel, stats, seq, dt)
            recs.append(rec)
            ds, rs = rec[2], rec[3]
            if ds:
                idx.extend([i] * len(ds))
                seqs.extend([seq] * len(ds))
                rts.extend(rs)
                delays.extend(ds)
        d.records.add_many(recs, t_recv)
        # a message whose rows were all lost still goes out (no copies): the horizon advances
        horizon = recs[-1][0] + channel.min_ticks
        d.pub_rx.put(_delivers(d, b, idx, seqs, rts, delays, horizon))
        stats.released += len(idx)


class WallOut:
    """Wall clock: each copy a one-row `delivers`, published at its release time."""

    def __init__(self, release: ReleaseThread) -> None:
        self.release = release

    def forward(self, d: DirectionLink, b: samples.SampleBatch, rows: list[int],
                t_recv: float) -> None:
        channel, stats = d.channel, d.stats
        recs: list[Decision] = []
        copies: list[tuple[int, int, float, float]] = []
        for i in rows:
            seq = b.seq0 + i
            t_send = b.t[i]
            ds = channel.decide(seq, t_send)
            stats.decided([t_send + x for x in ds])
            stats.delays_s.extend(ds)
            recs.append((seq, t_send, ds, []))
            copies.extend((i, seq, t_send, x) for x in ds)
        d.records.add_many(recs, t_recv)
        now_ns = time.monotonic_ns()
        for i, seq, t_send, x in copies:
            release_ns = d.t0_ns + round((t_send + x) * 1e9)
            if release_ns <= now_ns:
                stats.late_on_arrival += 1
            payload = _delivers(d, b, [i], [seq], None, [x], None)
            self.release.schedule(release_ns, d.direction, seq, payload)


def make_way(lockstep: bool, dt_s: float, release: ReleaseThread | None) -> Way:
    if lockstep:
        return LockstepOut(dt_s)
    assert release is not None
    return WallOut(release)

