"""``teleop run``: the three-process testbed on this host.

It starts the middleman and both sites as three OS processes on loopback, collects their
undelayed telemetry over Zenoh, shows progress, and prints the summary. The same processes run
by hand (``teleop netem|master|slave`` or ``python -m netem|master_site|slave_site``) for two
terminals or two hosts, observed by ``teleop watch``.
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from teleop.cli.sinks import add_recording_args, finish_recording, hand_over, make_recorder
from teleop.errors import ConfigError, PeerLost
from teleop.flags import (
    add_realtime_arg,
    add_scenario_args,
    apply_zenoh_config,
    load_plan,
    scenario_args_of,
)
from teleop.lifecycle import (
    EXIT_CONFIG,
    EXIT_FAIL,
    EXIT_INT,
    EXIT_OK,
    EXIT_PEER,
    Lifeline,
    steady_heap,
    wait_ready_file,
)

ENGINES = ("processes", "inproc")
CHILD_READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 1.5
#: a run that lost a process has no summary to wait for: the others get this long
LOST_STOP_GRACE_S = 0.5
#: the launcher's own Zenoh session: the children's link lease (flags, link.session_config), so
#: that it, too, sees a frozen middleman (the router) go within about a second
LAUNCHER_LEASE_MS = 1000
#: a child stopped (SIGSTOP, a debugger) this long is lost, whatever the clock: the sites see a
#: frozen peer in lockstep after the lease, but in wall time they hold and wait for it (a short
#: freeze is survived: safe hold, then re-coupling)
FROZEN_LOST_S = 2.5
#: set (to anything) in the environment, the launcher prints each step of its shutdown with the
#: host's monotonic clock (shared by every process here), for bench/reliability.py to time them
TRACE_ENV = "TELEOP_TRACE_SHUTDOWN"


def trace(step: str) -> None:
    """One step of the shutdown, timed (``TRACE_ENV``): ``teleop: trace STEP MONOTONIC_NS``."""
    if os.environ.get(TRACE_ENV):
        print(f"teleop: trace {step} {time.monotonic_ns()}", file=sys.stderr, flush=True)


def child_flags_of(a: argparse.Namespace) -> list[str]:
    """The launcher's flags that every child process takes too."""
    out = []
    if a.allow_uncertified:
        out.append("--allow-uncertified")
    if getattr(a, "realtime", False):
        out.append("--realtime")  # each child takes its own policy (teleop.realtime.enter)
    return out


def child_env_of(a: argparse.Namespace) -> dict[str, str]:
    """What the launcher's flags add to every child's environment."""
    if getattr(a, "realtime", False):
        from teleop.realtime import CHILD_ENV

        return dict(CHILD_ENV)
    return {}


def use_recorded_scenario(a: argparse.Namespace, work: Path) -> None:
    """``--from RUN.rrd``: the stored scenario text as ``<work>/<name>.toml`` (what the
    children load), its stored overrides where the command line gives none."""
    src = getattr(a, "from_rrd", None)
    if src is None:
        if a.scenario is None:
            raise ConfigError("teleop run: give a scenario file or --from RUN.rrd")
        return
    if a.scenario is not None:
        raise ConfigError("teleop run: give a scenario file or --from RUN.rrd, not both")
    from teleop.recording.stored import stored_scenario

    st = stored_scenario(src)
    a.scenario = str(st.write(work))
    for key, attr in (("run.duration_s", "duration"), ("run.clock", "clock"),
                      ("run.seed", "seed")):
        if getattr(a, attr) is None and key in st.overrides:
            setattr(a, attr, st.overrides[key])


class Child:
    def __init__(self, name: str, argv: list[str], log_dir: Path,
                 lifeline: Lifeline | None = None, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.ready = log_dir / f"{name}.ready"
        self.log_path = log_dir / f"{name}.log"
        self.log = self.log_path.open("wb")
        self.frozen_since: float | None = None
        env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        # the lifeline's read end: the child stops by itself when this process is gone, even
        # SIGKILLed (teleop.lifecycle); in a session of its own, our Ctrl-C is handled here
        life = [] if lifeline is None else ["--lifeline-fd", str(lifeline.fd)]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", *argv, "--ready-file", str(self.ready), *life],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True, pass_fds=() if lifeline is None else (lifeline.fd,))

    def poll(self) -> int | None:
        return self.proc.poll()

    def tail(self, lines: int = 6) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        keep = [t for t in text if "pybullet build time" not in t]
        return "\n".join(keep[-lines:])

    def error_line(self) -> str:
        """The child's last error line, if it printed one."""
        for line in reversed(self.tail(20).splitlines()):
            if "error" in line.lower():
                return line.strip()
        return ""

    def frozen(self) -> bool:
        """Stopped (SIGSTOP, a debugger): it cannot act on SIGTERM until continued."""
        from teleop.procs import proc_state

        return proc_state(self.proc.pid) in ("T", "t")

    def terminate(self) -> None:
        if self.proc.poll() is None:
            if self.frozen():
                self.proc.kill()  # a frozen peer has been declared lost: no grace to wait for
            else:
                self.proc.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()

    def close(self) -> None:
        self.log.close()

    def frozen_for(self, now: float) -> float:
        """How long it has been seen stopped (0 when running), for the supervisor's polls."""
        if self.poll() is not None or not self.frozen():
            self.frozen_since = None
            return 0.0
        if self.frozen_since is None:
            self.frozen_since = now
        return now - self.frozen_since


def stop_children(children: list[Child], grace_s: float = STOP_GRACE_S) -> None:
    for c in children:
        c.terminate()
    deadline = time.monotonic() + grace_s
    for c in children:
        left = max(0.0, deadline - time.monotonic())
        try:
            c.proc.wait(left)
        except subprocess.TimeoutExpired:
            c.kill()
            c.proc.wait(2.0)
    for c in children:
        c.close()


def cmd_run(a: argparse.Namespace) -> int:
    if getattr(a, "engine", "processes") == "inproc":
        from teleop.cli.inproc import cmd_run_inproc

        return cmd_run_inproc(a)
    from teleop.net.link import free_port, open_session

    if getattr(a, "realtime", False):
        # before anything is spawned: one line where the host does not permit SCHED_FIFO
        from teleop.realtime import host_refusal

        why = host_refusal()
        if why is not None:
            raise ConfigError(f"--realtime: {why}")
    apply_zenoh_config(a)
    if a.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError("--gui needs a display (DISPLAY or WAYLAND_DISPLAY is not set); "
                          "on a headless host use --serve to watch in a browser")
    from teleop.site.clock import lockstep_spin_s

    lockstep_spin_s()  # the sites read it from the environment: a bad value fails here, once
    steady_heap()  # as every process of the run (a collector behind a burst keeps no heap)
    run_id = a.run_id or f"r{int(time.time())}-{secrets.token_hex(3)}"
    work = Path(tempfile.mkdtemp(prefix=f"teleop-{run_id}-"))
    try:
        use_recorded_scenario(a, work)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    token = secrets.token_hex(16)
    listen = a.listen[0] if a.listen else f"tcp/127.0.0.1:{free_port()}"
    tok_file = work / "token"
    tok_file.write_text(token)
    os.chmod(tok_file, 0o600)
    common = ["--run-id", run_id, "--token-file", str(tok_file), "--quiet",
              *child_flags_of(a)]
    site_extra = ["--gui"] if a.gui else []
    scen = scenario_args_of(a)
    children: list[Child] = []
    lifeline = Lifeline()
    interrupted = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    t_start = time.monotonic()
    rec = None
    summary: dict[str, Any] | None = None
    try:
        # The three at once, before this process plans (issue 15, start-up: each imports and
        # plans for itself, in parallel): a site connecting before the middleman listens
        # retries (link.session_config), and the middleman starts the run only when both sites
        # and this observer have said hello. A scenario this process refuses is refused by
        # them too: they are stopped, and only this process's one line is said.
        env = child_env_of(a)
        children.append(Child("netem", ["netem", *scen, "--listen", listen, "--observers", "1",
                                        *common], work, lifeline, env))
        for role in ("master", "slave"):
            children.append(Child(role, [f"{role}_site", *scen, "--connect", listen,
                                         *common, *site_extra], work, lifeline, env))
        try:
            plan = load_plan(a)
        except ConfigError:
            for c in children:
                c.kill()
            stop_children(children)
            children.clear()  # their logs say what this process says
            raise
        from teleop.observe.collect import Collector

        rec = make_recorder(a, plan, run_id, "launcher")
        _wait_ready(children[0])
        with open_session([], [listen], mode="client", lease_ms=LAUNCHER_LEASE_MS) as ses:
            col = Collector(ses, run_id, token, plan, recorder=rec)
            finished = False
            status = EXIT_INT  # until _supervise says (a lost peer gets the short grace)
            try:
                status = _supervise(children, col, plan, interrupted, quiet=a.quiet,
                                    realtime=bool(getattr(a, "realtime", False)))
                trace("supervised")
                if status != EXIT_OK:
                    return status
                col.wait_final(timeout_s=10.0)
                finished = True
            finally:
                if not finished:
                    # the children first: a frozen middleman is the Zenoh router, and closing
                    # our subscriptions and session against it blocks until it is gone
                    # (issue 14: `teleop run` hung until the middleman was continued)
                    stop_children(children, LOST_STOP_GRACE_S if status == EXIT_PEER
                                  else STOP_GRACE_S)
                    trace("children_stopped")
                    # what arrived and was not read yet (an observer behind a loaded run) goes
                    # to the recording too: draining the local queues needs no router
                    try:
                        col.poll()
                        trace("drained")
                    finally:
                        col.close()
                        trace("collector_closed")
                else:
                    col.close()
        wall = time.monotonic() - t_start
        summary = col.summary(wall_time_s=wall)
        col.release()
        from teleop import rlin_cache

        rlin_cache.store(plan.cert)  # the next run of these gains reads r_lin from the cache
    except KeyboardInterrupt:
        print("teleop: interrupted; stopping the processes", file=sys.stderr)
        return EXIT_INT
    finally:
        trace("session_closed")
        signal.signal(signal.SIGTERM, old)
        stop_children(children)
        lifeline.close()
        if not failed_keep_logs(children, work):
            shutil.rmtree(work, ignore_errors=True)
        finish_recording(rec, summary, serve=bool(a.serve))
        trace("recording_closed")
    hand_over(a, summary, rec)
    return finished_exit_code(summary)


def finished_exit_code(summary: dict[str, Any]) -> int:
    """The exit code of a run that ended with its summary, either engine: a divergence is a
    stop both sites made together (said, never a lost peer), sites that did not finish are a
    lost peer (3), a partial summary is said; then ``run_exit_code``."""
    div = summary.get("divergence")
    if div:
        print(f"teleop: the run diverged: the {div['site']} at tick {div['tick']} "
              f"({div['reason']}); both sites stopped there", file=sys.stderr)
    elif not summary.get("sites_complete", True):
        return EXIT_PEER
    if not summary.get("complete", True):
        print(f"teleop: the summary is partial: {summary['telemetry_missing_ticks']} ticks of "
              "telemetry are missing", file=sys.stderr)
    return run_exit_code(summary)


def run_exit_code(summary: dict[str, Any]) -> int:
    """Of a run that finished with its summary (a lost peer, 3, and an interrupt, 130, are
    decided before): 1 when a certified bound broke with every premise held (the certificate
    itself was wrong), else 0. A bound broken with a premise broken is the run's, not the
    certificate's: it is said on the console, the exit stays 0."""
    from teleop.observe.verdict import certificate_failed

    if certificate_failed(summary):
        print("teleop: a certified bound broke with every premise held", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK


def failed_keep_logs(children: list[Child], work: Path) -> bool:
    """Keep the work folder (children's logs) when a child failed, and say where it is."""
    bad = [c.name for c in children if c.proc.returncode not in (0, None, -signal.SIGTERM)]
    if bad:
        print(f"teleop: logs of {', '.join(bad)} kept in {work}", file=sys.stderr)
    return bool(bad)


def _wait_ready(c: Child) -> None:
    try:
        wait_ready_file(c.ready, CHILD_READY_TIMEOUT_S, alive=c.proc)
    except (RuntimeError, TimeoutError) as e:
        if c.proc.poll() == EXIT_CONFIG:  # its own one-line error (a bad endpoint, scenario...)
            raise ConfigError(c.error_line() or f"{c.name}: bad configuration") from None
        raise PeerLost(f"{c.name} did not start: {e}\n{c.tail()}") from None


def _supervise(children: list[Child], col: Any, plan: Any, interrupted: threading.Event, *,
               quiet: bool, realtime: bool = False) -> int:
    """Wait for the sites to finish; stop everything when one crashes or the user interrupts."""
    from teleop.cli.console import Progress

    total = plan.scenario.s.run.n_ticks
    prog = Progress(total, enabled=not quiet and sys.stderr.isatty())
    try:
        while True:
            if interrupted.is_set():
                print("teleop: terminated; stopping the processes", file=sys.stderr)
                return EXIT_INT
            now = time.monotonic()
            frozen = [c for c in children if c.frozen_for(now) > 0.0]
            long_frozen = [c for c in frozen if c.frozen_for(now) >= FROZEN_LOST_S]
            done = [c for c in children if c.poll() is not None]
            if frozen and (long_frozen or any(c.poll() not in (None, 0) for c in done)):
                # a peer that lost the frozen one exits 3 naming it; say which one it was
                names = ", ".join(c.name for c in (long_frozen or frozen))
                print(f"teleop: {names} stopped responding (frozen, lost); stopping the others",
                      file=sys.stderr)
                for c in done:
                    if c.poll() not in (None, 0) and c.tail():
                        print(c.tail(), file=sys.stderr)
                return EXIT_PEER
            for c in done:
                rc = c.poll()
                if rc != 0:
                    how = f"was killed by signal {-rc}" if rc is not None and rc < 0 \
                        else f"exited with {rc}"
                    if realtime and rc == -signal.SIGKILL:
                        how += (" (under --realtime, RLIMIT_RTTIME's hard limit kills a "
                                "runaway real-time loop so)")
                    tail = c.tail()
                    print(f"teleop: {c.name} {how}; stopping the others"
                          + (f"\n{tail}" if tail else ""), file=sys.stderr)
                    return EXIT_CONFIG if rc == EXIT_CONFIG else EXIT_PEER
            sites = [c for c in children if c.name in ("master", "slave")]
            if all(c.poll() == 0 for c in sites):
                return EXIT_OK
            prog.update(col.progress())
            time.sleep(0.05)
    except KeyboardInterrupt:
        print("teleop: interrupted; stopping the processes", file=sys.stderr)
        return EXIT_INT
    finally:
        prog.close()


def register(sub: Any) -> None:
    r = sub.add_parser("run", help="run the three-process testbed on this host")
    add_scenario_args(r, from_recording=True)
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="where the middleman listens (default a free loopback port)")
    r.add_argument("--summary-json", metavar="PATH", help="write the summary as JSON")
    r.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 config for all three processes (TLS, access control)")
    r.add_argument("--run-id", default=None, help="run id (default: a fresh one); the token "
                   "is always fresh and never leaves this host's processes")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--engine", choices=ENGINES, default="processes",
                   help="processes: the middleman and both sites as three processes (default); "
                   "inproc: all of it in this process, lockstep only, the same trajectory")
    r.add_argument("--gui", action="store_true",
                   help="a PyBullet window per site (needs a display)")
    add_realtime_arg(r)
    add_recording_args(r)
    # everything it owns is closed and flushed when cmd_run returns: leave without the
    # interpreter's teardown (teleop.cli.main.entry)
    r.set_defaults(fn=cmd_run, fast_exit=True)
