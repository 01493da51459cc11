"""The inertia-scheduled DIDI (issue 12): the list kernel against the law written in numpy, the
scenario keys and their errors (one line, exit 2)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from teleop.cli.main import main
from teleop.control.base import Didi, DidiScheduled, Observation, Remote, make_controller
from teleop.errors import ConfigError
from teleop.scenario import parse_scenario, resolve_gains
from teleop.theory.gains import Gains, SiteGains

N = 4


def sched_gains() -> Gains:
    v = lambda *x: np.array(x, float)  # noqa: E731
    sg = SiteGains(P=v(6, 5, 4, 3), D=v(0.3, 0.2, 0.1, 0.4), K0=np.zeros(N),
                   K_hat=v(8, 9, 10, 7), M_hat=v(0.3, 0.5, 1.0, 0.2), Q=v(4, 4, 4, 4), mu=2.0,
                   zeta=1.0, omega=1.5, D_M=0.7, mu_M=1.3, eta=0.4)
    sl = replace(sg, omega=0.9, D_M=1.1, eta=2.0, P=v(5, 7, 3, 2))
    return Gains(type="didi", n=N, sigma=0.8, sigma_hat=0.3, P_hat=v(3, 2, 1, 2),
                 D_hat=v(2, 2, 2, 2), gamma=0.2, nu=1.0, psi=0.6, kappa=0.2, master=sg,
                 slave=sl, schedule="inertia")


def spd(rng: np.random.Generator) -> np.ndarray:
    A = rng.standard_normal((N, N))
    return A @ A.T + 0.05 * np.eye(N)


@pytest.mark.parametrize("site", ["master", "slave"])
def test_kernel_is_the_scheduled_law(site):
    """tau = -K(q, q') s - P e - D(q) q' with K = omega I + (sigma + psi/2 + sigma eta c_A
    ||q'||^2) M, D(q) = D I + D_M M, e = q - qh, s = q' + sigma e; the proxy is the paper's."""
    g = sched_gains()
    c_A = 1.7
    ctrl = make_controller(g, site, c_A, 1e-3)
    assert isinstance(ctrl, DidiScheduled)
    plain = Didi(g, site, c_A, 1e-3)  # the same proxy step, the paper's law
    sg = g.site(site)
    rng = np.random.default_rng(3)
    for _ in range(20):
        M = spd(rng)
        q, qd, qh, qhd, rq = (rng.standard_normal(N) for _ in range(5))
        st = ctrl.initial_state(q)._replace(qh=qh.tolist(), qhd=qhd.tolist())
        obs = Observation(q.tolist(), qd.tolist(), float(qd @ qd), M.tolist())
        tau, st2 = ctrl.step(st, obs, Remote(rq, np.zeros(N)))
        e = q - qh
        s = qd + g.sigma * e
        k = g.sigma + g.psi / 2 + g.sigma * sg.eta * c_A * float(qd @ qd)
        K = sg.omega * np.eye(N) + k * M
        D = np.diag(sg.D) + sg.D_M * M
        ref = -K @ s - np.diag(sg.P) @ e - D @ qd
        np.testing.assert_allclose(tau, ref, rtol=1e-12, atol=1e-12)
        _, st_ref = plain.step(st, obs, Remote(rq, np.zeros(N)))
        assert st2 == st_ref  # the proxy is untouched by the schedule
    # the schedule differs from the paper's law: at rest with an error, tau = -(omega + (sigma
    # + psi/2) sigma M) e - P e, not a diagonal gain
    M = spd(rng)
    e = np.array([0.1, 0.0, 0.0, 0.0])
    st = ctrl.initial_state(e)._replace(qh=[0.0] * N, qhd=[0.0] * N)
    tau, _ = ctrl.step(st, Observation(e.tolist(), [0.0] * N, 0.0, M.tolist()),
                       Remote(np.zeros(N), np.zeros(N)))
    k0 = g.sigma + g.psi / 2
    ref = -(sg.omega * np.eye(N) + k0 * M) @ (g.sigma * e) - sg.P * e
    np.testing.assert_allclose(tau, ref, rtol=1e-12)
    assert abs(tau[1]) > 1e-6  # M couples the joints


def test_scenario_keys_resolve_per_site():
    ls = parse_scenario("""
[controller]
gain_schedule = "inertia"
D_M = { master = 0.5, slave = 0.75 }
mu_M = 3.0
eta = { master = 0.1, slave = 0.2 }
""")
    g = resolve_gains(ls.s.controller, 2)
    assert g.schedule == "inertia"
    assert (g.master.D_M, g.slave.D_M) == (0.5, 0.75)
    assert (g.master.mu_M, g.slave.mu_M) == (3.0, 3.0)
    assert (g.master.eta, g.slave.eta) == (0.1, 0.2)
    # defaults: D_M 0, mu_M = mu, eta 1; "none" is the default schedule
    g2 = resolve_gains(parse_scenario('[controller]\ngain_schedule = "inertia"\nmu = 4.0\n')
                       .s.controller, 2)
    assert (g2.master.D_M, g2.master.mu_M, g2.master.eta) == (0.0, 4.0, 1.0)
    assert resolve_gains(parse_scenario("").s.controller, 2).schedule == "none"


@pytest.mark.parametrize(("text", "needle"), [
    ('gain_schedule = "inertia"\nK0 = 3.0\n', "controller.K0: not allowed"),
    ('D_M = 1.0\n', 'controller.D_M: only with gain_schedule = "inertia"'),
    ('eta = 1.0\n', 'controller.eta: only with gain_schedule = "inertia"'),
    ('gain_schedule = "inertia"\ntype = "p+d"\n', "is for didi"),
    ('gain_schedule = "mass"\n', "controller.gain_schedule"),
    ('gain_schedule = "inertia"\nD_M = -1.0\n', "controller.D_M"),
])
def test_bad_schedule_is_one_line(text, needle):
    with pytest.raises(ConfigError) as e:
        parse_scenario("[controller]\n" + text, source="x.toml")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("x.toml") and needle in msg, msg


def test_certify_exit_2_on_K0_with_schedule(tmp_path: Path, capsys):
    f = tmp_path / "k0.toml"
    f.write_text('[controller]\ngain_schedule = "inertia"\nK0 = 3.0\n')
    assert main(["certify", str(f)]) == 2
    err = capsys.readouterr().err
    assert "controller.K0" in err and "Traceback" not in err
