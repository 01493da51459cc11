"""``teleop design --drag-max``: one drag formula, the limit met, and no independent search
over the raw gains beating the design by more than 10 % (issue 11, Goals)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import differential_evolution

from teleop.cli.main import main
from teleop.robot.constants import constants_for
from teleop.theory import linear
from teleop.theory.certificate import certify
from teleop.theory.design import (
    PARAM_NAMES,
    DesignSpec,
    certificate_inputs,
    design,
    evaluate,
    gains_from_scalars,
)
from teleop.theory.gains import Gains, SiteGains

DRAG = 10.0  # N m s/rad: a drag a hand can push (issue 11, item 7)


@pytest.fixture(scope="module")
def spec() -> DesignSpec:
    """The Goal's case: planar2, dbar 0.1 s, unit agent bounds, 1 kHz, qdot_max 1 rad/s."""
    return DesignSpec(constants_for("planar2"), 0.1, 1.0, 1.0, 1000.0, 1.0, drag_max_nms=DRAG)


def _as_joints(X: np.ndarray) -> Gains:
    """Designs (columns of ``X``, rows PARAM_NAMES) as the joints of one ``Gains``: the drag of
    ``linear.drag_per_joint`` is per joint and elementwise, so each joint is one design."""
    p = dict(zip(PARAM_NAMES, X, strict=True))
    S = X.shape[1]
    lam2 = constants_for("planar2").lambda2
    K0 = p["sigma"] * lam2 + p["omega"] + p["psi"] * lam2 / 2.0  # its default minimum
    site = SiteGains(P=p["P"], D=p["D"], K0=K0, K_hat=p["K_hat"], M_hat=p["M_hat"], Q=p["Q"],
                     mu=0.0, zeta=0.0, omega=0.0)
    return Gains(type="didi", n=S, sigma=p["sigma"], sigma_hat=p["sigma_hat"],  # type: ignore
                 P_hat=p["P_hat"], D_hat=p["D_hat"], gamma=0.0, nu=0.0, psi=0.0, kappa=0.0,
                 master=site, slave=site)


def independent_search(spec: DesignSpec, *, seed: int) -> tuple[float, dict[str, float]]:
    """Best r_A a global search over the 15 raw gains finds (log-uniform 1e-6..1e6, none of
    the design's reductions, violations as penalties): Theorem 2 and the sampled loop by
    ``evaluate`` (checked against ``certify``), the drag by ``linear.drag_per_joint``."""
    assert spec.drag_max_nms is not None
    dmax = spec.drag_max_nms

    def fun(lx: np.ndarray) -> np.ndarray:
        X = np.exp(lx)
        ev = evaluate(spec, X)
        with np.errstate(all="ignore"):
            drag = linear.drag_per_joint(_as_joints(X), spec.dbar_s, spec.dbar_s)
            bad = ev.relative_violation(replace(spec, drag_max_nms=None)) \
                + np.nan_to_num(np.maximum(np.log(drag / dmax), 0.0), nan=1e6, posinf=1e6)
        return np.where(bad > 0, 1e3 + bad, -np.log(np.where(ev.J > 0, ev.J, 1e-300)))

    bounds = [(math.log(1e-6), math.log(1e6))] * len(PARAM_NAMES)
    r = differential_evolution(fun, bounds, seed=seed, popsize=15, maxiter=2000, tol=1e-12,
                               polish=False, vectorized=True, updating="deferred", init="sobol")
    g = dict(zip(PARAM_NAMES, (float(v) for v in np.exp(r.x)), strict=True))
    cert = certify(gains_from_scalars(g, 2), certificate_inputs(spec, 2))
    if not (cert.feasible and cert.sampled_ok and cert.drag_nms is not None
            and cert.drag_nms <= dmax * (1 + 1e-9)):
        return math.inf, g
    return cert.r_A, g


def test_vectorised_drag_is_linear_drag(spec: DesignSpec) -> None:
    """evaluate()'s drag (the design's) is linear.drag_nms of the same gains, exactly."""
    rng = np.random.default_rng(4)
    X = np.exp(rng.uniform(np.log(1e-3), np.log(1e3), size=(len(PARAM_NAMES), 40)))
    ev = evaluate(spec, X)
    for i in range(X.shape[1]):
        g = dict(zip(PARAM_NAMES, X[:, i], strict=True))
        cert = certify(gains_from_scalars(g, 2), certificate_inputs(spec, 2))
        assert ev.drag[i] == pytest.approx(cert.drag_nms, rel=1e-12)


def test_drag_limit_met_and_certified(spec: DesignSpec) -> None:
    d = design(spec)
    assert d.feasible
    cert = certify(d.to_gains(2), certificate_inputs(d.spec, 2))
    assert cert.feasible and cert.sampled_ok
    assert cert.drag_nms is not None and cert.drag_nms <= DRAG * (1 + 1e-9)
    assert cert.r_A == pytest.approx(d.r_A, rel=1e-9)
    assert any(b.startswith("drag") for b in d.binding)  # it costs r_A: the limit binds
    # the drag-free design is far stiffer than any hand can push, and tighter
    free = design(replace(spec, drag_max_nms=None))
    free_cert = certify(free.to_gains(2), certificate_inputs(free.spec, 2))
    assert free_cert.drag_nms is not None and free_cert.drag_nms > 1e3 * DRAG
    assert free.r_A < d.r_A
    # a looser limit can only help
    assert design(replace(spec, drag_max_nms=3 * DRAG)).r_A <= d.r_A * (1 + 1e-6)


@pytest.mark.slow
def test_no_independent_search_beats_it_by_10_percent(spec: DesignSpec) -> None:
    mine = design(spec).r_A
    theirs = min(independent_search(spec, seed=s)[0] for s in (1, 2))
    assert math.isfinite(theirs)  # the search is not vacuous: it finds certified gains
    assert mine <= 1.1 * theirs


def test_cli_drag_max(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["design", "--robot", "planar2", "--delay-max", "0.1", "--tau-h", "1", "--tau-e",
            "1", "--rate", "1000", "--qdot-max", "1", "--json"]
    assert main([*args, "--drag-max", "10"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["certificate"]["drag_nms"] <= 10 * (1 + 1e-9)
    assert d["drag_max_nms"] == 10.0
    # a drag below what any certified design has (the floor is ~0.092 here): exit 1 naming
    # the drag and the floor
    assert main([*args, "--drag-max", "0.02"]) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["binding"] == ["drag"] and "drag_nms" in d["message"]
    floor = float(d["message"].rsplit(" is ", 1)[1].split()[0])
    assert 0.02 < floor < 1.0
    # just above the floor the feasible set is a sliver the r_A search alone missed: the
    # least-drag design is the answer there, certified
    assert main([*args, "--drag-max", f"{floor * 1.05:.6g}"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["feasible"] and d["certificate"]["drag_nms"] <= floor * 1.05 * (1 + 1e-9)


@pytest.mark.parametrize("value", ["0", "-3", "nan", "inf"])
def test_cli_bad_drag_max(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["design", "--robot", "planar2", "--delay-max", "0.1", "--tau-h", "1", "--tau-e",
            "1", "--rate", "1000", "--qdot-max", "1", f"--drag-max={value}"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--drag-max" in err[0]
