"""The tick loop both site processes run: a SiteEngine behind a Zenoh link.

Per tick k (THEORY.md, "what the continuous-time theory leaves out"):
  1. take every sample delivered so far; the newest by sequence number that is due is in use
     (lockstep: due means its release tick <= k; wall: it has arrived). An older one arriving
     after a newer one is discarded, so the send time in use never goes backwards;
  2. step the controller, apply the torque, step physics (SiteEngine.tick);
  3. publish the own sample stamped t_k (the state the controller used) to the middleman;
  4. every ``TELE_BATCH`` ticks, publish the telemetry batch, undelayed, on ``tele/<site>``.

A diverging loop (SiteEngine.diverged: a state, torque or proxy value non-finite, or a joint at
the velocity clamp) is a stop both sites make together, not a lost peer (issue 11, item 5): the
site announces `diverged` (its tick) on the stop key and ends after that tick without publishing
its sample; the other site runs up to the same tick and ends; both exit 0, their final reports
carry the divergence, and the summary says ``diverged: true``.

Lockstep (deterministic): tick k runs only when the middleman has said that the inbound stream is
complete up to k (its ``horizon``: every sample with release tick <= horizon has been delivered,
lost ones included). A channel whose delay is at least m ticks lets a site run m ticks ahead of
the other (conservative parallel simulation) with the same result as one round per tick.
Wall: absolute deadlines at ``t0 + k dt`` (Pacer); the age at use is measured on the real clock.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from teleop.control.base import Remote
from teleop.errors import PeerLost, TeleopError
from teleop.lifecycle import write_ready_file
from teleop.net import link, samples, wire
from teleop.net.clocksync import ClockOffset, measure_clock_offset
from teleop.net.roles import Site, direction_in, direction_out, other
from teleop.net.timeline import timeline
from teleop.observe.running import Running
from teleop.observe.telemetry import encode_tele
from teleop.plan import Plan
from teleop.robot.arm import Robot
from teleop.site.clock import SPIN_S, Pacer, lockstep_spin_s
from teleop.site.engine import Agent, ReleaseBuffer, SiteEngine
from teleop.site.safehold import SafeHold

TELE_BATCH = 100  # ticks per telemetry batch
START_TIMEOUT_S = 60.0  # waiting for the middleman's start
STALL_TIMEOUT_S = 10.0  # lockstep: no progress from the inbound stream for this long -> lost
HELLO_EVERY_S = 0.1
NO_X_COLUMNS: Mapping[str, int] = MappingProxyType({})

AgentFactory = Callable[[Plan, Robot], Agent]


@dataclass
class SiteOptions:
    role: Site
    run_id: str
    token: str
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    gui: bool = False
    ready_file: str | None = None
    lease_ms: int | None = 1000
    quiet: bool = False
    #: at SCHED_FIFO (teleop.realtime, entered by the caller): no spin before a deadline, no
    #: sched_yield poll in lockstep (a FIFO thread that spins starves the host)
    realtime: bool = False


def take_deliveries_into(buf: ReleaseBuffer, rejects: Counter[str], msgs: list[bytes], *,
                         run: str, token: str, n: int, src: Site, lockstep: bool,
                         now_s: float | None, horizon: int,
                         x_columns: Mapping[str, int] = NO_X_COLUMNS) -> int:
    """Decode `delivers` messages into the release buffer, count what is rejected (a message,
    or a row), and return the horizon advanced by them (lockstep; wall sends none).

    ``x_columns``: the payload columns this site's controller declares (name -> values per
    row), which the other site's, the same controller, sends: a message whose columns differ
    (a missing, extra or wrong-width one) is ``bad_schema`` as a whole. Each row's columns go
    to its ``Remote.x`` as lists of floats."""
    add = buf.add
    for raw in msgs:
        d = samples.decode_delivers(raw, run=run, token=token, n=n, src=src, now_s=now_s)
        if isinstance(d, wire.Reject):
            rejects[d.reason] += 1
            continue
        x = d.x
        if (x or x_columns) and (x.keys() != x_columns.keys() or any(
                v.shape[1] != x_columns[k] for k, v in x.items())):
            rejects["bad_schema"] += 1
            continue
        rts = d.release_tick if lockstep else None
        q, qd, seqs, ts, reason = d.q, d.qd, d.seq, d.t, d.reason
        xl = {k: v.tolist() for k, v in x.items()} if x else None
        for i, ok in enumerate(d.ok):
            if not ok:
                rejects[reason[i] or "bad_schema"] += 1
                continue
            remote = Remote(q[i], qd[i], {k: v[i] for k, v in xl.items()}) if xl \
                else Remote(q[i], qd[i])
            add(-1 if rts is None else rts[i], seqs[i], ts[i], remote)
        if d.horizon is not None and d.horizon > horizon:
            horizon = d.horizon
    return horizon


def log(opts: SiteOptions, msg: str) -> None:
    if not opts.quiet:
        print(f"[{opts.role}] {msg}", file=sys.stderr, flush=True)


def run_site(plan: Plan, opts: SiteOptions, make_agent: AgentFactory,
             stop: threading.Event | None = None) -> int:
    """Run one site to the end of the run. Returns 0, or raises PeerLost / TeleopError."""
    stop = stop or threading.Event()
    lockstep_spin_s()  # a bad setting is an error before the run, not in the middle of it
    sc = plan.scenario.s
    role = opts.role
    keys = link.Keys(opts.run_id)
    dt = plan.dt_s
    mode: link.Mode = "client" if opts.connect else "peer"
    with link.open_session(opts.listen, opts.connect, mode=mode, lease_ms=opts.lease_ms) as ses, \
            Robot(sc.robot.urdf, gui=opts.gui, time_step_s=dt / sc.run.physics_substeps) as rb:
        agent = make_agent(plan, rb)
        closers: list[Any] = []
        try:
            # Wall: the samples stay in Zenoh's channel until the tick takes them (no Python
            # on arrival: one wake-up per tick, bench/README.md "Issue 15, session 6").
            # Lockstep blocks on them: the callback on Zenoh's receive thread wakes the loop
            # at once (this loop releases the GIL often: sys.setswitchinterval in site_main).
            # The clock is the scenario's, which the middleman's start repeats; a site whose
            # start says otherwise still runs right (a pull mailbox's wait polls).
            pull = sc.run.clock == "wall"
            rx = link.Mailbox(ses, keys.rx(direction_in(role)), pull=pull, direct=not pull)
            closers.append(rx)
            ctl = link.Mailbox(ses, keys.start)
            closers.append(ctl)
            stopbox_raw = link.Mailbox(ses, keys.stop)
            closers.append(stopbox_raw)
            stop_pub = link.Publisher(ses, keys.stop, priority=link.PRIORITY_CONTROL)
            closers.append(stop_pub)
            stopbox = StopSignal(stopbox_raw, opts.run_id, opts.token, stop_pub)
            watch = link.PeerWatch(ses, keys.alive_any)
            closers.append(watch)
            tx = link.Publisher(ses, keys.tx(direction_out(role)))
            closers.append(tx)
            # telemetry from a thread of its own: a blocked put (a slow observer) must not stall
            # the control loop (bench/README.md: up to 12 ms per 80 KB batch inline)
            tele = link.BackgroundPublisher(link.Publisher(
                ses, keys.tele(role), priority=link.PRIORITY_TELEMETRY, express=False))
            closers.append(tele)
            hello = link.Publisher(ses, keys.hello(role), priority=link.PRIORITY_CONTROL)
            closers.append(hello)
            token = link.Token(ses, keys.alive(role))
            closers.append(token)
            if opts.ready_file:
                write_ready_file(opts.ready_file, {"role": role, "pid": os.getpid()})
            # clock sync before the hello: the start (t0) comes only ~0.2 s ahead
            offset = _clock_offset(opts, ses, keys)
            start = _wait_start(opts, hello, ctl, stopbox, stop)
            if start is None:
                return 130
            status = _loop(plan, opts, rb, agent, start, offset, rx, stopbox, watch, tx, tele,
                           stop)
            if status == 0:
                _linger(token, watch, stopbox, stop, keys, opts.role)
            return status
        finally:
            for c in reversed(closers):
                c.close()


def _wait_start(opts: SiteOptions, hello: link.Publisher, ctl: link.Mailbox,
                stopbox: StopSignal, stop: threading.Event) -> wire.Start | None:
    """Say hello until the middleman announces the start."""
    msg = wire.encode_hello(run=opts.run_id, token=opts.token, role=opts.role, pid=os.getpid(),
                            host=socket.gethostname())
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if stop.is_set():
            return None
        hello.put(msg)
        if ctl.wait(HELLO_EVERY_S):
            for raw in ctl.drain():
                m = wire.decode_control(raw, run=opts.run_id, token=opts.token)
                if isinstance(m, wire.Start):
                    return m
        if stopbox.reason():
            raise PeerLost(f"the run was stopped before it started ({stopbox.reason()})")
    raise PeerLost(f"no start from the middleman within {START_TIMEOUT_S:.0f} s "
                   f"(is `teleop netem` running and reachable at {opts.connect or opts.listen}?)")


def _clock_offset(opts: SiteOptions, ses: Any, keys: link.Keys) -> ClockOffset:
    """Offset of the middleman's monotonic clock from ours (0 on one host, measured anyway);
    its uncertainty is half the best round trip."""
    try:
        off = measure_clock_offset(ses, keys, run=opts.run_id, token=opts.token, n=8)
    except TimeoutError:
        log(opts, "clock sync: no reply; assuming a shared clock (same host)")
        return ClockOffset(offset_ns=0, rtt_ns=-1, samples=0)
    log(opts, f"clock offset to the middleman {off.offset_ns / 1e6:+.3f} ms "
              f"(+- {off.rtt_ns / 2e6:.3f} ms, best of {off.samples} round trips)")
    return off


def _loop(plan: Plan, opts: SiteOptions, rb: Robot, agent: Agent, start: wire.Start,
          offset: ClockOffset, rx: link.Mailbox, stopbox: StopSignal, watch: link.PeerWatch,
          tx: link.Publisher, tele: link.BackgroundPublisher, stop: threading.Event) -> int:
    role = opts.role
    dt = plan.dt_s
    N = start.n_ticks
    lockstep = start.clock == "lockstep"
    eng = SiteEngine(plan, role, rb, agent, TELE_BATCH)
    inbox = ReleaseBuffer(eng.initial_remote())
    rejects: Counter[str] = Counter()
    n = plan.n
    src = other(role)
    run, tok = opts.run_id, opts.token
    horizon = start.min_ticks.get(direction_in(role), 1) - 1
    t0_local_ns = start.t0_ns - offset.offset_ns
    pacer = None if lockstep else Pacer(t0_local_ns, dt, spin_s=0.0 if opts.realtime else SPIN_S)
    peer_keys = [link.Keys(run).alive(r) for r in ("netem", src)]
    wall0 = time.monotonic()
    # the tick periods (wall) as running quantiles: memory bounded whatever the run's length
    periods = Running()
    wait_s = 0.0  # lockstep: blocked on the inbound horizon
    # Wall: one one-row `samples` per tick. Lockstep: the samples in batches, one message each
    # way per batch (the middleman answers a batch with one `delivers`). A batch is flushed
    # every min_ticks(out) samples (the lookahead the other site has on ours: it cannot get
    # further ahead than that anyway) and whenever this site must wait, so that the two never
    # wait for each other. Smaller batches would hide the transport latency better, but on the
    # 2-core VM each message costs more CPU than the wait costs time (bench/README.md).
    x_cols = eng.ctrl.x_columns  # the payload columns both sites' controllers send
    batcher = samples.SampleBatcher(run=run, token=tok, src=role, n=n, x_names=tuple(x_cols))
    batch_ticks = max(1, start.min_ticks.get(direction_out(role), 1)) if lockstep else 1
    guard = SafeHold(plan, eng, watch, peer_keys, lambda m: log(opts, m))
    tl = timeline(role)  # lockstep critical path, for bench/lockstep_timeline.py (off by default)
    spin_s = lockstep_spin_s() if lockstep and not opts.realtime else 0.0

    def take_deliveries(msgs: list[bytes], now_s: float | None) -> None:
        nonlocal horizon
        if lockstep and tl.enabled:
            tl.record("take", "", len(msgs))
        horizon = take_deliveries_into(inbox, rejects, msgs, run=run, token=tok, n=n, src=src,
                                       lockstep=lockstep, now_s=now_s, horizon=horizon,
                                       x_columns=x_cols)

    k = 0
    status = 0
    try:
        for k in range(N):
            if stopbox.past_end(k):
                log(opts, f"stopped at tick {k}: {stopbox.said_diverged()}")
                break
            if stop.is_set() or stopbox.reason():
                log(opts, f"stopped at tick {k}" + (f": {stopbox.reason()}"
                                                     if stopbox.reason() else ""))
                status = 130 if stop.is_set() else 3
                break
            period = 0.0
            t_now = None
            if lockstep:
                if horizon < k and len(batcher):
                    tl.record("flush", "", k)
                    tx.put(batcher.encode())
                if horizon < k:
                    tl.record("wait", "", k)
                last = time.monotonic()
                t_wait0 = time.perf_counter()
                spin_until = t_wait0 + spin_s
                while horizon < k:
                    while not len(rx) and time.perf_counter() < spin_until:
                        os.sched_yield()  # releases the GIL: the delivery callback can run
                    if rx.wait(0.2):
                        h0 = horizon
                        take_deliveries(rx.drain(), None)
                        if horizon > h0:  # progress (garbage on the key is no progress)
                            last = time.monotonic()
                        continue
                    if stop.is_set() or stopbox.reason() or stopbox.past_end(k):
                        break
                    lost = [key.rsplit("/", 1)[-1] for key in peer_keys if key in watch.lost]
                    if lost:
                        raise PeerLost(f"{role}: lost {', '.join(lost)} at tick {k}")
                    if time.monotonic() - last > STALL_TIMEOUT_S:
                        raise PeerLost(f"{role}: no data from the middleman for "
                                       f"{STALL_TIMEOUT_S:.0f} s at tick {k}")
                wait_s += time.perf_counter() - t_wait0
                if horizon < k and stopbox.past_end(k):
                    log(opts, f"stopped at tick {k}: {stopbox.said_diverged()}")
                    break
                if horizon < k:  # stopped while waiting
                    status = 130 if stop.is_set() else 3
                    log(opts, f"stopped at tick {k}: {stopbox.reason() or 'signal'}")
                    break
            else:
                assert pacer is not None
                start_ns, period = pacer.wait(k)
                t_now = (start_ns - t0_local_ns) / 1e9
                take_deliveries(rx.drain(), t_now)
                if k:  # the first period is measured from nothing
                    periods.append(period)
            held = inbox.take(k)
            coupling = 1.0
            if not lockstep:
                assert t_now is not None
                coupling, held = guard.check(k, t_now, held)
            out = eng.tick(k, held, period_s=period, t_now_s=t_now, coupling=coupling)
            if eng.diverged is not None:
                # its row is written; its sample is sent only if it is finite (the other site
                # never needs it: it ends at this tick, and a delay is at least one tick)
                if math.isfinite(sum(out.q) + sum(out.qd)) and all(
                        math.isfinite(sum(v)) for v in out.x.values()):
                    batcher.add(k, k * dt, out.q, out.qd, out.x)
                stopbox.announce(role, *eng.diverged)
                log(opts, f"diverged at tick {k} ({eng.diverged[1]}): stopping both sites")
                k += 1  # tick k ran
                break
            batcher.add(k, k * dt, out.q, out.qd, out.x)
            if len(batcher) >= batch_ticks:
                tl.record("flush", "", k)
                tx.put(batcher.encode())
            if pacer is not None:
                eng.mark_overrun(k, pacer.done(k))
            if eng.buf.full:
                tr = eng.buf.flush()
                if tr is not None:
                    tele.put(encode_tele(run=run, token=tok, site=role, trace=tr))
        else:
            k = N
    finally:
        if len(batcher):
            tx.put(batcher.encode())
        tr = eng.buf.flush()
        if tr is not None:
            tele.put(encode_tele(run=run, token=tok, site=role, trace=tr))
        rejects["stale_seq"] += inbox.discarded
        wall = time.monotonic() - wall0
        final = {
            "ticks": int(k), "complete": k >= N, "wall_time_s": wall,
            "counts": dict(eng.counts), "rejected": dict(rejects),
            "period_p50_s": periods.percentile(50) if len(periods) else None,
            "period_p99_s": periods.percentile(99) if len(periods) else None,
            "period_p999_s": periods.percentile(99.9) if len(periods) else None,
            "deadline_miss_fraction": (pacer.overruns / max(1, k)) if pacer else 0.0,
            "overruns": pacer.overruns if pacer else 0,
            "used_samples": inbox.used,
            "t0_monotonic_ns": t0_local_ns,  # tick k was due at t0 + k dt on this host
            "clock_offset_ns": offset.offset_ns,
            "clock_offset_uncertainty_ns": offset.rtt_ns // 2 if offset.rtt_ns >= 0 else None,
            "lockstep_wait_s": wait_s,
            "hold_events": guard.events,
            "hold_ticks": guard.ticks,
            # the earliest divergence this site knows of (its own or the other's): the run
            # ended after that tick (None: it did not diverge)
            "diverged": stopbox.divergence(),
        }
        tele.put(encode_tele(run=run, token=tok, site=role, final=final))
        tl.write()
    if status == 0:
        log(opts, f"done: {k} ticks in {time.monotonic() - wall0:.2f} s")
    return status


LINGER_MAX_S = 30.0


def _linger(token: link.Token, watch: link.PeerWatch, stopbox: StopSignal,
            stop: threading.Event, keys: link.Keys, role: Site) -> None:
    """After the last tick: withdraw the liveliness token ("done") but stay connected until
    the other site is done too.

    Closing a Zenoh session drops what is still queued to send, and in lockstep a site may
    finish up to its lookahead ahead of the other one: leaving at once would lose its last
    samples (and the middleman would judge it lost short of the end). The other site's token
    going away (it is done, or died), the middleman's, a stop or a signal end the wait.
    """
    token.close()
    others = [keys.alive(other(role)), keys.alive("netem")]
    deadline = time.monotonic() + LINGER_MAX_S
    while time.monotonic() < deadline and not stop.is_set() and not stopbox.reason():
        if any(not watch.is_alive(key) for key in others):
            return
        time.sleep(0.02)


class StopSignal:
    """The run's stop messages (ctl/stop): only a valid one of this run counts. A `stop` ends
    the run at once (a lost peer); a `diverged` ends it after its tick (the earliest one)."""

    def __init__(self, box: link.Mailbox, run: str, token: str,
                 pub: link.Publisher | None = None) -> None:
        self.box, self.run, self.token, self.pub = box, run, token, pub
        self._reason: str | None = None
        self._diverged: wire.Diverged | None = None

    def _poll(self) -> None:
        if len(self.box):
            for raw in self.box.drain():
                m = wire.decode_control(raw, run=self.run, token=self.token)
                if isinstance(m, wire.Stop) and self._reason is None:
                    self._reason = m.reason or "stop"
                elif isinstance(m, wire.Diverged):
                    self._note(m)

    def _note(self, m: wire.Diverged) -> None:
        if self._diverged is None or m.tick < self._diverged.tick:
            self._diverged = m

    def reason(self) -> str | None:
        self._poll()
        return self._reason

    def past_end(self, k: int) -> bool:
        """Tick k lies after the divergence announced (this run ends before it)."""
        self._poll()
        return self._diverged is not None and k > self._diverged.tick

    def announce(self, site: str, tick: int, reason: str) -> None:
        """This site diverged at `tick`: tell the others (and remember it)."""
        self._note(wire.Diverged(site=site, tick=tick, reason=reason))
        if self.pub is not None:
            self.pub.put(wire.encode_diverged(run=self.run, token=self.token, site=site,
                                              tick=tick, reason=reason))

    def divergence(self) -> dict[str, Any] | None:
        self._poll()
        d = self._diverged
        return None if d is None else {"site": d.site, "tick": d.tick, "reason": d.reason}

    def said_diverged(self) -> str:
        d = self._diverged
        return "" if d is None else f"the {d.site} diverged at tick {d.tick} ({d.reason})"


__all__ = ["SiteOptions", "run_site", "TeleopError"]
