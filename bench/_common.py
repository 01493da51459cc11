"""What every benchmark prints: the machine, the versions, quantiles and a short table.

Benchmarks are scripts (``python bench/NAME.py``), never timed unit tests: timings on a shared
2-core VM are noisy (+-30 %, FACTS.md), so every script measures the things it compares side by
side in one run, repeats them interleaved, and reports medians and ratios.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import math
import os
import platform
import subprocess
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "bench" / "scenarios"
PACKAGES = ("pybullet", "eclipse-zenoh", "numpy", "msgpack", "rerun-sdk")


def machine() -> dict[str, Any]:
    """Cores, CPU, load, Python and package versions, and the source revision."""
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = md.version(p)
        except md.PackageNotFoundError:
            versions[p] = "-"
    rev = "-"
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                             capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, text=True, capture_output=True).stdout.strip()
        rev += "+dirty" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        pass
    return {
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "cpu": cpu,
        "loadavg_1m": os.getloadavg()[0],
        "python": platform.python_version(),
        "versions": versions,
        "revision": rev,
    }


def print_machine(title: str) -> dict[str, Any]:
    m = machine()
    vers = ", ".join(f"{k} {v}" for k, v in m["versions"].items())
    print(f"# {title}")
    print(f"machine: {m['cores']} cores ({m['cores_usable']} usable), {m['cpu']}, "
          f"load {m['loadavg_1m']:.2f} at start")
    print(f"python {m['python']}; {vers}; source {m['revision']}")
    busy = busy_processes()
    if busy:
        print("other busy processes (not ours, they share the cores): " + "; ".join(busy))
    return m


def busy_processes(threshold_pct: float = 20.0) -> list[str]:
    """Processes outside this benchmark using more than `threshold_pct` of a core right now."""
    try:
        out = subprocess.run(["ps", "-eo", "pid,ppid,pcpu,args", "--sort=-pcpu"], text=True,
                             capture_output=True, check=True).stdout.splitlines()[1:]
    except (OSError, subprocess.CalledProcessError):
        return []
    me = os.getpid()
    res = []
    for line in out:
        parts = line.split(None, 3)
        if len(parts) < 4:
            continue
        pid, ppid, pcpu, args = int(parts[0]), int(parts[1]), float(parts[2]), parts[3]
        if pcpu < threshold_pct:
            break
        if me in (pid, ppid) or args.startswith("ps "):
            continue
        res.append(f"{pcpu:.0f}% {args[:60]}")
    return res


def status_kib(pid: int, *fields: str) -> dict[str, int]:
    """The KiB figures ``fields`` of process `pid`'s /proc status (VmRSS, RssAnon, RssFile,
    ...), each 0 where absent or once the process is gone."""
    got = dict.fromkeys(fields, 0)
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key in got:
                got[key] = int(rest.split()[0])
    except OSError:
        pass
    return got


def rss_kib(pid: int) -> int:
    """Resident memory of process `pid` in KiB (VmRSS), 0 once it is gone."""
    return status_kib(pid, "VmRSS")["VmRSS"]


#: the child processes of a ``teleop run``, by their ``python -m`` module
RUN_CHILDREN = ("netem", "master_site", "slave_site")


def run_children(run_id: str) -> dict[str, int]:
    """The pids of run `run_id`'s children found so far (``teleop.procs.module_pid``)."""
    from teleop.procs import module_pid

    found = {m: module_pid(run_id, m) for m in RUN_CHILDREN}
    return {m: p for m, p in found.items() if p is not None}


def q(xs: Iterable[float] | np.ndarray, p: float) -> float:
    a = np.asarray(list(xs) if not isinstance(xs, np.ndarray) else xs, dtype=float)
    return float(np.percentile(a, p)) if len(a) else math.nan


def median(xs: Sequence[float]) -> float:
    return float(np.median(np.asarray(xs, dtype=float))) if len(xs) else math.nan


def fmt(x: Any, unit: str = "", digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return f"{x}{unit}"
    if isinstance(x, float):
        return f"{x:.{digits}g}{unit}" if abs(x) < 1e5 else f"{x:.3e}{unit}"
    return f"{x}{unit}"


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [[str(h) for h in headers]] + [[c if isinstance(c, str) else fmt(c) for c in r]
                                           for r in rows]
    w = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["| " + " | ".join(c.ljust(w[i]) for i, c in enumerate(r)) + " |" for r in cells]
    lines.insert(1, "|" + "|".join("-" * (x + 2) for x in w) + "|")
    return "\n".join(lines)


def save_json(path: str | None, obj: Any) -> None:
    if path:
        Path(path).write_text(json.dumps(obj, indent=2, default=float))
        print(f"(results written to {path})", file=sys.stderr)


def goal(ok: bool | None) -> str:
    return "-" if ok is None else ("met" if ok else "NOT met")
