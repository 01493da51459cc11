"""Cost of one site's control tick (``SiteEngine.tick``) in the bare single-process loop.

Prints the machine and its load, then per case the wall and CPU microseconds per site-tick of
``run_bare`` (median over ``--reps`` interleaved repetitions) and the trajectory digest, which
must not change when the tick is made faster (compare the digest with the one printed before the
change: old and new code cannot run side by side in one process). ``--profile`` adds a cProfile
top 15 (by own time) of one run per case.

    .venv/bin/python bench/engine_tick.py [--duration 3] [--reps 5] [--cases planar2,iiwa]
"""

from __future__ import annotations

import argparse
import os
import pstats
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._bare import BareResult, run_bare  # noqa: E402
from bench._common import SCENARIOS, print_machine  # noqa: E402
from teleop.plan import Plan, make_plan  # noqa: E402
from teleop.scenario import load_scenario  # noqa: E402

CASES = {"planar2": "planar2_const20ms.toml", "iiwa": "iiwa_const20ms.toml"}


def plan_of(case: str, duration_s: float) -> Plan:
    return make_plan(load_scenario(SCENARIOS / CASES[case],
                                   {"run.duration_s": duration_s, "run.clock": "lockstep"}))


def profile(case: str, plan: Plan, top: int = 15) -> None:
    fd, path = tempfile.mkstemp(suffix=".prof")
    os.close(fd)
    try:
        r = run_bare(plan, profile=path)
        # per call of SiteEngine.tick: two per loop tick
        print(f"\n## cProfile {case} ({r.n_ticks} ticks, profiled: "
              f"{r.us_per_site_tick:.1f} us/site-tick), top {top} by own time")
        pstats.Stats(path).sort_stats("tottime").print_stats(top)
    finally:
        os.unlink(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cases", default=",".join(CASES), help="comma list of " + ", ".join(CASES))
    ap.add_argument("--profile", action="store_true", help="also a cProfile top 15 per case")
    a = ap.parse_args(argv)
    cases = [c for c in a.cases.split(",") if c]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}")
    print_machine("SiteEngine.tick cost, bare loop")
    plans = {c: plan_of(c, a.duration) for c in cases}
    runs: dict[str, list[BareResult]] = {c: [] for c in cases}
    for _ in range(a.reps):  # interleaved, so that a load spike hits every case alike
        for c in cases:
            runs[c].append(run_bare(plans[c]))
    print(f"\n{'case':8} {'us/site-tick':>12} {'cpu us':>8} {'min':>7} {'max':>7}  digest")
    for c in cases:
        rs = runs[c]
        wall = [r.us_per_site_tick for r in rs]
        digests = {r.digest for r in rs}
        dg = digests.pop() if len(digests) == 1 else "NOT DETERMINISTIC: " + ",".join(digests)
        print(f"{c:8} {statistics.median(wall):12.1f} "
              f"{statistics.median(r.cpu_us_per_site_tick for r in rs):8.1f} "
              f"{min(wall):7.1f} {max(wall):7.1f}  {dg}")
    print(f"load {os.getloadavg()[0]:.2f} at the end")
    if a.profile:
        for c in cases:
            profile(c, plans[c])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
