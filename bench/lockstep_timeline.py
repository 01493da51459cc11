"""Where a lockstep cycle goes: the critical path of a three-process run, segment by segment.

    python bench/lockstep_timeline.py [--case planar2_20ms] [--duration 6] [--reps 2]

With a minimum delay of L ticks each site computes L ticks, publishes them as one batch and
waits until the other site's batch has come back through the middleman. One cycle is

    compute (L ticks)  ->  site to middleman  ->  middleman  ->  middleman to site  ->  compute

and the real-time factor is L ticks of simulated time over the cycle. The processes record one
event per message (`teleop/timeline.py`, on only when TELEOP_TIMELINE_DIR is set); this script
joins the three timelines (one monotonic clock on one host) and prints each segment's median and
p90, the cycle, and the RTF the median cycle allows.
"""

from __future__ import annotations

import argparse
import bisect
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import SCENARIOS, print_machine, q, save_json, table  # noqa: E402
from bench._testbed import run_testbed  # noqa: E402
from bench.lockstep import CASES  # noqa: E402
from teleop.net import timeline

_DIRECTION = {"master": "master_to_slave", "slave": "slave_to_master"}
_OTHER = {"master": "slave", "slave": "master"}


def segments(directory: str) -> dict[str, list[float]]:
    """Per segment, the durations (us) of every occurrence in one run."""
    ev = {n: timeline.load(directory, n) for n in ("master", "slave", "netem")}
    out: dict[str, list[float]] = {k: [] for k in (
        "compute a batch", "site -> middleman", "middleman", "middleman -> site",
        "site blocked", "cycle")}
    for site in ("master", "slave"):
        e = ev[site]
        takes = [t for t, k, _, _ in e if k == "take"]
        flushes = [t for t, k, _, _ in e if k == "flush"]
        waits = [t for t, k, _, _ in e if k == "wait"]
        for f in flushes:  # from the deliveries that let it compute to the batch it publishes
            i = bisect.bisect_right(takes, f) - 1
            if i >= 0:
                out["compute a batch"].append((f - takes[i]) / 1e3)
        out["cycle"] += [(b - a) / 1e3 for a, b in zip(flushes, flushes[1:], strict=False)]
        for w in waits:
            i = bisect.bisect_left(takes, w)
            if i < len(takes):
                out["site blocked"].append((takes[i] - w) / 1e3)
        d = _DIRECTION[site]
        ins = [t for t, k, tag, _ in ev["netem"] if k == "in" and tag == d]
        outs = [t for t, k, tag, _ in ev["netem"] if k == "out" and tag == d]
        # every flush is one message, handled in order: the i-th flush is the i-th arrival
        out["site -> middleman"] += [(b - a) / 1e3 for a, b in zip(flushes, ins, strict=False)]
        out["middleman"] += [(b - a) / 1e3 for a, b in zip(ins, outs, strict=False)]
        rtakes = [t for t, k, _, _ in ev[_OTHER[site]] if k == "take"]
        for o in outs:
            i = bisect.bisect_left(rtakes, o)
            if i < len(rtakes):
                out["middleman -> site"].append((rtakes[i] - o) / 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--case", default="planar2_20ms", choices=sorted(CASES))
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--json", help="write the raw segments here")
    a = ap.parse_args(argv)
    print_machine(f"lockstep cycle, segment by segment ({a.case})")
    scen = (SCENARIOS / CASES[a.case][0]).resolve()
    allseg: dict[str, list[float]] = {}
    rtfs = []
    batch_ticks: list[int] = []
    for _ in range(a.reps):
        with tempfile.TemporaryDirectory(prefix="timeline-") as tmp:
            os.environ[timeline.ENV] = tmp  # inherited by the three processes
            try:
                r = run_testbed(scen, clock="lockstep", duration_s=a.duration)
            finally:
                del os.environ[timeline.ENV]
            rtfs.append(r.rtf_loop)
            for k, v in segments(tmp).items():
                allseg.setdefault(k, []).extend(v)
            ks = [v for _, k, _, v in timeline.load(tmp, "master") if k == "flush"]
            batch_ticks.extend(b - a for a, b in zip(ks, ks[1:], strict=False))
    rows = [[k, f"{q(v, 50):.0f}", f"{q(v, 90):.0f}", len(v)] for k, v in allseg.items() if v]
    print(f"\n{a.reps} runs of {a.duration:g} s simulated; us; RTF of the loops "
          f"{', '.join(f'{x:.2f}' for x in rtfs)}")
    print(table(["segment", "p50", "p90", "n"], rows))
    cyc = q(allseg["cycle"], 50)
    path = sum(q(allseg[k], 50) for k in ("compute a batch", "site -> middleman", "middleman",
                                          "middleman -> site"))
    ticks = int(q(batch_ticks, 50))
    print(f"\nmedian cycle {cyc:.0f} us for {ticks} ticks: {ticks * 1e3 / cyc:.1f}x real time at "
          f"the median; the four segments' medians add up to {path:.0f} us "
          f"({ticks * 1e3 / path:.1f}x); the transport (three middle segments) is "
          f"{(path - q(allseg['compute a batch'], 50)) / path * 100:.0f} % of it")
    save_json(a.json, allseg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
