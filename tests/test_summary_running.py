"""The running summary (issue 14) against the whole-array one it replaced: the observer keeps
accumulators, not rows, and must say the same. Exact where the summary always was (counts,
maxima, first and last values, the digest); the delay quantiles within the histogram's stated
resolution; rms and means (exactly rounded sums now, numpy's pairwise sums before) to 1e-12."""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np
import pytest

from teleop.lab.inproc import run_single
from teleop.observe.joiner import LiveJoiner
from teleop.observe.running import RESOLUTION
from teleop.observe.summary import (
    SummaryAccumulator,
    _age_over,
    _over_urdf_speed,
    bound_series,
    lyapunov_series,
    summarize,
)
from teleop.observe.telemetry import JointView
from teleop.plan import Plan, make_plan
from teleop.scenario import load_scenario
from tests.helpers import ROOT


def numpy_summary(view: JointView, plan: Plan) -> dict[str, Any]:
    """The formulas of the summary before issue 14, on whole arrays (the reference)."""
    sc, cert, dt = plan.scenario.s, plan.cert, plan.dt_s
    t, err = view.t, view.error_norm()
    rel = sc.operator.release_s
    if rel is not None:
        after = err[t >= rel - 1e-12]
        before = (t >= rel - 1.0 - 1e-12) & (t < rel - 1e-12)
    else:
        after = np.zeros(0)
        before = t >= t[-1] - 1.0 + dt / 2
    steady = err[before] if np.any(before) else err[-1:]
    V = lyapunov_series(view, plan)
    b = bound_series(view, plan)
    m, s = view.master, view.slave
    h = hashlib.sha256()
    for a, dtype in ((m.tick, "<i8"), (m["q"], "<f8"), (s["q"], "<f8")):
        h.update(np.ascontiguousarray(a, dtype=dtype).tobytes())
    ages = {d: r["age_s"] for d, r in (("master_to_slave", s), ("slave_to_master", m))}
    return {
        "ticks": len(t),
        "error": {"max": float(np.max(err)), "rms": float(np.sqrt(np.mean(err ** 2))),
                  "final": float(err[-1]), "initial": float(err[0]),
                  "steady": float(np.max(steady)),
                  "max_after_release": float(np.max(after)) if len(after) else None},
        "violations": {
            "envelope_ticks": int(np.sum(err > b["envelope"] * (1 + 1e-9) + 1e-12)),
            "envelope_tight_ticks": int(np.sum(err ** 2 > cert.w_tight * b["V_bound"]
                                               * (1 + 1e-9) + 1e-12)),
            "outside_S_I_ticks": int(np.sum(err > cert.r_I * (1 + 1e-9) + 1e-12))
            if math.isfinite(cert.r_I) else 0,
            "V_over_bound_ticks": 0 if V is None else int(np.sum(V > b["V_bound"] * (1 + 1e-6)
                                                                 + 1e-12)),
            "age_over_dbar_ticks": int(np.sum(_age_over(m, plan, "slave"))
                                       + np.sum(_age_over(s, plan, "master"))),
            "tau_h_over_bound_ticks": int(np.sum(m["tau_ext_norm"]
                                                 > sc.operator.tau_max_nm * (1 + 1e-9))),
            "tau_e_over_bound_ticks": int(np.sum(s["tau_ext_norm"]
                                                 > sc.environment.tau_max_nm * (1 + 1e-9))),
            "saturated_ticks": int(np.sum(m["saturated"]) + np.sum(s["saturated"])),
            "speed_over_bound_ticks": int(np.sum(m["speed_over"]) + np.sum(s["speed_over"])),
            "joint_limit_ticks": int(np.sum(m["joint_limit"]) + np.sum(s["joint_limit"])),
            "velocity_limit_ticks": int(np.sum(_over_urdf_speed(m, plan))
                                        + np.sum(_over_urdf_speed(s, plan))),
        },
        "torque": {"tau_h_max_norm": float(np.max(m["tau_ext_norm"])),
                   "tau_e_max_norm": float(np.max(s["tau_ext_norm"]))},
        "delay": {d: {"mean_s": float(np.mean(a)), "p99_s": float(np.percentile(a, 99)),
                      "max_s": float(np.max(a))} for d, a in ages.items()},
        "V": None if V is None else {"max": float(np.max(V)),
                                     "max_ratio_to_bound": float(np.max(V / b["V_bound"]))},
        "trajectory_digest": h.hexdigest(),
    }


def streamed(view: JointView, plan: Plan, batch: int, seed: int) -> dict[str, Any]:
    """The summary as the observer makes it: site batches of `batch` ticks in an interleaved
    order (the master up to 3 batches ahead), joined live, accumulated."""
    rng = np.random.default_rng(seed)
    N = len(view.t)
    starts = list(range(0, N, batch))
    order: list[tuple[str, int]] = []
    mi = si = 0
    while mi < len(starts) or si < len(starts):
        if mi < len(starts) and (si >= len(starts) or mi - si < 3 and rng.random() < 0.6):
            order.append(("master", starts[mi]))
            mi += 1
        else:
            order.append(("slave", starts[si]))
            si += 1
    j, acc = LiveJoiner(plan.dt_s), SummaryAccumulator(plan)
    for site, a in order:
        tr = view.master if site == "master" else view.slave
        v = j.add(tr.slice(a, a + batch))
        if v is not None:
            acc.add(v)
    assert j.unmatched == 0
    return acc.summary()


SCENARIOS = ["scenarios/planar2_wall.toml", "scenarios/planar2_jitter_loss.toml",
             "tests/scenarios/ctrl_didi_direct.toml", "tests/scenarios/ctrl_pd.toml"]


@pytest.fixture(scope="module", params=SCENARIOS)
def run(request: pytest.FixtureRequest) -> tuple[JointView, Plan]:
    plan = make_plan(load_scenario(ROOT / request.param, {"run.duration_s": 1.5}))
    return run_single(plan).view, plan


@pytest.mark.parametrize("batch", [1, 37, 250])
def test_running_summary_equals_the_whole_array_one(run: tuple[JointView, Plan],
                                                    batch: int) -> None:
    view, plan = run
    ref = numpy_summary(view, plan)
    got = streamed(view, plan, batch, seed=batch)
    assert got["ticks"] == ref["ticks"]
    assert got["trajectory_digest"] == ref["trajectory_digest"]
    for k in ("max", "final", "initial", "steady", "max_after_release"):
        assert got["error"][k] == ref["error"][k], k
    assert got["error"]["rms"] == pytest.approx(ref["error"]["rms"], rel=1e-12)
    for k, v in ref["violations"].items():
        assert got["violations"][k] == v, k
    for k, v in ref["torque"].items():
        assert got["torque"][k] == v, k
    if ref["V"] is not None:
        assert got["V"] == ref["V"]
    for d, st in ref["delay"].items():
        assert got["delay"][d]["max_s"] == st["max_s"]
        assert got["delay"][d]["mean_s"] == pytest.approx(st["mean_s"], rel=1e-12)
        assert abs(got["delay"][d]["p99_s"] - st["p99_s"]) <= RESOLUTION * st["p99_s"]


def test_summaries_of_different_batchings_agree_exactly(run: tuple[JointView, Plan]) -> None:
    """Exactly rounded sums: the live summary and one from a recording (other batches) agree
    to the last bit."""
    view, plan = run
    a, b = streamed(view, plan, 13, 1), streamed(view, plan, 400, 2)
    assert a == b == summarize(view, plan)


def test_accumulator_refuses_ticks_out_of_order(run: tuple[JointView, Plan]) -> None:
    view, plan = run
    acc = SummaryAccumulator(plan)
    acc.add(JointView(view.master.slice(10, 20), view.slave.slice(10, 20), view.dt_s, 0))
    with pytest.raises(ValueError, match="after tick 19"):
        acc.add(JointView(view.master.slice(5, 8), view.slave.slice(5, 8), view.dt_s, 0))


def test_what_waits_in_the_joiner_is_bounded() -> None:
    """A site whose peer stops sending: its ticks wait at most MAX_AHEAD_S, then are counted."""
    from teleop.observe import joiner as jmod
    from tests import synthetic

    j = jmod.LiveJoiner(1e-3)
    j._max_held = 500  # the same rule at a test's scale
    for a in range(0, 5000, 100):
        j.add(synthetic.trace("master", range(a, a + 100)))
    assert j.held == 500 and j.unmatched == 5000
    v = j.add(synthetic.trace("slave", range(4600, 4700)))
    assert v is not None and list(v.master.tick) == list(range(4600, 4700))
    assert j.unmatched == 4900  # ticks 0-4599 dropped, 4700-4999 waiting


class _Box:
    def __init__(self, msgs: list[bytes]) -> None:
        self.msgs = msgs

    def drain(self) -> list[bytes]:
        out, self.msgs = self.msgs, []
        return out


def test_a_backlog_of_both_sites_is_joined_in_tick_order() -> None:
    """An observer slower than the run finds many batches of both sites queued at once: it
    joins them in tick order, so no site's ticks wait longer than the joiner holds them (the
    soak's 10-minute wall run lost 37 % of its telemetry before this)."""
    from teleop.observe.collect import Collector
    from teleop.observe.telemetry import encode_tele
    from tests import synthetic

    plan = make_plan(load_scenario(ROOT / "scenarios" / "demo.toml", {"run.duration_s": 3.0}))
    col = Collector.__new__(Collector)  # the real poll, without a Zenoh session
    col.run, col.token, col.plan, col.rec, col.keep_rows = "r", "t", plan, None, False
    col.joiner, col.acc = LiveJoiner(plan.dt_s), SummaryAccumulator(plan)
    col.joiner._max_held = 500  # the joiner's rule at a test's scale: 3000 ticks queued
    col.finals, col.last_tick, col.net = {}, {"master": -1, "slave": -1}, {}
    col.tele = {s: _Box([encode_tele(run="r", token="t", site=s,  # type: ignore[arg-type]
                                     trace=synthetic.trace(s, range(a, a + 100)))
                         for a in range(0, 3000, 100)]) for s in ("master", "slave")}
    col.poll()
    assert col.acc.n == 3000 and col.joiner.unmatched == 0
