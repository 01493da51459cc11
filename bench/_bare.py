"""The bare single-process baseline: both sites' engines, robots and agents in one loop, with the
middleman's own lockstep decisions replayed as an ideal delay line.

The same `SiteEngine`, the same operator and scene as the site processes, and the same seeded
`Channel` decisions (release tick `seq + ticks(d)` per copy) as the middleman in lockstep, so the
trajectory digest equals the three-process lockstep run's. The decisions are drawn before the
clock starts: what is timed is the robots, the controllers and the telemetry rows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from master_site.operators import make_operator
from netem.models import Channel, direction_seed, ticks
from slave_site.scenes import make_scene
from teleop.net.roles import SITES, Site, other
from teleop.observe.summary import digest
from teleop.observe.telemetry import JointView
from teleop.plan import Plan
from teleop.robot.arm import Robot
from teleop.site.engine import Agent, ReleaseBuffer, SiteEngine

_DIR: dict[Site, str] = {"master": "master_to_slave", "slave": "slave_to_master"}


@dataclass
class BareResult:
    loop_s: float
    cpu_s: float  # this thread's CPU time over the loop: less sensitive to other load
    n_ticks: int
    digest: str
    view: JointView | None = field(default=None, repr=False)  # the joined telemetry

    @property
    def us_per_site_tick(self) -> float:
        return self.loop_s / (2 * self.n_ticks) * 1e6

    @property
    def cpu_us_per_site_tick(self) -> float:
        return self.cpu_s / (2 * self.n_ticks) * 1e6

    @property
    def rtf(self) -> float:
        return self.n_ticks * 1e-3 / self.loop_s


def release_ticks(plan: Plan, n_ticks: int) -> dict[Site, list[list[int]]]:
    """Per sender and seq: the release ticks of its copies, as the middleman decides them."""
    sc = plan.scenario.s
    dt = plan.dt_s
    base = plan.scenario.path.parent if plan.scenario.path else None
    specs = sc.network.channels(clock="lockstep", dt_s=dt, base_dir=base)
    out: dict[Site, list[list[int]]] = {}
    for s in SITES:
        d = _DIR[s]
        ch = Channel(specs[d], direction_seed(sc.run.seed, d))  # type: ignore[arg-type]
        out[s] = [[j + ticks(x, dt) for x in ch.decide(j, j * dt)] for j in range(n_ticks)]
    return out


def run_bare(plan: Plan, n_ticks: int | None = None, *, profile: str | None = None) -> BareResult:
    sc = plan.scenario.s
    dt = plan.dt_s
    N = sc.run.n_ticks if n_ticks is None else n_ticks
    rel = release_ticks(plan, N)
    robots = {s: Robot(sc.robot.urdf, time_step_s=dt / sc.run.physics_substeps) for s in SITES}
    try:
        agents: dict[Site, Agent] = {"master": make_operator(plan, robots["master"]),
                                     "slave": make_scene(plan, robots["slave"])}
        eng = {s: SiteEngine(plan, s, robots[s], agents[s], N) for s in SITES}
        inbox = {s: ReleaseBuffer(eng[s].initial_remote()) for s in SITES}
        pairs = [(eng[s], inbox[s], inbox[other(s)], rel[s]) for s in SITES]

        def loop() -> None:
            for k in range(N):
                outs = [e.tick(k, box.take(k)) for e, box, _, _ in pairs]
                t = k * dt
                for (_, _, dst, r), out in zip(pairs, outs, strict=True):
                    for rt in r[k]:
                        dst.add(rt, k, t, out)

        t0, c0 = time.perf_counter(), time.thread_time()
        if profile:
            import cProfile

            cProfile.runctx("loop()", globals(), {"loop": loop}, profile)
        else:
            loop()
        el, cpu = time.perf_counter() - t0, time.thread_time() - c0
        m, s = eng["master"].buf.flush(), eng["slave"].buf.flush()
        assert m is not None and s is not None
        view = JointView.join(m, s, dt)
        return BareResult(el, cpu, N, digest(view), view)
    finally:
        for r in robots.values():
            r.close()
