"""One site's tick, the same in every process layout.

``SiteEngine.tick`` is what a site does at tick k once it has the remote sample in use: read the
robot, step the controller, add gravity compensation and the agent's torque, saturate, apply,
step physics, write a telemetry row, and return the sample to publish (stamped t_k: the state the
controller used). The single-process loop runs two engines with an ideal delay line; a site
process runs one engine with a Zenoh link. Same code, so the bare baseline of the benchmarks and
the distributed run compute the same trajectory.
"""

from __future__ import annotations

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
        self.discarded = 0
        self.used = 0

    def add(self, release_tick: int, seq: int, t_send_s: float, remote: Remote) -> None:
        self.pending.append((release_tick, seq, t_send_s, remote))

    def take(self, k: int) -> Held:
        if self.pending:
            keep = []
            for item in self.pending:
                if item[0] <= k:
                    if item[1] > self.held.seq:
                        self.held = Held(item[1], item[2], item[3])
                        self.used += 1
                    else:
                        self.discarded += 1
                else:
                    keep.append(item)
            self.pending = keep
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
        q, qd = self.robot.state()
        obs = Observation(q, qd)
        out = self.ctrl.outgoing(self.state, obs)
        tau, self.state = self.ctrl.step(self.state, obs, held.remote)
        if coupling < 1.0:
            tau = coupling * tau - (1.0 - coupling) * self.hold_damping * qd
        applied, measured = self.agent.torque(t, q, qd)
        g = self.robot.gravity(q)
        cmd = tau + (1.0 + self.grav_err) * g
        sat = False
        if self.tau_lim is not None:
            clipped = np.clip(cmd, -self.tau_lim, self.tau_lim)
            sat = bool(np.any(clipped != cmd))
            cmd = clipped
        total = cmd + applied
        for _ in range(self.substeps):
            self.robot.apply_torque(total)
            self.robot.step()
        # external torque in the bound checks: the agent's plus the gravity-compensation error
        ext = measured + self.grav_err * g if self.grav_err else measured
        age = (t if t_now_s is None else t_now_s) - held.t_send_s
        speed_over = float(qd @ qd) > self.vbar * self.vbar
        jl = bool(np.any(q < self.lower - 1e-6) or np.any(q > self.upper + 1e-6))
        # the held sample is used until the next tick: the proof needs age + dt <= dbar
        age_over = age + self.dt > self.dbar_remote * (1 + 1e-9) + 1e-12
        self.counts["saturated"] += sat
        self.counts["speed_over"] += speed_over
        self.counts["joint_limit"] += jl
        self.counts["age_over_dbar"] += age_over
        b = self.buf
        i = b.row(k)
        c = b.cols
        c["q"][i] = q
        c["qd"][i] = qd
        c["qh"][i] = out.q
        c["qhd"][i] = out.qd
        c["tau"][i] = tau
        c["tau_cmd"][i] = cmd
        c["tau_ext"][i] = ext
        c["remote_q"][i] = held.remote.q
        c["M"][i] = self.robot.mass_matrix(q)
        c["age_s"][i] = age
        c["V2"][i] = self.v2.push(out.qd)
        c["saturated"][i] = sat
        c["speed_over"][i] = speed_over
        c["joint_limit"][i] = jl
        c["tau_ext_norm"][i] = float(np.linalg.norm(ext))
        c["overrun"][i] = overrun
        c["period_s"][i] = period_s
        c["hold"][i] = hold
        return out
