"""Soak: a long wall-clock run, memory growth and deadline misses over time.

    .venv/bin/python bench/soak.py [--minutes 10] [--scenario scenarios/demo.toml]

Runs `teleop run --clock wall` for the given time with a recording, samples the resident memory
of each of the three processes and the launcher every 10 s, and afterwards reads the recording
back to count deadline misses (overruns) per minute and per site. Prints a table per minute and
the memory growth per process (first minute to last).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from teleop.procs import module_pid

ROOT = Path(__file__).resolve().parents[1]


def rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def pids_of(run_id: str) -> dict[str, int]:
    found = {m: module_pid(run_id, m) for m in ("netem", "master_site", "slave_site")}
    return {m: p for m, p in found.items() if p is not None}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "demo.toml"))
    a = ap.parse_args()
    dur = a.minutes * 60
    run_id = f"soak-{os.getpid()}"
    print(f"machine: {os.cpu_count()} cores, {platform.platform()}; {a.minutes} min wall run")
    with tempfile.TemporaryDirectory() as d:
        rrd = Path(d) / "soak.rrd"
        p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "run", a.scenario, "--clock",
                              "wall", "--duration", str(dur), "--quiet", "--run-id", run_id,
                              "--save", str(rrd), "--summary-json", str(Path(d) / "s.json")],
                             cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
        samples: list[tuple[float, dict[str, int]]] = []
        t0 = time.monotonic()
        while p.poll() is None:
            procs = pids_of(run_id)
            procs["launcher"] = p.pid
            samples.append((time.monotonic() - t0, {k: rss_kib(v) for k, v in procs.items()}))
            time.sleep(10.0)
        print(f"teleop run exited {p.returncode}")
        from teleop.recording.reader import read_recording

        data = read_recording(rrd)
    print(f"\n{'minute':>6s} " + " ".join(f"{s + ' misses':>15s}" for s in ("master", "slave")))
    per_min = {}
    for site in ("master", "slave"):
        tr = data.sites[site]
        minute = (tr.tick // 60000).astype(int)
        over = tr["overrun"]
        per_min[site] = [float(np.mean(over[minute == m])) for m in range(minute.max() + 1)]
    for m in range(len(per_min["master"])):
        print(f"{m:6d} " + " ".join(f"{per_min[s][m]:15.4%}" for s in ("master", "slave")))
    print("\nresident memory (MiB): first sample after 60 s -> last sample")
    first = next((s for t, s in samples if t >= 60), samples[0][1] if samples else {})
    last = samples[-1][1] if samples else {}
    for k in sorted(last):
        a0, a1 = first.get(k, 0) / 1024, last.get(k, 0) / 1024
        print(f"  {k:12s} {a0:8.1f} -> {a1:8.1f}  ({a1 - a0:+.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
