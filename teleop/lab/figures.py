"""The figures of a sweep's results: each kind a function ``(report, config, png path) ->
caption``. What ``teleop report`` draws is the ``[report]`` table of the sweep SPEC::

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
    group = "dbar_m2s_s"              # optional: one set of lines per value of this column,
    group_format = "dbar {} s"        #   named so in the legend
    [[report.figures]]
    kind = "decay"                    # V after release against e^{-kappa t}; fitted rates
    [[report.figures]]
    kind = "compare"                  # controllers on one trace: error, felt torque, energy
    by = "controller.type"
    facet = "environment.scene"
    [[report.figures]]
    kind = "bars"                     # grouped bars of ratio columns, a line at 1
    y = ["m.ratio.steady_over_r_A"]

Every figure has a title, axis labels with units and a legend; the kinds drawn from the time
series are here, those drawn from the table's columns in ``charts.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teleop.errors import ConfigError
from teleop.lab.charts import fig_bars, fig_line, fig_map, fig_sup_vs_bound
from teleop.lab.labels import FINISHED, num
from teleop.lab.plotting import colors, finish, grid_values, pyplot
from teleop.lab.results import Report


def _radii(ser: Mapping[str, np.ndarray]) -> dict[str, float]:
    r = ser["radii"]  # the order analyse() stores them in
    return {"r_I": float(r[0]), "r_A": float(r[1]), "r_I_paper": float(r[2]),
            "r_A_paper": float(r[3]), "kappa": float(r[4]), "kappa_paper": float(r[5])}


def _bound_name(stem: str, bound: str, s: Mapping[str, np.ndarray]) -> str:
    """The series of the bound a figure draws: the cell's own, the paper's, or the claimed
    certificate's (where the cell has one)."""
    if bound == "claim" and f"{stem}_claim" in s:
        return f"{stem}_claim"
    return f"{stem}_paper" if bound == "paper" else stem


_ENVELOPES = {"envelope": "envelope (eq. 61, 6/p′)",
              "envelope_claim": "claimed envelope (certificate at the claimed dbar)",
              "envelope_paper": "paper's envelope (printed κ, 4/p′)"}
_V_BOUNDS = {"V_bound": "bound e^(−κt) V0 + τ²/(4κω) (eq. 61)",
             "V_bound_claim": "claimed bound (eq. 61 at the claimed dbar)",
             "V_bound_paper": "the paper's bound (eq. 61, printed κ)"}


def _draw_envelopes(ax: Any, rep: Report, rows: Sequence[Mapping[str, Any]],
                    series: Sequence[Mapping[str, np.ndarray]], cols: Sequence[Any],
                    cfg: Mapping[str, Any], bound: str) -> bool:
    """The error envelope of each cell, or one black line when they all have the same; whether
    they do."""
    env_keys: set[tuple[float, ...]] = set()
    for s in series:
        env = s[_bound_name("envelope", bound, s)]
        if np.all(np.isfinite(env)):
            env_keys.add(tuple(np.round(env[:: max(1, len(env) // 20)], 9)))
    same = len(env_keys) <= 1
    for r, s, c in zip(rows, series, cols, strict=True):
        env_name = _bound_name("envelope", bound, s)
        env = s[env_name]
        if not np.all(np.isfinite(env)):
            continue
        what = _ENVELOPES[env_name]
        if same:
            ax.plot(s["t"], env, color="k", ls="--", lw=1.6, label=what)
            break
        ax.plot(s["t"], env, color=c, ls="--", lw=1.0,
                label=f"{what}, {rep.label(r, cfg.get('label'))}" if len(rows) <= 4 else None)
    if cfg.get("paper_envelope", False) and bound != "paper":
        s = series[0]
        if np.all(np.isfinite(s["envelope_paper"])):
            ax.plot(s["t"], s["envelope_paper"], color="0.45", ls=":", lw=1.6,
                    label="paper's envelope as printed (4/p′)")
    return same


def _draw_sets(ax: Any, rows: Sequence[Mapping[str, Any]],
               series: Sequence[Mapping[str, np.ndarray]], bound: str, log: bool
               ) -> float | None:
    """The S_A and S_I bands (the largest r_I and the smallest r_A of the cells); r_I, or None
    when no cell has finite radii."""
    radii = [_radii(s) for s in series]
    fin = [rr for rr in radii if math.isfinite(rr["r_I"])]
    if not fin:
        return None
    if bound == "claim":
        r_I = max(num(r.get("m.claim.r_I")) for r in rows)
        r_A = min(num(r.get("m.claim.r_A")) for r in rows)
    else:
        suffix = "_paper" if bound == "paper" else ""
        r_I = max(rr["r_I" + suffix] for rr in fin)
        r_A = min(rr["r_A" + suffix] for rr in fin)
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
    return r_I


def _draw_V(axv: Any, rep: Report, rows: Sequence[Mapping[str, Any]],
            series: Sequence[Mapping[str, np.ndarray]], cols: Sequence[Any],
            cfg: Mapping[str, Any], bound: str, same: bool) -> None:
    """V(t) of each cell against its bound (one black line when the cells share it)."""
    drawn = False
    for r, s, c in zip(rows, series, cols, strict=True):
        if "V" not in s:
            continue
        axv.plot(s["t"], s["V"], color=c, lw=1.3, label=f"V(t), {rep.label(r, cfg.get('label'))}")
        vb_name = _bound_name("V_bound", bound, s)
        if not same or not drawn:
            axv.plot(s["t"], s[vb_name], color="k" if same else c, ls="--", lw=1.4,
                     label=_V_BOUNDS[vb_name] if not drawn else None)
            drawn = True
    axv.set_yscale("log")
    axv.set_ylabel("V [J]")
    axv.set_title("Lyapunov–Krasovskii functional V (eq. 35) against its bound")
    axv.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)


def fig_timeseries(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    """The error norm of each cell over time with the envelope and the S_I / S_A bands; with
    ``V = true`` a second panel of V against its bound. ``bound``: "own" (each cell's
    certificate), "paper" (the printed constants) or "claim" (the SPEC's [claim])."""
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in FINISHED]
    pairs = [(r, s) for r in rows if (s := rep.series(r["key"])) is not None]
    if not pairs:
        raise ConfigError("timeseries: no finished cell with a series")
    rows = [r for r, _ in pairs]
    series = [s for _, s in pairs]
    withV = bool(cfg.get("V", False)) and any("V" in s for s in series)
    log = bool(cfg.get("log", False))
    bound = str(cfg.get("bound", "own"))
    fig, axes = pyplot().subplots(2 if withV else 1, 1, figsize=(12.5, 7.4 if withV else 4.8),
                                  sharex=True, squeeze=False)
    ax = axes[0, 0]
    cols = colors(len(rows))
    for r, s, c in zip(rows, series, cols, strict=True):
        ax.plot(s["t"], s["err"], color=c, lw=1.3,
                label=f"‖q_m − q_s‖, {rep.label(r, cfg.get('label'))}")
    same = _draw_envelopes(ax, rep, rows, series, cols, cfg, bound)
    r_I = _draw_sets(ax, rows, series, bound, log)
    releases = [float(rel) for r in rows if (rel := r.get("m.decay.release_s")) is not None]
    if releases:
        t_rel = releases[-1]
        for a in axes[:, 0]:
            a.axvline(t_rel, color="k", ls=":", lw=1)
        ax.annotate("operator lets go", (t_rel, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -12), textcoords="offset points", fontsize=8)
    ax.set_ylabel("‖q_m − q_s‖ [rad]")
    if log:
        ax.set_yscale("log")
        lo_data = min(float(np.nanmin(np.maximum(s["err"], 1e-12))) for s in series)
        hi = max(r_I if r_I is not None else 1.0, max(num(r.get("error.max")) for r in rows))
        ax.set_ylim(max(lo_data * 0.5, 1e-5), hi * 2.0)
    else:
        ax.set_ylim(0, None)
    ax.set_xlim(0, max(float(s["t"][-1]) for s in series))
    ax.set_title(cfg.get("title", f"{rep.title}: master-slave error against the sets"))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    if withV:
        _draw_V(axes[1, 0], rep, rows, series, cols, cfg, bound, same)
    axes[-1, 0].set_xlabel("time [s]")
    over = sum(int(v) for r in rows
               if math.isfinite(v := num(r.get("violations.envelope_ticks"))))
    return finish(fig, path, cfg, f"Error norm over time for {len(rows)} cell(s) with the "
                  f"envelope and the S_I/S_A bands; {over} tick(s) over the envelope in all.")


def fig_decay(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = pyplot()
    from matplotlib.lines import Line2D

    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in FINISHED
            and r.get("m.decay.release_s") is not None]
    rows = [r for r in rows if "V" in (rep.series(r["key"]) or {})]
    if not rows:
        raise ConfigError("decay: no cell with a release and V")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.8),
                                 gridspec_kw={"width_ratios": [1.5, 1]})
    kappas = sorted({num(r.get("bounds.kappa")) for r in rows})
    kc = dict(zip(kappas, colors(len(kappas)), strict=True))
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
        k = num(r.get("bounds.kappa"))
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
    kap = np.array([num(r.get("bounds.kappa")) for r in rows])
    cols = [kc[k] for k in kap]
    fv = np.array([num(r.get("m.decay.V_rate_fit")) for r in rows])
    fmin = np.array([num(r.get("m.decay.V_rate_min")) for r in rows])
    fe = np.array([num(r.get("m.decay.err_rate_fit")) for r in rows])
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
    return finish(fig, path, cfg, "V after the release against e^{-κ(t-t_r)}, and the "
                  "fitted rates against κ.")


def fig_compare(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = pyplot()
    by = str(cfg.get("by", "controller.type"))
    facet = cfg.get("facet")
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in FINISHED]
    facets: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        facets.setdefault(str(r.get(facet)) if facet else "", []).append(r)
    names = grid_values(rows, by)
    cmap = dict(zip(map(str, names), colors(len(names)), strict=True))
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
            bars_ctrl.append(num(r.get("m.energy.controllers_absorbed_J")))
            bars_op.append(num(r.get("m.energy.operator_in_J")))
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
    return finish(fig, path, cfg, "Position error, master control torque and energy per "
                  "controller.")


#: a figure: (report, figure config, png path) -> caption
FigureFn = Callable[[Report, Mapping[str, Any], Path], str]
FIGURES: dict[str, FigureFn] = {
    "timeseries": fig_timeseries, "sup_vs_bound": fig_sup_vs_bound, "map": fig_map,
    "line": fig_line, "decay": fig_decay, "compare": fig_compare, "bars": fig_bars,
}


def default_figures(rep: Report) -> list[dict[str, Any]]:
    figs: list[dict[str, Any]] = []
    ok = [r for r in rep.rows if r.get("status") in FINISHED]
    if ok and len(ok) <= 10:
        figs.append({"kind": "timeseries", "log": True, "V": True})
    if any(num(r.get("error.max_after_release")) == num(r.get("error.max_after_release"))
           for r in ok):
        figs.append({"kind": "sup_vs_bound"})
    num_axes = [a["column"] for a in rep.index.get("axes", []) if len(a["values"]) > 1]
    if len(num_axes) >= 2:
        figs.append({"kind": "map", "x": num_axes[0], "y": num_axes[1]})
    return figs


def figure_fn(cfg: Mapping[str, Any], where: str) -> FigureFn:
    """The function that draws a figure config's ``kind``."""
    kind = cfg.get("kind")
    if kind not in FIGURES:
        raise ConfigError(f"{where}: unknown kind {kind!r} (known: {', '.join(FIGURES)})")
    return FIGURES[str(kind)]
