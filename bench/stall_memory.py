"""What a stall of the whole host leaves in each process's memory (issue 14, soak): in a wall
run of the demo, every process of the run (the launcher, the middleman, both sites) is
SIGSTOPped at once for ``--stall`` seconds and continued, ``--times`` times, 5 s apart; the
resident memory of each before the first stall and after each.

    python bench/stall_memory.py [--stall 1.0] [--times 3] [--scenario scenarios/demo.toml]

A shared VM loses its CPU for a moment now and then; the sites then catch up the missed ticks
back to back, and thousands of messages wait at once in Zenoh's receive buffers. The soaks
showed such steps (the middleman +30 MiB at one sample, both sites +5 MiB, flat after). A
process whose heap gives back what the moment needed (``lifecycle.steady_heap``) returns to
within a few MiB of where it was.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import ROOT, RUN_CHILDREN, print_machine, rss_kib, run_children  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stall", type=float, default=1.0, help="s without CPU for every process")
    ap.add_argument("--times", type=int, default=3)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "demo.toml"))
    a = ap.parse_args()
    print_machine(f"stall memory: {a.times} stalls of {a.stall:g} s, every process of a wall run")
    run_id = f"stall{os.getpid()}"
    duration = 20 + a.times * (a.stall + 6) + 5
    p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "run", a.scenario, "--clock", "wall",
                          "--duration", str(duration), "--run-id", run_id, "--quiet"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        pids: dict[str, int] = {}
        while len(pids) < len(RUN_CHILDREN) + 1:  # the run's processes, within 60 s
            if p.poll() is not None or time.monotonic() - t0 > 60:
                print(f"the run did not start: {(p.stderr.read() if p.stderr else '')[-400:]}")
                return 1
            pids = {"launcher": p.pid, **run_children(run_id)}
            time.sleep(0.2)
        while time.monotonic() - t0 < 15:  # past the start-up
            time.sleep(0.2)

        def row(label: str) -> None:
            print(f"{label:>16s} " + " ".join(f"{k} {rss_kib(v) / 1024:7.1f}"
                                              for k, v in pids.items()), flush=True)

        row("before (MiB)")
        for i in range(a.times):
            for q in pids.values():
                os.kill(q, signal.SIGSTOP)
            time.sleep(a.stall)
            for q in pids.values():
                os.kill(q, signal.SIGCONT)
            time.sleep(5)
            row(f"after stall {i + 1}")
        p.wait(timeout=duration + 60)
        print(f"teleop run exited {p.returncode}")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
