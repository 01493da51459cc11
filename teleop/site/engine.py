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
from typing import Any, Protocol

import numpy as np

from teleop.control.base import Didi, Observation, Remote, make_controller
from teleop.control.proxy import ProxyState
from teleop.net.roles import Site, other
from teleop.observe.telemetry import TraceBuffer
from teleop.plan import Plan
from teleop.robot.arm import Robot
from teleop.theory.gains import Vec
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


@dataclass(slots=True)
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
            if p[0][0] > k:
                return self.held
            if len(p) == 1 or p[1][0] > k:  # the usual case: one sample due, `_use` inlined
                item = p.pop(0)
                if item[1] > self.held.seq:
                    self.held = Held(item[1], item[2], item[3])
                    self.used += 1
                else:
                    self.discarded += 1
                return self.held
            j = 0
            while j < len(p) and p[j][0] <= k:
                self._use(p[j])
                j += 1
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
        # The proxy controller (didi, what every shipped scenario runs) has a kernel on lists
        # of floats: its tick (`_tick_lists`) computes elementwise on Python floats, which for
        # n = 2..7 costs a fraction of the numpy calls on tiny arrays, and takes only the dot
        # products from numpy (their summation order is numpy's). Same operations in the same
        # order on the same doubles: the trajectory is bit-identical to the generic tick's.
        self._didi = self.ctrl if isinstance(self.ctrl, Didi) else None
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
        # the same constants as lists, for `_tick_lists`
        self._lower_tol_l: list[float] = self._lower_tol.tolist()
        self._upper_tol_l: list[float] = self._upper_tol.tolist()
        self._lim_l: list[float] | None = None
        self._nlim_l: list[float] = []
        if self.tau_lim is not None:
            self._lim_l = self.tau_lim.tolist()
            self._nlim_l = (-self.tau_lim).tolist()
        # remote.q as a list, cached by the identity of the sample in use (held for many ticks)
        self._rq_of: Remote | None = None
        self._rq_l: list[float] = []

    @property
    def state(self) -> Any:
        """The controller's state (a ``ProxyState`` for didi)."""
        if self._didi is not None:
            return ProxyState(self._qh_a, self._qhd_a)
        return self._state

    @state.setter
    def state(self, st: Any) -> None:
        if self._didi is not None:
            # the list kernel's state: the proxy as lists, and as the arrays it sends
            self._qh_a = np.array(st.qh, dtype=np.float64)
            self._qhd_a = np.array(st.qhd, dtype=np.float64)
            self._qh_l: list[float] = self._qh_a.tolist()
            self._qhd_l: list[float] = self._qhd_a.tolist()
        else:
            self._state = st

    def _count(self, sat: bool, speed_over: bool, jl: bool, age: float) -> None:
        """Count one tick's bound checks (both ticks). The held sample is used until the next
        tick: the proof needs age + dt <= dbar."""
        counts = self.counts
        counts["saturated"] += sat
        counts["speed_over"] += speed_over
        counts["joint_limit"] += jl
        counts["age_over_dbar"] += age + self.dt > self._age_limit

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
        if self._didi is not None:
            return self._tick_lists(k, held, period_s, overrun, hold, t_now_s, coupling)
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
        self._count(sat, speed_over, jl, age)
        # one row: VEC_FIELDS = q, qd, qh, qhd, tau, tau_ext, tau_cmd, remote_q; then M; then
        # SCALAR_FIELDS = age_s, V2, saturated, speed_over, joint_limit, tau_ext_norm, overrun,
        # period_s, hold (|ext| = sqrt(ext . ext), what np.linalg.norm computes)
        self.buf.put_row(
            k, (q, qd, out.q, out.qd, tau, ext, cmd, held.remote.q), rb.mass_matrix(q),
            (age, self.v2.push(out.qd), sat, speed_over, jl, math.sqrt(ext.dot(ext)), overrun,
             period_s, hold))
        return out

    def _tick_lists(self, k: int, held: Held, period_s: float, overrun: bool, hold: bool,
                    t_now_s: float | None, coupling: float) -> Remote:
        """``tick`` for the proxy controller, on lists of floats: the same operations as the
        generic tick, in the same order, and the same PyBullet calls in the same order (state,
        the agent's, gravity, torque and step, mass matrix)."""
        assert self._didi is not None
        t = k * self.dt
        rb = self.robot
        q, qd = rb.state_lists()
        q_a = np.array(q)
        qd_a = np.array(qd)
        # every dot product from numpy, on arrays, as the generic tick computes it
        qd2 = float(qd_a.dot(qd_a))
        qh, qhd = self._qh_l, self._qhd_l
        out = Remote(self._qh_a, self._qhd_a)
        remote = held.remote
        if remote is not self._rq_of:
            self._rq_of = remote
            self._rq_l = np.asarray(remote.q, dtype=np.float64).tolist()
        rq = self._rq_l
        tau, nqh, nqhd = self._didi.step_lists(qh, qhd, q, qd, qd2, rq)
        if coupling < 1.0:
            c_hold = (1.0 - coupling) * self.hold_damping
            tau = [coupling * x - c_hold * v for x, v in zip(tau, qd, strict=True)]
        applied, measured = self.agent.torque(t, q_a, qd_a)
        g = rb.gravity_list(q)
        gs = self._g_scale
        m_a = np.asarray(measured, dtype=np.float64)
        m_l: list[float] = m_a.tolist()
        a_l = m_l if applied is measured else np.asarray(applied, dtype=np.float64).tolist()
        cmd: list[float] = []
        total: list[float] = []  # one loop for cmd and total: a comprehension each costs more
        sat = False
        if self._lim_l is None:
            for x, y, a in zip(tau, g, a_l, strict=True):
                c = x + gs * y
                cmd.append(c)
                total.append(c + a)
        else:
            for x, y, a, lo, hi in zip(tau, g, a_l, self._nlim_l, self._lim_l, strict=True):
                c = x + gs * y
                # np.clip(c, lo, hi); a NaN passes through and counts as saturated (NaN != NaN),
                # as in the generic tick
                cc = lo if c < lo else hi if c > hi else c
                if cc != c:
                    sat = True
                cmd.append(cc)
                total.append(cc + a)
        for _ in range(self.substeps):
            rb.apply_torque_list(total)
            rb.step()
        # external torque in the bound checks: the agent's plus the gravity-compensation error
        if self.grav_err:
            ge = self.grav_err
            ext_l = [m + ge * y for m, y in zip(m_l, g, strict=True)]
            ext_a = np.array(ext_l)
        else:
            ext_l, ext_a = m_l, m_a
        age = (t if t_now_s is None else t_now_s) - held.t_send_s
        speed_over = qd2 > self._vbar2
        jl = False
        for x, lo, hi in zip(q, self._lower_tol_l, self._upper_tol_l, strict=True):
            if x < lo or x > hi:
                jl = True
                break
        self._count(sat, speed_over, jl, age)
        M = rb.mass_matrix_flat(q)
        v2 = self.v2.push(out.qd)
        ext_norm = math.sqrt(ext_a.dot(ext_a))
        # one row, laid out as in the generic tick
        row = [*q, *qd, *qh, *qhd, *tau, *ext_l, *cmd, *rq, *M]
        self.buf.put_row_values(
            k, row, (age, v2, sat, speed_over, jl, ext_norm, overrun, period_s, hold))
        self._qh_l, self._qhd_l = nqh, nqhd
        self._qh_a, self._qhd_a = np.array(nqh), np.array(nqhd)
        return out
