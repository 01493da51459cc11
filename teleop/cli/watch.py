"""``teleop watch``: observe a run started by hand (``teleop netem|master|slave``): collect
both sites' telemetry, record it if asked, print the summary."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from teleop.cli.sinks import add_recording_args, finish_recording, hand_over, make_recorder
from teleop.errors import PeerLost
from teleop.flags import (
    add_network_args,
    add_scenario_args,
    apply_zenoh_config,
    load_plan,
    token_of,
)
from teleop.lifecycle import EXIT_INT, EXIT_OK, EXIT_PEER, install_signal_handlers


def cmd_watch(a: argparse.Namespace) -> int:
    """Observe a run started by hand: collect both sites' telemetry, print the summary."""
    from teleop.net.link import open_session
    from teleop.observe.collect import Collector

    apply_zenoh_config(a)
    plan = load_plan(a)
    stop = install_signal_handlers()
    connect = a.connect or ["tcp/127.0.0.1:7447"]
    t0 = time.monotonic()
    rec = make_recorder(a, plan, a.run_id, f"observer-{a.name}")
    summary: dict[str, Any] | None = None
    with open_session([], connect, mode="client") as ses:
        col = Collector(ses, a.run_id, token_of(a), plan, name=a.name, recorder=rec)
        try:
            prog = None
            while not stop.is_set():
                started = col.greet()
                col.poll()
                if len(col.finals) == 2 and len(col.netstats) == 2:
                    break
                if not started and time.monotonic() - t0 > a.start_timeout_s:
                    raise PeerLost(f"no start within {a.start_timeout_s:.0f} s: is the middleman "
                                   f"running with --observers 1 at {connect}?")
                if started and prog is None:
                    from teleop.cli.console import Progress

                    prog = Progress(plan.scenario.s.run.n_ticks,
                                    enabled=not a.quiet and sys.stderr.isatty())
                if prog is not None:
                    prog.update(col.progress())
                time.sleep(0.05)
            if prog is not None:
                prog.close()
            if stop.is_set():
                return EXIT_INT
            col.wait_final(timeout_s=5.0)
            summary = col.summary(wall_time_s=time.monotonic() - t0)
        finally:
            col.close()
            finish_recording(rec, summary, serve=bool(a.serve))
    hand_over(a, summary, rec)
    return EXIT_OK if summary.get("sites_complete") else EXIT_PEER


def register(sub: Any) -> None:
    w = sub.add_parser("watch", help="observe a run started by hand and print its summary "
                                     "(start the middleman with --observers 1)")
    add_scenario_args(w)
    add_network_args(w)
    w.add_argument("--name", default="watch", help="observer name (unique per run)")
    w.add_argument("--summary-json", metavar="PATH", help="write the summary as JSON")
    w.add_argument("--start-timeout-s", type=float, default=120.0)
    add_recording_args(w)
    w.set_defaults(fn=cmd_watch)
