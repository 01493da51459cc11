"""``teleop netem|master|slave ARGS``: one process of the testbed by hand, exactly
``python -m netem|master_site|slave_site ARGS`` (this process becomes it)."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any


def cmd_forward(module: str) -> Callable[[argparse.Namespace], int]:
    def run(a: argparse.Namespace) -> int:
        os.execv(sys.executable, [sys.executable, "-m", module, *a.rest])

    return run


def register(sub: Any) -> None:
    for name, module in (("netem", "netem"), ("master", "master_site"), ("slave", "slave_site")):
        f = sub.add_parser(name, help=f"run the {name} process by hand (python -m {module})",
                           add_help=False)
        f.add_argument("rest", nargs=argparse.REMAINDER)
        f.set_defaults(fn=cmd_forward(module))
