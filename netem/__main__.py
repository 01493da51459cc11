"""``python -m netem SCENARIO.toml --listen tcp/127.0.0.1:7447 --run-id R --token-file F``:
the middleman process.

It opens the hub session (Zenoh ``router`` mode: the sites connect to it as clients), resolves
both directions' channels from the scenario's ``[network]`` table, and runs
``netem.middleman.run_middleman``. Exit codes: 0 ok, 2 scenario or command-line error, 3 peer lost,
130 interrupted.
"""

from __future__ import annotations

import logging
import sys

from netem.middleman import run_middleman
from teleop import realtime
from teleop.errors import ConfigError, TeleopError
from teleop.flags import (
    Parser,
    add_network_args,
    add_scenario_args,
    apply_zenoh_config,
    overrides_of,
    token_of,
)
from teleop.lifecycle import EXIT_INT, install_signal_handlers, lifeline_of, steady_heap
from teleop.net import link
from teleop.scenario import load_scenario

log = logging.getLogger("netem")


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m netem", description="the netem-style middleman")
    add_scenario_args(ap)
    add_network_args(ap, listen_default="tcp/127.0.0.1:7447")
    ap.add_argument("--observers", type=int, default=0,
                    help="observers (telemetry collectors) to wait for before the start")
    ap.add_argument("--hello-timeout-s", type=float, default=60.0)
    ap.add_argument("--lease-ms", type=int, default=1000)
    ap.add_argument("--spin-us", type=float, default=None,
                    help="wall: busy-wait before each release (default 200; 0 under --realtime, "
                         "which refuses any other)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="netem %(levelname)s %(message)s", stream=sys.stderr)
    stop = install_signal_handlers()
    steady_heap()
    try:
        lifeline_of(args.lifeline_fd, stop, say=lambda m: log.warning("%s", m))
        apply_zenoh_config(args)
        ls = load_scenario(args.scenario, overrides_of(args))
        run = ls.s.run
        specs = ls.s.network.channels(clock=run.clock, dt_s=run.dt_s,
                                      base_dir=ls.path.parent if ls.path else None)
        listen = args.listen if args.listen is not None else ["tcp/127.0.0.1:7447"]
        if args.realtime and args.spin_us:
            raise ConfigError("--spin-us: no busy-wait at SCHED_FIFO (--realtime): it would "
                              "starve every lower-priority thread of the host")
        spin_us = (0.0 if args.realtime else 200.0) if args.spin_us is None else args.spin_us
        if args.realtime:  # the policy before the Zenoh session opens (its threads inherit it)
            realtime.enter("netem", realtime.MIDDLEMAN_PRIORITY)
        with link.open_session(listen, args.connect or [], mode="router",
                               lease_ms=args.lease_ms) as session:
            return run_middleman(
                specs["master_to_slave"], specs["slave_to_master"],
                keys=link.Keys(args.run_id), session=session, run_id=args.run_id,
                token=token_of(args), seed=run.seed, clock=run.clock, dt_s=run.dt_s,
                n_ticks=run.n_ticks, ready_file=args.ready_file, stop_flag=stop,
                hello_timeout_s=args.hello_timeout_s, spin_s=spin_us * 1e-6,
                observers=args.observers,
                # lockstep: a vanished site's samples are all in already (the horizon waits on
                # them), so judge it at once; wall: let in-flight samples be counted first
                grace_s=0.1 if run.clock == "lockstep" else 0.5)
    except TeleopError as exc:
        print(f"netem: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return EXIT_INT


if __name__ == "__main__":
    sys.exit(main())
