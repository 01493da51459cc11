"""A/B of two source trees with `wall.py`: this tree against another one (a base revision),
round by round, interleaved (ABBA), each round one `wall.py --reps 1` from each tree.

    git archive BASE | tar -x -C /tmp/base        # the tree to compare against (never a worktree
                                                   # someone else works in)
    python bench/ab_trees.py --base /tmp/base [--rounds 4] -- --duration 10 \
        --realtime off,on --recording off --scenario scenarios/demo.toml

Each `wall.py` runs with the tree's directory as its working directory, so that it and the
processes it starts (`python -m netem` / `master_site` / `slave_site`: the working directory
comes first on their path) import that tree's code; the venv is this one (the same packages).
Prints, per mode and tree, the medians over the rounds of what the issue's CPU goal needs: CPU
per tick of each process and of its threads grouped by kind (`rx-*`, `tx-*`, ...), misses,
period p99, the middleman's lateness; and the ratios B / A of the medians and the median of the
paired ratios (same round). A = the base tree, B = this tree.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import ROOT, median, print_machine, save_json, table  # noqa: E402

_KIND = re.compile(r"-\d+$")


def kinds(threads: dict[str, float]) -> dict[str, float]:
    """Threads summed by kind: Zenoh's `rx-0`, `rx-1` -> `rx`; others by name."""
    out: dict[str, float] = {}
    for name, v in threads.items():
        k = _KIND.sub("", name)
        out[k] = out.get(k, 0.0) + v
    return out


def figures(raw: dict[str, Any]) -> dict[str, dict[str, float]]:
    """mode label -> flat figures of one `wall.py --reps 1` run."""
    out: dict[str, dict[str, float]] = {}
    for label, r in raw.items():
        f: dict[str, float] = {}
        for site, figs in r["sites"].items():
            g = figs[0]
            f[f"{site} cpu us/tick"] = g["cpu_us_tick"]
            f[f"{site} miss %"] = g["miss_pct"]
            f[f"{site} period p99 ms"] = g["p99_ms"]
        n = r["netem"][0]
        f["netem cpu us/tick"] = n["cpu_us_tick"]
        f["netem late p99 us"] = n["late_p99_us"]
        f["netem late p50 us"] = n["late_p50_us"]
        for proc, threads in r["threads_us_tick"][0].items():
            for k, v in kinds(threads).items():
                if v >= 1.0:
                    f[f"{proc} thr {k}"] = v
        out[label] = f
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="the source tree A (B is this one)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--json", help="write the figures of every round here")
    ap.add_argument("wall_args", nargs=argparse.REMAINDER,
                    help="after --: the arguments of every wall.py (--reps is always 1)")
    a = ap.parse_args(argv)
    wall_args = [x for x in a.wall_args if x != "--"]
    trees = {"A": Path(a.base).resolve(), "B": ROOT}
    for t in trees.values():
        if not (t / "bench" / "wall.py").is_file():
            ap.error(f"{t}: no bench/wall.py")
    print_machine(f"A/B of source trees with wall.py: A = {trees['A']}, B = {trees['B']}")
    tmp = Path(tempfile.mkdtemp(prefix="bench-ab-"))
    got: dict[str, list[dict[str, dict[str, float]]]] = {"A": [], "B": []}
    loads: list[float] = []
    for i in range(a.rounds):
        for tree in ("AB" if i % 2 == 0 else "BA"):
            out = tmp / f"r{i}{tree}.json"
            loads.append(os.getloadavg()[0])
            cmd = [sys.executable, str(trees[tree] / "bench" / "wall.py"), *wall_args,
                   "--reps", "1", "--json", str(out)]
            # scenario paths relative to where this script was started
            cmd = [str(Path(x).resolve()) if x.endswith(".toml") and Path(x).exists() else x
                   for x in cmd]
            p = subprocess.run(cmd, cwd=trees[tree], text=True, capture_output=True)
            if p.returncode != 0:
                print(p.stdout[-2000:], p.stderr[-4000:], file=sys.stderr)
                return 1
            got[tree].append(figures(json.loads(out.read_text())))
            print(f"  round {i} tree {tree}: load {loads[-1]:.2f}", file=sys.stderr)
    rows = []
    for label in got["A"][0]:
        keys = sorted(set(got["A"][0][label]) | set(got["B"][0][label]))
        for k in keys:
            va = [r[label].get(k, 0.0) for r in got["A"]]
            vb = [r[label].get(k, 0.0) for r in got["B"]]
            ma, mb = median(va), median(vb)
            paired = median([b / x for x, b in zip(va, vb, strict=True) if x]) if any(va) \
                else float("nan")
            rows.append([label, k, f"{ma:.3g}", f"{mb:.3g}",
                         f"{mb / ma:.2f}" if ma else "-", f"{paired:.2f}",
                         " ".join(f"{x:.3g}" for x in va), " ".join(f"{x:.3g}" for x in vb)])
    print(f"\nmedians of {a.rounds} rounds (ABBA), load at the starts "
          f"{min(loads):.2f}-{max(loads):.2f}")
    print(table(["mode", "figure", "A", "B", "B/A", "paired B/A", "A runs", "B runs"], rows))
    save_json(a.json, {"A": got["A"], "B": got["B"], "loads": loads,
                       "trees": {k: str(v) for k, v in trees.items()}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
