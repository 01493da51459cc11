"""Reliability figures: how fast lost peers are detected and how fast a run shuts down.

    .venv/bin/python bench/reliability.py [--repeat N] [--skip-load]

Each case is a real `teleop run` of scenarios/demo.toml on loopback, with a fault injected into
one of its processes (SIGKILL, SIGSTOP, SIGTERM). Printed: median and worst over the repeats,
next to the goals (detection within 1 s, shutdown within 2 s), and the false-alarm count of the
1 s Zenoh lease on a loaded machine (two CPU hogs beside a wall-clock run, no fault injected).
Times are measured from the fault to the observed effect on this host's monotonic clock.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from teleop.procs import module_pid

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenarios" / "demo.toml"


def _pids(run_id: str, module: str) -> list[int]:
    p = module_pid(run_id, module)
    return [] if p is None else [p]


def _wait_pid(run_id: str, module: str, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        p = _pids(run_id, module)
        if p:
            return p[0]
        time.sleep(0.02)
    raise RuntimeError(f"{module} of {run_id} never appeared")


def _run(run_id: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "teleop.cli", "run", str(DEMO), "--quiet",
                             "--run-id", run_id, *extra], cwd=ROOT, text=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _orphans(run_id: str) -> int:
    return sum(len(_pids(run_id, m)) for m in ("netem", "master_site", "slave_site"))


def lockstep_fault(i: int, victim: str, sig: int) -> dict[str, float | int]:
    """A peer killed or frozen in lockstep: time until `teleop run` has exited (everything
    stopped, exit code 3)."""
    run_id = f"bench-{victim}-{sig}-{i}"
    p = _run(run_id, "--duration", "120")
    pid = _wait_pid(run_id, victim)
    _wait_pid(run_id, "master_site" if victim != "master_site" else "slave_site")
    time.sleep(3.0)
    t0 = time.monotonic()
    os.kill(pid, sig)
    rc = p.wait(60)
    took = time.monotonic() - t0
    if sig == signal.SIGSTOP:
        with contextlib.suppress(ProcessLookupError):  # the launcher already killed it
            os.kill(pid, signal.SIGCONT)
    time.sleep(0.5)
    return {"seconds": took, "rc": rc, "orphans": _orphans(run_id)}


def sigterm_shutdown(i: int) -> dict[str, float | int]:
    run_id = f"bench-term-{i}"
    with tempfile.TemporaryDirectory() as d:
        p = _run(run_id, "--duration", "120", "--save", str(Path(d) / "r.rrd"))
        _wait_pid(run_id, "slave_site")
        time.sleep(3.0)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        rc = p.wait(60)
        took = time.monotonic() - t0
        size = (Path(d) / "r.rrd").stat().st_size
    return {"seconds": took, "rc": rc, "orphans": _orphans(run_id), "rrd_bytes": size}


def wall_detection(i: int, freeze_s: float = 1.5) -> dict[str, float | int]:
    """Wall clock: the slave frozen; time until the master's safe hold (from its event tick)."""
    run_id = f"bench-hold-{i}"
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        p = _run(run_id, "--clock", "wall", "--duration", "8", "--summary-json", str(out))
        pid = _wait_pid(run_id, "slave_site")
        time.sleep(4.0)
        t_stop = time.monotonic_ns()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(freeze_s)
        os.kill(pid, signal.SIGCONT)
        p.wait(120)
        s = json.loads(out.read_text())
    m = s["timing"]["master"]
    t0 = m.get("t0_monotonic_ns")
    dt_ns = 1e9 / s["control_rate_hz"]
    holds = [e for e in s["safe_hold"]["master"]["events"] if e["event"] == "hold"]
    if t0 is None:
        return {"seconds": float("nan"), "holds": len(holds)}
    after = [e for e in holds if t0 + e["tick"] * dt_ns >= t_stop]
    if not after:
        return {"seconds": float("nan"), "holds": len(holds)}
    return {"seconds": (t0 + after[0]["tick"] * dt_ns - t_stop) / 1e9, "holds": len(holds)}


def _hog(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


def false_alarms(duration_s: float = 20.0) -> dict[str, int]:
    """Wall clock, no fault, two CPU hogs: does the 1 s lease or the peer timeout fire?"""
    run_id = "bench-load"
    stop_at = time.monotonic() + duration_s + 15
    hogs = [mp.Process(target=_hog, args=(stop_at,)) for _ in range(2)]
    for h in hogs:
        h.start()
    try:
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "s.json"
            p = _run(run_id, "--clock", "wall", "--duration", str(duration_s),
                     "--summary-json", str(out))
            rc = p.wait(duration_s + 120)
            s = json.loads(out.read_text()) if out.exists() else {}
    finally:
        for h in hogs:
            h.terminate()
    holds = {k: len([e for e in v["events"] if e["event"] == "hold"])
             for k, v in s.get("safe_hold", {}).items()}
    return {"rc": rc, "master_holds": holds.get("master", -1),
            "slave_holds": holds.get("slave", -1),
            "miss_master": s.get("timing", {}).get("master", {}).get("deadline_miss_fraction")}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-load", action="store_true")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, {platform.platform()}, Python "
          f"{platform.python_version()}")
    rows = []
    for name, fn, goal in (
        ("lockstep: slave SIGKILL -> run stopped", lambda i: lockstep_fault(
            i, "slave_site", signal.SIGKILL), 2.0),
        ("lockstep: netem SIGKILL -> run stopped", lambda i: lockstep_fault(
            i, "netem", signal.SIGKILL), 2.0),
        ("lockstep: slave SIGSTOP -> run stopped", lambda i: lockstep_fault(
            i, "slave_site", signal.SIGSTOP), 2.0),
        ("SIGTERM to teleop run -> all stopped", sigterm_shutdown, 2.0),
        ("wall: slave SIGSTOP -> master safe hold", wall_detection, 1.0),
    ):
        res = [fn(i) for i in range(a.repeat)]
        secs = [r["seconds"] for r in res]
        extra = {k: [r[k] for r in res] for k in res[0] if k != "seconds"}
        rows.append((name, statistics.median(secs), max(secs), goal, extra))
    print(f"\n{'case':44s} {'median s':>9s} {'worst s':>9s} {'goal s':>7s}  details")
    for name, med, worst, goal, extra in rows:
        ok = "ok" if worst <= goal else "MISSED"
        print(f"{name:44s} {med:9.3f} {worst:9.3f} {goal:7.1f}  {ok} {extra}")
    if not a.skip_load:
        print("\nfalse alarms under load (wall, 20 s, 2 CPU hogs, no fault):", false_alarms())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
