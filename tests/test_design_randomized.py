"""The Goal "certified means it holds": designs under random constraints, started at random
within their start_error_max_rad, run in lockstep; no run whose premises held breaks a
certified bound (envelope, V, S_I). A bounded randomized search, marked slow."""

from __future__ import annotations

import numpy as np
import pytest

from teleop.cli.design import scenario_text
from teleop.lab.inproc import run_single
from teleop.net.roles import Site
from teleop.observe.summary import summarize
from teleop.plan import make_plan
from teleop.robot.constants import constants_for
from teleop.scenario import parse_scenario
from teleop.site.engine import Agent
from teleop.theory.design import DesignSpec, design
from teleop.theory.gains import Vec

#: premises of the certificate, counted by the summary (a run breaking one proves nothing)
PREMISES = ("age_over_dbar_ticks", "tau_h_over_bound_ticks", "tau_e_over_bound_ticks",
            "saturated_ticks", "joint_limit_ticks")
BOUNDS = ("envelope_ticks", "V_over_bound_ticks", "outside_S_I_ticks")


class Push:
    """A constant push of the declared norm along a random direction, released at a random
    time: the input bound holds exactly at its edge."""

    def __init__(self, direction: Vec, norm: float, release_s: float) -> None:
        self.tau: Vec = norm * direction / np.linalg.norm(direction)
        self.zero: Vec = np.zeros(len(direction))
        self.release_s = release_s

    def torque(self, t: float, q: Vec, qd: Vec) -> tuple[Vec, Vec]:
        v = self.tau if t < self.release_s else self.zero
        return v, v


@pytest.mark.slow
def test_no_certified_run_breaks_a_bound() -> None:
    rng = np.random.default_rng(20261217)
    k = constants_for("planar2")
    checked = 0
    for _ in range(5):
        # whole periods: the loop's constant delay is dbar less one period, in ticks
        dbar = int(rng.integers(20, 101)) / 1000.0
        drag = float(np.exp(rng.uniform(np.log(5.0), np.log(50.0))))
        R = float(rng.uniform(0.1, 1.0))
        spec = DesignSpec(k, dbar, float(rng.uniform(0.2, 1.0)), float(rng.uniform(0.2, 1.0)),
                          1000.0, float(rng.uniform(2.0, 10.0)), drag_max_nms=drag,
                          start_error_max_rad=R)
        d = design(spec, seed=int(rng.integers(1000)))
        assert d.feasible, spec
        text = scenario_text(d, "planar2")
        for edge in (True, False):  # one start at the edge of the ball, one inside
            u = rng.normal(size=2)
            err = R * (1.0 if edge else rng.random()) * u / np.linalg.norm(u)
            qm = rng.uniform(-0.5, 0.5, 2)
            qs = qm - err
            start = (f"q0_master = [{float(qm[0])!r}, {float(qm[1])!r}]\n"
                     f"q0_slave = [{float(qs[0])!r}, {float(qs[1])!r}]\n")
            plan = make_plan(parse_scenario(text.replace("[robot]\n", "[robot]\n" + start)),
                             constants={"master": k, "slave": k})
            assert plan.cert.feasible and plan.cert.sampled_ok
            agents: dict[Site, Agent] = {
                "master": Push(rng.normal(size=2), spec.tau_h_max, float(rng.uniform(0.2, 1))),
                "slave": Push(rng.normal(size=2), spec.tau_e_max, float(rng.uniform(0.2, 1)))}
            res = run_single(plan, agents=agents, n_ticks=1500)
            v = summarize(res.view, plan)["violations"]
            premises = [p for p in PREMISES if v[p]]
            if plan.cert.sampled_conditional and v["speed_over_bound_ticks"]:
                premises.append("speed")
            if premises:
                continue
            checked += 1
            broken = {b: v[b] for b in BOUNDS if v[b]}
            assert not broken, (spec, start, broken)
    assert checked >= 5  # the search is not vacuous: most runs keep their premises

