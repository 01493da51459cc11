"""Benchmark 4: lockstep speed. The in-process engine (``teleop run --engine inproc``) against the
three processes (``--engine processes``), whole commands, measured in the same invocation
(interleaved, medians).

    python bench/lockstep.py [--duration 20] [--reps 3] [--cases planar2_20ms,iiwa_20ms,...]
                             [--engines inproc,processes]

Per case and engine, every repetition is one ``teleop run SCENARIO --engine E --quiet
--summary-json`` in a child process: "whole command" is its wall time from spawn to exit
(interpreter start, imports, planning with the constants from the cache, the run, the summary);
"run" is the summary's own ``timing.wall_time_s`` (from the plan to the summary: for the
processes their start-up, spawning and Zenoh, included); "loop" the sites' loops alone (the
processes' ``timing.<site>.wall_time_s``; in-process the same as "run" less robot set-up, not
separable from the command line, so the run figure is given). Then the ratio of the two engines'
whole-command RTFs and whether every digest is equal (it must be: same engine, same decisions).

Goals (2-core machine, issue 15): in-process, whole command of a 20 s run: >= 10x planar2 at
20 ms, >= 5x iiwa, >= 3x planar2 with a 1-tick delay; the three processes' loops >= 10x
planar2 and >= 5x iiwa at 20 ms, within 2x of the in-process engine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import ROOT, SCENARIOS, goal, median, print_machine, save_json, table  # noqa: E402

# name -> (scenario under bench/scenarios, goal RTF in-process (whole command), goal RTF of the
# three processes' loops)
CASES: dict[str, tuple[str, float | None, float | None]] = {
    "planar2_20ms": ("planar2_const20ms.toml", 10.0, 10.0),
    "iiwa_20ms": ("iiwa_const20ms.toml", 5.0, 5.0),
    "planar2_1ms": ("planar2_const1ms.toml", 3.0, None),
    "planar2_walk": ("../../scenarios/demo.toml", None, None),
}
ENGINES = ("inproc", "processes")


def run_command(scenario: Path, engine: str, duration_s: float) -> dict[str, Any]:
    """One whole ``teleop run``: its wall time from spawn to exit and its summary."""
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        out = Path(tmp) / "s.json"
        cmd = [sys.executable, "-m", "teleop.cli", "run", str(scenario), "--engine", engine,
               "--clock", "lockstep", "--duration", str(duration_s), "--quiet",
               "--summary-json", str(out)]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                           stdin=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-2000:]}")
        s = json.loads(out.read_text())
    t = s["timing"]
    loops = [t[site].get("wall_time_s") for site in ("master", "slave")]
    loop_s = max(x for x in loops if x is not None) if all(loops) else None
    return {"whole_s": wall, "run_s": t["wall_time_s"], "loop_s": loop_s,
            "digest": s["trajectory_digest"], "sim_s": s["duration_s"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--engines", default=",".join(ENGINES),
                    help="comma list of inproc, processes (default both, interleaved)")
    ap.add_argument("--json", help="write the raw figures here")
    a = ap.parse_args(argv)
    engines = [e for e in a.engines.split(",") if e]
    for e in engines:
        if e not in ENGINES:
            ap.error(f"unknown engine {e!r}")
    cases = [c for c in a.cases.split(",") if c]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}")
    print_machine("lockstep speed: the in-process engine vs the three processes, whole commands")
    rows, raw = [], {}
    for name in cases:
        scen, goal_in, goal_proc = CASES[name]
        path = (SCENARIOS / scen).resolve()
        runs: dict[str, list[dict[str, Any]]] = {e: [] for e in engines}
        for i in range(a.reps):  # interleaved, the order alternating: load hits both alike
            for e in engines if i % 2 == 0 else engines[::-1]:
                runs[e].append(run_command(path, e, a.duration))
        digests = {r["digest"] for rs in runs.values() for r in rs}
        rtf: dict[str, dict[str, float | None]] = {}
        for e, rs in runs.items():
            sim = rs[0]["sim_s"]
            rtf[e] = {"whole": median([sim / r["whole_s"] for r in rs]),
                      "run": median([sim / r["run_s"] for r in rs]),
                      "loop": median([sim / r["loop_s"] for r in rs])
                      if all(r["loop_s"] for r in rs) else None}
        ratio = (rtf["inproc"]["whole"] / rtf["processes"]["whole"]  # type: ignore[operator]
                 if len(engines) == 2 else None)
        # per interleaved pair: the in-process RTF over the processes' (a load spike hits both)
        ratios = ([rp["whole_s"] / ri["whole_s"]
                   for ri, rp in zip(runs["inproc"], runs["processes"], strict=True)]
                  if len(engines) == 2 else [])
        verdicts = []
        if "inproc" in rtf and goal_in is not None:
            w = rtf["inproc"]["whole"]
            verdicts.append(f"inproc >= {goal_in:g}x: {goal(w is not None and w >= goal_in)}")
        if "processes" in rtf and goal_proc is not None:
            lp = rtf["processes"]["loop"]
            ok = lp is not None and lp >= goal_proc
            verdicts.append(f"3-proc loop >= {goal_proc:g}x: {goal(ok)}")
        if ratio is not None and goal_proc is not None:
            verdicts.append(f"within 2x: {goal(ratio <= 2.0)}")

        def f(x: float | None) -> str:
            return "-" if x is None else f"{x:.2f}"

        rows.append([name,
                     *(f(rtf[e][k]) if e in rtf else "-" for e in ENGINES
                       for k in ("whole", "run", "loop") if not (e == "inproc" and k == "loop")),
                     f(ratio), f(median(ratios)) if ratios else "-",
                     "yes" if len(digests) == 1 else "NO", "; ".join(verdicts) or "-"])
        raw[name] = runs
        print(f"  {name}: " + ", ".join(
            f"{e} whole {[round(r['sim_s'] / r['whole_s'], 2) for r in rs]}"
            for e, rs in runs.items()), file=sys.stderr)
    print(f"\n{a.duration:g} s simulated per run, median of {a.reps} interleaved repetitions "
          "(real-time factors)")
    print(table(["case", "inproc whole", "inproc run", "3-proc whole", "3-proc run",
                 "3-proc loop", "inproc/3-proc whole", "paired", "digest equal", "goal"], rows))
    save_json(a.json, raw)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
