"""``teleop sweep`` and ``teleop report``: markdown tables and PNG figures of a sweep's results.

``teleop report RESULTS [--out DIR]`` reads a results folder written by ``teleop sweep`` and
writes ``report.md`` and ``img/*.png`` into DIR (default ``RESULTS/report``). What it draws is
the ``[report]`` table of the sweep SPEC::

    [report]
    label = "variant"                 # the column that names a cell in legends (default: name)
    table = ["error.max", "bounds.r_A"]   # columns of the markdown table (default: a standard set)

    [[report.figures]]
    kind = "timeseries"               # error norm over time, the envelope, the S_I / S_A bands
    cells = ["walk"]                  # variants or cell names (default: every cell)
    log = true                        # log y axis
    V = true                          # a second panel: V(t) against its bound (eq. 61)

    [[report.figures]]
    kind = "sup_vs_bound"             # measured sup error after release against r_A
    [[report.figures]]
    kind = "map"                      # stability map: x, y columns; colour = value; markers:
    x = "network.delay_max_s"         # certified (corrected), accepted as printed, sampled fails
    y = "scale:controller.omega"
    value = "error.max"
    [[report.figures]]
    kind = "line"                     # columns against one parameter (theory lines, measured)
    x = "scale:controller.omega"
    y = ["bounds.r_A", "error.steady"]
    [[report.figures]]
    kind = "decay"                    # V after release against e^{-kappa t}; fitted rates
    [[report.figures]]
    kind = "compare"                  # controllers on one trace: error, felt torque, energy
    by = "controller.type"
    facet = "environment.scene"
    [[report.figures]]
    kind = "bars"                     # grouped bars of ratio columns, a line at 1
    y = ["m.ratio.steady_over_r_A"]

Every figure has a title, axis labels with units and a legend; every figure function returns its
caption, which the markdown uses. Matplotlib runs on the Agg backend (no display needed).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleop.errors import ConfigError

#: readable names (with units) of the table columns
LABELS: dict[str, str] = {
    "error.max": "max ‖e‖ [rad]",
    "error.rms": "rms ‖e‖ [rad]",
    "error.final": "final ‖e‖ [rad]",
    "error.steady": "steady ‖e‖ [rad]",
    "error.max_after_release": "sup ‖e‖ after release [rad]",
    "bounds.r_I": "r_I [rad]",
    "bounds.r_A": "r_A [rad]",
    "bounds.r_I_paper": "r_I paper [rad]",
    "bounds.r_A_paper": "r_A paper [rad]",
    "bounds.kappa": "κ [1/s]",
    "bounds.V0": "V0 [J]",
    "bounds.feasible": "certified",
    "bounds.feasible_paper": "printed accepts",
    "bounds.sampled_ok": "sampled ok",
    "violations.envelope_ticks": "ticks over envelope",
    "violations.outside_S_I_ticks": "ticks outside S_I",
    "violations.V_over_bound_ticks": "ticks V > bound",
    "violations.age_over_dbar_ticks": "ticks age > dbar",
    "violations.saturated_ticks": "saturated ticks",
    "violations.tau_h_over_bound_ticks": "ticks ‖τ_h‖ > bound",
    "violations.tau_e_over_bound_ticks": "ticks ‖τ_e‖ > bound",
    "violations.speed_over_bound_ticks": "ticks ‖q̇‖ > bound",
    "V.max_ratio_to_bound": "max V / bound",
    "delay.m2s.max_s": "max age m→s [s]",
    "delay.s2m.max_s": "max age s→m [s]",
    "dbar_m2s_s": "dbar [s]",
    "model_m2s": "delay model",
    "controller.type": "controller",
    "m.decay.V_rate_fit": "fitted V rate [1/s]",
    "m.decay.V_rate_min": "slowest V rate [1/s]",
    "m.decay.err_rate_fit": "fitted ‖e‖ rate [1/s]",
    "m.decay.V_ratio_to_guarantee_max": "max V / (V_r e^{-κt})",
    "m.err_over_envelope_max": "max ‖e‖ / envelope",
    "m.paper.err_over_envelope_max": "max ‖e‖ / paper envelope",
    "m.paper.V_max_ratio_to_bound": "max V / paper bound",
    "m.paper.V_over_bound_ticks": "ticks V > paper bound",
    "m.paper.envelope_ticks": "ticks over paper envelope",
    "m.claim.err_over_envelope_max": "max ‖e‖ / claimed envelope",
    "m.claim.V_max_ratio_to_bound": "max V / claimed bound",
    "m.claim.envelope_ticks": "ticks over claimed envelope",
    "m.claim.r_A": "claimed r_A [rad]",
    "m.claim.r_I": "claimed r_I [rad]",
    "m.ratio.steady_over_r_A": "steady ‖e‖ / r_A",
    "m.ratio.steady_over_r_A_paper": "steady ‖e‖ / r_A paper",
    "m.ratio.max_over_r_I": "max ‖e‖ / r_I",
    "m.steady_error": "steady ‖e‖ [rad]",
    "m.energy.controllers_absorbed_J": "energy absorbed by controllers [J]",
    "m.energy.operator_in_J": "operator energy in [J]",
    "m.energy.environment_in_J": "environment energy in (∫ τ_e·q̇_s dt) [J]",
    "torque.tau_e_max_norm": "max ‖τ_e‖ [N m]",
    "torque.tau_h_max_norm": "max ‖τ_h‖ [N m]",
    "controller.omega": "ω",
    "environment.scene": "scene",
    "m.max_speed_rad_s": "max ‖q̇‖ [rad/s]",
    "violations.joint_limit_ticks": "ticks at joint limits",
    "m.torque.tau_m_rms": "rms ‖τ_m‖ [N m]",
    "m.sampled_value": "sampled-loop value (<2)",
    "m.diverged": "diverged",
    "status": "status",
    "wall_s": "wall [s]",
}

DEFAULT_TABLE = ("status", "error.max", "error.steady", "error.max_after_release",
                 "bounds.r_I", "bounds.r_A", "bounds.feasible", "bounds.sampled_ok",
                 "violations.envelope_ticks", "violations.V_over_bound_ticks",
                 "violations.age_over_dbar_ticks", "V.max_ratio_to_bound")

_OK = ("ok", "incomplete")


def label_of(col: str) -> str:
    if col in LABELS:
        return LABELS[col]
    if col.startswith("scale:"):
        keys = ",".join(k.rsplit(".", 1)[-1] for k in col[6:].split(","))
        return f"{keys} scale (x base)"
    return col


def fmt(x: Any) -> str:
    if x is None or x == "":
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "**no**"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        if x != 0 and (abs(x) >= 1e4 or abs(x) < 1e-3):
            return f"{x:.3g}"
        return f"{x:.4g}"
    return str(x).replace("|", "/")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "savefig.dpi": 110, "font.size": 9.5,
                         "axes.titlesize": 10.5, "axes.grid": True, "grid.alpha": 0.3,
                         "legend.fontsize": 8.5, "legend.framealpha": 0.85})
    return plt


# --------------------------------------------------------------------------------------------
# data access
# --------------------------------------------------------------------------------------------

class Report:
    """One results folder: its index, rows and series, and the figure settings."""

    def __init__(self, results: str | Path) -> None:
        from teleop.lab.sweep import Results, load_rows

        self.dir = Path(results)
        if self.dir.is_file():
            self.dir = self.dir.parent
        self.index, self.rows = load_rows(self.dir)
        self.res = Results(self.dir)
        self.cfg: dict[str, Any] = dict(self.index.get("report") or {})
        self.label_col: str = self.cfg.get("label", "name")
        self._series: dict[str, dict[str, np.ndarray] | None] = {}

    @property
    def title(self) -> str:
        return str(self.index.get("title") or self.index.get("name"))

    def series(self, key: str) -> dict[str, np.ndarray] | None:
        if key not in self._series:
            self._series[key] = self.res.series(key)
        return self._series[key]

    def label(self, row: Mapping[str, Any], col: str | None = None) -> str:
        col = col or self.label_col
        v = row.get(col)
        if v is None:
            v = row.get("name")
            col = "name"
        text = str(fmt(v) if isinstance(v, float) else v)
        if col == "name" and len({r.get("seed") for r in self.rows}) == 1:
            text = text.removesuffix(f" seed={row.get('seed')}")
        return text

    def select(self, spec: Any = None, rows: Sequence[dict[str, Any]] | None = None
               ) -> list[dict[str, Any]]:
        """Rows by variant or cell name (a list), by column values (a table), or all."""
        rows = list(self.rows if rows is None else rows)
        if spec is None or spec == "all":
            return rows
        if isinstance(spec, str):
            spec = [spec]
        if isinstance(spec, list):
            want = set(map(str, spec))
            return [r for r in rows if str(r.get("variant")) in want or r.get("name") in want]
        if isinstance(spec, dict):
            out = []
            for r in rows:
                if all(_matches(r.get(k), v) for k, v in spec.items()):
                    out.append(r)
            return out
        raise ConfigError(f"report: cannot select cells with {spec!r}")


def _matches(value: Any, want: Any) -> bool:
    wants = want if isinstance(want, list) else [want]
    for w in wants:
        if isinstance(w, float | int) and isinstance(value, float | int) \
                and not isinstance(w, bool):
            if math.isclose(float(value), float(w), rel_tol=1e-9, abs_tol=1e-12):
                return True
        elif value == w or str(value) == str(w):
            return True
    return False


def _num(x: Any) -> float:
    if x is None or x == "" or isinstance(x, bool):
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _colors(n: int) -> list[Any]:
    plt = _plt()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _finish(fig: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    _plt().close(fig)


def _radii(ser: Mapping[str, np.ndarray]) -> dict[str, float]:
    r = ser["radii"]
    return {"r_I": float(r[0]), "r_A": float(r[1]), "r_I_paper": float(r[2]),
            "r_A_paper": float(r[3]), "kappa": float(r[4]), "kappa_paper": float(r[5])}


# --------------------------------------------------------------------------------------------
# figures: each takes (report, figure config, output path) and returns its caption
# --------------------------------------------------------------------------------------------

def fig_timeseries(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in _OK]
    rows = [r for r in rows if rep.series(r["key"]) is not None]
    if not rows:
        raise ConfigError("timeseries: no finished cell with a series")
    withV = bool(cfg.get("V", False)) and any("V" in (rep.series(r["key"]) or {}) for r in rows)
    log = bool(cfg.get("log", False))
    bound = str(cfg.get("bound", "own"))
    fig, axes = plt.subplots(2 if withV else 1, 1, figsize=(12.5, 7.4 if withV else 4.8),
                             sharex=True, squeeze=False)
    ax = axes[0, 0]
    cols = _colors(len(rows))
    env_keys: set[tuple[float, ...]] = set()
    radii: list[dict[str, float]] = []
    t_rel = None
    tmax = 0.0
    for r, c in zip(rows, cols, strict=True):
        s = rep.series(r["key"])
        assert s is not None
        t = s["t"]
        tmax = max(tmax, float(t[-1]))
        ax.plot(t, s["err"], color=c, lw=1.3,
                label=f"‖q_m − q_s‖, {rep.label(r, cfg.get('label'))}")
        env_name = "envelope_claim" if bound == "claim" and "envelope_claim" in s else \
            ("envelope_paper" if bound == "paper" else "envelope")
        env = s[env_name]
        if np.all(np.isfinite(env)):
            env_keys.add(tuple(np.round(env[:: max(1, len(env) // 20)], 9)))
        radii.append(_radii(s))
        rel = r.get("m.decay.release_s")
        if rel is not None:
            t_rel = float(rel)
    same = len(env_keys) <= 1
    for r, c in zip(rows, cols, strict=True):
        s = rep.series(r["key"])
        assert s is not None
        env_name = "envelope_claim" if bound == "claim" and "envelope_claim" in s else \
            ("envelope_paper" if bound == "paper" else "envelope")
        env = s[env_name]
        if not np.all(np.isfinite(env)):
            continue
        what = {"envelope": "envelope (eq. 61, 6/p′)",
                "envelope_claim": "claimed envelope (certificate at the claimed dbar)",
                "envelope_paper": "paper's envelope (printed κ, 4/p′)"}[env_name]
        if same:
            ax.plot(s["t"], env, color="k", ls="--", lw=1.6, label=what)
            break
        ax.plot(s["t"], env, color=c, ls="--", lw=1.0,
                label=f"{what}, {rep.label(r, cfg.get('label'))}" if len(rows) <= 4 else None)
    if cfg.get("paper_envelope", False) and bound != "paper":
        s = rep.series(rows[0]["key"])
        assert s is not None
        if np.all(np.isfinite(s["envelope_paper"])):
            ax.plot(s["t"], s["envelope_paper"], color="0.45", ls=":", lw=1.6,
                    label="paper's envelope as printed (4/p′)")
    fin = [rr for rr in radii if math.isfinite(rr["r_I"])]
    if fin:
        key = "claim" if bound == "claim" else ""
        suffix = "_paper" if bound == "paper" else ""
        r_I = max(rr["r_I" + suffix] for rr in fin)
        r_A = min(rr["r_A" + suffix] for rr in fin)
        if key:
            r_I = max(_num(r.get("m.claim.r_I")) for r in rows)
            r_A = min(_num(r.get("m.claim.r_A")) for r in rows)
        lo = 1e-4 if log else 0.0
        which = {"paper": " (as printed)", "claim": " (claimed)"}.get(bound, "")
        ax.axhspan(lo, r_A, color="tab:blue", alpha=0.08,
                   label=f"S_A{which}: ‖e‖ ≤ r_A = {r_A:.3g} rad")
        ax.axhspan(r_A, r_I, color="tab:green", alpha=0.10,
                   label=f"S_I{which}: ‖e‖ ≤ r_I = {r_I:.3g} rad")
        ax.axhline(r_A, color="tab:blue", lw=0.8)
        ax.axhline(r_I, color="tab:green", lw=0.8)
        ax.annotate(f"r_I = {r_I:.3g} rad", (0.0, r_I), xycoords=("axes fraction", "data"),
                    xytext=(4, 2), textcoords="offset points", va="bottom", fontsize=8,
                    color="darkgreen")
        ax.annotate(f"r_A = {r_A:.3g} rad", (0.0, r_A), xycoords=("axes fraction", "data"),
                    xytext=(4, -2), textcoords="offset points", va="top", fontsize=8,
                    color="tab:blue")
    if t_rel is not None:
        for a in axes[:, 0]:
            a.axvline(t_rel, color="k", ls=":", lw=1)
        ax.annotate("operator lets go", (t_rel, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -12), textcoords="offset points", fontsize=8)
    ax.set_ylabel("‖q_m − q_s‖ [rad]")
    if log:
        ax.set_yscale("log")
        lo_data = min(float(np.nanmin(np.maximum((rep.series(r["key"]) or {})["err"], 1e-12)))
                      for r in rows)
        hi = max(r_I if fin else 1.0, max(_num(r.get("error.max")) for r in rows))
        ax.set_ylim(max(lo_data * 0.5, 1e-5), hi * 2.0)
    else:
        ax.set_ylim(0, None)
    ax.set_xlim(0, tmax)
    ax.set_title(cfg.get("title", f"{rep.title}: master-slave error against the sets"))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    if withV:
        axv = axes[1, 0]
        drawn = False
        for r, c in zip(rows, cols, strict=True):
            s = rep.series(r["key"])
            assert s is not None
            if "V" not in s:
                continue
            axv.plot(s["t"], s["V"], color=c, lw=1.3,
                     label=f"V(t), {rep.label(r, cfg.get('label'))}")
            vb_name = "V_bound_claim" if bound == "claim" and "V_bound_claim" in s else \
                ("V_bound_paper" if bound == "paper" else "V_bound")
            if not same or not drawn:
                vlab = {"V_bound": "bound e^(−κt) V0 + τ²/(4κω) (eq. 61)",
                        "V_bound_claim": "claimed bound (eq. 61 at the claimed dbar)",
                        "V_bound_paper": "the paper's bound (eq. 61, printed κ)"}[vb_name]
                axv.plot(s["t"], s[vb_name], color="k" if same else c, ls="--", lw=1.4,
                         label=vlab if not drawn else None)
                drawn = True
        axv.set_yscale("log")
        axv.set_ylabel("V [J]")
        axv.set_title("Lyapunov–Krasovskii functional V (eq. 35) against its bound")
        axv.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    _finish(fig, path)
    over = sum(int(v) for r in rows
               if math.isfinite(v := _num(r.get("violations.envelope_ticks"))))
    return str(cfg.get("caption") or f"Error norm over time for {len(rows)} cell(s) with the "
               f"envelope and the S_I/S_A bands; {over} tick(s) over the envelope in all.")


def fig_sup_vs_bound(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    ycol = str(cfg.get("y", "error.max_after_release"))
    xcol = str(cfg.get("bound_col", "bounds.r_A"))
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in _OK
            and math.isfinite(_num(r.get(ycol))) and math.isfinite(_num(r.get(xcol)))]
    if not rows:
        raise ConfigError("sup_vs_bound: no finished cell with both columns")
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(rows) + 3), 4.6))
    x = np.arange(len(rows))
    y = np.array([_num(r.get(ycol)) for r in rows])
    rA = np.array([_num(r.get(xcol)) for r in rows])
    rAp = np.array([_num(r.get("bounds.r_A_paper")) for r in rows])
    cert = [bool(r.get("bounds.feasible")) for r in rows]
    ax.bar(x, y, color=["tab:blue" if c else "tab:gray" for c in cert], alpha=0.85,
           label=f"measured: {label_of(ycol)}")
    ax.scatter(x, rA, marker="_", s=900, color="tab:red", lw=2.5, zorder=3,
               label=f"{label_of(xcol)} (corrected)")
    if cfg.get("paper", True):
        ax.scatter(x, rAp, marker="_", s=600, color="0.35", lw=1.6, zorder=3,
                   label="r_A as printed (eq. 60)")
    for xi, yi, ri in zip(x, y, rA, strict=True):
        ax.annotate(f"{yi / ri:.2g}×", (xi, yi), xytext=(0, 3), textcoords="offset points",
                    ha="center", fontsize=8)
    ax.set_xticks(x)
    ax.set_xticklabels([rep.label(r, cfg.get("label")) for r in rows], rotation=35,
                       ha="right")
    if cfg.get("log", False):
        ax.set_yscale("log")
    else:
        ax.set_ylim(0, float(np.nanmax(np.r_[rA, rAp, y])) * 1.15)
    ax.set_ylabel("‖q_m − q_s‖ [rad]")
    ax.set_title(cfg.get("title", f"{rep.title}: measured error against r_A "
                 "(labels: measured / r_A)"))
    from matplotlib.patches import Patch

    h, lab = ax.get_legend_handles_labels()
    if not all(cert):
        h.append(Patch(color="tab:gray"))
        lab.append("grey bar: cell not certified")
    ax.legend(h, lab, loc=cfg.get("legend", "center right"))
    fig.tight_layout()
    _finish(fig, path)
    worst = float(np.max(y / rA))
    return str(cfg.get("caption") or f"{label_of(ycol)} per cell against r_A; the largest "
               f"ratio is {worst:.3g}.")


def _grid_values(rows: Sequence[Mapping[str, Any]], col: str) -> list[Any]:
    vals: list[Any] = []
    for r in rows:
        v = r.get(col)
        if v not in vals:
            vals.append(v)
    try:
        return sorted(vals, key=lambda v: float(v))
    except (TypeError, ValueError):
        return vals


def fig_map(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    from matplotlib.colors import LogNorm
    from matplotlib.lines import Line2D

    xcol, ycol = str(cfg["x"]), str(cfg["y"])
    vcol = str(cfg.get("value", "error.max"))
    rows = rep.select(cfg.get("cells"))
    xs, ys = _grid_values(rows, xcol), _grid_values(rows, ycol)
    Z = np.full((len(ys), len(xs)), np.nan)
    status: dict[tuple[int, int], dict[str, Any]] = {}
    for r in rows:
        i, j = ys.index(r.get(ycol)), xs.index(r.get(xcol))
        st = status.setdefault((i, j), {"cert": True, "paper": True, "sampled": True,
                                        "bad": False, "div": False})
        v = _num(r.get(vcol))
        if r.get("status") not in _OK:
            st["bad"] = True
        if r.get("m.diverged"):
            st["div"] = True
        st["cert"] &= bool(r.get("bounds.feasible"))
        st["paper"] &= bool(r.get("bounds.feasible_paper"))
        st["sampled"] &= r.get("bounds.sampled_ok") is not False
        if math.isfinite(v):
            Z[i, j] = v if math.isnan(Z[i, j]) else max(Z[i, j], v)  # worst over seeds
    fig, ax = plt.subplots(figsize=(max(5.5, 1.1 * len(xs) + 2.5), max(4.0, 0.8 * len(ys) + 2)))
    finite = Z[np.isfinite(Z) & (Z > 0)]
    cap = float(cfg.get("cap", math.inf))
    Zc = np.where(Z > cap, cap, Z)
    norm = LogNorm(vmin=float(np.min(finite)), vmax=float(min(np.max(finite), cap))) \
        if len(finite) else None
    im = ax.imshow(Zc, origin="lower", aspect="auto", cmap=cfg.get("cmap", "viridis"),
                   norm=norm)
    cb = fig.colorbar(im, ax=ax)
    cb.set_label(label_of(vcol) + (" (worst over seeds)" if len({r.get('seed') for r in rows})
                                   > 1 else ""))
    for (i, j), st in status.items():
        z = Z[i, j]
        if st["bad"] or not math.isfinite(z):
            ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=True, color="0.85",
                                       hatch="xx", ec="0.5"))
            ax.text(j, i, "failed" if st["bad"] else "no value", ha="center", va="center",
                    fontsize=8)
            continue
        txt = f"{z:.2g}" + (" (div.)" if st["div"] else "")
        ax.text(j, i - 0.28, txt, ha="center", va="center", fontsize=8, color="w",
                bbox={"boxstyle": "round,pad=0.15", "fc": "black", "alpha": 0.35, "lw": 0})
        if st["cert"]:
            ax.plot(j - 0.22, i + 0.18, marker="o", ms=11, mfc="none", mec="w", mew=2)
        if st["paper"]:
            ax.plot(j + 0.02, i + 0.18, marker="s", ms=9, mfc="none", mec="orange", mew=1.6)
        if not st["sampled"]:
            ax.plot(j + 0.25, i + 0.18, marker="x", ms=10, color="red", mew=2.2)
    ax.set_xticks(range(len(xs)))
    ax.set_xticklabels([fmt(v) for v in xs])
    ax.set_yticks(range(len(ys)))
    ax.set_yticklabels([fmt(v) for v in ys])
    ax.set_xlabel(cfg.get("xlabel", label_of(xcol)))
    ax.set_ylabel(cfg.get("ylabel", label_of(ycol)))
    ax.grid(False)
    ax.set_title(cfg.get("title", f"{rep.title}: {label_of(vcol)}"))
    handles = [Line2D([], [], marker="o", ls="", mfc="none", mec="k", mew=2,
                      label="certified (corrected Theorem 2)"),
               Line2D([], [], marker="s", ls="", mfc="none", mec="orange", mew=1.6,
                      label="accepted by the printed conditions"),
               Line2D([], [], marker="x", ls="", color="red", mew=2.2,
                      label="sampled-loop check fails")]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3,
              fontsize=8)
    fig.tight_layout()
    _finish(fig, path)
    ncert = sum(1 for st in status.values() if st["cert"])
    return str(cfg.get("caption") or f"{label_of(vcol)} over {label_of(xcol)} × "
               f"{label_of(ycol)}; {ncert} of {len(status)} cells certified.")


def fig_line(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    xcol = str(cfg["x"])
    ycols = cfg.get("y") or ["bounds.r_A", "error.steady"]
    if isinstance(ycols, str):
        ycols = [ycols]
    rows = rep.select(cfg.get("cells"))
    groups: dict[str, list[dict[str, Any]]] = {}
    gcol = cfg.get("group")
    for r in rows:
        groups.setdefault(str(r.get(gcol)) if gcol else "", []).append(r)
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    styles = cfg.get("styles") or {}
    cols = _colors(len(ycols) * max(1, len(groups)))
    ci = 0
    for g, grows in groups.items():
        grows = sorted(grows, key=lambda r: _num(r.get(xcol)))
        x = np.array([_num(r.get(xcol)) for r in grows])
        dashes = ["--", (0, (1, 1.5)), "-.", (0, (6, 2))]
        nth = 0
        for yc in ycols:
            y = np.array([_num(r.get(yc)) if r.get("status") in _OK or yc.startswith("bounds.")
                          else math.nan for r in grows])
            theory = yc.startswith("bounds.") or yc.startswith("m.claim.r")
            lab = label_of(yc) + (f" ({g})" if g else "")
            st = styles.get(yc, {})
            if theory:
                ax.plot(x, y, ls=st.get("ls", dashes[nth % len(dashes)]), color=cols[ci],
                        lw=1.8, label=st.get("label", lab))
                nth += 1
            else:  # measured: a line through the runs that converged, hollow marks for the rest
                div = np.array([bool(r.get("m.diverged")) for r in grows])
                yc_ok = np.where(div, math.nan, y)
                ax.plot(x, yc_ok, ls="-", marker=st.get("marker", "o"), color=cols[ci], lw=1.6,
                        label=st.get("label", lab))
                if np.any(div):
                    ax.plot(x[div], y[div], ls="", marker="o", mfc="none", color=cols[ci],
                            label=f"{label_of(yc)}, diverged run")
            ci += 1
        bad = [r for r in grows if r.get("status") not in _OK or r.get("m.diverged")]
        if bad:
            ax.scatter([_num(r.get(xcol)) for r in bad], [1.0] * len(bad), marker="x", s=70,
                       color="red", transform=ax.get_xaxis_transform(), clip_on=False,
                       zorder=4, label="run failed / diverged")
        nos = [r for r in grows if r.get("bounds.sampled_ok") is False]
        if nos:
            x0 = min(_num(r.get(xcol)) for r in nos)
            ax.axvspan(x0, max(x) * 1.05 if len(x) else x0, color="red", alpha=0.07,
                       label="sampled-loop check fails" if g == next(iter(groups)) else None)
    if cfg.get("logx", True):
        ax.set_xscale("log")
    if cfg.get("logy", True):
        ax.set_yscale("log")
    ax.set_xlabel(cfg.get("xlabel", label_of(xcol)))
    ax.set_ylabel(cfg.get("ylabel", "[rad]"))
    ax.set_title(cfg.get("title", rep.title))
    ax.legend(loc="best")
    fig.tight_layout()
    _finish(fig, path)
    return str(cfg.get("caption", f"{', '.join(label_of(c) for c in ycols)} against "
                       f"{label_of(xcol)}."))


def fig_decay(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    from matplotlib.lines import Line2D

    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in _OK
            and r.get("m.decay.release_s") is not None]
    rows = [r for r in rows if "V" in (rep.series(r["key"]) or {})]
    if not rows:
        raise ConfigError("decay: no cell with a release and V")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.8),
                                 gridspec_kw={"width_ratios": [1.5, 1]})
    kappas = sorted({_num(r.get("bounds.kappa")) for r in rows})
    kc = dict(zip(kappas, _colors(len(kappas)), strict=True))
    horizon = float(cfg.get("horizon_s", 3.0))
    lo = 1.0
    styles = ["-", "-.", ":", (0, (5, 1))]
    seeds = sorted({r.get("seed") for r in rows}, key=str)
    for r in rows:
        s = rep.series(r["key"])
        assert s is not None
        tr = float(r["m.decay.release_s"])
        sel = (s["t"] >= tr - 1e-9) & (s["t"] <= tr + horizon)
        tt = s["t"][sel] - tr
        V = s["V"][sel]
        if not len(V) or not V[0] > 0:
            continue
        k = _num(r.get("bounds.kappa"))
        ls = styles[seeds.index(r.get("seed")) % len(styles)]
        a1.plot(tt, V / V[0], color=kc[k], lw=1.5, ls=ls)
        lo = min(lo, float(np.min(V / V[0])))
    tt = np.linspace(0, horizon, 50)
    for k in kappas:
        a1.plot(tt, np.exp(-k * tt), color=kc[k], ls="--", lw=1.2)
    handles = [Line2D([], [], color=kc[k], lw=2, label=f"κ = {k:.3g}/s") for k in kappas]
    handles += [Line2D([], [], color="k", ls=styles[i % len(styles)], lw=1.5,
                       label=f"measured V/V(t_r), seed {sd}") for i, sd in enumerate(seeds)]
    handles.append(Line2D([], [], color="k", ls="--", lw=1.2,
                          label="guarantee e^(−κ(t−t_r)) (eq. 57)"))
    a1.legend(handles=handles, loc="lower left", fontsize=8)
    a1.set_yscale("log")
    a1.set_ylim(max(lo * 0.3, 1e-9), 2)
    a1.set_xlabel("time since the operator let go, t − t_r [s]")
    a1.set_ylabel("V(t) / V(t_r)  [–]")
    a1.set_title("V after release (solid) against the guaranteed decay (dashed)")
    kap = np.array([_num(r.get("bounds.kappa")) for r in rows])
    cols = [kc[k] for k in kap]
    fv = np.array([_num(r.get("m.decay.V_rate_fit")) for r in rows])
    fmin = np.array([_num(r.get("m.decay.V_rate_min")) for r in rows])
    fe = np.array([_num(r.get("m.decay.err_rate_fit")) for r in rows])
    a2.scatter(kap, fv, c=cols, marker="o", s=50, zorder=3, edgecolors="k",
               label="fitted rate of V")
    a2.scatter(kap, fmin, c=cols, marker="v", s=50, zorder=3, edgecolors="k",
               label="slowest rate of V: min −ln(V/V_r)/(t−t_r)")
    a2.scatter(kap / 2, fe, c=cols, marker="^", s=50, zorder=3, edgecolors="k",
               label="fitted rate of ‖e‖ (plotted at x = κ/2)")
    hi = float(np.nanmax(np.r_[fv, fe, fmin, kap])) * 2.0
    xx = np.array([min(float(np.nanmin(kap)) / 4, 0.01), hi])
    a2.plot(xx, xx, color="k", lw=1, label="measured = guaranteed (κ, resp. κ/2)")
    a2.fill_between(xx, xx[0] / 10, xx, color="red", alpha=0.07,
                    label="slower than guaranteed")
    a2.set_xscale("log")
    a2.set_yscale("log")
    a2.set_xlim(xx[0], hi)
    a2.set_ylim(xx[0], hi)
    a2.set_xlabel("guaranteed rate: κ for V, κ/2 for ‖e‖ [1/s]")
    a2.set_ylabel("measured rate [1/s]")
    a2.set_title("Measured decay rates against the guarantee")
    a2.legend(loc="lower right", fontsize=7.5)
    fig.suptitle(cfg.get("title", f"{rep.title}: exponential approach after release"))
    fig.tight_layout()
    _finish(fig, path)
    return str(cfg.get("caption", "V after the release against e^{-κ(t-t_r)}, and the fitted "
                       "rates against κ."))


def fig_compare(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    by = str(cfg.get("by", "controller.type"))
    facet = cfg.get("facet")
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in _OK]
    facets: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        facets.setdefault(str(r.get(facet)) if facet else "", []).append(r)
    names = _grid_values(rows, by)
    cmap = dict(zip(map(str, names), _colors(len(names)), strict=True))
    fig, axes = plt.subplots(len(facets), 3, figsize=(14, 3.9 * len(facets)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.3, 1.3, 0.9]})
    for fi, (fv, frows) in enumerate(facets.items()):
        a_e, a_t, a_b = axes[fi]
        flabel = cfg.get("facet_labels", {}).get(fv, fv)
        bars_ctrl, bars_op, labs = [], [], []
        for r in sorted(frows, key=lambda r: names.index(r.get(by))):
            s = rep.series(r["key"])
            if s is None:
                continue
            c = cmap[str(r.get(by))]
            lab = rep.label(r, cfg.get("label", by))
            a_e.plot(s["t"], s["err"], color=c, lw=1.3, label=lab)
            a_t.plot(s["t"], np.linalg.norm(s["tau_m"], axis=1), color=c, lw=1.2, label=lab)
            bars_ctrl.append(_num(r.get("m.energy.controllers_absorbed_J")))
            bars_op.append(_num(r.get("m.energy.operator_in_J")))
            labs.append(lab)
        s0 = rep.series(frows[0]["key"]) if frows else None
        if s0 is not None and cfg.get("show_tau_h", True):
            a_t.plot(s0["t"], np.linalg.norm(s0["tau_h"], axis=1), color="k", ls=":", lw=1.2,
                     label="‖τ_h‖ operator (same input)" if cfg.get("same_input", False)
                     else f"‖τ_h‖ operator ({rep.label(frows[0], cfg.get('label', by))})")
        if cfg.get("log", True):
            a_e.set_yscale("log")
            top = max((float(np.nanmax(ln.get_ydata())) for ln in a_e.get_lines()),
                      default=1.0)
            a_e.set_ylim(top * 1e-3, top * 2)
        a_e.set_title(f"{flabel}: position error")
        a_e.set_ylabel("‖q_m − q_s‖ [rad]")
        a_e.set_xlabel("time [s]")
        a_e.legend(loc="best")
        a_t.set_title(f"{flabel}: what the operator feels (master control torque)")
        a_t.set_ylabel("‖τ_m‖ [N m]")
        a_t.set_xlabel("time [s]")
        a_t.legend(loc="best")
        xb = np.arange(len(labs))
        a_b.bar(xb - 0.2, bars_ctrl, width=0.4, color=[cmap.get(lb, "tab:blue") for lb in labs],
                label="absorbed by the controllers −∫Σ τ_i·q̇_i dt")
        a_b.bar(xb + 0.2, bars_op, width=0.4, color="none", edgecolor="k", hatch="//",
                label="put in by the operator ∫ τ_h·q̇_m dt")
        a_b.axhline(0, color="k", lw=0.8)
        a_b.set_xticks(xb)
        a_b.set_xticklabels(labs, rotation=20)
        a_b.set_ylabel("energy over the run [J]")
        a_b.set_title(f"{flabel}: energy")
        top = max([v for v in bars_ctrl + bars_op if math.isfinite(v)] or [1.0])
        a_b.set_ylim(min(0.0, *[v for v in bars_ctrl if math.isfinite(v)]), top * 1.45)
        a_b.legend(loc="upper center", fontsize=7.5)
    fig.suptitle(cfg.get("title", f"{rep.title}: controllers on the same channel"), y=1.0)
    fig.tight_layout()
    _finish(fig, path)
    return str(cfg.get("caption", "Position error, master control torque and energy per "
                       "controller."))


def fig_bars(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = _plt()
    ycols = cfg.get("y") or ["m.ratio.steady_over_r_A"]
    if isinstance(ycols, str):
        ycols = [ycols]
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in _OK]
    if cfg.get("certified_only", False):
        rows = [r for r in rows if r.get("bounds.feasible")]
    if not rows:
        raise ConfigError("bars: no finished cell")
    fig, ax = plt.subplots(figsize=(min(15.0, max(6.5, 0.32 * len(rows) * len(ycols) + 3)),
                                    5.0))
    x = np.arange(len(rows))
    w = 0.8 / len(ycols)
    cols = _colors(len(ycols))
    for k, yc in enumerate(ycols):
        y = np.array([_num(r.get(yc)) for r in rows])
        ax.bar(x + (k - (len(ycols) - 1) / 2) * w, y, width=w, color=cols[k],
               label=cfg.get("labels", {}).get(yc, label_of(yc)))
        for xi, yi in zip(x, y, strict=True):
            if math.isfinite(yi):
                ax.annotate(f"{yi:.2g}", (xi + (k - (len(ycols) - 1) / 2) * w, yi),
                            xytext=(0, 2), textcoords="offset points", ha="center", fontsize=7)
    if cfg.get("one", True):
        ax.axhline(1.0, color="tab:red", lw=1.5, ls="--", label=cfg.get("one_label",
                                                                       "ratio 1: the bound"))
    ax.set_xticks(x)
    ax.set_xticklabels([rep.label(r, cfg.get("label")) for r in rows], rotation=30,
                       ha="right")
    if cfg.get("log", True):
        ax.set_yscale("log")
    ax.set_ylabel(cfg.get("ylabel", "ratio [–]"))
    ax.set_title(cfg.get("title", rep.title))
    ax.legend(loc="best")
    fig.tight_layout()
    _finish(fig, path)
    return str(cfg.get("caption", ", ".join(label_of(c) for c in ycols) + " per cell."))


FIGURES: dict[str, Callable[[Report, Mapping[str, Any], Path], str]] = {
    "timeseries": fig_timeseries, "sup_vs_bound": fig_sup_vs_bound, "map": fig_map,
    "line": fig_line, "decay": fig_decay, "compare": fig_compare, "bars": fig_bars,
}


def default_figures(rep: Report) -> list[dict[str, Any]]:
    figs: list[dict[str, Any]] = []
    ok = [r for r in rep.rows if r.get("status") in _OK]
    if ok and len(ok) <= 10:
        figs.append({"kind": "timeseries", "log": True, "V": True})
    if any(_num(r.get("error.max_after_release")) == _num(r.get("error.max_after_release"))
           for r in ok):
        figs.append({"kind": "sup_vs_bound"})
    num_axes = [a["column"] for a in rep.index.get("axes", []) if len(a["values"]) > 1]
    if len(num_axes) >= 2:
        figs.append({"kind": "map", "x": num_axes[0], "y": num_axes[1]})
    return figs


# --------------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------------

def markdown_table(rows: Sequence[Mapping[str, Any]], cols: Sequence[str],
                   label: Callable[[Mapping[str, Any]], str] | None = None) -> str:
    head = ["cell"] + [label_of(c) for c in cols]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = label(r) if label else str(r.get("name"))
        out.append("| " + " | ".join([name.replace("|", "/")] + [fmt(r.get(c)) for c in cols])
                   + " |")
    return "\n".join(out)


def draw_figures(rep: Report, img_dir: Path, prefix: str,
                 figures: Sequence[Mapping[str, Any]] | None = None
                 ) -> list[tuple[Path, str, str]]:
    """(png path, title, caption) of every figure of the report config."""
    figs = list(figures if figures is not None else
                (rep.cfg.get("figures") or default_figures(rep)))
    out = []
    for i, fc in enumerate(figs):
        kind = fc.get("kind")
        if kind not in FIGURES:
            raise ConfigError(f"report: figure {i + 1}: unknown kind {kind!r} "
                              f"(known: {', '.join(FIGURES)})")
        name = fc.get("name") or f"{prefix}{i + 1}_{kind}"
        path = img_dir / f"{name}.png"
        try:
            cap = FIGURES[str(kind)](rep, fc, path)
        except ConfigError as e:
            cap = f"(not drawn: {e})"
            path = Path("")
        out.append((path, str(fc.get("title", kind)), cap))
    return out


def make_report(results: str | Path, out: str | Path | None = None) -> Path:
    rep = Report(results)
    out_dir = Path(out) if out else rep.dir / "report"
    img = out_dir / "img"
    figs = draw_figures(rep, img, f"{rep.index.get('name')}_")
    cols = rep.cfg.get("table") or list(DEFAULT_TABLE)
    lines = [f"# {rep.title}", ""]
    if rep.index.get("description"):
        lines += [str(rep.index["description"]), ""]
    lines += [f"Sweep `{rep.index.get('spec_path')}`: {len(rep.rows)} cells, "
              f"{sum(r.get('status') == 'ok' for r in rep.rows)} ok "
              f"(teleop {rep.index.get('teleop_version')}).", ""]
    lines += [markdown_table(rep.rows, cols, rep.label), ""]
    for p, title, cap in figs:
        if str(p):
            lines += [f"![{title}](img/{p.name})", "", f"*{cap}*", ""]
        else:
            lines += [f"*{title}: {cap}*", ""]
    md = out_dir / "report.md"
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines))
    return md


def cmd_report(a: argparse.Namespace) -> int:
    md = make_report(a.results, a.out)
    print(md)
    return 0


def register(sub: Any) -> None:
    from teleop.lab.sweep import add_sweep_parser

    add_sweep_parser(sub)
    r = sub.add_parser("report", help="markdown tables and PNG figures of a sweep's results")
    r.add_argument("results", help="results folder of `teleop sweep` (or its results.json)")
    r.add_argument("--out", metavar="DIR", help="output folder (default RESULTS/report)")
    r.set_defaults(fn=cmd_report)
