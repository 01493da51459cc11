"""A/B of source trees with `wall.py`: this tree against others (base revisions), round by
round, interleaved (ABBA..., the order reversed every other round), each round one
`wall.py --reps 1` from each tree.

    git archive BASE | tar -x -C /tmp/base        # the tree to compare against (never a worktree
                                                   # someone else works in)
    python bench/ab_trees.py --base /tmp/base[,/tmp/step1] [--rounds 4] -- --duration 10 \
        --realtime off,on --recording off --scenario scenarios/demo.toml

Each `wall.py` runs with the tree's directory as its working directory, so that it and the
processes it starts (`python -m netem` / `master_site` / `slave_site`: the working directory
comes first on their path) import that tree's code; the venv is this one (the same packages).
Prints, per mode and tree, the medians over the rounds of what the issue's CPU goal needs: CPU
per tick of each process and of its threads grouped by kind (`rx-*`, `tx-*`, ...; a Python
thread is `python`, the main one `python-main`), misses, period p99, the middleman's lateness;
and the ratios X / A of the medians and the median of the paired ratios (same round). A, B, ...
are the `--base` trees in order; the last one is this tree.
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
        f["netem late on arrival %"] = n["late_on_arrival_pct"]
        f["netem cap violations"] = n["cap_violations"]
        for proc, threads in r["threads_us_tick"][0].items():
            for k, v in kinds(threads).items():
                if v >= 1.0:
                    f[f"{proc} thr {k}"] = v
        out[label] = f
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True,
                    help="the source trees to compare, comma-separated (A, B, ...; this tree "
                         "comes last)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--json", help="write the figures of every round here")
    ap.add_argument("wall_args", nargs=argparse.REMAINDER,
                    help="after --: the arguments of every wall.py (--reps is always 1)")
    a = ap.parse_args(argv)
    wall_args = [x for x in a.wall_args if x != "--"]
    paths = [Path(x).resolve() for x in a.base.split(",")] + [ROOT]
    names = [chr(ord("A") + i) for i in range(len(paths))]
    trees = dict(zip(names, paths, strict=True))
    for t in trees.values():
        if not (t / "bench" / "wall.py").is_file():
            ap.error(f"{t}: no bench/wall.py")
    print_machine("A/B of source trees with wall.py: "
                  + ", ".join(f"{k} = {v}" for k, v in trees.items()))
    tmp = Path(tempfile.mkdtemp(prefix="bench-ab-"))
    got: dict[str, list[dict[str, dict[str, float]]]] = {k: [] for k in names}
    loads: list[float] = []
    for i in range(a.rounds):
        for tree in (names if i % 2 == 0 else names[::-1]):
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
    first = got["A"]
    for label in first[0]:
        keys = sorted({k for t in names for k in got[t][0][label]})
        for k in keys:
            vals = {t: [r[label].get(k, 0.0) for r in got[t]] for t in names}
            meds = {t: median(v) for t, v in vals.items()}
            row = [label, k, *(f"{meds[t]:.3g}" for t in names)]
            for t in names[1:]:
                paired = [b / x for x, b in zip(vals["A"], vals[t], strict=True) if x]
                row.append(f"{meds[t] / meds['A']:.2f}" if meds["A"] else "-")
                row.append(f"{median(paired):.2f}" if paired else "-")
            row.extend(" ".join(f"{x:.3g}" for x in vals[t]) for t in names)
            rows.append(row)
    print(f"\nmedians of {a.rounds} rounds (the order reversed every other round), load at the "
          f"starts {min(loads):.2f}-{max(loads):.2f}")
    heads = ["mode", "figure", *names]
    for t in names[1:]:
        heads += [f"{t}/A", f"paired {t}/A"]
    heads += [f"{t} runs" for t in names]
    print(table(heads, rows))
    save_json(a.json, {"runs": got, "loads": loads,
                       "trees": {k: str(v) for k, v in trees.items()}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
