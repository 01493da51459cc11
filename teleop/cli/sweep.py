"""``teleop sweep SPEC``: run a grid of lockstep experiments into a results folder (resumable)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from teleop.errors import ConfigError


def cmd_sweep(a: argparse.Namespace) -> int:
    # imported here: every command parses this one's flags too (start-up, issue 15)
    from teleop.lab.cells import expand
    from teleop.lab.results import Results
    from teleop.lab.runner import run_sweep
    from teleop.lab.spec import load_spec

    spec = load_spec(a.spec)
    out = Path(a.out) if a.out else Path("results") / spec.name
    if a.list:
        res = Results(out)
        for c in expand(spec):
            st = (res.result(c.key) or {}).get("status", "pending")
            print(f"{c.key}  {st:<10} {c.name}")
        return 0
    if a.jobs < 1:
        raise ConfigError("--jobs: must be >= 1")
    rows = run_sweep(spec, out, jobs=a.jobs, scheduler=a.scheduler, force=a.force,
                     quiet=a.quiet, engine=a.engine)
    # a refused cell (uncertified, not allowed) or an incomplete one is a result, not a failure
    bad = [r for r in rows if r.get("status") not in ("ok", "incomplete", "refused")]
    if not a.quiet:
        print(f"results: {out / 'results.csv'} ({len(rows)} cells, "
              f"{sum(r.get('status') == 'ok' for r in rows)} ok, "
              f"{sum(r.get('status') == 'refused' for r in rows)} refused, {len(bad)} failed)")
    return 1 if bad else 0


def register(sub: Any) -> None:
    p = sub.add_parser("sweep", help="run a grid of lockstep experiments (resumable)")
    p.add_argument("spec", help="sweep SPEC.toml")
    p.add_argument("--out", metavar="DIR", help="results folder (default results/<name>)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="cells in parallel here")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cells on a Dask cluster (tcp://HOST:PORT)")
    p.add_argument("--engine", choices=("inproc", "processes"), default="inproc",
                   help="inproc: each cell in one process (default; the same trajectory and "
                   "summary); processes: each cell as the three processes")
    p.add_argument("--force", action="store_true", help="re-run cells already done")
    p.add_argument("--list", action="store_true", help="list the cells and their status")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_sweep)
