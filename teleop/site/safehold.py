"""Safe hold (wall clock): decouple and damp the robot when the link goes quiet, re-couple smoothly.

The peer counts as lost when the remote sample in use is older than ``run.peer_timeout_s`` or
when the middleman's or the other site's liveliness token is gone. Then the site's proxy is
decoupled from the remote one (its remote input is its own position) and the robot is damped to
rest. When samples flow again the controller's torque is ramped back in over ``run.recouple_s``:
the proxy state is continuous, so re-coupling makes no torque jump.
"""

from __future__ import annotations

from collections.abc import Callable, Container
from typing import Any, Protocol

from teleop.plan import Plan
from teleop.site.engine import Held, SiteEngine


class PeerStatus(Protocol):
    """The liveliness tokens seen and then gone (``teleop.net.link.PeerWatch``)."""

    @property
    def lost(self) -> Container[str]: ...


class SafeHold:
    def __init__(self, plan: Plan, eng: SiteEngine, watch: PeerStatus, peer_keys: list[str],
                 say: Callable[[str], None]) -> None:
        run = plan.scenario.s.run
        self.timeout = run.peer_timeout_s
        self.ramp_ticks = max(1, round(run.recouple_s / plan.dt_s))
        self.eng, self.watch, self.peer_keys, self.say = eng, watch, peer_keys, say
        self.holding = False
        self.since = 0
        self.recovered_at: int | None = None
        self.events: list[dict[str, Any]] = []
        self.ticks = 0

    def check(self, k: int, t_now: float, held: Held) -> tuple[float, Held]:
        """``(coupling, remote input)`` for tick k: 1 and ``held`` while the link is fine; 0
        and the decoupled input during a hold; a ramp from 0 to 1 after it."""
        age = t_now - held.t_send_s
        lost = [key.rsplit("/", 1)[-1] for key in self.peer_keys if key in self.watch.lost]
        ok = age <= self.timeout and not lost
        if not ok and not self.holding:
            why = f"lost {', '.join(lost)}" if lost else f"remote sample {age:.3f} s old"
            self.say(f"safe hold at tick {k}: {why}")
            self.events.append({"tick": k, "event": "hold", "reason": why})
            self.holding, self.since, self.recovered_at = True, k, None
        elif ok and self.holding:
            self.say(f"re-coupled at tick {k} after {(k - self.since) * self.eng.dt:.3f} s")
            self.events.append({"tick": k, "event": "recouple"})
            self.holding, self.recovered_at = False, k
        if self.holding:
            self.ticks += 1
            return 0.0, self.eng.decoupled_remote(held)
        if self.recovered_at is not None:
            c = (k - self.recovered_at) / self.ramp_ticks
            if c < 1.0:
                return c, held
            self.recovered_at = None
        return 1.0, held
