"""Benchmark 4: lockstep speed. Real-time factor of whole three-process runs against the bare
single-process loop stepping the same robots with the same controller, same agents and the same
channel decisions, measured in the same invocation (interleaved, medians).

    python bench/lockstep.py [--duration 10] [--reps 3] [--cases planar2_20ms,iiwa_20ms,...]

Per case it prints the bare loop (us per site-tick, RTF), the three-process run (RTF of the
sites' loop, RTF including the ~3 s of process start-up, time each site spent blocked on the
horizon, CPU per process per tick), the ratio of the two, and whether the digests are equal
(they must be: same engine, same decisions).

Goals (2-core machine): >= 10x (planar2) and >= 5x (iiwa) on a channel of >= 20 ms, within 3x of
the bare loop; >= 3x for planar2 with a 1-tick minimum delay.
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._bare import run_bare  # noqa: E402
from bench._common import SCENARIOS, goal, median, print_machine, save_json, table  # noqa: E402
from bench._testbed import run_testbed  # noqa: E402

# name -> (scenario under bench/scenarios, goal RTF of the three-process loop)
CASES: dict[str, tuple[str, float | None]] = {
    "planar2_20ms": ("planar2_const20ms.toml", 10.0),
    "iiwa_20ms": ("iiwa_const20ms.toml", 5.0),
    "planar2_1ms": ("planar2_const1ms.toml", 3.0),
    "planar2_walk": ("../../scenarios/demo.toml", None),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--json", help="write the raw figures here")
    a = ap.parse_args(argv)
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    print_machine("lockstep speed: three processes vs the bare single-process loop")
    rows, raw = [], {}
    for name in a.cases.split(","):
        scen, target = CASES[name]
        path = (SCENARIOS / scen).resolve()
        plan = make_plan(load_scenario(path, {"run.duration_s": a.duration,
                                              "run.clock": "lockstep"}))
        bare, tb = [], []
        for _ in range(a.reps):  # interleaved: the machine's load hits both alike
            gc.collect()  # not during the timed loop
            bare.append(run_bare(plan))
            tb.append(run_testbed(path, clock="lockstep", duration_s=a.duration).lighten())
        digests_equal = all(b.digest == t.digest for b, t in zip(bare, tb, strict=True))
        n = plan.scenario.s.run.n_ticks
        rtf_bare = median([b.rtf for b in bare])
        rtf_loop = median([t.rtf_loop for t in tb])
        rtf_total = median([t.rtf_total for t in tb])
        wait = median([max(t.finals[s].get("lockstep_wait_s") or 0 for s in t.finals)
                       / t.loop_s for t in tb])
        cpu = {p: median([t.cpu_loop_s.get(p, 0.0) / n * 1e6 for t in tb])
               for p in ("master", "slave", "netem")}
        ratio = rtf_bare / rtf_loop
        ok = None if target is None else (rtf_loop >= target and ratio <= 3.0)
        rows.append([name, f"{median([b.us_per_site_tick for b in bare]):.1f}",
                     f"{rtf_bare:.2f}", f"{rtf_loop:.2f}", f"{rtf_total:.2f}",
                     f"{ratio:.2f}", f"{wait * 100:.0f}%",
                     f"{cpu['master']:.0f}/{cpu['slave']:.0f}/{cpu['netem']:.0f}",
                     "yes" if digests_equal else "NO",
                     "-" if target is None else f">= {target:g}x, <= 3x: {goal(ok)}"])
        raw[name] = {"bare": [vars(b) for b in bare],
                     "testbed": [{"rtf_loop": t.rtf_loop, "rtf_total": t.rtf_total,
                                  "loop_s": t.loop_s, "startup_s": t.startup_s,
                                  "cpu_loop_s": t.cpu_loop_s, "threads_cpu_s": t.threads_cpu_s,
                                  "finals": t.finals, "digest": t.digest} for t in tb]}
        print(f"  {name}: bare {[round(b.rtf, 2) for b in bare]}, "
              f"3-proc loop {[round(t.rtf_loop, 2) for t in tb]}", file=sys.stderr)
    print(f"\n{a.duration:g} s simulated per run, median of {a.reps} interleaved repetitions")
    print(table(["case", "bare us/site-tick", "bare RTF", "3-proc RTF (loop)",
                 "3-proc RTF (with start-up)", "bare/3-proc", "site blocked",
                 "CPU us/tick m/s/netem", "digest equal", "goal"], rows))
    save_json(a.json, raw)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
