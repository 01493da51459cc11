"""``teleop report RESULTS``: markdown tables and PNG figures of a sweep's results."""

from __future__ import annotations

import argparse
from typing import Any


def cmd_report(a: argparse.Namespace) -> int:
    from teleop.lab.report import make_report  # matplotlib: only for this command

    print(make_report(a.results, a.out))
    return 0


def register(sub: Any) -> None:
    r = sub.add_parser("report", help="markdown tables and PNG figures of a sweep's results")
    r.add_argument("results", help="results folder of `teleop sweep` (or its results.json)")
    r.add_argument("--out", metavar="DIR", help="output folder (default RESULTS/report)")
    r.set_defaults(fn=cmd_report)
