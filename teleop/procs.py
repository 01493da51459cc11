"""The processes of a run, found by their command line (every process of a run carries
``--run-id RUN``): for tests and benchmarks that signal, watch or measure one of them."""

from __future__ import annotations

import os
from pathlib import Path


def run_processes(run_id: str) -> dict[int, list[str]]:
    """pid -> argv of every live process started with ``--run-id run_id`` (not this one)."""
    out: dict[int, list[str]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            raw = Path(f"/proc/{d}/cmdline").read_bytes()
        except OSError:
            continue  # gone meanwhile
        args = raw.decode(errors="replace").split("\0")
        if any(a == "--run-id" and b == run_id for a, b in zip(args, args[1:], strict=False)):
            out[int(d)] = args
    return out


def module_pid(run_id: str, module: str) -> int | None:
    """The pid of the run's ``python -m module`` process (netem, master_site, slave_site)."""
    for pid, args in run_processes(run_id).items():
        if any(a == "-m" and b == module for a, b in zip(args, args[1:], strict=False)):
            return pid
    return None
