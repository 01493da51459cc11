"""One site's tick, the same in every process layout.

``SiteEngine.tick`` is what a site does at tick k once it has the remote sample in use: read the
robot, step the controller, add gravity compensation and the agent's torque, saturate, apply,
step physics, write a telemetry row, and return the sample to publish (stamped t_k: the state the
controller used). The single-process loop runs two engines with an ideal delay line; a site
process runs one engine with a Zenoh link. Same code, so the bare baseline of the benchmarks and
the distributed run compute the same trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from teleop.control.base import Observation, Remote, make_controller
from teleop.plan import Plan
from teleop.robot import Robot
from teleop.telemetry import TraceBuffer
from teleop.theory.gains import Site, Vec, other
from teleop.theory.lyapunov import V2Accumulator


class Agent(Protocol):
    """The external agent of a site: the operator (master) or the environment (slave)."""

    def torque(self, t: float, q: Vec, qd: Vec) -> tuple[Vec, Vec]:
        """(applied, measured): the torque the site adds to the robot for this tick, and the
        external torque acting on the robot (tau_h or tau_e) as measured. An operator applies
        what it measures; a contact scene applies nothing (physics does) and measures J^T F."""
        ...


class NoAgent:
    def __init__(self, n: int) -> None:
        self.z = np.zeros(n)

    def torque(self, t: float, q: Vec, qd: Vec) -> tuple[Vec, Vec]:
        return self.z, self.z


@dataclass
class Held:
    """The remote sample in use and its send time."""

    seq: int
    t_send_s: float
    remote: Remote


class ReleaseBuffer:
    """Samples waiting for their release tick; the newest released one (by seq) is in use.

    An older sample released after a newer one is discarded, so the send time of the sample in
    use never goes backwards (THEORY.md, loss and reordering).
    """

    def __init__(self, initial: Held) -> None:
        self.held = initial
        self.pending: list[tuple[int, int, float, Remote]] = []
        # pending in non-decreasing release-tick order (a FIFO channel, the usual case): then the
        # due items are a prefix, taken in arrival order without scanning the rest
        self._sorted = True
        self.discarded = 0
        self.used = 0

    def add(self, release_tick: int, seq: int, t_send_s: float, remote: Remote) -> None:
        p = self.pending
        if p and release_tick < p[-1][0]:
            self._sorted = False
        p.append((release_tick, seq, t_send_s, remote))

    def _use(self, item: tuple[int, int, float, Remote]) -> None:
        if item[1] > self.held.seq:
            self.held = Held(item[1], item[2], item[3])
            self.used += 1
        else:
            self.discarded += 1

    def take(self, k: int) -> Held:
        p = self.pending
        if not p:
            return self.held
        if self._sorted:
            j = 0
            while j < len(p) and p[j][0] <= k:
                self._use(p[j])
                j += 1
            if j:
                del p[:j]
            return self.held
        # any order: every due item in arrival order, the others kept in order
        keep = []
        for item in p:
            if item[0] <= k:
                self._use(item)
            else:
                keep.append(item)
        self.pending = keep
        self._sorted = all(a[0] <= b[0] for a, b in zip(keep, keep[1:], strict=False))
        return self.held


class SiteEngine:
    def __init__(self, plan: Plan, site: Site, robot: Robot, agent: Agent,
                 trace_capacity: int) -> None:
        sc = plan.scenario.s
        self.plan, self.site, self.robot, self.agent = plan, site, robot, agent
        self.n = plan.n
        self.dt = plan.dt_s
        self.substeps = sc.run.physics_substeps
        self.ctrl = make_controller(plan.gains, site, plan.constants[site].c, self.dt)
        self.q0 = plan.q0[site]
        self.state = self.ctrl.initial_state(self.q0)
        robot.reset(self.q0)
        self.gravity_on = True
        self.grav_err = sc.robot.gravity_error
        lim = plan.robot.torque_limit
        self.tau_lim = None if lim is None else np.asarray(lim, float)
        self.vbar = plan.vbar[site]
        self.lower, self.upper = plan.robot.joint_lower, plan.robot.joint_upper
        self.v2 = V2Accumulator(plan.gains.site(site).Q, plan.dbar[site], plan.gains.gamma,
                                self.dt)
        self.buf = TraceBuffer(site, self.n, trace_capacity)
        self.counts = {"saturated": 0, "speed_over": 0, "joint_limit": 0, "age_over_dbar": 0}
        self.dbar_remote = plan.dbar[other(site)]  # the delay bound of the samples we receive
        # constants of the per-tick checks, computed once (the same floats as written inline)
        self._g_scale = 1.0 + self.grav_err
        self._lower_tol = self.lower - 1e-6
        self._upper_tol = self.upper + 1e-6
        self._vbar2 = self.vbar * self.vbar
        self._age_limit = self.dbar_remote * (1 + 1e-9) + 1e-12
        self.hold_damping = sc.run.hold_damping_nms

    def decoupled_remote(self, last: Held) -> Held:
        """The remote input of a safe hold: this site's own proxy (or robot) position, at rest,
        so the proxy-proxy coupling exerts no force. It keeps the send time of the last real
        sample, so the age at use still tells how stale the link is."""
        own = self.ctrl.outgoing(self.state, Observation(*self.robot.state()))
        return Held(last.seq, last.t_send_s, Remote(own.q.copy(), np.zeros(self.n)))

    def initial_remote(self) -> Held:
        """Until a sample arrives: the other proxy's start position, stamped t = 0."""
        q0j = self.plan.q0[other(self.site)]
        return Held(-1, 0.0, Remote(q0j.copy(), np.zeros(self.n)))

    def tick(self, k: int, held: Held, *, period_s: float = 0.0, overrun: bool = False,
             hold: bool = False, t_now_s: float | None = None,
             coupling: float = 1.0) -> Remote:
        """One tick. ``t_now_s``: when the sample is used (wall clock, since the run's start);
        default the scheduled tick time ``k dt`` (lockstep).

        Safe hold (``coupling`` < 1, wall clock, peer lost): the controller's torque is blended
        with pure damping ``-hold_damping q'`` as ``c tau + (1 - c) tau_hold``; the site ramps
        ``c`` back to 1 on recovery so that re-coupling makes no torque jump. ``held`` is then
        the site's own proxy (decoupled from the remote one), see ``decoupled_remote``."""
        t = k * self.dt
        rb = self.robot
        q, qd = rb.state()
        obs = Observation(q, qd)
        out = self.ctrl.outgoing(self.state, obs)
        tau, self.state = self.ctrl.step(self.state, obs, held.remote)
        if coupling < 1.0:
            tau = coupling * tau - (1.0 - coupling) * self.hold_damping * qd
        applied, measured = self.agent.torque(t, q, qd)
        g = rb.gravity(q)
        cmd = tau + self._g_scale * g
        sat = False
        if self.tau_lim is not None:
            clipped = np.clip(cmd, -self.tau_lim, self.tau_lim)
            sat = bool(np.count_nonzero(clipped != cmd))
            cmd = clipped
        total = cmd + applied
        for _ in range(self.substeps):
            rb.apply_torque(total)
            rb.step()
        # external torque in the bound checks: the agent's plus the gravity-compensation error
        ext = measured + self.grav_err * g if self.grav_err else measured
        age = (t if t_now_s is None else t_now_s) - held.t_send_s
        speed_over = float(qd.dot(qd)) > self._vbar2
        jl = bool(np.count_nonzero(q < self._lower_tol) or np.count_nonzero(q > self._upper_tol))
        # the held sample is used until the next tick: the proof needs age + dt <= dbar
        age_over = age + self.dt > self._age_limit
        counts = self.counts
        counts["saturated"] += sat
        counts["speed_over"] += speed_over
        counts["joint_limit"] += jl
        counts["age_over_dbar"] += age_over
        # one row: VEC_FIELDS = q, qd, qh, qhd, tau, tau_ext, tau_cmd, remote_q; then M; then
        # SCALAR_FIELDS = age_s, V2, saturated, speed_over, joint_limit, tau_ext_norm, overrun,
        # period_s, hold (|ext| = sqrt(ext . ext), what np.linalg.norm computes)
        self.buf.put_row(
            k, (q, qd, out.q, out.qd, tau, ext, cmd, held.remote.q), rb.mass_matrix(q),
            (age, self.v2.push(out.qd), sat, speed_over, jl, math.sqrt(ext.dot(ext)), overrun,
             period_s, hold))
        return out
