"""The entry of both site processes (``python -m master_site`` / ``python -m slave_site``):
parse the shared flags, load the plan, run the site until it ends or is stopped.

A site differs from the other only by its agent (the operator or the environment), which its
own package hands in as `make_agent`.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from teleop import realtime
from teleop.errors import TeleopError
from teleop.flags import (
    Parser,
    add_network_args,
    add_scenario_args,
    apply_zenoh_config,
    load_plan,
    token_of,
)
from teleop.lifecycle import EXIT_INT, install_signal_handlers, lifeline_of, steady_heap
from teleop.net.roles import Site
from teleop.site.process import SiteOptions, run_site

# Zenoh delivers on its own threads, which need the GIL: with the default 5 ms switch interval
# an arriving sample can wait that long behind a computing control loop.
SWITCH_INTERVAL_S = 1e-4


def site_main(role: Site, argv: list[str] | None,
              make_agent: Callable[[Any, Any, bool], Any]) -> int:
    """Run the `role` site; returns the process's exit code."""
    p = Parser(prog=f"python -m {role}_site", description=f"the {role} site process")
    add_scenario_args(p)
    add_network_args(p)
    p.add_argument("--gui", action="store_true", help="open a PyBullet window (needs a display)")
    a = p.parse_args(argv)
    stop = install_signal_handlers()
    steady_heap()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        lifeline_of(a.lifeline_fd, stop, say=None if a.quiet else
                    lambda m: print(f"[{role}] {m}", file=sys.stderr, flush=True))
        apply_zenoh_config(a)
        plan = load_plan(a)
        listen = a.listen or []
        connect = a.connect or ([] if listen else ["tcp/127.0.0.1:7447"])
        opts = SiteOptions(role=role, run_id=a.run_id, token=token_of(a), listen=listen,
                           connect=connect, gui=a.gui, ready_file=a.ready_file, quiet=a.quiet,
                           realtime=a.realtime)
        if a.realtime:  # planned at SCHED_OTHER; the policy before the Zenoh session opens
            realtime.enter(role, realtime.SITE_PRIORITY)
        return run_site(plan, opts, lambda pl, rb: make_agent(pl, rb, a.gui), stop)
    except TeleopError as e:
        print(f"[{role}] error: {e}", file=sys.stderr, flush=True)
        return e.exit_code
    except KeyboardInterrupt:
        return EXIT_INT
