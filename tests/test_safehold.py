"""SafeHold: when the site decouples, what it feeds the controller, and the re-coupling ramp."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from teleop.control.base import Remote
from teleop.site.engine import Held
from teleop.site.safehold import SafeHold

DT = 1e-3
TIMEOUT_S = 0.05
RECOUPLE_S = 0.004  # 4 ticks


class FakeEngine:
    dt = DT

    def __init__(self) -> None:
        self.own = Remote([0.5, -0.5], [0.0, 0.0])

    def decoupled_remote(self, last: Held) -> Held:
        return Held(last.seq, last.t_send_s, self.own)


def guard(lost: set[str] | None = None) -> tuple[SafeHold, FakeEngine, set[str], list[str]]:
    run = SimpleNamespace(peer_timeout_s=TIMEOUT_S, recouple_s=RECOUPLE_S)
    plan: Any = SimpleNamespace(scenario=SimpleNamespace(s=SimpleNamespace(run=run)), dt_s=DT)
    eng: Any = FakeEngine()
    lost = set() if lost is None else lost
    said: list[str] = []
    keys = ["teleop/r/alive/netem", "teleop/r/alive/slave"]
    return SafeHold(plan, eng, SimpleNamespace(lost=lost), keys, said.append), eng, lost, said


def fresh(t: float) -> Held:
    return Held(round(t / DT), t - 0.01, Remote([1.0, 1.0], [0.0, 0.0]))


def test_fresh_samples_pass_through_fully_coupled() -> None:
    g, _, _, said = guard()
    for k in range(100):
        h = fresh(k * DT)
        assert g.check(k, k * DT, h) == (1.0, h)
    assert g.events == [] and g.ticks == 0 and said == []


def test_a_stale_sample_decouples_then_recovery_ramps_the_coupling_back() -> None:
    g, eng, _, said = guard()
    stale = Held(3, 0.0, Remote([1.0, 1.0], [0.0, 0.0]))
    t = TIMEOUT_S + 0.01  # the sample in use is 60 ms old
    c, h = g.check(60, t, stale)
    assert c == 0.0 and h.remote is eng.own and h.seq == 3 and h.t_send_s == 0.0
    c, h = g.check(61, t + DT, stale)
    assert c == 0.0 and g.ticks == 2
    assert g.events[0]["event"] == "hold" and "s old" in g.events[0]["reason"]
    # samples flow again: coupling 0, 1/4, 2/4, 3/4, then 1 and stays there
    cs = [g.check(k, k * DT, fresh(k * DT))[0] for k in range(62, 68)]
    assert cs == [0.0, 0.25, 0.5, 0.75, 1.0, 1.0]
    assert [e["event"] for e in g.events] == ["hold", "recouple"] and g.ticks == 2
    assert len(said) == 2


def test_a_lost_peer_token_decouples_even_with_fresh_samples() -> None:
    g, eng, lost, _ = guard()
    lost.add("teleop/r/alive/netem")
    c, h = g.check(10, 10 * DT, fresh(10 * DT))
    assert c == 0.0 and h.remote is eng.own
    assert g.events[0]["reason"] == "lost netem"
    lost.clear()
    assert g.check(11, 11 * DT, fresh(11 * DT))[0] == 0.0  # start of the ramp
    assert g.events[-1] == {"tick": 11, "event": "recouple"}
