"""The middleman: receives each site's samples, delays/drops/duplicates/reorders them with a
seeded `Channel` per direction, and delivers them to the other site.

Protocol (keys in `teleop.net.link.Keys`):
1. Declare everything, then write the ready file (JSON: pid, endpoints, run_id).
2. Wait for `hello` from master and slave and for their liveliness tokens (bounded).
3. Publish `start` (t0 = now + `start_lead_s`, monotonic ns of this host; dt; clock; seed;
   n_ticks; min_ticks per direction), repeated every 50 ms until both sites' first samples came
   (a subscription can reach us after the hello that followed it; sites ignore repeats).
4. Per direction (`netem.direction`), every `samples` message on `*/tx` is validated
   (`teleop.net.samples`), decided row by row (`Channel`) and recorded, then delivered on `*/rx`
   as `delivers`: in lockstep at once, one message per batch with release ticks and the
   horizon; in wall time each copy at its release time by the release thread (a Condition wait
   with the timer slack lowered to 1 ns, then a short adaptive spin of at most `spin_s`; FACTS:
   asyncio timers are ~1 ms coarse). In lockstep (and in wall time for a delay under
   `PULL_MIN_DELAY_S`) this happens on Zenoh's receive thread as the message arrives
   (`link.Listener`): no queue and no hand-over to the main thread per message. In wall time
   otherwise the samples wait in Zenoh's channel and the release thread takes them after each
   release and at least every `pull_poll_s` (no Python on Zenoh's thread, no GIL hand-off per
   message; bench/README.md "Issue 15, session 6"). Before any sample a site may assume
   `horizon = min_ticks - 1`.
5. Record batches go out on `net/<dir>` every `batch_period_s`; at the end, a final `netstats`.
6. Exit on a valid `ctl/stop`, on the stop flag (SIGTERM), or when the sites' tokens are gone:
   0 when both sites sent all `n_ticks` samples (or stop came), 3 (peer lost) when a site
   vanished before its last sample; then a `stop` with reason "peer_lost:<role>" is published
   so that the other site does not wait for samples that will never come.
7. A `diverged` on `ctl/stop` (a site's loop diverged at some tick, `teleop.net.wire`) is no
   stop: the other site still runs up to that tick, so the middleman goes on forwarding; from
   then on a site that leaves is done, not lost, and the exit is 0 once both have left.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

from netem.direction import DirectionLink, make_way
from netem.release import ReleaseThread
from teleop.errors import ConfigError, PeerLost
from teleop.lifecycle import write_ready_file
from teleop.net import clocksync, link, samples, wire
from teleop.net.netconfig import ChannelSpec
from teleop.net.roles import DIRECTIONS, SITES, Direction, Site, direction_out
from teleop.net.timeline import timeline

log = logging.getLogger("netem")

EXIT_OK = 0
EXIT_PEER_LOST = PeerLost.exit_code


#: wall: the release thread takes the samples itself (no Python on Zenoh's receive thread)
#: when the smallest delay any copy can get is at least this; a copy's decision may then come
#: up to a poll period after its arrival and still before it is due
PULL_MIN_DELAY_S = 2e-3
PULL_POLL_MAX_S = 1e-3


def pull_poll_s(min_delay_s: float) -> float:
    """How often the release thread must take the samples of channels whose smallest delay is
    `min_delay_s` (>= PULL_MIN_DELAY_S): a quarter of it, at most 1 ms."""
    return min(PULL_POLL_MAX_S, min_delay_s / 4)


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
    future_tolerance_s: float = samples.DEFAULT_FUTURE_TOLERANCE_S,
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
        self.diverged: wire.Diverged | None = None  # the run ends after this tick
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
        self.dirs: dict[Direction, DirectionLink] = {}
        for d in DIRECTIONS:
            # wall: the release thread takes a direction's samples itself when every copy's
            # delay leaves it the time to (PULL_MIN_DELAY_S); else each is handled on Zenoh's
            # receive thread as it arrives
            self.dirs[d] = self._own(
                DirectionLink(d, specs[d], seed, session=session, keys=keys, run_id=run_id,
                              token=token, n_dof=n_dof, lockstep=lockstep,
                              future_tolerance_s=future_tolerance_s,
                              pull_min_delay_s=PULL_MIN_DELAY_S)
            )
        pulled = [d.channel.min_delay_s for d in self.dirs.values() if d.pull]
        self.poll_s = pull_poll_s(min(pulled)) if pulled else None
        self.timeline = timeline("netem")  # bench/lockstep_timeline.py (off by default)
        if self.timeline.enabled:
            for dd in self.dirs.values():
                dd.timeline = self.timeline
        self.token_alive = self._own(link.Token(session, keys.alive("netem")))
        self.release: ReleaseThread | None = None
        if not lockstep:
            self.release = ReleaseThread(
                self._publish_rx, self._on_release, spin_s=spin_s,
                poll=self._poll_samples if self.poll_s is not None else None,
                poll_s=self.poll_s or 1e-3)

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

    def _poll_samples(self) -> None:
        for d in self.dirs.values():
            d.poll()

    def _publish_rx(self, direction: Direction, payload: bytes) -> None:
        self.dirs[direction].pub_rx.put(payload)

    def _on_release(self, direction: Direction, seq: int, late_s: float, own_s: float) -> None:
        d = self.dirs[direction]
        d.stats.released += 1
        d.stats.lateness_s.append(late_s)
        d.stats.release_jitter_s.append(own_s)
        d.records.add_release(seq, late_s)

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
        want_alive = [self.keys.alive(r) for r in SITES]
        while True:
            for buf in self.ctl_hello.drain():
                msg = wire.decode_control(buf, run=self.run_id, token=self.token)
                if isinstance(msg, wire.Hello) and msg.role in SITES:
                    if msg.role not in hellos:
                        log.info("hello from %s (pid %d on %s)", msg.role, msg.pid, msg.host)
                    hellos[msg.role] = msg
                elif isinstance(msg, wire.Hello) and msg.role.startswith("observer"):
                    seen_observers.add(msg.role)
            if (set(hellos) == set(SITES) and len(seen_observers) >= self.observers
                    and all(self.peers.is_alive(k) for k in want_alive)):
                return True
            if self._stop_requested():
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [r for r in SITES if r not in hellos]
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
            if isinstance(msg, wire.Diverged) and (self.diverged is None
                                                   or msg.tick < self.diverged.tick):
                log.warning("the %s diverged at tick %d (%s): the run ends there",
                            msg.site, msg.tick, msg.reason)
                self.diverged = msg
        return False

    def _loop(self, start_msg: bytes, *, grace_s: float, batch_period_s: float) -> int:
        gone_since: dict[Site, float] = {}
        last_seq: dict[Site, int] = {}
        next_batch = time.monotonic() + batch_period_s
        next_start = time.monotonic() + 0.05
        start_repeats = True
        way = make_way(self.lockstep, self.dt_s, self.release)
        for d in self.dirs.values():
            d.begin(self.t0_ns, way)
        while True:
            self.wakeup.wait(0.02)
            self.wakeup.clear()
            if self.release is not None and self.release.error is not None:
                raise RuntimeError("release thread failed") from self.release.error
            for d in self.dirs.values():
                if d.listener is not None and d.listener.error is not None:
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
            for role in SITES:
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
            if len(judged) == len(SITES):
                log.info("both sites finished")
                return EXIT_OK

    def _dir_from(self, role: Site) -> DirectionLink:
        return self.dirs[direction_out(role)]

    def _site_complete(self, role: Site) -> bool:
        """It sent its last sample, or it left after the run diverged (it ran to the end)."""
        return self.diverged is not None or self._dir_from(role).newest_seq >= self.n_ticks - 1

    def _flush_batches(self) -> None:
        for d in self.dirs.values():
            rec = d.records.take()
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
                # the release thread took this direction's samples from Zenoh's channel
                # (wall, delay >= PULL_MIN_DELAY_S) instead of a callback on Zenoh's thread
                pulled=d.pull,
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
                "late on arrival %d, lateness p50 %s p99 %s (release thread p50 %s p99 %s)%s",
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
                "; samples taken by the release thread" if d.pull else "",
            )
            self.last_stats[name] = body


def _us(x: object) -> str:
    return f"{float(x) * 1e6:.0f} us" if isinstance(x, int | float) else "-"
