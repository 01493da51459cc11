"""Human-facing output of a run: the summary table and a progress bar (rich)."""

from __future__ import annotations

import math
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as RichProgress
from rich.table import Table


def _f(x: Any, unit: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return (f"{x:.4g}" if math.isfinite(x) else str(x)) + unit
    return f"{x}{unit}"


def print_summary(s: dict[str, Any], console: Console | None = None) -> None:
    con = console or Console(stderr=False)
    b, e, v = s["bounds"], s["error"], s["violations"]
    con.print(f"[bold]{s['scenario']}[/]: {s['controller']}, {s['clock']}, seed {s['seed']}, "
              f"{_f(s['duration_s'], ' s')} at {_f(s['control_rate_hz'], ' Hz')}")
    t = Table(title="||q_m - q_s|| [rad] against the sets (corrected; paper as printed)")
    for col in ("max", "rms", "steady", "after release", "final", "r_I", "r_A",
                "r_I paper", "r_A paper", "certified"):
        t.add_column(col)
    t.add_row(_f(e["max"]), _f(e["rms"]), _f(e["steady"]), _f(e["max_after_release"]),
              _f(e["final"]), _f(b["r_I"]), _f(b["r_A"]), _f(b["r_I_paper"]),
              _f(b["r_A_paper"]), _f(b["feasible"]))
    con.print(t)
    vt = Table(title="violations [ticks]")
    for k in v:
        vt.add_column(k.replace("_ticks", "").replace("_", " "))
    vt.add_row(*[("[red]" + str(x) + "[/]") if x else "0" for x in v.values()])
    con.print(vt)
    nt = Table(title="network (age at use: the delay the proof sees)")
    for col in ("direction", "age mean", "age p99", "age max", "sent", "delivered", "lost",
                "dup", "reord", "rejected"):
        nt.add_column(col)
    for d in ("master_to_slave", "slave_to_master"):
        dl, nw = s["delay"][d], s["network"].get(d, {})
        nt.add_row(d, _f(dl["mean_s"], " s"), _f(dl["p99_s"], " s"), _f(dl["max_s"], " s"),
                   _f(nw.get("sent")), _f(nw.get("delivered")), _f(nw.get("lost")),
                   _f(nw.get("duplicated")), _f(nw.get("reordered")), _f(nw.get("rejected")))
    con.print(nt)
    tm = s.get("timing", {})
    line = f"wall {_f(tm.get('wall_time_s'), ' s')}, real-time factor " \
           f"{_f(tm.get('realtime_factor'))}"
    for site in ("master", "slave"):
        st = tm.get(site) or {}
        if st.get("period_p50_s") is not None:
            line += (f"; {site} period p50 {_f(st['period_p50_s'] * 1e3, ' ms')} "
                     f"p99 {_f(st['period_p99_s'] * 1e3, ' ms')}, misses "
                     f"{_f(st['deadline_miss_fraction'])}")
    con.print(line)
    con.print(f"trajectory digest {s['trajectory_digest'][:16]}…"
              + ("" if s.get("complete", True) else "  [red]INCOMPLETE[/]"))
    for w in warnings(s):
        con.print(f"[yellow]warning:[/] {w}")


MISS_WARN = 0.01  # a wall-clock run that missed more deadlines than this is told so


def warnings(s: dict[str, Any]) -> list[str]:
    """What a user must not overlook in a summary: the delay bound broken (the certificate
    does not cover the run), and a host that could not keep the wall-clock rate."""
    out = []
    n = s["violations"].get("age_over_dbar_ticks") or 0
    if n:
        out.append(f"the sample in use was older than dbar on {n} ticks: the certificate "
                   "(Theorem 2) does not cover this run")
    tm = s.get("timing") or {}
    missed = {site: (tm.get(site) or {}).get("deadline_miss_fraction") for site in
              ("master", "slave")}
    bad = {k: v for k, v in missed.items() if isinstance(v, int | float) and v > MISS_WARN}
    if bad:
        which = ", ".join(f"{k} {v:.1%}" for k, v in bad.items())
        out.append(f"deadlines missed ({which}): this host did not keep "
                   f"{_f(s['control_rate_hz'], ' Hz')} with three processes "
                   "(bench/README.md: wall-clock figures and what they need)")
    return out


class Progress:
    """Ticks done out of the total, on stderr, only where a terminal shows it."""

    def __init__(self, total: int, *, enabled: bool) -> None:
        self.enabled = enabled
        self.p: RichProgress | None = None
        if enabled:
            self.p = RichProgress(TextColumn("run"), BarColumn(), MofNCompleteColumn(),
                                  TimeElapsedColumn(), console=Console(stderr=True),
                                  transient=True)
            self.p.start()
            self.task = self.p.add_task("run", total=total)

    def update(self, done: int) -> None:
        if self.p is not None:
            self.p.update(self.task, completed=max(0, done))

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()
            self.p = None
