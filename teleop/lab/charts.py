"""The figures drawn from a sweep's table (one value per cell): measured against bound per
cell, a stability map over two parameters, columns against one parameter, grouped bars."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teleop.errors import ConfigError
from teleop.lab.labels import FINISHED, fmt, label_of, num
from teleop.lab.plotting import colors, finish, grid_values, pyplot
from teleop.lab.results import Report


def fig_sup_vs_bound(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = pyplot()
    ycol = str(cfg.get("y", "error.max_after_release"))
    xcol = str(cfg.get("bound_col", "bounds.r_A"))
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in FINISHED
            and math.isfinite(num(r.get(ycol))) and math.isfinite(num(r.get(xcol)))]
    if not rows:
        raise ConfigError("sup_vs_bound: no finished cell with both columns")
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(rows) + 3), 4.6))
    x = np.arange(len(rows))
    y = np.array([num(r.get(ycol)) for r in rows])
    rA = np.array([num(r.get(xcol)) for r in rows])
    rAp = np.array([num(r.get("bounds.r_A_paper")) for r in rows])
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
    worst = float(np.max(y / rA))
    return finish(fig, path, cfg, f"{label_of(ycol)} per cell against r_A; the largest "
                  f"ratio is {worst:.3g}.")


def fig_map(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = pyplot()
    from matplotlib.colors import LogNorm
    from matplotlib.lines import Line2D

    xcol, ycol = str(cfg["x"]), str(cfg["y"])
    vcol = str(cfg.get("value", "error.max"))
    rows = rep.select(cfg.get("cells"))
    xs, ys = grid_values(rows, xcol), grid_values(rows, ycol)
    Z = np.full((len(ys), len(xs)), np.nan)
    status: dict[tuple[int, int], dict[str, Any]] = {}
    for r in rows:
        i, j = ys.index(r.get(ycol)), xs.index(r.get(xcol))
        st = status.setdefault((i, j), {"cert": True, "paper": True, "sampled": True,
                                        "bad": False, "div": False})
        v = num(r.get(vcol))
        if r.get("status") not in FINISHED:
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
    ncert = sum(1 for st in status.values() if st["cert"])
    return finish(fig, path, cfg, f"{label_of(vcol)} over {label_of(xcol)} × "
                  f"{label_of(ycol)}; {ncert} of {len(status)} cells certified.")


def fig_line(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = pyplot()
    xcol = str(cfg["x"])
    ycols = cfg.get("y") or ["bounds.r_A", "error.steady"]
    if isinstance(ycols, str):
        ycols = [ycols]
    rows = rep.select(cfg.get("cells"))
    groups: dict[str, list[dict[str, Any]]] = {}
    gcol = cfg.get("group")
    gfmt = str(cfg.get("group_format", "{}"))  # how a group's value reads in the legend
    for r in rows:
        groups.setdefault(str(r.get(gcol)) if gcol else "", []).append(r)
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    styles = cfg.get("styles") or {}
    cols = colors(len(ycols) * max(1, len(groups)))
    ci = 0
    for g, grows in groups.items():
        grows = sorted(grows, key=lambda r: num(r.get(xcol)))
        x = np.array([num(r.get(xcol)) for r in grows])
        dashes = ["--", (0, (1, 1.5)), "-.", (0, (6, 2))]
        nth = 0
        for yc in ycols:
            y = np.array([num(r.get(yc)) if r.get("status") in FINISHED or yc.startswith("bounds.")
                          else math.nan for r in grows])
            theory = yc.startswith("bounds.") or yc.startswith("m.claim.r")
            lab = label_of(yc) + (f" ({gfmt.format(g)})" if g else "")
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
        bad = [r for r in grows if r.get("status") not in FINISHED or r.get("m.diverged")]
        if bad:
            ax.scatter([num(r.get(xcol)) for r in bad], [1.0] * len(bad), marker="x", s=70,
                       color="red", transform=ax.get_xaxis_transform(), clip_on=False,
                       zorder=4, label="run failed / diverged")
        nos = [r for r in grows if r.get("bounds.sampled_ok") is False]
        if nos:
            x0 = min(num(r.get(xcol)) for r in nos)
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
    return finish(fig, path, cfg, f"{', '.join(label_of(c) for c in ycols)} against "
                  f"{label_of(xcol)}.")


def fig_bars(rep: Report, cfg: Mapping[str, Any], path: Path) -> str:
    plt = pyplot()
    ycols = cfg.get("y") or ["m.ratio.steady_over_r_A"]
    if isinstance(ycols, str):
        ycols = [ycols]
    rows = [r for r in rep.select(cfg.get("cells")) if r.get("status") in FINISHED]
    if cfg.get("certified_only", False):
        rows = [r for r in rows if r.get("bounds.feasible")]
    if not rows:
        raise ConfigError("bars: no finished cell")
    fig, ax = plt.subplots(figsize=(min(15.0, max(6.5, 0.32 * len(rows) * len(ycols) + 3)),
                                    5.0))
    x = np.arange(len(rows))
    w = 0.8 / len(ycols)
    cols = colors(len(ycols))
    for k, yc in enumerate(ycols):
        y = np.array([num(r.get(yc)) for r in rows])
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
    return finish(fig, path, cfg, ", ".join(label_of(c) for c in ycols) + " per cell.")
