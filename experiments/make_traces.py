"""Make the shipped trace files of experiment 4 (run once; the files are committed).

- ``traces/delay_trace.csv``: one delay trace, ``t_send_s, delay_s`` every 1 ms over 12 s: a
  20 ms floor, a slow wander, per-packet jitter and short congestion spikes, clipped to
  [2, 45] ms (under the 49 ms cap of dbar = 50 ms). Seeded: the same file every time.
- ``traces/operator_free.csv``, ``traces/operator_wall.csv``: recorded operator torques
  ``t, tau_1, tau_2``: the hand of ``scenarios/record_free.toml`` / ``record_wall.toml`` (an
  impedance pulling the master toward a moving reference), recorded from a DIDI run of the
  testbed (the master's measured tau_h). Replayed open loop, every controller gets the same
  tau_h(t).

    python -m experiments.make_traces
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TRACES = HERE / "traces"


def delay_trace(path: Path, *, seed: int = 2024, duration_s: float = 12.0) -> None:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 0.001)
    wander = 0.008 * np.sin(2 * np.pi * 0.15 * t + 0.7) + 0.004 * np.sin(2 * np.pi * 0.9 * t)
    jitter = rng.gamma(2.0, 0.0015, len(t))
    spikes = np.zeros(len(t))
    for start in rng.choice(len(t) - 300, 10, replace=False):
        n = int(rng.integers(40, 250))
        spikes[start:start + n] += np.linspace(0.018, 0.0, n)
    d = np.clip(0.020 + wander + jitter + spikes, 0.002, 0.045)
    with path.open("w") as f:
        f.write("t_send_s,delay_s\n")
        for a, b in zip(t, d, strict=True):
            f.write(f"{a:.3f},{b:.6f}\n")


def operator_trace(scenario: Path, out: Path) -> None:
    from teleop.recording.reader import read_recording

    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "run.rrd"
        subprocess.run([sys.executable, "-m", "teleop.cli", "run", str(scenario), "--quiet",
                        "--save", str(rrd)], check=True)
        v = read_recording(rrd).view()
    tau = v.master["tau_ext"]
    with out.open("w") as f:
        f.write("t_s," + ",".join(f"tau_{j + 1}_nm" for j in range(tau.shape[1])) + "\n")
        for t, row in zip(v.t, tau, strict=True):
            f.write(f"{t:.3f}," + ",".join(f"{x:.6f}" for x in row) + "\n")


def main() -> None:
    TRACES.mkdir(exist_ok=True)
    delay_trace(TRACES / "delay_trace.csv")
    operator_trace(HERE / "scenarios" / "record_free.toml", TRACES / "operator_free.csv")
    operator_trace(HERE / "scenarios" / "record_wall.toml", TRACES / "operator_wall.csv")
    print(f"wrote {', '.join(p.name for p in sorted(TRACES.glob('*.csv')))}")


if __name__ == "__main__":
    main()
