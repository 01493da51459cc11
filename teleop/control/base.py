"""One interface for every controller a site can run.

A controller is pure: ``step(state, obs, remote) -> (torque, new_state)`` with numpy only.
At tick k a site calls ``outgoing(state, obs)`` for the sample it publishes (the proxy's position
and velocity for ``didi``, the robot's for the others), then ``step``. ``remote`` is the newest
received sample of the other site, as held at this tick.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from teleop.control.proxy import Proxy, ProxyState
from teleop.net.roles import Site
from teleop.theory.gains import Gains, SiteGains, Vec

CONTROLLER_TYPES = ("didi", "didi-direct", "p+d", "pd+d")


@dataclass(frozen=True)
class Observation:
    """The robot as read at the start of a tick."""

    q: Vec
    qd: Vec


@dataclass(frozen=True)
class Remote:
    """The other site's sample in use: a position and a velocity (what the wire carries)."""

    q: Vec
    qd: Vec


class Controller(Protocol):
    kind: str
    sends: str  # "proxy" or "robot": whose state crosses the network

    def initial_state(self, q0: Vec) -> Any: ...

    def outgoing(self, state: Any, obs: Observation) -> Remote: ...

    def step(self, state: Any, obs: Observation, remote: Remote) -> tuple[Vec, Any]: ...


class Didi:
    """Dynamic interconnection and damping injection with a proxy (eq. 28, 32, 34)."""

    kind = "didi"
    sends = "proxy"

    def __init__(self, g: Gains, site: Site, c: float, dt_s: float) -> None:
        sg = g.site(site)
        self.sigma = g.sigma
        self.c = c
        self._sigma_c = self.sigma * self.c  # evaluated first in K's expression, as written
        self.P, self.D, self.K0 = sg.P, sg.D, sg.K0
        self.proxy = Proxy(M_hat=sg.M_hat, K_hat=sg.K_hat, D_hat=g.D_hat, P=sg.P,
                           P_hat=g.P_hat, sigma_hat=g.sigma_hat, dt_s=dt_s)
        # per-joint (K0, P, D) as Python floats for `step_lists`
        self._gains_l = list(zip(np.asarray(sg.K0, float).tolist(),
                                 np.asarray(sg.P, float).tolist(),
                                 np.asarray(sg.D, float).tolist(), strict=True))

    def initial_state(self, q0: Vec) -> ProxyState:
        # default start: the proxy on its robot, at rest
        return ProxyState(np.array(q0, float), np.zeros(len(q0)))

    def outgoing(self, state: ProxyState, obs: Observation) -> Remote:
        return Remote(state.qh, state.qhd)

    def step(self, state: ProxyState, obs: Observation,
             remote: Remote) -> tuple[Vec, ProxyState]:
        q, qd = obs.q, obs.qd
        e = q - state.qh
        s = qd + self.sigma * e  # eq. 32
        K = self.K0 + self._sigma_c * float(qd.dot(qd))  # K_i(q') = K0 + sigma c ||q'||^2 I
        tau = -K * s - self.P * e - self.D * qd  # eq. 34
        # only the received proxy *position* enters (eq. 28)
        return tau, self.proxy.step(state, q, remote.q)

    def step_lists(self, qh: list[float], qhd: list[float], q: list[float], qd: list[float],
                   qd2: float, qh_remote: list[float]
                   ) -> tuple[list[float], list[float], list[float]]:
        """``step`` on lists of floats, for a site's tick: ``(tau, qh+, qhd+)``.

        The same operations in the same order on the same doubles, so bit-identical to
        ``step``. ``qd2 = float(qd.dot(qd))`` comes from the caller: a numpy dot may sum in
        another order (or fuse) than a Python loop, so the caller takes it from numpy as
        ``step`` does."""
        sig = self.sigma
        kd = self._sigma_c * qd2
        tau: list[float] = []
        nqh: list[float] = []
        nqhd: list[float] = []
        # one loop for the law and the proxy's step (`Proxy.step` per joint, its terms summed
        # in the same order): a third of the cost of three comprehensions at n = 2..7
        for (k0, p, d), (a0, a1, a2, a3, b0, b1, b2, b3), x, v, h, hd, r in zip(
                self._gains_l, self.proxy.rows, q, qd, qh, qhd, qh_remote, strict=True):
            e = x - h
            tau.append(-(k0 + kd) * (v + sig * e) - p * e - d * v)  # eq. 32, 34
            nqh.append(a0 * h + a1 * hd + a2 * x + a3 * r)  # eq. 28, exact ZOH
            nqhd.append(b0 * h + b1 * hd + b2 * x + b3 * r)
        return tau, nqh, nqhd


class DidiDirect:
    """Eq. 7 and 10: DIDI without proxies, robots coupled directly (Theorem 1, no delay)."""

    kind = "didi-direct"
    sends = "robot"

    def __init__(self, g: Gains, site: Site, c: float, dt_s: float) -> None:
        sg = g.site(site)
        self.sigma, self.c = g.sigma, c
        self._sigma_c = self.sigma * self.c
        self.P, self.D, self.K0 = sg.P, sg.D, sg.K0

    def initial_state(self, q0: Vec) -> None:
        return None

    def outgoing(self, state: None, obs: Observation) -> Remote:
        return Remote(obs.q, obs.qd)

    def step(self, state: None, obs: Observation, remote: Remote) -> tuple[Vec, None]:
        q, qd = obs.q, obs.qd
        e = q - remote.q
        s = qd + self.sigma * e  # eq. 7
        K = self.K0 + self._sigma_c * float(qd.dot(qd))
        return -K * s - self.P * e - self.D * qd, None  # eq. 10


class PD:
    """P+d (Nuno et al. 2008): tau_i = -P (q_i - q_jd) - D_i q_i'."""

    kind = "p+d"
    sends = "robot"

    def __init__(self, g: Gains, site: Site, c: float, dt_s: float) -> None:
        sg: SiteGains = g.site(site)
        self.P, self.D = sg.P, sg.D

    def initial_state(self, q0: Vec) -> None:
        return None

    def outgoing(self, state: None, obs: Observation) -> Remote:
        return Remote(obs.q, obs.qd)

    def step(self, state: None, obs: Observation, remote: Remote) -> tuple[Vec, None]:
        return -self.P * (obs.q - remote.q) - self.D * obs.qd, None


class PDD:
    """PD+d (Lee and Spong 2006): -K_v (q_i' - q_jd') - (K_p + P_eps)(q_i - q_jd) - D_i q_i'."""

    kind = "pd+d"
    sends = "robot"

    def __init__(self, g: Gains, site: Site, c: float, dt_s: float) -> None:
        sg = g.site(site)
        self.K_v, self.Kp_eps, self.D = sg.K_v, sg.K_p + sg.P_eps, sg.D

    def initial_state(self, q0: Vec) -> None:
        return None

    def outgoing(self, state: None, obs: Observation) -> Remote:
        return Remote(obs.q, obs.qd)

    def step(self, state: None, obs: Observation, remote: Remote) -> tuple[Vec, None]:
        tau = -self.K_v * (obs.qd - remote.qd) - self.Kp_eps * (obs.q - remote.q) \
            - self.D * obs.qd
        return tau, None


_TYPES: dict[str, type[Didi] | type[DidiDirect] | type[PD] | type[PDD]] = {
    "didi": Didi, "didi-direct": DidiDirect, "p+d": PD, "pd+d": PDD,
}


def make_controller(g: Gains, site: Site, c: float, dt_s: float) -> Controller:
    """The controller of ``g.type`` for one site; ``c`` is that robot's Christoffel bound.

    ``g`` must be resolved (K0 filled in, see ``teleop.theory.certificate.default_K0``).
    """
    return _TYPES[g.type](g, site, c, dt_s)
