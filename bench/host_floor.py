"""What this host allows a 1 kHz loop, with nothing of the testbed in it (issue 15, wall goals).

    python bench/host_floor.py [--seconds 20] [--work-us 40] [--copies 1,3] [--reps 2]
                               [--realtime off,on]

Each copy is a process running the sites' own ``teleop.site.clock.Pacer`` at 1 kHz with a
busy ``--work-us`` per tick (a site's control step is ~40 us) and nothing else: no Zenoh, no
Python thread besides the loop, no message. ``--copies 3`` runs three at once, as many loops as
a wall run has (both sites and the middleman) on a machine's cores. ``--realtime on`` puts
them at SCHED_FIFO in the testbed's own order (``teleop.realtime``: the first copy at the
middleman's priority, the others at the sites', each under RLIMIT_RTTIME; refused with one
line where the host does not permit it), every loop blocking between its ticks. Per
configuration, over every copy: the fraction of ticks whose work ended after the next deadline
(the sites' ``deadline_miss_fraction``), and the tick period's p99 and p99.9.

The wall goals of issue 15 (misses <= 0.1 %, period p99 <= 1.1 ms) are for the whole testbed;
a bare loop that misses them here says the host, not the testbed, sets the floor. Interleaved
repetitions (``--reps``), medians.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import ROOT, median, print_machine, table  # noqa: E402


def child(seconds: float, work_us: float, start_ns: int, priority: int) -> None:
    from teleop.site.clock import Pacer

    if priority:
        from teleop import realtime

        realtime.enter("host_floor", priority)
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


def run(copies: int, seconds: float, work_us: float, fifo: bool) -> dict[str, float]:
    from teleop import realtime

    start_ns = time.monotonic_ns() + 1_500_000_000  # all copies start on the same tick
    prio = [0 if not fifo else realtime.MIDDLEMAN_PRIORITY if i == 0 and copies > 1
            else realtime.SITE_PRIORITY for i in range(copies)]
    procs = [subprocess.Popen(
        [sys.executable, __file__, "--child", "--seconds", str(seconds), "--work-us",
         str(work_us), "--start-ns", str(start_ns), "--priority", str(prio[i])],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, **realtime.CHILD_ENV) if fifo else None)
        for i in range(copies)]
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
    ap.add_argument("--realtime", default="off", help="off, on, or off,on")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--priority", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--start-ns", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.seconds, a.work_us, a.start_ns, a.priority)
        return 0
    print_machine(f"host floor: the sites' Pacer at 1 kHz, {a.work_us:g} us of work per tick, "
                  f"{a.seconds:g} s per run")
    modes = [m == "on" for m in a.realtime.split(",")]
    if any(modes):
        from teleop import realtime

        why = realtime.host_refusal()
        if why:
            print(f"--realtime on: {why}")
            return 2
    cases = [(int(c), m) for m in modes for c in a.copies.split(",")]
    got: dict[tuple[int, bool], list[dict[str, float]]] = {c: [] for c in cases}
    for rep in range(a.reps):
        for case in cases if rep % 2 == 0 else cases[::-1]:
            r = run(case[0], a.seconds, a.work_us, case[1])
            got[case].append(r)
            print(f"  {case[0]} loop(s), {'FIFO' if case[1] else 'OTHER'}, rep {rep}: "
                  f"misses {r['misses_pct']:.3f} %, period p99 {r['p99_ms']:.3f} ms, "
                  f"p99.9 {r['p999_ms']:.3f} ms", flush=True)
    rows = [[str(c[0]), "FIFO" if c[1] else "OTHER",
             f"{median([g['misses_pct'] for g in got[c]]):.3f}",
             f"{median([g['p99_ms'] for g in got[c]]):.3f}",
             f"{median([g['p999_ms'] for g in got[c]]):.3f}"] for c in cases]
    print()
    print(table(["loops at once", "policy", "misses %", "period p99 ms", "period p99.9 ms"],
                rows))
    print("goals of the whole testbed: misses <= 0.1 %, period p99 <= 1.1 ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
