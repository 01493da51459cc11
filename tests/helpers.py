"""Running the real processes from tests: bounded in time, always cleaned up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def teleop(*args: str, timeout: float = 240.0, check: bool = True,
           env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``teleop ARGS`` as a child process; its exit code is part of the interface."""
    cmd = [sys.executable, "-m", "teleop.cli", *args]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, **(env or {})), stdin=subprocess.DEVNULL)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(args)} exited {p.returncode}\n{p.stderr[-3000:]}")
    return p


def run_summary(tmp: Path, scenario: str | Path, *extra: str, name: str = "summary",
                timeout: float = 240.0) -> dict[str, Any]:
    out = tmp / f"{name}.json"
    teleop("run", str(scenario), "--quiet", "--summary-json", str(out), *extra, timeout=timeout)
    result: dict[str, Any] = json.loads(out.read_text())
    return result
