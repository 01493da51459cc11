"""Benchmark 5: the cost of Rerun logging to a control loop.

    python bench/logging_cost.py [--ticks 20000] [--duration 10] [--reps 3]

Two measurements, side by side in one invocation:

A. In the loop (the hook for site-side logging): a site's tick loop (the bare engine of one
   site, robot and agent included) with and without logging each flushed 100-tick telemetry
   batch, either synchronously (``Recorder.log_site_batch``) or through ``AsyncRecorder`` (what a
   site would use: the loop only enqueues). Reported per tick and as a share of the 1 ms period,
   with the worst tick (a batch tick) against the period.
B. Whole runs: the sites' loop time and CPU per tick in lockstep, and deadline misses in wall
   time, with the launcher's recording (``teleop run --save``) off and on. Today the observer
   logs, not the sites, so this is what logging costs the control loops through the shared cores.

Goal: logging <= 5 % of the control period, and never a missed deadline because of it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from bench._common import SCENARIOS, goal, median, print_machine, save_json, table  # noqa: E402
from bench._testbed import run_testbed  # noqa: E402

TELE_BATCH = 100  # ticks per telemetry batch (teleop.site.process.TELE_BATCH)


def site_loop(plan, n_ticks: int, mode: str, rrd: str | None):  # type: ignore[no-untyped-def]
    """One site (master) ticking alone against a still remote, logging per `mode`."""
    from master_site.operators import make_operator
    from teleop.recording.writer import AsyncRecorder, Recorder
    from teleop.robot.arm import Robot
    from teleop.site.engine import ReleaseBuffer, SiteEngine

    sc = plan.scenario.s
    rec = arec = None
    if mode != "off":
        rec = Recorder(run_id=f"bench-{mode}", role="master", save=rrd, out=sys.stderr)
        rec.log_metadata(plan)
        if mode == "async":
            arec = AsyncRecorder(rec)
    with Robot(sc.robot.urdf, time_step_s=plan.dt_s / sc.run.physics_substeps) as rb:
        eng = SiteEngine(plan, "master", rb, make_operator(plan, rb), TELE_BATCH)
        box = ReleaseBuffer(eng.initial_remote())
        tick_s = np.zeros(n_ticks)
        c0 = time.thread_time()
        t_all = time.perf_counter()
        for k in range(n_ticks):
            t0 = time.perf_counter()
            eng.tick(k, box.take(k))
            if eng.buf.full:
                tr = eng.buf.flush()
                if tr is not None:
                    if arec is not None:
                        arec.log_site_batch(tr, plan.dt_s)
                    elif rec is not None:
                        rec.log_site_batch(tr, plan.dt_s)
            tick_s[k] = time.perf_counter() - t0
        wall = time.perf_counter() - t_all
        cpu = time.thread_time() - c0
    dropped = arec.dropped if arec is not None else 0
    if arec is not None:
        arec.close()
    elif rec is not None:
        rec.close()
    return {"wall_s": wall, "cpu_s": cpu, "tick_s": tick_s, "dropped": dropped}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ticks", type=int, default=20000, help="A: ticks per loop")
    ap.add_argument("--duration", type=float, default=10.0, help="B: simulated s per run")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--skip-runs", action="store_true", help="A only")
    ap.add_argument("--json", help="write the raw figures here")
    a = ap.parse_args(argv)
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    print_machine("logging cost: control loop with and without Rerun logging")
    scen = SCENARIOS / "planar2_const20ms.toml"
    plan = make_plan(load_scenario(scen))
    tmp = Path(tempfile.mkdtemp(prefix="bench-logging-"))
    modes = ("off", "sync", "async")
    res: dict[str, list[dict]] = {m: [] for m in modes}  # type: ignore[type-arg]
    for i in range(a.reps):
        for m in modes:
            rrd = str(tmp / f"{m}{i}.rrd") if m != "off" else None
            res[m].append(site_loop(plan, a.ticks, m, rrd))
    period_us = plan.dt_s * 1e6
    base = median([r["wall_s"] for r in res["off"]]) / a.ticks * 1e6
    rows = []
    for m in modes:
        per_tick = median([r["wall_s"] for r in res[m]]) / a.ticks * 1e6
        cpu = median([r["cpu_s"] for r in res[m]]) / a.ticks * 1e6
        batch_ticks = np.concatenate([r["tick_s"][TELE_BATCH - 1::TELE_BATCH] for r in res[m]])
        worst = float(np.max(np.concatenate([r["tick_s"] for r in res[m]]))) * 1e6
        extra = per_tick - base
        rows.append([m, f"{per_tick:.1f}", f"{cpu:.1f}", f"{extra:+.1f}",
                     f"{extra / period_us * 100:+.2f}%",
                     f"{np.median(batch_ticks) * 1e6:.0f}", f"{worst:.0f}",
                     f"{sum(r['dropped'] for r in res[m])}",
                     "-" if m == "off" else
                     f"<= 5%: {goal(extra / period_us <= 0.05)}"])
    print(f"\nA. one site's loop, {a.ticks} ticks, median of {a.reps}; logging each "
          f"{TELE_BATCH}-tick batch (us)")
    print(table(["logging", "us/tick", "CPU us/tick", "extra", "of 1 ms period",
                 "batch tick p50", "worst tick", "dropped", "goal"], rows))
    raw: dict[str, object] = {"A": {m: [{k: v for k, v in r.items() if k != "tick_s"}
                                        for r in res[m]] for m in modes}}
    if not a.skip_runs:
        rows_b = []
        out_b: dict[str, dict[str, list[float]]] = {}
        for clock in ("lockstep", "wall"):
            figs: dict[str, dict[str, list[float]]] = {"off": {}, "on": {}}
            for i in range(a.reps):
                for rec_on in (False, True):
                    rrd = str(tmp / f"run{i}.rrd") if rec_on else None
                    r = run_testbed(scen, clock=clock, duration_s=a.duration, save_rrd=rrd)
                    n = min(int(f.get("ticks") or 0) for f in r.finals.values()) or 1
                    f = figs["on" if rec_on else "off"]
                    f.setdefault("loop_s", []).append(r.loop_s)
                    f.setdefault("cpu_us", []).append(
                        (r.cpu_loop_s["master"] + r.cpu_loop_s["slave"]) / 2 / n * 1e6)
                    f.setdefault("miss", []).append(max(
                        float(x.get("deadline_miss_fraction") or 0) for x in r.finals.values()))
            for m in ("off", "on"):
                f = figs[m]
                rows_b.append([clock, m, f"{median(f['loop_s']):.2f}",
                               f"{median(f['cpu_us']):.0f}",
                               f"{median(f['miss']) * 100:.2f}%" if clock == "wall" else "-"])
            on, off = figs["on"], figs["off"]
            d_cpu = median(on["cpu_us"]) - median(off["cpu_us"])
            d_loop = median(on["loop_s"]) - median(off["loop_s"])
            rows_b.append([clock, "on - off", f"{d_loop:+.2f}",
                           f"{d_cpu:+.0f} ({d_cpu / period_us * 100:+.1f}% of 1 ms)",
                           f"{(median(on['miss']) - median(off['miss'])) * 100:+.2f}%"
                           if clock == "wall" else "-"])
            out_b[clock] = {k: v for m in ("off", "on") for k, v in
                            {f"{m}_{x}": y for x, y in figs[m].items()}.items()}
        print(f"\nB. whole runs ({scen.name}, {a.duration:g} s), recording by the launcher off / "
              f"on, median of {a.reps} interleaved")
        print(table(["clock", "recording", "site loop s", "site CPU us/tick", "misses (worst)"],
                    rows_b))
        raw["B"] = out_b
    save_json(a.json, raw)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
