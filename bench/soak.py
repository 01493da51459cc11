"""Soak: a long run's resident memory and open file descriptors per process, and whether every
tick's telemetry arrived (issue 14).

    .venv/bin/python bench/soak.py --clock wall --minutes 10 [--scenario scenarios/demo.toml]
    .venv/bin/python bench/soak.py --clock lockstep --sim-minutes 60 [--save]

Runs `teleop run` for the given simulated time and samples, every `--every` seconds, the resident
memory (VmRSS) and the number of open file descriptors of the launcher (the observer: summary and
recording), the middleman and both sites. Prints the series, then per process the growth from the
first sample after the warm-up (`--warmup`, 60 s of wall time) to the last, and the telemetry
completeness of the run's summary (ticks joined against the ticks run, rows lost). Wall runs also
read the recording back for the deadline misses per minute (`--save` is implied for them; a
lockstep hour is not recorded unless asked: ~45 MB per minute of disk).
Goal: RSS growth under 5 % after warm-up per process, no fd growth, 0 telemetry rows lost. The
slope over the second half of the run is printed too: a process whose memory is bounded is flat
there, whatever steps it took to reach its working size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import RUN_CHILDREN, rss_kib, run_children, status_kib  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROLES = ("launcher", *RUN_CHILDREN)


def rss_parts_kib(pid: int) -> tuple[int, int]:
    """The anonymous and the file-backed parts of a process's resident memory (KiB): a step in
    the second is code and mapped files paged in, not the process's own allocations."""
    got = status_kib(pid, "RssAnon", "RssFile")
    return got["RssAnon"], got["RssFile"]


def open_fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


Sample = tuple[int, int, tuple[int, int]]  # RSS KiB, open fds, (anon, file) KiB


def growth(samples: list[tuple[float, dict[str, Sample]]], warmup_s: float) -> None:
    first = next((s for t, s in samples if t >= warmup_s and len(s) == len(ROLES)), None)
    last = next((s for t, s in reversed(samples) if len(s) == len(ROLES)), None)
    if first is None or last is None:
        print("not enough samples after the warm-up")
        return
    t0 = next(t for t, s in samples if s is first)
    t1 = next(t for t, s in reversed(samples) if s is last)
    print(f"\ngrowth from t = {t0:.0f} s to t = {t1:.0f} s (after a {warmup_s:.0f} s warm-up):")
    print(f"  {'process':12s} {'RSS MiB':>17s} {'growth':>8s} {'fds':>9s}   of which MiB")
    for k in ROLES:
        (r0, f0, (a0, m0)), (r1, f1, (a1, m1)) = first[k], last[k]
        g = (r1 - r0) / r0 if r0 else float("nan")
        print(f"  {k:12s} {r0 / 1024:8.1f} {r1 / 1024:8.1f} {g:+8.2%} {f0:4d} {f1:4d}   "
              f"anon {(a1 - a0) / 1024:+.1f}, file {(m1 - m0) / 1024:+.1f}")
    # what a warm-up cannot hide: the trend of the second half (a bounded process is flat there,
    # whatever steps it took to reach its working size, e.g. the recording's 30 s hold)
    half = [(t, s) for t, s in samples if t >= (t0 + t1) / 2 and len(s) == len(ROLES)]
    if len(half) >= 3:
        ts = np.array([t for t, _ in half])
        print(f"\nslope of the second half (t = {ts[0]:.0f} to {ts[-1]:.0f} s, least squares):")
        for k in ROLES:
            rss = np.array([s[k][0] / 1024 for _, s in half])
            slope = float(np.polyfit(ts, rss, 1)[0]) * 60  # MiB per minute
            print(f"  {k:12s} {slope:+7.3f} MiB/min ({slope * 10 / rss[0]:+.2%} per 10 min)")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clock", choices=("wall", "lockstep"), default="wall")
    ap.add_argument("--minutes", type=float, default=None, help="wall: run time (10)")
    ap.add_argument("--sim-minutes", type=float, default=None,
                    help="simulated time (lockstep default 60)")
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "demo.toml"))
    ap.add_argument("--every", type=float, default=10.0, help="sampling period, s")
    ap.add_argument("--warmup", type=float, default=60.0, help="s of wall time")
    ap.add_argument("--save", action="store_true", help="record the run (wall: always)")
    ap.add_argument("--timeout", type=float, default=3 * 3600.0, help="s of wall time")
    a = ap.parse_args()
    minutes = a.sim_minutes or a.minutes or (10.0 if a.clock == "wall" else 60.0)
    dur = minutes * 60
    save = a.save or a.clock == "wall"
    run_id = f"soak-{os.getpid()}"
    print(f"machine: {os.cpu_count()} cores, {platform.platform()}, load {os.getloadavg()[0]:.1f}"
          f" (shared: other work runs beside); {a.clock} run of {minutes:g} simulated min of "
          f"{Path(a.scenario).name}")
    with tempfile.TemporaryDirectory() as d:
        rrd, js = Path(d) / "soak.rrd", Path(d) / "s.json"
        cmd = [sys.executable, "-m", "teleop.cli", "run", a.scenario, "--clock", a.clock,
               "--duration", str(dur), "--quiet", "--run-id", run_id, "--summary-json", str(js)]
        if save:
            cmd += ["--save", str(rrd)]
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
        samples: list[tuple[float, dict[str, Sample]]] = []
        t0 = time.monotonic()
        print(f"\n{'t_s':>6s} " + " ".join(f"{k + ' MiB/fds':>22s}" for k in ROLES))
        try:
            while p.poll() is None:
                if time.monotonic() - t0 > a.timeout:
                    p.terminate()
                    break
                procs = run_children(run_id)
                procs["launcher"] = p.pid
                row = {k: (rss_kib(v), open_fds(v), rss_parts_kib(v)) for k, v in procs.items()}
                t = time.monotonic() - t0
                samples.append((t, row))
                print(f"{t:6.0f} " + " ".join(
                    f"{row[k][0] / 1024:15.1f} {row[k][1]:6d}" if k in row else f"{'-':>22s}"
                    for k in ROLES), flush=True)
                time.sleep(a.every)
            err = p.communicate(timeout=120)[1]
        finally:
            if p.poll() is None:
                p.kill()
        wall = time.monotonic() - t0
        print(f"\nteleop run exited {p.returncode} after {wall:.0f} s"
              + (f": {err.strip()[-500:]}" if p.returncode else ""))
        growth(samples, a.warmup)
        if not js.exists():
            print("no summary")
            return 1
        s = json.loads(js.read_text())
        n_run = s["timing"]["master"]["ticks"], s["timing"]["slave"]["ticks"]
        print(f"\ntelemetry: {s['ticks']} ticks joined of {n_run} run (master, slave); "
              f"telemetry_missing_ticks {s['telemetry_missing_ticks']}, complete {s['complete']};"
              f" realtime factor {s['timing']['realtime_factor']:.2f}")
        for site in ("master", "slave"):
            t = s["timing"][site]
            print(f"  {site}: deadline_miss_fraction {t['deadline_miss_fraction']}, "
                  f"period p50/p99/p99.9 {t['period_p50_s']}/{t['period_p99_s']}/"
                  f"{t['period_p999_s']} s")
        if save and rrd.exists():
            print(f"recording: {rrd.stat().st_size / 2**20:.0f} MiB")
        if a.clock == "wall" and save and rrd.exists():
            from teleop.recording.reader import read_recording

            data = read_recording(rrd)
            print(f"recording rows: master {len(data.sites['master'])}, "
                  f"slave {len(data.sites['slave'])}")
            print(f"\n{'minute':>6s} " + " ".join(f"{x + ' misses':>15s}"
                                                 for x in ("master", "slave")))
            per_min = {}
            rate = s["control_rate_hz"]
            for site in ("master", "slave"):
                tr = data.sites[site]
                minute = (tr.tick // int(60 * rate)).astype(int)
                over = tr["overrun"]
                per_min[site] = [float(np.mean(over[minute == m]))
                                 for m in range(minute.max() + 1)]
            for m in range(len(per_min["master"])):
                print(f"{m:6d} " + " ".join(f"{per_min[x][m]:15.4%}" for x in ("master", "slave")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
