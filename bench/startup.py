"""Start-up of ``teleop run``: how long a whole command takes when it has (almost) nothing to run,
per engine, and what each process spends importing, measured in the same invocation
(interleaved, medians).

    python bench/startup.py [--reps 5] [--scenario scenarios/demo.toml] [--ticks 10]
                            [--against /tmp/base]

1. Whole command: ``teleop run SCENARIO --duration <ticks> --quiet`` from spawn to exit, with
   ``--engine processes`` (the launcher, the middleman and both sites: spawning, imports,
   planning with the constants from the cache, Zenoh, the summary) and ``--engine inproc``; the
   run itself is a few ticks, so this is start-up and tear-down. The cache (constants, r_lin) is
   warmed by one run first.
2. Imports: ``python -c "import M"`` for each process's entry module against ``python -c pass``
   (the interpreter alone), and the three largest imports of each (``-X importtime``).

``--against DIR``: another checkout (the base of a change, e.g. ``git archive main | tar -x -C
DIR``) run with this venv's interpreter from DIR, interleaved with this one, run by run: both
tables get its rows, and the paired ratios this / base are printed.

Goal (issue 15): the whole ``teleop run`` start-up under 1 s on this machine. The machine is
shared: single figures are noisy, the interleaved medians are what to compare.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import ROOT, goal, median, print_machine, save_json, table  # noqa: E402

ENTRIES = {
    "launcher (teleop.cli.main)": "teleop.cli.main",
    "master (master_site.__main__)": "master_site.__main__",
    "slave (slave_site.__main__)": "slave_site.__main__",
    "middleman (netem.__main__)": "netem.__main__",
    "in-process engine (teleop.lab.inproc)": "teleop.lab.inproc",
}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _env(tree: Path) -> dict[str, str]:
    """This interpreter on the sources of ``tree`` (they come first on the path, for the
    children too: they inherit the environment and the working directory)."""
    return dict(os.environ, PYTHONPATH=str(tree))


def whole(scenario: str, engine: str, ticks: int, tree: Path = ROOT) -> tuple[float, float]:
    """Wall and CPU seconds of one whole command (CPU: every process of it, grandchildren
    included once waited for: less sensitive than wall time to what else the host runs)."""
    cmd = [sys.executable, "-m", "teleop.cli", "run", str(ROOT / scenario), "--engine", engine,
           "--quiet", "--clock", "lockstep", "--duration", f"{ticks / 1000:g}"]
    c0, t0 = _children_cpu(), time.perf_counter()
    p = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, timeout=300,
                       stdin=subprocess.DEVNULL, env=_env(tree))
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-2000:]}")
    return wall, cpu


def import_time(module: str | None, tree: Path = ROOT) -> float:
    code = "pass" if module is None else f"import {module}"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], cwd=tree, check=True, capture_output=True,
                   timeout=120, env=_env(tree))
    return time.perf_counter() - t0


def top_imports(module: str, n: int = 3, tree: Path = ROOT) -> str:
    """The n largest top-level imports (cumulative) under ``module``, from -X importtime."""
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", f"import {module}"], cwd=tree,
                       capture_output=True, text=True, timeout=120, check=True, env=_env(tree))
    rows = []
    for line in p.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = line.split("|")
        if not cum.strip().isdigit():
            continue
        depth = (len(name) - len(name.lstrip())) // 2
        if depth <= 1:
            rows.append((int(cum), name.strip()))
    rows.sort(reverse=True)
    return ", ".join(f"{nm} {us / 1e3:.0f}" for us, nm in rows[1:n + 1] if nm != module)


PACKAGES = ("teleop", "master_site", "slave_site", "netem", "dashboards")


def stale_bytecode(tree: Path) -> list[str]:
    """The tree's modules whose bytecode is missing or older than the source: with
    PYTHONDONTWRITEBYTECODE set (this VM) every process compiles them again at each start
    (~0.1 s of each of the three processes for a tree edited since ``make``'s compileall)."""
    out = []
    for pkg in PACKAGES:
        for src in (tree / pkg).rglob("*.py"):
            pyc = src.parent / "__pycache__" / f"{src.stem}.{sys.implementation.cache_tag}.pyc"
            if not pyc.exists() or pyc.stat().st_mtime < src.stat().st_mtime:
                out.append(str(src.relative_to(tree)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--scenario", default="scenarios/demo.toml")
    ap.add_argument("--ticks", type=int, default=10, help="ticks of the run (at 1 kHz)")
    ap.add_argument("--against", type=Path, metavar="DIR",
                    help="another checkout to compare with, interleaved (rows 'base')")
    ap.add_argument("--json", help="write the raw figures here")
    a = ap.parse_args(argv)
    print_machine("start-up of teleop run, per engine; imports per process")
    trees = {"": ROOT} if a.against is None else {"base ": a.against.resolve(), "": ROOT}
    for label, tree in trees.items():
        stale = stale_bytecode(tree)
        if stale:
            print(f"{label or 'this tree'}: bytecode stale or missing for {len(stale)} modules "
                  f"(PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '')!r}): "
                  f"every start compiles them; `python -m compileall -q {' '.join(PACKAGES)}` "
                  "first to measure the start-up a user gets")
    for tree in trees.values():  # warm the caches (constants, r_lin, ZOH rows), the page cache
        whole(a.scenario, "inproc", a.ticks, tree)
        whole(a.scenario, "processes", a.ticks, tree)
    cases = [(t, e) for t in trees for e in ("processes", "inproc")]
    runs: dict[tuple[str, str], list[tuple[float, float]]] = {c: [] for c in cases}
    imports: dict[tuple[str, str], list[float]] = {
        (t, k): [] for t in trees for k in ["python -c pass", *ENTRIES]}
    for i in range(a.reps):  # interleaved, the order alternating
        for c in cases if i % 2 == 0 else cases[::-1]:
            runs[c].append(whole(a.scenario, c[1], a.ticks, trees[c[0]]))
        for t, tree in trees.items():
            imports[(t, "python -c pass")].append(import_time(None, tree))
            for k, m in ENTRIES.items():
                imports[(t, k)].append(import_time(m, tree))
    rows = []
    for (t, e), v in runs.items():
        w = [x[0] for x in v]
        rows.append([t + e, f"{median(w):.2f}", f"{min(w):.2f}-{max(w):.2f}",
                     f"{median([x[1] for x in v]):.2f}", goal(median(w) < 1.0)])
    paired = median([p[0] / q[0] for p, q in zip(runs[("", "processes")],
                                                 runs[("", "inproc")], strict=True)])
    print(f"\n1. whole `teleop run` of {a.ticks} ticks ({a.scenario}), s, median of {a.reps} "
          f"interleaved; processes / inproc paired: {paired:.2f}")
    print(table(["engine", "wall s", "range", "CPU s (all processes)", "wall < 1 s"], rows))
    if a.against is not None:
        for e in ("processes", "inproc"):
            new, base = runs[("", e)], runs[("base ", e)]
            rw = median([n[0] / b[0] for n, b in zip(new, base, strict=True)])
            rc = median([n[1] / b[1] for n, b in zip(new, base, strict=True)])
            print(f"   {e}: this / base, paired medians: wall {rw:.2f}, CPU {rc:.2f}")
    irows = []
    for t, tree in trees.items():
        base_t = median(imports[(t, "python -c pass")])
        irows.append([t + "python -c pass", f"{base_t:.3f}", "-", "-"])
        for k, m in ENTRIES.items():
            t_k = median(imports[(t, k)])
            irows.append([t + k, f"{t_k:.3f}", f"{t_k - base_t:.3f}", top_imports(m, tree=tree)])
    print(f"\n2. imports, s (median of {a.reps}); the largest top-level imports in ms "
          "(-X importtime, one run)")
    print(table(["entry", "python -c 'import M'", "minus the interpreter", "largest"], irows))
    save_json(a.json, {"whole": {" ".join(k).strip(): v for k, v in runs.items()},
                       "imports": {" ".join(k).strip(): v for k, v in imports.items()}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
