"""How a recording process's memory grows with what it records (issue 14, soak): the demo's
telemetry and the middleman's records replayed through ``Recorder`` into a file, many times,
in a fresh process per configuration, interleaved; the resident memory after each round.

    python bench/recording_memory.py [--rounds 24] [--reps 2] [--seconds 30]

A round is ``--seconds`` of the demo at 1 kHz (both sites' telemetry in 50-tick batches as the
sites send them, the joined view, and one middleman record batch per direction every 83
messages, as the middleman reports them), the ticks shifted on each round. What it compares:

- ``coalescing``: ``file`` is what a file-only recorder does (batches held for
  ``FILE_COALESCE_TICKS``, the middleman's records with them); ``live`` is what it does when a
  viewer is fed too (``COALESCE_TICKS``: 10x more chunks); ``nofooter`` is ``file`` with
  Rerun's ``FileSink(write_footer=False)`` (the SDK keeps the footer's manifest in memory until
  the file is closed: what is left without it is not the footer's). ``MODE@TICKS`` holds
  batches for ``TICKS`` instead (``file@10000``: the hold before session 7). ``both`` is a
  viewer fed and a file written (``--serve --save``): a ``rerun`` gRPC server on loopback,
  saving what it receives, is the viewer (its memory is its own process's, not counted).
- ``MODE:sdk``: the same with the Rerun SDK's allocator at its own default
  (``MIMALLOC_PURGE_DELAY=1000``, mimalloc 3's) instead of ``teleop.recording.SDK_ALLOCATOR``
  (session 8): ``--modes file,file:sdk`` is that A/B.

Growth is from the end of round 2 (after the first coalesced flushes) to the last round, per
1000 ticks of telemetry (= per second of a 1 kHz run). The 10-minute wall soak
(``bench/soak.py``) is the end-to-end check; this one takes a minute and is not disturbed by
the host's scheduling. Goal (issue 14): a 10-minute 1 kHz run grows its launcher by under 5 %.
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import median, print_machine, rss_kib, table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BATCH = 50  # ticks per telemetry batch
NET_BATCH = 83  # records per middleman report (~12 per second at 1 kHz)


def child(mode: str, rounds: int, seconds: float, out: Path) -> None:
    import teleop.recording.writer as writer
    from teleop.lab.inproc import run_single
    from teleop.plan import make_plan
    from teleop.scenario import parse_scenario

    mode, _, hold = mode.partition(":")[0].partition("@")
    demo = ROOT / "scenarios" / "demo.toml"
    plan = make_plan(parse_scenario(demo.read_text(), overrides={"run.duration_s": seconds},
                                    path=demo))
    view = run_single(plan).view  # no thread has started yet: the engine is this thread
    assert view is not None, "the in-process run kept no view"
    viewer = None
    if mode == "both":
        from teleop.recording.viewer import free_port, rerun_cli_path, wait_port

        port = free_port("127.0.0.1")
        srv = subprocess.Popen([str(rerun_cli_path()), "--bind", "127.0.0.1", "--port",
                                str(port), "--save", str(out.with_suffix(".viewer.rrd"))],
                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        wait_port("127.0.0.1", port, 30.0, srv)
        viewer = f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        print(" ".join(f"{x:.2f}" for x in replay(
            writer.Recorder(save=out, viewer=viewer, run_id="mem", out=io.StringIO(),
                            coalesce_ticks=(int(hold) if hold else writer.COALESCE_TICKS
                                            if mode == "live" else None),
                            write_footer=mode != "nofooter"), plan, view, rounds)))
    finally:
        if viewer is not None:
            srv.terminate()
            srv.wait(30)


def replay(rec: Any, plan: Any, view: Any, rounds: int) -> list[float]:
    """``rounds`` replays of the run into ``rec``, the ticks shifted each time; the resident
    memory after each (the first stream flushed to its sink, not the held batches)."""
    from teleop.net import wire
    from teleop.observe.telemetry import JointView, SiteTrace

    ms, ss, n = view.master, view.slave, len(view.t)
    rec.log_metadata(plan)
    rec.log_world(plan)

    def shifted(tr: SiteTrace, a: int, b: int, off: int) -> SiteTrace:
        return SiteTrace(tr.site, tr.n, tr.tick[a:b] + off,
                         {k: v[a:b] for k, v in tr.cols.items()})

    after = []
    for r in range(rounds):
        off = r * n
        for a in range(0, n, BATCH):
            b = min(a + BATCH, n)
            m, s = shifted(ms, a, b, off), shifted(ss, a, b, off)
            rec.log_site_batch(m, plan.dt_s)
            rec.log_site_batch(s, plan.dt_s)
            rec.log_joint(JointView(m, s, plan.dt_s, 0), plan)
        for d in ("master_to_slave", "slave_to_master"):
            for a in range(0, n, NET_BATCH):
                seq = list(range(off + a, off + min(a + NET_BATCH, n)))
                rec.log_net_records(d, wire.NetRecords(
                    direction=d, seq=seq, t_send_s=[k * 1e-3 for k in seq],
                    t_recv_s=[k * 1e-3 + 1e-4 for k in seq],
                    delays_s=[[0.02 + 0.001 * (k % 10)] for k in seq],
                    release_tick=[[k + 30] for k in seq], released_seq=seq,
                    lateness_s=[1e-4] * len(seq), rejected={}), plan.dt_s)
        rec.rec.flush()
        after.append(rss_kib(os.getpid()) / 1024)
    rec.close()
    return after


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=24)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--modes", default="file,live,nofooter",
                    help="comma-separated: file, live, nofooter, both, each optionally @TICKS, "
                    "then :sdk")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.rounds, a.seconds, Path(a.out))
        return 0
    print_machine("recording memory: telemetry replayed into a file, RSS per round")
    modes = tuple(a.modes.split(","))
    got: dict[str, list[tuple[float, float, float]]] = {m: [] for m in modes}
    ticks = (a.rounds - 2) * a.seconds * 1000
    with tempfile.TemporaryDirectory() as d:
        for rep in range(a.reps):
            for mode in modes if rep % 2 == 0 else modes[::-1]:
                env = dict(os.environ, **({"MIMALLOC_PURGE_DELAY": "1000"}
                                          if mode.endswith(":sdk") else {}))
                p = subprocess.run(
                    [sys.executable, __file__, "--child", mode, "--rounds", str(a.rounds),
                     "--seconds", str(a.seconds), "--out", str(Path(d) / "out.rrd")],
                    cwd=ROOT, capture_output=True, text=True, timeout=1800, env=env)
                if p.returncode:
                    print(f"{mode}: exit {p.returncode}: {p.stderr[-800:]}")
                    return 1
                rss = [float(x) for x in p.stdout.split()]
                r0, r1 = rss[1], rss[-1]
                got[mode].append((r0, r1, (r1 - r0) / ticks * 1000))
                print(f"  {mode:8s} rep {rep}: {r0:.1f} -> {r1:.1f} MiB "
                      f"({(r1 - r0) / ticks * 1e6:.2f} MiB per 1000 s at 1 kHz)", flush=True)
    rows = []
    for m in modes:
        per_kt = median([g[2] for g in got[m]])
        rows.append([m, f"{median([g[0] for g in got[m]]):.1f}",
                     f"{median([g[1] for g in got[m]]):.1f}", f"{per_kt * 1e3:.2f}",
                     f"{per_kt * 600:.1f}"])
    print(f"\n{a.rounds - 2} rounds of {a.seconds:g} s after round 2 ({ticks:.0f} ticks):")
    print(table(["coalescing", "RSS MiB (round 2)", "RSS MiB (last)", "MiB per 1000 s",
                 "MiB per 10 min"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
