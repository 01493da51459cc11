"""The in-process engine: both sites and the emulated network of a lockstep run in one process.

Both sites' ``SiteEngine``s, robots and agents (the master's operator, the slave's scene), and
per direction the middleman's own seeded ``Channel`` with its lockstep decision
(``netem.models.decide_lockstep``: release tick ``seq + ticks(d)`` per copy, the send time
``seq * dt``), called once per sample in send order as the middleman calls it. Each site's
receive buffer (``ReleaseBuffer``) gets the copies in the order a site process gets them, so the
trajectory, and its digest, is the three-process lockstep run's (``tests/test_digests.py``).

Telemetry goes in the site processes' batches (``TELE_BATCH`` ticks) to the same observer
(``teleop.observe.collect.RunObserver``) that the launcher feeds from Zenoh, with the
middleman's per-message records: the same recording and the same summary, key for key, except
what only processes have. Per site: the loop and start-up figures of a process (``wall_time_s``,
``lockstep_wait_s``, ``t0_monotonic_ns``, clock offsets) are null; the period figures null and
no deadline missed, as in any lockstep run. Per direction: nothing crosses a wire, so nothing is
rejected (``rejected`` 0, ``rejected_by_reason`` empty: a copy the receiver discards as older
than the one in use, a duplicate or an overtaken sample, is not counted as a rejection here
while a site process counts it as ``stale_seq``) and nothing is released late
(``release_lateness_s`` null). The summary's ``timing.wall_time_s`` and ``realtime_factor``
are measured.

Lockstep only: a wall-clock run needs the three processes. Outside the core (the core never
imports the lab): it uses the sites' operators and scenes and the middleman's channel models.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from master_site.operators import make_operator
from netem.models import Channel, decide_lockstep, direction_seed
from netem.stats import DirectionStats, RecordBatch
from slave_site.scenes import make_scene
from teleop.net.netconfig import ChannelSpec
from teleop.net.roles import DIRECTIONS, SITES, Direction, Site, direction_out, other, sender
from teleop.observe.collect import RunObserver
from teleop.observe.summary import digest
from teleop.observe.telemetry import JointView
from teleop.observe.verdict import divergence_of
from teleop.plan import Plan
from teleop.robot.arm import Robot
from teleop.site.engine import Agent, NoAgent, ReleaseBuffer, SiteEngine

TELE_BATCH = 100  # ticks per telemetry batch, as a site process publishes them
NET_RECORD_TICKS = 100  # ticks of the middleman's records per batch


def lockstep_channels(plan: Plan) -> dict[Direction, ChannelSpec]:
    """Both directions of the scenario resolved for the lockstep clock."""
    sc = plan.scenario.s
    base = plan.scenario.path.parent if plan.scenario.path else None
    return sc.network.channels(clock="lockstep", dt_s=plan.dt_s, base_dir=base)


def constant_channels(plan: Plan, delay_s: Mapping[Site, float] | None = None
                      ) -> dict[Direction, ChannelSpec]:
    """Each direction a constant delay, lossless and in order: ``delay_s[i]`` for what site i
    sends, by default the direction's cap (dbar less its margin, in whole ticks: the longest
    delay the middleman applies). A delay over the cap is kept (the cap is raised to it): the
    way to break the age premise on purpose."""
    out: dict[Direction, ChannelSpec] = {}
    for d, spec in lockstep_channels(plan).items():
        s = sender(d)
        x = spec.cap_s if delay_s is None or s not in delay_s else float(delay_s[s])
        out[d] = dataclasses.replace(spec, model="constant", params={"delay_s": x},
                                     cap_s=max(spec.cap_s, x), loss=0.0, burst=None,
                                     duplicate=0.0, fifo=True, trace_path=None,
                                     trace_max_s=None)
    return out


@dataclass
class InprocResult:
    """A run of the in-process engine."""

    view: JointView | None  # every row (None: run without keep_rows)
    dt_s: float
    finals: dict[str, dict[str, Any]]  # per site: what a site process reports at its end
    netstats: dict[str, dict[str, Any]]  # per direction: the middleman's final stats
    counts: dict[Site, dict[str, int]]  # per site: the engine's per-tick check counters
    min_ticks: dict[Site, int]  # per sender: its channel's fewest ticks of delay
    loop_s: float  # wall time of the loop (robots, controllers, channels, telemetry)
    cpu_s: float  # this thread's CPU time over the loop: less sensitive to other load
    n_ticks: int
    observer: RunObserver = field(repr=False)

    @property
    def digest(self) -> str:
        if self.view is None:
            return str(self.summary(wall_time_s=self.loop_s)["trajectory_digest"])
        return digest(self.view)

    @property
    def us_per_site_tick(self) -> float:
        return self.loop_s / (2 * self.n_ticks) * 1e6 if self.n_ticks else math.nan

    @property
    def cpu_us_per_site_tick(self) -> float:
        return self.cpu_s / (2 * self.n_ticks) * 1e6 if self.n_ticks else math.nan

    @property
    def rtf(self) -> float:
        """Simulated over wall time of the loop."""
        return self.n_ticks * self.dt_s / self.loop_s if self.loop_s > 0 else 0.0

    def summary(self, *, wall_time_s: float) -> dict[str, Any]:
        return self.observer.summary(wall_time_s=wall_time_s)


def _earliest_divergence(eng: Mapping[Site, SiteEngine]) -> dict[str, Any]:
    """The site that diverged first, its tick and why (what both sites' final reports carry),
    by the rule ``verdict.divergence_of`` applies to the processes' reports."""
    own: dict[str, Any] = {
        s: {"diverged": {"site": s, "tick": e.diverged[0], "reason": e.diverged[1]}}
        for s, e in eng.items() if e.diverged is not None}
    found = divergence_of(own)
    assert found is not None  # called once a site has diverged
    return found


def _site_final(k: int, n_ticks: int, eng: SiteEngine, inbox: ReleaseBuffer) -> dict[str, Any]:
    """A site process's final report (``teleop.site.process``), of what one process has."""
    return {
        "ticks": k, "complete": k >= n_ticks, "wall_time_s": None,
        "counts": dict(eng.counts), "rejected": {},
        "period_p50_s": None, "period_p99_s": None, "period_p999_s": None,
        "deadline_miss_fraction": 0.0, "overruns": 0,
        "used_samples": inbox.used, "discarded_samples": inbox.discarded,
        "t0_monotonic_ns": None, "clock_offset_ns": None, "clock_offset_uncertainty_ns": None,
        "lockstep_wait_s": None, "hold_events": [], "hold_ticks": 0,
    }


def _netstats(d: Direction, spec: ChannelSpec, ch: Channel, st: DirectionStats
              ) -> dict[str, Any]:
    """The middleman's final stats of one direction, of what the engine has."""
    body = st.summary()
    body.update(direction=d, clock="lockstep", model=spec.model, cap_s=spec.cap_s,
                dbar_s=spec.dbar_s, margin_s=spec.margin_s, min_ticks=ch.min_ticks,
                fifo_raised=ch.fifo_raised, cap_dominated=ch.cap_dominated,
                lateness_s=None, release_jitter_s=None)
    return body


def run_inproc(plan: Plan, *, agents: Mapping[Site, Agent] | None = None,
               channels: Mapping[Direction, ChannelSpec] | None = None,
               n_ticks: int | None = None, recorder: Any = None,
               progress: Callable[[int], None] | None = None,
               stop: Callable[[], bool] | None = None,
               profile: str | None = None, keep_rows: bool = True) -> InprocResult:
    """Run both sites and the network of ``plan`` in this process, in lockstep.

    ``agents``: per site, an agent in place of the scenario's (the master's operator, the
    slave's scene). ``channels``: per direction, a channel in place of the scenario's (e.g.
    ``constant_channels``). ``recorder``: a ``Recorder`` fed as the launcher's observer feeds
    it. ``progress(ticks_done)`` is called every telemetry batch; ``stop()`` is asked there too
    (True ends the run early: the finals say it is incomplete). ``profile``: write a cProfile
    of the loop to this path. ``keep_rows``: keep every telemetry row for ``view`` (tests,
    benchmarks); without it memory is bounded by the configuration, not the run's length
    (issue 14), and the result's ``view`` is None.
    """
    sc = plan.scenario.s
    dt = plan.dt_s
    N = sc.run.n_ticks if n_ticks is None else int(n_ticks)
    specs = dict(channels) if channels is not None else lockstep_channels(plan)
    chans = {d: Channel(specs[d], direction_seed(sc.run.seed, d)) for d in DIRECTIONS}
    stats = {d: DirectionStats() for d in DIRECTIONS}
    records = {d: RecordBatch(d, lockstep=True) for d in DIRECTIONS}
    obs = RunObserver(plan, recorder, keep_rows)
    robots: dict[Site, Robot] = {}
    try:
        for s in SITES:
            robots[s] = Robot(sc.robot.urdf, time_step_s=dt / sc.run.physics_substeps)
        given = dict(agents or {})
        ag: dict[Site, Agent] = {
            "master": given.get("master") or make_operator(plan, robots["master"]),
            "slave": given.get("slave") or make_scene(plan, robots["slave"]),
        }
        eng = {s: SiteEngine(plan, s, robots[s], ag[s], TELE_BATCH) for s in SITES}
        inbox = {s: ReleaseBuffer(eng[s].initial_remote()) for s in SITES}
        # per site: its engine, its inbound buffer, the other's buffer, its channel's parts
        sides = [(eng[s], inbox[s], inbox[other(s)].add, chans[direction_out(s)],
                  stats[direction_out(s)], records[direction_out(s)]) for s in SITES]
        done = 0
        diverged: list[dict[str, Any]] = []

        def loop() -> int:
            t_loop0 = time.perf_counter()
            k = 0
            while k < N:
                if stop is not None and stop():
                    break
                end = min(N, k + TELE_BATCH)
                recs: list[list[tuple[int, float, list[float], list[int]]]] = [[], []]
                for j in range(k, end):
                    outs = [e.tick(j, box.take(j)) for e, box, _, _, _, _ in sides]
                    for (_, _, add, ch, st, _), out, rl in zip(sides, outs, recs, strict=True):
                        rec = decide_lockstep(ch, st, j, dt)
                        rl.append(rec)
                        t_send = rec[1]
                        for rt in rec[3]:
                            add(rt, j, t_send, out)
                        st.received += 1
                        st.released += len(rec[3])
                    if eng["master"].diverged is not None or eng["slave"].diverged is not None:
                        # a stop both sites make together after this tick (as the processes
                        # do: teleop.site.process); no tick after it runs
                        end = j + 1
                        diverged.append(_earliest_divergence(eng))
                        break
                t_recv = time.perf_counter() - t_loop0
                for (e, _, _, _, _, rb), rl in zip(sides, recs, strict=True):
                    rb.add_many(rl, t_recv)
                    tr = e.buf.flush()
                    if tr is not None:
                        obs.add_batch(e.site, tr)
                k = end
                if k % NET_RECORD_TICKS == 0 or k == N:
                    for d in DIRECTIONS:
                        m = records[d].take()
                        if m is not None:
                            obs.add_net_records(d, m)
                if progress is not None:
                    progress(k)
                if diverged:
                    break
            return k

        t0, c0 = time.perf_counter(), time.thread_time()
        if profile:
            import cProfile

            box: dict[str, int] = {}
            cProfile.runctx("box['k'] = loop()", globals(), {"loop": loop, "box": box}, profile)
            done = box["k"]
        else:
            done = loop()
        el, cpu = time.perf_counter() - t0, time.thread_time() - c0
        for d in DIRECTIONS:  # what is left of the records (a run stopped early)
            m = records[d].take()
            if m is not None:
                obs.add_net_records(d, m)
            obs.netstats[d] = _netstats(d, specs[d], chans[d], stats[d])
        for s in SITES:
            obs.finals[s] = _site_final(done, N, eng[s], inbox[s])
            obs.finals[s]["diverged"] = diverged[0] if diverged else None
        return InprocResult(view=obs.view() if keep_rows else None, dt_s=dt,
                            finals=dict(obs.finals),
                            netstats=dict(obs.netstats),
                            counts={s: dict(eng[s].counts) for s in SITES},
                            min_ticks={s: chans[direction_out(s)].min_ticks for s in SITES},
                            loop_s=el, cpu_s=cpu, n_ticks=done, observer=obs)
    finally:
        for r in robots.values():
            r.close()


def run_single(plan: Plan, *, agents: Mapping[Site, Agent] | None = None,
               delay_s: Mapping[Site, float] | None = None,
               n_ticks: int | None = None) -> InprocResult:
    """The engine as the design and verdict tests use it: only the ``agents`` given (a site
    without one gets none), each channel a constant delay (``constant_channels``: by default
    its cap, the longest delay the middleman applies)."""
    given = dict(agents or {})
    full: dict[Site, Agent] = {s: given.get(s) or NoAgent(plan.n) for s in SITES}
    return run_inproc(plan, agents=full, channels=constant_channels(plan, delay_s),
                      n_ticks=n_ticks)
