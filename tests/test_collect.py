"""``teleop.observe.collect`` (the pure parts: the summary's network and timing sections from the
sites' final reports and the middleman's stats, the live summary) and ``teleop.observe.joiner``
(both sites' batches joined by tick as they arrive). The Collector on Zenoh is exercised by the
multi-process tests."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import synthetic
from recorded import demo_plan

from teleop.observe.collect import live_summary, network_of, timing_of
from teleop.observe.joiner import LiveJoiner
from teleop.plan import Plan


@pytest.fixture(scope="module")
def plan() -> Plan:
    return demo_plan()


def _finals(complete: bool = True) -> dict[str, dict[str, Any]]:
    return {
        "master": {"ticks": 1000, "complete": complete, "rejected": {"stale": 2},
                   "period_p50_s": 1e-3, "overruns": 1, "hold_ticks": 7,
                   "hold_events": [[10, "peer lost"]]},
        "slave": {"ticks": 998, "complete": True, "rejected": {"bad_token": 1, "stale": 1},
                  "period_p50_s": 1.1e-3},
    }


NETSTATS = {"master_to_slave": {"delivered": 990, "lost": 10, "duplicated": 3, "reordered": 0,
                                "rejected": {"stale": 4}, "delay_s": {"p50": 0.02},
                                "lateness_s": None}}


def test_network_of() -> None:
    net = network_of(_finals(), NETSTATS)
    m2s, s2m = net["master_to_slave"], net["slave_to_master"]
    assert m2s["sent"] == 1000 and m2s["delivered"] == 990 and m2s["lost"] == 10
    # what the middleman rejected and what the receiving site (the slave) rejected
    assert m2s["rejected_by_reason"] == {"stale": 5, "bad_token": 1} and m2s["rejected"] == 6
    assert m2s["added_delay_s"] == {"p50": 0.02}
    # no middleman stats that way: only what the sites said
    assert s2m["sent"] == 998 and s2m["delivered"] is None
    assert s2m["rejected_by_reason"] == {"stale": 2} and s2m["rejected"] == 2
    assert network_of({}, {})["master_to_slave"]["sent"] == 0


def test_timing_of() -> None:
    t = timing_of(_finals(), sim_s=2.0, wall_time_s=4.0)
    assert t["wall_time_s"] == 4.0 and t["realtime_factor"] == 0.5
    assert t["master"]["period_p50_s"] == 1e-3 and t["master"]["overruns"] == 1
    assert t["slave"]["overruns"] is None  # not reported: said as such
    assert timing_of({}, 1.0, 0.0)["realtime_factor"] is None


def test_live_summary(plan: Plan) -> None:
    v = synthetic.view(1000)
    s = live_summary(plan, v, _finals(), NETSTATS, wall_time_s=2.0)
    assert s["complete"] and s["sites_complete"] and s["telemetry_missing_ticks"] == 0
    assert s["safe_hold"] == {"master": {"ticks": 7, "events": [[10, "peer lost"]]},
                              "slave": {"ticks": 0, "events": []}}
    assert s["network"] == network_of(_finals(), NETSTATS)
    assert s["timing"]["realtime_factor"] == pytest.approx(0.5)
    bad = live_summary(plan, v, _finals(complete=False), NETSTATS, wall_time_s=2.0)
    assert not bad["sites_complete"] and not bad["complete"]
    assert not live_summary(plan, synthetic.view(990), _finals(), NETSTATS, 2.0)["complete"]


def test_joiner_any_order_master_ahead() -> None:
    """The master runs 300 ticks ahead; each joined view is the ticks both sites have now,
    every tick exactly once, and nothing is left unmatched at the end."""
    m = synthetic.trace("master", range(1000), q=np.arange(1000)[:, None] * [1.0, 0.0])
    s = synthetic.trace("slave", range(1000))
    order = [(m, a) for a in range(0, 300, 100)]
    for a in range(0, 1000, 100):
        order.append((s, a))
        if a + 300 < 1000:
            order.append((m, a + 300))
    j = LiveJoiner(1e-3)
    joined: list[int] = []
    for tr, a in order:
        v = j.add(tr.slice(a, a + 100))
        if v is not None:
            assert np.array_equal(v.master.tick, v.slave.tick) and v.missing_ticks == 0
            assert np.array_equal(v.master["q"][:, 0], v.master.tick.astype(float))
            joined += list(v.master.tick)
    assert joined == list(range(1000)) and j.unmatched == 0


def test_joiner_holds_what_one_site_lacks() -> None:
    j = LiveJoiner(1e-3)
    assert j.add(synthetic.trace("master", range(0, 10))) is None  # no slave yet
    assert j.add(synthetic.trace("master", range(0, 0))) is None  # an empty batch
    v = j.add(synthetic.trace("slave", range(5, 8)))
    assert v is not None and list(v.master.tick) == [5, 6, 7]
    assert j.unmatched == 7  # ticks 0-4 and 8-9 of the master wait
    assert j.add(synthetic.trace("slave", range(20, 22))) is None  # nothing in common yet
    assert j.unmatched == 9
