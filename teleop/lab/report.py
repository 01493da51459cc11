"""``teleop report``: a sweep's results as ``report.md`` with a markdown table and PNG figures.

``make_report(RESULTS, DIR)`` reads a results folder written by ``teleop sweep`` and writes
``report.md`` and ``img/*.png`` into DIR (default ``RESULTS/report``); what it draws is the
``[report]`` table of the sweep SPEC (figures.py), by default a standard set.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from teleop.errors import ConfigError
from teleop.lab.figures import default_figures, figure_fn
from teleop.lab.labels import DEFAULT_TABLE, fmt, label_of
from teleop.lab.results import Report


def markdown_table(rows: Sequence[Mapping[str, Any]], cols: Sequence[str],
                   label: Callable[[Mapping[str, Any]], str] | None = None) -> str:
    head = ["cell"] + [label_of(c) for c in cols]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = label(r) if label else str(r.get("name"))
        out.append("| " + " | ".join([name.replace("|", "/")] + [fmt(r.get(c)) for c in cols])
                   + " |")
    return "\n".join(out)


def figure_markdown(title: str, link: str, caption: str) -> list[str]:
    """The lines that show a drawn figure, with its caption under it."""
    return [f"![{title}]({link})", "", f"*{caption}*", ""]


def draw_figures(rep: Report, img_dir: Path, prefix: str,
                 figures: Sequence[Mapping[str, Any]] | None = None
                 ) -> list[tuple[Path | None, str, str]]:
    """(png path, title, caption) of every figure of the report config; a figure the results
    cannot draw (no finished cell, say) has no path and says why in its caption."""
    figs = list(figures if figures is not None else
                (rep.cfg.get("figures") or default_figures(rep)))
    # every kind checked before anything is drawn: a typo fails at once
    fns = [figure_fn(fc, f"report: figure {i + 1}") for i, fc in enumerate(figs)]
    out: list[tuple[Path | None, str, str]] = []
    for i, (fc, fn) in enumerate(zip(figs, fns, strict=True)):
        name = fc.get("name") or f"{prefix}{i + 1}_{fc['kind']}"
        path = img_dir / f"{name}.png"
        title = str(fc.get("title", fc["kind"]))
        try:
            out.append((path, title, fn(rep, fc, path)))
        except ConfigError as e:
            out.append((None, title, f"(not drawn: {e})"))
    return out


def make_report(results: str | Path, out: str | Path | None = None) -> Path:
    rep = Report(results)
    out_dir = Path(out) if out else rep.dir / "report"
    figs = draw_figures(rep, out_dir / "img", f"{rep.index.get('name')}_")
    cols = rep.cfg.get("table") or list(DEFAULT_TABLE)
    lines = [f"# {rep.title}", ""]
    if rep.index.get("description"):
        lines += [str(rep.index["description"]), ""]
    lines += [f"Sweep `{rep.index.get('spec_path')}`: {len(rep.rows)} cells, "
              f"{sum(r.get('status') == 'ok' for r in rep.rows)} ok "
              f"(teleop {rep.index.get('teleop_version')}).", ""]
    lines += [markdown_table(rep.rows, cols, rep.label), ""]
    for p, title, cap in figs:
        if p is not None:
            lines += figure_markdown(title, f"img/{p.name}", cap)
        else:
            lines += [f"*{title}: {cap}*", ""]
    md = out_dir / "report.md"
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines))
    return md
