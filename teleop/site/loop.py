"""The single-process loop: master, slave, both controllers and an ideal delay line.

No network and no clock: the reference the three-process testbed is measured against (the
benchmarks' bare baseline) and the loop the design tests run. The delay line holds every sample
for a whole number of ticks per direction (at least one: a sample published at tick k is usable at
tick k + 1 at the earliest), the lockstep quantization of the testbed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from teleop.net.roles import SITES, Site, other
from teleop.observe.telemetry import JointView
from teleop.plan import Plan
from teleop.robot.arm import Robot
from teleop.site.engine import Agent, NoAgent, ReleaseBuffer, SiteEngine


def delay_ticks(delay_s: float, dt_s: float) -> int:
    """Whole ticks, rounded up, at least one."""
    return max(1, math.ceil(delay_s / dt_s - 1e-9))


@dataclass
class LoopResult:
    view: JointView
    counts: dict[Site, dict[str, int]]
    delay_ticks: dict[Site, int]  # per sender: master -> the master-to-slave delay


def run_single(plan: Plan, *, agents: dict[Site, Agent] | None = None,
               delay_s: dict[Site, float] | None = None, n_ticks: int | None = None) -> LoopResult:
    """Run both sites in this process. ``delay_s[i]`` is the constant delay of what i sends
    (default: the cap of that direction, dbar - one period)."""
    sc = plan.scenario.s
    dt = plan.dt_s
    N = sc.run.n_ticks if n_ticks is None else n_ticks
    if delay_s is None:
        delay_s = {s: plan.dbar[s] - dt for s in SITES}
    d = {s: delay_ticks(delay_s[s], dt) for s in SITES}
    robots = {s: Robot(sc.robot.urdf, time_step_s=dt / sc.run.physics_substeps) for s in SITES}
    try:
        eng = {s: SiteEngine(plan, s, robots[s], (agents or {}).get(s) or NoAgent(plan.n), N)
               for s in SITES}
        # each site's inbound buffer, pre-filled with the other proxy's start position
        inbox = {s: ReleaseBuffer(eng[s].initial_remote()) for s in SITES}
        for k in range(N):
            outs = {}
            for s in SITES:
                outs[s] = eng[s].tick(k, inbox[s].take(k))
            for s in SITES:
                inbox[other(s)].add(k + d[s], k, k * dt, outs[s])
        traces = {s: eng[s].buf.flush() for s in SITES}
        m, sl = traces["master"], traces["slave"]
        assert m is not None and sl is not None
        return LoopResult(JointView.join(m, sl, dt), {s: dict(eng[s].counts) for s in SITES}, d)
    finally:
        for r in robots.values():
            r.close()
