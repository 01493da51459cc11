"""What every figure shares: matplotlib on the Agg backend (no display needed), the colours,
saving a figure and returning its caption, and the grid of values of a column."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "savefig.dpi": 110, "font.size": 9.5,
                         "axes.titlesize": 10.5, "axes.grid": True, "grid.alpha": 0.3,
                         "legend.fontsize": 8.5, "legend.framealpha": 0.85})
    return plt


def colors(n: int) -> list[Any]:
    cmap = pyplot().get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def finish(fig: Any, path: Path, cfg: Mapping[str, Any], caption: str) -> str:
    """Lay out, save and close ``fig``; return the figure's caption (the config's, if given,
    else ``caption``)."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    pyplot().close(fig)
    return str(cfg.get("caption") or caption)


def grid_values(rows: Sequence[Mapping[str, Any]], col: str) -> list[Any]:
    """The distinct values of a column, sorted when they are numbers (else in table order)."""
    vals: list[Any] = []
    for r in rows:
        v = r.get(col)
        if v not in vals:
            vals.append(v)
    try:
        return sorted(vals, key=lambda v: float(v))
    except (TypeError, ValueError):
        return vals
