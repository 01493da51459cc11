"""What this host allows a 1 kHz loop, with nothing of the testbed in it (issue 15, wall goals).

    python bench/host_floor.py [--seconds 20] [--work-us 40] [--copies 1,3] [--reps 2]

Each copy is a process running the sites' own ``teleop.site.clock.Pacer`` at 1 kHz with a
busy ``--work-us`` per tick (a site's control step is ~40 us) and nothing else: no Zenoh, no
Python thread besides the loop, no message. ``--copies 3`` runs three at once, as many loops as
a wall run has (both sites and the middleman) on a machine's cores. SCHED_OTHER only: copies
at one SCHED_FIFO priority are what starved this host once (the testbed's ``--realtime`` puts
the middleman above the sites). Per configuration, over every copy: the fraction of ticks whose
work ended after the next deadline (the sites' ``deadline_miss_fraction``), and the tick
period's p99 and p99.9.

The wall goals of issue 15 (misses <= 0.1 %, period p99 <= 1.1 ms) are for the whole testbed;
a bare loop that misses them here says the host, not the testbed, sets the floor. Interleaved
repetitions (``--reps``), medians.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import ROOT, median, print_machine, table  # noqa: E402


def child(seconds: float, work_us: float, start_ns: int) -> None:
    from teleop.site.clock import Pacer

    n = int(seconds * 1000)
    periods = np.zeros(n)
    pacer = Pacer(start_ns, 0.001)
    work_ns = int(work_us * 1000)
    for k in range(n):
        t, periods[k] = pacer.wait(k)
        while time.monotonic_ns() - t < work_ns:
            pass
        pacer.done(k)
    print(json.dumps({"n": n, "overruns": pacer.overruns,
                      "periods": periods[1:].tolist()}))


def run(copies: int, seconds: float, work_us: float) -> dict[str, float]:
    start_ns = time.monotonic_ns() + 1_500_000_000  # all copies start on the same tick
    procs = [subprocess.Popen(
        [sys.executable, __file__, "--child", "--seconds", str(seconds), "--work-us",
         str(work_us), "--start-ns", str(start_ns)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(copies)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=seconds + 120)
        if p.returncode:
            raise SystemExit(f"a loop failed (exit {p.returncode}): {err.strip()[-600:]}")
        outs.append(json.loads(out))
    per = np.concatenate([np.array(o["periods"]) for o in outs])
    return {"misses_pct": 100 * sum(o["overruns"] for o in outs) / sum(o["n"] for o in outs),
            "p99_ms": float(np.quantile(per, 0.99)) * 1e3,
            "p999_ms": float(np.quantile(per, 0.999)) * 1e3}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--work-us", type=float, default=40.0)
    ap.add_argument("--copies", default="1,3")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--start-ns", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.seconds, a.work_us, a.start_ns)
        return 0
    print_machine(f"host floor: the sites' Pacer at 1 kHz, {a.work_us:g} us of work per tick, "
                  f"{a.seconds:g} s per run")
    cases = [int(c) for c in a.copies.split(",")]
    got: dict[int, list[dict[str, float]]] = {c: [] for c in cases}
    for rep in range(a.reps):
        for case in cases if rep % 2 == 0 else cases[::-1]:
            r = run(case, a.seconds, a.work_us)
            got[case].append(r)
            print(f"  {case} loop(s), rep {rep}: "
                  f"misses {r['misses_pct']:.3f} %, period p99 {r['p99_ms']:.3f} ms, "
                  f"p99.9 {r['p999_ms']:.3f} ms", flush=True)
    rows = [[str(c), f"{median([g['misses_pct'] for g in got[c]]):.3f}",
             f"{median([g['p99_ms'] for g in got[c]]):.3f}",
             f"{median([g['p999_ms'] for g in got[c]]):.3f}"] for c in cases]
    print()
    print(table(["loops at once", "misses %", "period p99 ms", "period p99.9 ms"],
                rows))
    print("goals of the whole testbed: misses <= 0.1 %, period p99 <= 1.1 ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
