"""``python -m dashboards [--out DIR] [NAME ...]``: (re)generate the ``.rbl`` blueprint files.

The files are generated, not committed: the blueprint format follows the Rerun version, and
``teleop replay`` regenerates them when they are missing.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from dashboards import DASHBOARDS, DEFAULT, save_all


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dashboards", description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", metavar="NAME",
                   help=f"dashboards to write (default all: {', '.join(DASHBOARDS)})")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent,
                   help="directory for the .rbl files (default: the dashboards package)")
    p.add_argument("--list", action="store_true", help="list the dashboards and exit")
    a = p.parse_args(argv)
    if a.list:
        for name in DASHBOARDS:
            print(name + ("  (default)" if name == DEFAULT else ""))
        return 0
    bad = [n for n in a.names if n not in DASHBOARDS]
    if bad:
        print(f"python -m dashboards: unknown dashboard {', '.join(bad)} "
              f"(have {', '.join(DASHBOARDS)})", file=sys.stderr)
        return 2
    for path in save_all(a.out, a.names or None):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
