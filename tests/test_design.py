"""``teleop design``: the optimum certifies, runs inside its envelope, and no search beats it."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.optimize import differential_evolution

from teleop.cli.main import main
from teleop.lab.inproc import run_single
from teleop.net.roles import Site
from teleop.observe.summary import summarize
from teleop.plan import make_plan
from teleop.robot.constants import constants_for
from teleop.scenario import load_scenario
from teleop.site.engine import Agent
from teleop.theory.certificate import certify
from teleop.theory.design import (
    MARGIN_CONDITIONS,
    PARAM_NAMES,
    DesignSpec,
    best_r_A,
    certificate_inputs,
    design,
    evaluate,
    gains_from_scalars,
    relaxation,
)
from teleop.theory.gains import Vec

TARGET = 1e-3  # rad: planar2 reaches it a little below 1 kHz
ARGS = ["--robot", "planar2", "--delay-max", "0.05", "--tau-h", "1", "--tau-e", "1",
        "--rate", "1000", "--qdot-max", "2"]


@pytest.fixture(scope="module")
def spec() -> DesignSpec:
    return DesignSpec(constants_for("planar2"), 0.05, 1.0, 1.0, 1000.0, 2.0)


@pytest.fixture(scope="module")
def designed(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    """The CLI's design of the brief's planar2 case, as JSON, and the scenario it wrote."""
    out = tmp_path_factory.mktemp("design") / "designed.toml"
    cap = _Capture()
    with cap:
        code = main(["design", *ARGS, "--target-r-a", str(TARGET), "--json", "--out", str(out)])
    assert code == 0
    return json.loads(cap.text), out


class _Capture:
    """Capture print() output (the JSON) without pytest's capsys, for a module fixture."""

    def __enter__(self) -> _Capture:
        import contextlib
        import io

        self._buf = io.StringIO()
        self._cm = contextlib.redirect_stdout(self._buf)
        self._cm.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._cm.__exit__(None, None, None)
        self.text = self._buf.getvalue()


def _column(g: dict[str, float]) -> np.ndarray:
    return np.array([[g[k]] for k in PARAM_NAMES])


# --------------------------------------------------------------------------------------------

def test_evaluate_matches_certify(spec: DesignSpec) -> None:
    """The vectorised closed forms (margins, delta, kappa, sampled, r_A) are certify()'s."""
    rng = np.random.default_rng(3)
    X = np.exp(rng.uniform(np.log(1e-3), np.log(1e3), size=(len(PARAM_NAMES), 60)))
    ev = evaluate(spec, X)
    names = {"Pbar": "Pbar_m", "W": "W", "Ktil": "Ktil_m", "Dbar": "Dbar_m", "Dtil": "Dtil_m"}
    for i in range(X.shape[1]):
        g = dict(zip(PARAM_NAMES, X[:, i], strict=True))
        cert = certify(gains_from_scalars(g, 2), certificate_inputs(spec, 2))
        for k, ck in names.items():
            c = cert.conditions[ck]
            assert ev.margins[k][i] == pytest.approx(c.margin, rel=1e-9, abs=1e-12 * c.scale)
            assert ev.scales[k][i] == pytest.approx(c.scale, rel=1e-12)
            assert cert.conditions[ck.replace("_m", "_s")].margin == pytest.approx(c.margin)
        assert cert.conditions["Kbar_m"].holds  # K0 at its default minimum
        if math.isfinite(cert.delta):
            assert ev.delta[i] == pytest.approx(cert.delta, rel=1e-7, abs=1e-9 * abs(g["sigma"]))
        assert ev.sampled[i] == pytest.approx(cert.sampled["master"].value, rel=1e-12)
        if cert.kappa > 0:
            assert ev.r_A[i] == pytest.approx(cert.r_A, rel=1e-7)


def test_designed_scenario_certifies(designed: tuple[dict[str, Any], Path],
                                     spec: DesignSpec) -> None:
    d, path = designed
    assert d["feasible"] and d["r_A"] > 0
    assert main(["certify", str(path)]) == 0  # what the lead will run
    plan = make_plan(load_scenario(path))
    cert = plan.cert
    assert cert.feasible and cert.sampled_ok
    assert cert.r_A == pytest.approx(d["r_A"], rel=1e-12)
    for name, c in cert.conditions.items():  # every margin but Kbar's (K0 = its minimum)
        if not name.startswith("Kbar"):
            assert c.margin >= spec.margin * c.scale, name
    for s in cert.sampled.values():
        assert s.value <= spec.sampled_limit
    # psi = gamma = kappa (step 2 of the method) and the supremum bounds the design
    g = d["gains"]
    assert g["psi"] == g["gamma"] == pytest.approx(cert.kappa, rel=1e-9)
    assert d["r_A_supremum"] <= d["r_A"] <= d["r_A_supremum"] * (1 + spec.eps)
    # the brief's JSON keys
    for key in ("r_I", "kappa", "omega", "p_prime", "sampled", "min_rate_hz"):
        assert key in d


def test_loop_stays_inside_envelope(designed: tuple[dict[str, Any], Path]) -> None:
    """1 kHz, both agents pushing with the declared norms, released at 1 s."""
    d, path = designed
    plan = make_plan(load_scenario(path))
    n = plan.n

    class Push:
        def __init__(self, direction: Vec, norm: float, release_s: float) -> None:
            self.tau: Vec = norm * direction / np.linalg.norm(direction)
            self.zero: Vec = np.zeros(n)
            self.release_s = release_s

        def torque(self, t: float, q: Vec, qd: Vec) -> tuple[Vec, Vec]:
            v = self.tau if t < self.release_s else self.zero
            return v, v

    agents: dict[Site, Agent] = {"master": Push(np.array([1.0, 0.6]), d["tau_h_max_nm"], 1.0),
              "slave": Push(np.array([-0.3, 1.0]), d["tau_e_max_nm"], 0.5)}
    res = run_single(plan, agents=agents, n_ticks=2000)
    s = summarize(res.view, plan)
    v = s["violations"]
    assert v["envelope_ticks"] == 0
    assert v["V_over_bound_ticks"] == 0
    assert v["outside_S_I_ticks"] == 0
    assert v["tau_h_over_bound_ticks"] == 0 and v["tau_e_over_bound_ticks"] == 0
    assert v["speed_over_bound_ticks"] == 0 and v["saturated_ticks"] == 0
    assert 0 < s["error"]["max"] <= d["r_I"]


def test_no_independent_search_beats_it(designed: tuple[dict[str, Any], Path],
                                        spec: DesignSpec) -> None:
    """A different global search over all 15 raw parameters (log-uniform over 1e-9..1e9, none
    of the design's reductions, constraints as penalties) ends within 1e-3 of the design; no
    feasible point it or a random local search visits goes below the supremum."""
    d, _ = designed
    mine, sup = d["r_A"], d["r_A_supremum"]
    best_seen = math.inf

    def fun(lx: np.ndarray) -> np.ndarray:
        nonlocal best_seen
        ev = evaluate(spec, np.exp(lx))
        bad = ev.relative_violation(spec)
        ok = ev.ok(spec)
        if np.any(ok):
            best_seen = min(best_seen, float(np.min(ev.r_A[ok])))
        return np.where(bad > 0, 1e3 + bad, -np.log(np.where(ev.J > 0, ev.J, 1e-300)))

    bounds = [(math.log(1e-9), math.log(1e9))] * len(PARAM_NAMES)
    r = differential_evolution(fun, bounds, seed=11, popsize=15, maxiter=1500, tol=1e-12,
                               polish=False, vectorized=True, updating="deferred", init="sobol")
    ev = evaluate(spec, np.exp(r.x)[:, None])
    assert bool(ev.ok(spec)[0])
    theirs = float(ev.r_A[0])
    assert mine <= theirs * (1 + 1e-3)
    assert best_seen >= sup * (1 - 1e-9)
    # random local search around the design: feasible neighbours never beat the supremum
    rng = np.random.default_rng(5)
    X = _column(d["gains"]) * np.exp(rng.normal(0.0, 0.05, size=(len(PARAM_NAMES), 100_000)))
    evn = evaluate(spec, X)
    ok = evn.ok(spec)
    assert np.count_nonzero(ok) > 100
    assert float(np.min(evn.r_A[ok])) >= sup * (1 - 1e-9)


def test_relaxation_is_global(spec: DesignSpec) -> None:
    """Stage 1 against a dense random search of its four variables and other DE seeds."""
    from teleop.theory.design import problem, relax

    rx = relaxation(spec)
    inner = replace(spec, margin=spec.margin / problem._SAFETY,
                    sampled_margin=spec.sampled_margin / problem._SAFETY)
    b = np.array(relax._relax_bounds(inner))
    rng = np.random.default_rng(0)
    best = -math.inf
    for _ in range(4):
        y = b[:, :1] + (b[:, 1:] - b[:, :1]) * rng.random((4, 250_000))
        f, c = relax._relax_eval(inner, y)
        feas = np.all(c >= 0, axis=0)
        best = max(best, float(np.exp(-np.min(f[feas]))))
    assert best <= rx.J * (1 + 1e-9)
    assert relaxation(spec, seed=7).J == pytest.approx(rx.J, rel=1e-7)


def test_min_rate_reaches_target(designed: tuple[dict[str, Any], Path],
                                 spec: DesignSpec) -> None:
    d, _ = designed
    rate = d["min_rate_hz"]
    assert d["target_met"] == (d["r_A"] <= TARGET)
    assert 100 < rate < 1000
    assert best_r_A(spec.at_rate(rate)) * (1 + spec.eps) <= TARGET
    assert best_r_A(spec.at_rate(rate * 0.999)) * (1 + spec.eps) > TARGET
    at = design(spec.at_rate(rate))
    assert at.feasible and at.r_A <= TARGET


def test_infeasible_names_the_binding_condition(capsys: pytest.CaptureFixture[str]) -> None:
    # at 1 Hz even the smallest P that Pbar admits (c/4) breaks the sampled loop
    code = main(["design", "--robot", "planar2", "--delay-max", "2", "--tau-h", "1",
                 "--tau-e", "1", "--rate", "1", "--qdot-max", "2", "--json"])
    assert code == 1
    d = json.loads(capsys.readouterr().out)
    assert d["feasible"] is False and d["r_A"] is None
    assert "Pbar_m" in d["binding"] and "sampled" in d["binding"]
    assert d["message"].startswith("infeasible")


def test_torque_limit_is_a_constraint(spec: DesignSpec) -> None:
    from teleop.theory.design import problem

    tight = design(replace(spec, torque_max_nm=5.0))
    assert not tight.feasible and tight.binding == ["torque"]
    assert "infeasible" in tight.message and "N m" in tight.message
    ok = design(replace(spec, torque_max_nm=35.0))
    assert ok.feasible and any("torque" in b for b in ok.binding)
    g = ok.gains
    rb = problem._robot_side(ok.spec, np.array(g["sigma"]), np.array(g["P"]), np.array(g["mu"]),
                         np.array(g["psi"]), g["sigma_hat"] / g["zeta"])
    assert float(rb.torque) <= 35.0
    cert = certify(ok.to_gains(2), certificate_inputs(ok.spec, 2))
    assert cert.feasible and cert.sampled_ok
    assert ok.r_A > design(spec).r_A  # the limit costs something


@pytest.mark.parametrize("extra, needle", [
    (["--delay-max", "0.0005"], "--delay-max"),
    (["--rate", "0"], "--rate"),
    (["--tau-h", "0", "--tau-e", "0"], "both 0"),
    (["--robot", "no_such_robot"], "no_such_robot"),
    (["--eps", "0.7"], "--eps"),
])
def test_bad_arguments_exit_2(extra: list[str], needle: str,
                              capsys: pytest.CaptureFixture[str]) -> None:
    args = list(ARGS)
    for i in range(0, len(extra), 2):
        if extra[i] in args:
            args[args.index(extra[i]) + 1] = extra[i + 1]
        else:
            args += extra[i:i + 2]
    assert main(["design", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_margin_conditions_listed() -> None:
    assert set(MARGIN_CONDITIONS) == {"Pbar", "W", "Ktil", "Dbar", "Dtil"}
