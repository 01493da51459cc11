"""The run summary: errors, theoretical bounds, violations, delay, network, timing, digest.

Computed from the joint view (master and slave telemetry joined by tick) and the plan alone, so
the live summary of ``teleop run`` and one recomputed from a recording agree. ``build_summary``
is the one assembly of a run's summary: the launcher feeds it what the sites and the middleman
reported (``teleop.observe.collect``), ``teleop summarize RUN.rrd`` what the recording kept
(``teleop.recording.reader``).
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from teleop.observe.running import ExactSum, Running
from teleop.observe.telemetry import Arr, JointView, SiteTrace, controller_field
from teleop.observe.transparency import TransparencyAccumulator
from teleop.observe.verdict import (
    broken_premises,
    certified_bound_broken,
    is_certified,
    with_divergence,
)
from teleop.plan import Plan
from teleop.theory.lyapunov import V_theorem1, V_theorem2

#: slack on V(t) <= bound: V is evaluated at ticks and V2 by a rectangle rule
V_REL_TOL = 1e-6


def lyapunov_series(view: JointView, plan: Plan) -> Arr | None:
    g = plan.gains
    m, s = view.master, view.slave
    if g.type == "didi":
        return V_theorem2(g, q_m=m["q"], qd_m=m["qd"], qh_m=m["qh"], qhd_m=m["qhd"], M_m=m["M"],
                          q_s=s["q"], qd_s=s["qd"], qh_s=s["qh"], qhd_s=s["qhd"], M_s=s["M"],
                          V2_m=m["V2"], V2_s=s["V2"])
    if g.type == "didi-direct":
        return V_theorem1(g, q_m=m["q"], qd_m=m["qd"], M_m=m["M"], q_s=s["q"], qd_s=s["qd"],
                          M_s=s["M"])
    return None


def bound_series(view: JointView, plan: Plan) -> dict[str, Arr]:
    """V's bound (eq. 61) and the error envelope at every tick, with the S_I / S_A radii."""
    cert = plan.cert
    t = view.t
    if cert.theorem == "none":
        inf = np.full(len(t), math.inf)
        return {"V_bound": inf, "envelope": inf}
    V_bound = cert.V_bound_series(t)
    return {"V_bound": V_bound, "envelope": np.sqrt(cert.envelope_factor * V_bound)}


def digest(view: JointView) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(view.master.tick, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(view.master["q"], dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(view.slave["q"], dtype="<f8").tobytes())
    return h.hexdigest()


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _stats(r: Running) -> dict[str, float | None]:
    if len(r) == 0:
        return {"mean_s": None, "p99_s": None, "max_s": None}
    return {"mean_s": r.mean, "p99_s": r.percentile(99), "max_s": r.max}


def _max(acc: float, a: Arr) -> float:
    """The running maximum, NaN as numpy's ``max`` has it: one NaN and the maximum is NaN."""
    if not len(a):
        return acc
    m = float(np.max(a))
    return math.nan if math.isnan(acc) or math.isnan(m) else max(acc, m)


def _none_or(x: float) -> float | None:
    return None if x == -math.inf else float(x)


class SummaryAccumulator:
    """The summary's running state: fed joined ticks in increasing order (``add``, any batch
    sizes), it holds what the summary needs in memory bounded by the run's configuration, not its
    length (issue 14). Exact where the summary is exact: counts, maxima, first and last values,
    the digest; sums exactly rounded (``ExactSum``: rms and means independent of the batching);
    the delay quantiles from ``teleop.observe.running`` (relative resolution ``RESOLUTION``).

    ``trajectory_digest`` keeps its definition (sha256 of the ticks, then every q_m, then every
    q_s): the ticks go into the hash as they come, q_m and q_s are spooled (to disk past
    ``SPOOL_MEM_BYTES``) until the end. Without a release time, ``steady`` is the maximum of the
    run's last second: a ring of that second's errors.
    """

    #: held in memory per site before the spool moves to a file: small, because the spool grows
    #: with the run (8 MiB here was a 10-minute wall run's launcher growing by 6 %, bench/README
    #: "Soak"); a file costs a short run nothing it would notice
    SPOOL_MEM_BYTES = 256 << 10

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        sc = plan.scenario.s
        self.release = sc.operator.release_s
        self.n = 0
        self.missing_ticks = 0  # ticks one site has and the other lacks (the joiner's count)
        self.last_tick = -1
        self.err_first: float | None = None
        self.err_last: float | None = None
        self.err_max = -math.inf
        self.err_sq = ExactSum()
        self.before_max = -math.inf  # the second before the release
        self.after_max = -math.inf  # from the release on
        self.tail: deque[tuple[float, float]] = deque(maxlen=int(round(1.0 / plan.dt_s)) + 2)
        self.counts = dict.fromkeys(
            ("envelope_ticks", "outside_S_I_ticks", "V_over_bound_ticks", "age_over_dbar_ticks",
             "tau_h_over_bound_ticks", "tau_e_over_bound_ticks", "saturated_ticks",
             "speed_over_bound_ticks", "joint_limit_ticks", "envelope_tight_ticks",
             "velocity_limit_ticks", "hold_ticks"), 0)
        self.tau_h_max = -math.inf
        self.tau_e_max = -math.inf
        self.age = {"master": Running(), "slave": Running()}  # age at use, per receiver
        self.has_V = False
        self.V_max = -math.inf
        self.V_ratio_max = -math.inf
        self.broken: bool | None = None if not is_certified(plan) else False
        self.passivity = PassivityAccumulator() if plan.gains.type == "tdpa" else None
        self.wave = WaveAccumulator() if plan.gains.type == "wave" else None
        self.transparency = TransparencyAccumulator(plan)
        self._hash = hashlib.sha256()
        # closed by close() (the accumulator outlives any one block)
        self._spool = {s: tempfile.SpooledTemporaryFile(max_size=self.SPOOL_MEM_BYTES)  # noqa: SIM115
                       for s in ("master", "slave")}

    def add(self, view: JointView) -> None:
        """Joined ticks, after every tick added before."""
        if not len(view.master.tick):
            return
        plan, cert, sc = self.plan, self.plan.cert, self.plan.scenario.s
        m, s = view.master, view.slave
        if int(m.tick[0]) <= self.last_tick:
            raise ValueError(f"tick {int(m.tick[0])} after tick {self.last_tick}")
        self.last_tick = int(m.tick[-1])
        self.n += len(m.tick)
        self.missing_ticks += view.missing_ticks
        t = view.t
        err = view.error_norm()
        if self.err_first is None:
            self.err_first = float(err[0])
        self.err_last = float(err[-1])
        self.err_max = _max(self.err_max, err)
        self.err_sq.add_all(err ** 2)
        if self.release is not None:
            r = self.release
            self.after_max = _max(self.after_max, err[t >= r - 1e-12])
            self.before_max = _max(self.before_max, err[(t >= r - 1.0 - 1e-12) & (t < r - 1e-12)])
        else:
            self.tail.extend(zip(t.tolist(), err.tolist(), strict=True))
        V = lyapunov_series(view, plan)
        b = bound_series(view, plan)
        tol = 1e-9
        c = self.counts
        c["envelope_ticks"] += int(np.sum(err > b["envelope"] * (1 + tol) + 1e-12))
        c["envelope_tight_ticks"] += int(np.sum(err ** 2 > cert.w_tight * b["V_bound"] * (1 + tol)
                                                + 1e-12))
        if math.isfinite(cert.r_I):
            c["outside_S_I_ticks"] += int(np.sum(err > cert.r_I * (1 + tol) + 1e-12))
        if V is not None:
            c["V_over_bound_ticks"] += int(np.sum(V > b["V_bound"] * (1 + V_REL_TOL) + 1e-12))
            self.has_V = True
            self.V_max = _max(self.V_max, V)
            self.V_ratio_max = _max(self.V_ratio_max, V / b["V_bound"])
        c["age_over_dbar_ticks"] += int(np.sum(_age_over(m, plan, "slave"))
                                        + np.sum(_age_over(s, plan, "master")))
        c["tau_h_over_bound_ticks"] += int(np.sum(m["tau_ext_norm"]
                                                  > sc.operator.tau_max_nm * (1 + 1e-9)))
        c["tau_e_over_bound_ticks"] += int(np.sum(s["tau_ext_norm"]
                                                  > sc.environment.tau_max_nm * (1 + 1e-9)))
        c["saturated_ticks"] += int(np.sum(m["saturated"]) + np.sum(s["saturated"]))
        c["speed_over_bound_ticks"] += int(np.sum(m["speed_over"]) + np.sum(s["speed_over"]))
        c["joint_limit_ticks"] += int(np.sum(m["joint_limit"]) + np.sum(s["joint_limit"]))
        # information, not a premise: the URDF's own per-joint limits (PyBullet no longer
        # clamps at them, teleop.robot.arm)
        c["velocity_limit_ticks"] += int(np.sum(_over_urdf_speed(m, plan))
                                         + np.sum(_over_urdf_speed(s, plan)))
        c["hold_ticks"] += int(np.sum(m["hold"]) + np.sum(s["hold"]))
        self.tau_h_max = _max(self.tau_h_max, m["tau_ext_norm"])
        self.tau_e_max = _max(self.tau_e_max, s["tau_ext_norm"])
        # age at use of what the slave receives is the master-to-slave delay
        self.age["slave"].add_array(s["age_s"])
        self.age["master"].add_array(m["age_s"])
        if self.broken is False:
            self.broken = certified_bound_broken(view, plan, err, V, b["V_bound"])
        if self.passivity is not None:
            self.passivity.add(m, s)
        if self.wave is not None:
            self.wave.add(m, s)
        self._hash.update(np.ascontiguousarray(m.tick, dtype="<i8").tobytes())
        self._spool["master"].write(np.ascontiguousarray(m["q"], dtype="<f8").tobytes())
        self._spool["slave"].write(np.ascontiguousarray(s["q"], dtype="<f8").tobytes())
        self.transparency.add(view)

    def digest(self) -> str:
        """``digest(view)`` of every tick added: sha256 of the ticks, then q_m, then q_s."""
        h = self._hash.copy()
        for site in ("master", "slave"):
            f = self._spool[site]
            f.seek(0)
            while chunk := f.read(1 << 20):
                h.update(chunk)
            f.seek(0, 2)
        return h.hexdigest()

    def close(self) -> None:
        for f in self._spool.values():
            f.close()
        self.transparency.close()

    def _steady(self) -> float | None:
        if self.n == 0:
            return None
        if self.release is not None:
            return self.before_max if self.before_max != -math.inf else self.err_last
        t_end = self.tail[-1][0]
        dt = self.plan.dt_s
        win = np.array([e for t, e in self.tail if t >= t_end - 1.0 + dt / 2])
        return _max(-math.inf, win) if len(win) else self.err_last

    def summary(self, *, network: dict[str, Any] | None = None,
                timing: dict[str, Any] | None = None, clock: str | None = None,
                seed: int | None = None) -> dict[str, Any]:
        plan, cert = self.plan, self.plan.cert
        sc = plan.scenario.s
        n = self.n
        c = dict(self.counts)
        hold = c.pop("hold_ticks")
        out: dict[str, Any] = {
            "scenario": plan.scenario.name,
            "controller": plan.gains.type,
            "clock": clock or sc.run.clock,
            "seed": sc.run.seed if seed is None else seed,
            "duration_s": float(n * plan.dt_s),
            "control_rate_hz": sc.run.control_rate_hz,
            "ticks": int(n),
            "error": {
                "max": _none_or(self.err_max),
                "rms": math.sqrt(self.err_sq.value() / n) if n else None,
                "final": self.err_last,
                "initial": self.err_first,
                "steady": self._steady(),
                "max_after_release": _none_or(self.after_max),
            },
            "bounds": {
                "feasible": cert.feasible, "feasible_paper": cert.feasible_paper,
                "sampled_ok": cert.sampled_ok, "kappa": _f(cert.kappa), "V0": _f(cert.V0),
                "r_I": _f(cert.r_I), "r_A": _f(cert.r_A),
                "r_I_paper": _f(cert.r_I_paper), "r_A_paper": _f(cert.r_A_paper),
                "r_I_tight": _f(cert.r_I_tight), "r_A_tight": _f(cert.r_A_tight),
                "r_lin": None if cert.r_lin is None else _f(cert.r_lin),
                "speed_ok": cert.speed_ok,
                "drag_nms": None if cert.drag_nms is None else _f(cert.drag_nms),
            },
            "violations": c,
            "torque": {
                "tau_h_max_norm": _none_or(self.tau_h_max) if n else None,
                "tau_e_max_norm": _none_or(self.tau_e_max) if n else None,
                "tau_h_bound": sc.operator.tau_max_nm,
                "tau_e_bound": sc.environment.tau_max_nm,
            },
            "delay": {
                "master_to_slave": _stats(self.age["slave"]),
                "slave_to_master": _stats(self.age["master"]),
            },
            "network": network or {},
            "timing": timing or {},
            "V": {"max": _f(self.V_max) if self.has_V and n else None,
                  "max_ratio_to_bound": _f(self.V_ratio_max) if self.has_V and n else None},
            "missing_ticks": self.missing_ticks,
            "trajectory_digest": self.digest(),
        }
        out["passivity"] = self.passivity.summary() if self.passivity is not None else None
        out["wave"] = self.wave.summary() if self.wave is not None else None
        out["transparency"] = self.transparency.summary(position_rms_rad=out["error"]["rms"])
        out["certified_bound_broken"] = self.broken
        out["broken_premises"] = broken_premises(out["violations"], plan, hold)
        return out


class PassivityAccumulator:
    """TDPA's ``passivity`` block (docs/theory.md, section TDPA) from the controller's
    telemetry columns: per port (site) the least observed energy over the ticks on which the
    passivity controller's limit did not bind (``energy_min_J``, None when it bound on every
    tick), the energy its PC dissipated (``dissipated_J``, the last cumulative count) and the
    ticks on which the limit bound (``pc_limited_ticks``); at the top the minimum of the two
    ports' energies and the sums of the rest. A trace without the columns (a recording that
    lacks them) leaves its port's figures None.

    What the PC's damper really did (docs/theory.md 9.6): the observer books ``alpha(n) dt
    |q'(n)|^2`` for tick n, while the torque ``-alpha(n) q'(n)``, held over the period, does the
    work ``alpha(n) q'(n) . (q(n+1) - q(n))`` on the robot. ``dissipated_realized_J`` sums the
    latter (the last tick, whose next position is not in the run, left out) and
    ``pc_injecting_ticks`` counts the ticks on which it was negative: the damper, far above the
    sampled loop's stable damping, reversed the velocity within the period and put energy in."""

    E, LIMITED, DISS, ALPHA = (controller_field(f) for f in (
        "E_obs_J", "pc_limited", "pc_dissipated_J", "pc_damping_nms"))

    def __init__(self) -> None:
        self.ports: dict[str, dict[str, Any]] = {
            s: {"energy_min_J": math.inf, "dissipated_J": None, "pc_limited_ticks": 0,
                "realized": ExactSum(), "injecting": 0, "last": None, "columns": True}
            for s in ("master", "slave")}

    def add(self, *traces: SiteTrace) -> None:
        for tr in traces:
            p = self.ports[tr.site]
            if not all(f in tr.cols for f in (self.E, self.LIMITED, self.DISS, self.ALPHA)):
                p["columns"] = False
                continue
            lim = tr[self.LIMITED] > 0.5
            free = tr[self.E][~lim]
            if len(free):
                p["energy_min_J"] = min(p["energy_min_J"], float(np.min(free)))
            p["pc_limited_ticks"] += int(np.sum(lim))
            if not len(tr):
                continue
            p["dissipated_J"] = float(tr[self.DISS][-1])
            a, qd, q = tr[self.ALPHA], tr["qd"], tr["q"]
            if p["last"] is not None:  # the previous batch's last tick, completed by this one
                a, qd = np.concatenate([p["last"][0], a]), np.concatenate([p["last"][1], qd])
                q = np.concatenate([p["last"][2], q])
            work = a[:-1] * np.einsum("ij,ij->i", qd[:-1], q[1:] - q[:-1])
            p["realized"].add_all(work)
            p["injecting"] += int(np.sum(work < 0.0))
            p["last"] = (a[-1:], qd[-1:], q[-1:])

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for site, p in self.ports.items():
            ok = p["columns"]
            out[site] = {
                "energy_min_J": p["energy_min_J"] if ok and math.isfinite(p["energy_min_J"])
                else None,
                "dissipated_J": p["dissipated_J"] if ok else None,
                "pc_limited_ticks": p["pc_limited_ticks"] if ok else None,
                "dissipated_realized_J": p["realized"].value() if ok else None,
                "pc_injecting_ticks": p["injecting"] if ok else None}
        ports = [out["master"], out["slave"]]
        e = [x["energy_min_J"] for x in ports if x["energy_min_J"] is not None]

        def total(k: str) -> Any:
            v = [x[k] for x in ports]
            return None if None in v else sum(v)

        return {"energy_min_J": min(e) if e else None,
                "dissipated_J": total("dissipated_J"),
                "pc_limited_ticks": total("pc_limited_ticks"),
                "dissipated_realized_J": total("dissipated_realized_J"),
                "pc_injecting_ticks": total("pc_injecting_ticks"), **out}


class WaveAccumulator:
    """The wave channel's ``wave`` block (docs/theory.md, section 11) from the controller's
    telemetry columns: the channel's stored energy ``E_port,m + E_port,s`` on each joined tick,
    its least value (``channel_energy_min_J``, >= 0 by the ledger argument) and its last; per
    port the last ``E_port_J`` (the energy that entered the channel there, negative where the
    channel gave more than it took), the largest receive reserve ``E_reserve_J`` and the ticks on
    which the energy limit clipped the rebuilt wave of some joint (``limited_ticks``); at the top
    the sum of the two ports' ticks. A trace without the columns leaves the figures None."""

    PORT, RESERVE, LIMITED = (controller_field(f) for f in ("E_port_J", "E_reserve_J",
                                                            "limited"))

    def __init__(self) -> None:
        self.columns = True
        self.ch_min = math.inf
        self.ch_last: float | None = None
        self.ports: dict[str, dict[str, Any]] = {
            s: {"port_energy_J": None, "reserve_max_J": -math.inf, "limited_ticks": 0}
            for s in ("master", "slave")}

    def add(self, m: SiteTrace, s: SiteTrace) -> None:
        if not all(f in tr.cols for tr in (m, s) for f in (self.PORT, self.RESERVE,
                                                            self.LIMITED)):
            self.columns = False
            return
        if not len(m.tick):
            return
        ch = m[self.PORT] + s[self.PORT]  # joined by tick: the two ports at the same tick
        self.ch_min = min(self.ch_min, float(np.min(ch)))
        self.ch_last = float(ch[-1])
        for tr in (m, s):
            p = self.ports[tr.site]
            p["port_energy_J"] = float(tr[self.PORT][-1])
            p["reserve_max_J"] = max(p["reserve_max_J"], float(np.max(tr[self.RESERVE])))
            p["limited_ticks"] += int(np.sum(tr[self.LIMITED] > 0.5))

    def summary(self) -> dict[str, Any]:
        ok = self.columns and self.ch_last is not None
        ticks = sum(int(p["limited_ticks"]) for p in self.ports.values())
        ports = {site: {"port_energy_J": p["port_energy_J"] if ok else None,
                        "reserve_max_J": p["reserve_max_J"] if ok else None,
                        "limited_ticks": p["limited_ticks"] if ok else None}
                 for site, p in self.ports.items()}
        return {"channel_energy_min_J": self.ch_min if ok else None,
                "channel_energy_final_J": self.ch_last if ok else None,
                "limited_ticks": ticks if ok else None,
                **ports}


def summarize(view: JointView, plan: Plan, *, network: dict[str, Any] | None = None,
              timing: dict[str, Any] | None = None, clock: str | None = None,
              seed: int | None = None) -> dict[str, Any]:
    """The summary of a whole joint view (one ``SummaryAccumulator`` fed it at once)."""
    acc = SummaryAccumulator(plan)
    try:
        acc.add(view)
        return acc.summary(network=network, timing=timing, clock=clock, seed=seed)
    finally:
        acc.close()


def _over_urdf_speed(tr: Any, plan: Plan) -> Arr:
    """Ticks where some joint's |q'| exceeds the URDF's velocity limit (a limit of 0: none)."""
    lim = np.asarray(plan.robot.qdot_max, float)
    lim = np.where(lim > 0, lim, np.inf)
    return np.asarray(np.any(np.abs(tr["qd"]) > lim * (1 + 1e-9), axis=1))


def _age_over(recv: Any, plan: Plan, sender: str) -> Arr:
    """Ticks where the held sample's age reaches past dbar before the next tick."""
    dbar = plan.dbar["master" if sender == "master" else "slave"]
    return np.asarray(recv["age_s"] + plan.dt_s > dbar * (1 + 1e-9) + 1e-12)


def build_summary(plan: Plan, view: JointView | SummaryAccumulator, *, network: Mapping[str, Any],
                  timing: Mapping[str, Any], safe_hold: Mapping[str, Any] | None,
                  sites_complete: bool | None, missing_fields: Mapping[str, Any] | None = None,
                  clock: str | None = None, seed: int | None = None,
                  divergence: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A run's summary: ``summarize`` (or the running ``SummaryAccumulator`` of a live run) and
    how complete the run and its telemetry are.

    ``divergence``: where the run diverged (``verdict.divergence_of``): it ended after that
    tick, so the ticks expected are those up to it (one site's rows past it are no gap).

    ``sites_complete``: the sites' own word that they ran every tick (None where nobody kept
    it: a recording without the live summary). ``missing_fields``: per site, the fields whose
    samples are missing among the ticks it has (a partial recording).
    """
    if isinstance(view, SummaryAccumulator):
        out = view.summary(network=dict(network), timing=dict(timing), clock=clock, seed=seed)
        n_seen, missing = view.n, view.missing_ticks
    else:
        out = summarize(view, plan, network=dict(network), timing=dict(timing), clock=clock,
                        seed=seed)
        n_seen, missing = len(view.t), view.missing_ticks
    if safe_hold is not None:
        out["safe_hold"] = dict(safe_hold)
        # a hold the sites report counts even where its ticks' telemetry is missing
        held = sum(int((h or {}).get("ticks") or 0) for h in safe_hold.values())
        if held and "safe_hold" not in out["broken_premises"]:
            out["broken_premises"] = broken_premises(out["violations"], plan, held)
    # the sites ran every tick; the telemetry can still have gaps (a peer frozen past the
    # lease is disconnected, and what it published meanwhile is gone): say so, by how much
    out["sites_complete"] = sites_complete
    n_expected = plan.scenario.s.run.n_ticks
    # the ticks of the run not in the joint view, each once: a tick only one site has is one
    # of them (the joiner's count is never more, unless a site sent ticks the run never had)
    out["telemetry_missing_ticks"] = max(n_expected - n_seen, missing, 0)
    with_divergence(out, divergence)
    if divergence is not None:
        out["telemetry_missing_ticks"] = max(0, int(divergence["tick"]) + 1 - n_seen)
    # a diverged run is whole when its telemetry is, up to the tick it ended after
    out["complete"] = (sites_complete is not False or divergence is not None) \
        and out["telemetry_missing_ticks"] == 0 \
        and not any(missing_fields.values() if missing_fields else ())
    return out
