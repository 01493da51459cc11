"""``teleop run`` (the three-process launcher) and the shared entry of the site processes.

``teleop run`` starts the middleman and both sites as three OS processes on loopback, collects
their undelayed telemetry over Zenoh, shows progress, and prints the summary. The same processes
run by hand (``teleop netem|master|slave`` or ``python -m netem|master_site|slave_site``) for two
terminals or two hosts.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from teleop.errors import ConfigError, PeerLost, TeleopError

EXIT_OK, EXIT_FAIL, EXIT_CONFIG, EXIT_PEER, EXIT_INT = 0, 1, 2, 3, 130
CHILD_READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 1.5
SWITCH_INTERVAL_S = 1e-4


# --------------------------------------------------------------------------------------------
# shared flags (one place for every process)
# --------------------------------------------------------------------------------------------

def add_scenario_args(p: argparse.ArgumentParser, *, from_recording: bool = False) -> None:
    if from_recording:  # teleop run: the scenario may come from a recording instead
        p.add_argument("scenario", nargs="?", help="scenario TOML file (or --from RUN.rrd)")
        p.add_argument("--from", dest="from_rrd", metavar="RUN.rrd",
                       help="re-run the scenario stored in a recording (with its overrides, "
                            "unless given here)")
    else:
        p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--duration", type=float, metavar="S", help="override run.duration_s")
    p.add_argument("--clock", choices=("wall", "lockstep"), help="override run.clock")
    p.add_argument("--seed", type=int, metavar="N", help="override run.seed")
    p.add_argument("--allow-uncertified", action="store_true",
                   help="run even if the certificate or the sampled-loop check fails")


def add_network_args(p: argparse.ArgumentParser, *, listen_default: str | None = None) -> None:
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on (default {listen_default or 'none'})")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--run-id", default="manual", help="run id shared by the three processes")
    p.add_argument("--token", default=None, help="run token shared by the three processes")
    p.add_argument("--token-file", default=None, help="read the run token from this file")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 config to start from (TLS, access control); endpoints "
                        "and mode still come from the flags (also $TELEOP_ZENOH_CONFIG)")
    p.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)
    p.add_argument("--quiet", action="store_true")


def apply_zenoh_config(a: argparse.Namespace) -> None:
    """--zenoh-config reaches every session of this process (and its children) via the env."""
    if getattr(a, "zenoh_config", None):
        if not Path(a.zenoh_config).is_file():
            raise ConfigError(f"--zenoh-config {a.zenoh_config}: no such file")
        os.environ["TELEOP_ZENOH_CONFIG"] = str(Path(a.zenoh_config).resolve())


def overrides_of(a: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    if getattr(a, "duration", None) is not None:
        o["run.duration_s"] = a.duration
    if getattr(a, "clock", None) is not None:
        o["run.clock"] = a.clock
    if getattr(a, "seed", None) is not None:
        o["run.seed"] = a.seed
    return o


def token_of(a: argparse.Namespace) -> str:
    if a.token_file:
        try:
            return Path(a.token_file).read_text().strip()
        except OSError as e:
            raise ConfigError(f"--token-file {a.token_file}: {e.strerror or e}") from None
    return a.token or "open"


def scenario_args_of(a: argparse.Namespace) -> list[str]:
    """The scenario flags to hand to a child process, so all three load the same scenario."""
    out = [str(a.scenario)]
    for flag, v in (("--duration", a.duration), ("--clock", a.clock), ("--seed", a.seed)):
        if v is not None:
            out += [flag, str(v)]
    return out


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


def load_plan(a: argparse.Namespace) -> Any:
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    plan = make_plan(load_scenario(a.scenario, overrides_of(a)))
    check_certified(plan, allow=a.allow_uncertified)
    return plan


def add_recording_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recording (Rerun)")
    g.add_argument("--save", metavar="PATH.rrd", help="write the run's recording to this file")
    g.add_argument("--viewer", metavar="URL", help="stream to a running viewer "
                   "(rerun+http://HOST:PORT/proxy)")
    g.add_argument("--spawn", action="store_true", help="start a viewer (needs a display)")
    g.add_argument("--serve", nargs="?", const="127.0.0.1", default=None, metavar="ADDR",
                   help="serve the web viewer (default on 127.0.0.1) and print the URL to open")
    g.add_argument("--recording-id", default=None, help="Rerun recording id (default: run id)")


def make_recorder(a: argparse.Namespace, plan: Any, run_id: str, role: str) -> Any:
    """A Recorder for the sinks asked for, or None (no recording: nothing is imported)."""
    if not (a.save or a.viewer or a.spawn or a.serve):
        return None
    import dashboards
    from teleop.recording.writer import Recorder

    rec = Recorder(run_id=run_id, recording_id=a.recording_id or run_id, role=role,
                   save=a.save, viewer=a.viewer, spawn=a.spawn,
                   serve=a.serve if a.serve else False, blueprint=dashboards.blueprint())
    rec.log_metadata(plan, overrides=overrides_of(a))
    rec.log_world(plan)
    return rec


def finish_recording(rec: Any, summary: dict[str, Any] | None, *, serve: bool) -> None:
    if rec is None:
        return
    if summary is not None:
        rec.log_summary(summary)
    rec.close(keep_serving=serve and summary is not None)  # a failed run: stop it now


def hold_viewer(rec: Any) -> None:
    """--serve: the page keeps its data until Ctrl-C / SIGTERM; then the server stops."""
    if rec is not None and rec.server is not None and rec.server.proc.poll() is None:
        print("teleop: still serving the recording (Ctrl-C to stop)", file=sys.stderr)
        rec.server.hold()


def check_certified(plan: Any, *, allow: bool) -> None:
    cert = plan.cert
    problems = []
    if cert.theorem != "none" and not cert.feasible:
        bad = [k for k, c in cert.conditions.items() if not c.holds]
        problems.append(f"Theorem {cert.theorem} fails ({', '.join(bad) or 'kappa <= 0'})")
    if not cert.sampled_ok:
        problems.append("the sampled-loop check fails at this control rate")
    if problems and not allow:
        raise ConfigError(f"{plan.scenario.name}: " + "; ".join(problems)
                          + " (see `teleop certify`; --allow-uncertified runs it anyway)")


# --------------------------------------------------------------------------------------------
# site processes
# --------------------------------------------------------------------------------------------

def site_main(role: str, argv: list[str] | None,
              make_agent: Callable[[Any, Any, bool], Any]) -> int:
    """Entry of ``python -m master_site`` / ``python -m slave_site``."""
    from teleop.cli.main import _Parser
    from teleop.net.link import install_signal_handlers
    from teleop.site.process import SiteOptions, run_site

    p = _Parser(prog=f"python -m {role}_site", description=f"the {role} site process")
    add_scenario_args(p)
    add_network_args(p)
    p.add_argument("--gui", action="store_true", help="open a PyBullet window (needs a display)")
    a = p.parse_args(argv)
    stop = install_signal_handlers()
    # Zenoh delivers on its own threads, which need the GIL: with the default 5 ms switch
    # interval an arriving sample can wait that long behind a computing control loop.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        apply_zenoh_config(a)
        plan = load_plan(a)
        listen = a.listen or []
        connect = a.connect or ([] if listen else ["tcp/127.0.0.1:7447"])
        opts = SiteOptions(role=role, run_id=a.run_id, token=token_of(a), listen=listen,  # type: ignore[arg-type]
                           connect=connect, gui=a.gui, ready_file=a.ready_file, quiet=a.quiet)
        return run_site(plan, opts, lambda pl, rb: make_agent(pl, rb, a.gui), stop)
    except TeleopError as e:
        print(f"[{role}] error: {e}", file=sys.stderr, flush=True)
        return e.exit_code
    except KeyboardInterrupt:
        return EXIT_INT


# --------------------------------------------------------------------------------------------
# teleop run
# --------------------------------------------------------------------------------------------

class Child:
    def __init__(self, name: str, argv: list[str], log_dir: Path) -> None:
        self.name = name
        self.ready = log_dir / f"{name}.ready"
        self.log_path = log_dir / f"{name}.log"
        self.log = self.log_path.open("wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", *argv, "--ready-file", str(self.ready)],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True)  # our Ctrl-C is handled here, not delivered to children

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
        try:
            stat = Path(f"/proc/{self.proc.pid}/stat").read_text()
        except OSError:
            return False
        return stat.rsplit(")", 1)[-1].split()[0] in ("T", "t")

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
    from teleop.net.link import free_port, open_session, wait_ready_file
    from teleop.observe.collect import Collector

    apply_zenoh_config(a)
    if a.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError("--gui needs a display (DISPLAY or WAYLAND_DISPLAY is not set); "
                          "on a headless host use --serve to watch in a browser")
    from teleop.site.clock import lockstep_spin_s

    lockstep_spin_s()  # the sites read it from the environment: a bad value fails here, once
    run_id = a.run_id or f"r{int(time.time())}-{secrets.token_hex(3)}"
    work = Path(tempfile.mkdtemp(prefix=f"teleop-{run_id}-"))
    try:
        use_recorded_scenario(a, work)
        plan = load_plan(a)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    token = secrets.token_hex(16)
    listen = a.listen[0] if a.listen else f"tcp/127.0.0.1:{free_port()}"
    tok_file = work / "token"
    tok_file.write_text(token)
    os.chmod(tok_file, 0o600)
    common = ["--run-id", run_id, "--token-file", str(tok_file), "--quiet"]
    if a.allow_uncertified:
        common.append("--allow-uncertified")
    site_extra = ["--gui"] if a.gui else []
    scen = scenario_args_of(a)
    children: list[Child] = []
    interrupted = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    t_start = time.monotonic()
    rec = None
    summary: dict[str, Any] | None = None
    try:
        rec = make_recorder(a, plan, run_id, "launcher")
        children.append(Child("netem", ["netem", *scen, "--listen", listen, "--observers", "1",
                                        *common], work))
        _wait_ready(children[0], wait_ready_file)
        with open_session([], [listen], mode="client") as ses:
            col = Collector(ses, run_id, token, plan, recorder=rec)
            try:
                for role in ("master", "slave"):
                    children.append(Child(role, [f"{role}_site", *scen, "--connect", listen,
                                                 *common, *site_extra], work))
                status = _supervise(children, col, plan, interrupted, quiet=a.quiet)
                if status != EXIT_OK:
                    return status
                col.wait_final(timeout_s=10.0)
            finally:
                col.close()
        wall = time.monotonic() - t_start
        summary = col.summary(wall_time_s=wall)
    except KeyboardInterrupt:
        print("teleop: interrupted; stopping the processes", file=sys.stderr)
        return EXIT_INT
    finally:
        signal.signal(signal.SIGTERM, old)
        stop_children(children)
        if not failed_keep_logs(children, work):
            shutil.rmtree(work, ignore_errors=True)
        finish_recording(rec, summary, serve=bool(a.serve))
    if a.summary_json:
        Path(a.summary_json).write_text(json.dumps(summary, indent=2))
    if not a.quiet:
        from teleop.cli.console import print_summary

        print_summary(summary)
    hold_viewer(rec)
    if not summary.get("sites_complete", True):
        return EXIT_PEER
    if not summary.get("complete", True):
        print(f"teleop: the summary is partial: {summary['telemetry_missing_ticks']} ticks of "
              "telemetry are missing", file=sys.stderr)
    return EXIT_OK


def failed_keep_logs(children: list[Child], work: Path) -> bool:
    """Keep the work folder (children's logs) when a child failed, and say where it is."""
    bad = [c.name for c in children if c.proc.returncode not in (0, None, -signal.SIGTERM)]
    if bad:
        print(f"teleop: logs of {', '.join(bad)} kept in {work}", file=sys.stderr)
    return bool(bad)


def _wait_ready(c: Child, wait_ready_file: Any) -> None:
    try:
        wait_ready_file(c.ready, CHILD_READY_TIMEOUT_S, alive=c.proc)
    except (RuntimeError, TimeoutError) as e:
        if c.proc.poll() == EXIT_CONFIG:  # its own one-line error (a bad endpoint, scenario...)
            raise ConfigError(c.error_line() or f"{c.name}: bad configuration") from None
        raise PeerLost(f"{c.name} did not start: {e}\n{c.tail()}") from None


def _supervise(children: list[Child], col: Any, plan: Any, interrupted: threading.Event, *,
               quiet: bool) -> int:
    """Wait for the sites to finish; stop everything when one crashes or the user interrupts."""
    from teleop.cli.console import Progress

    total = plan.scenario.s.run.n_ticks
    prog = Progress(total, enabled=not quiet and sys.stderr.isatty())
    try:
        while True:
            if interrupted.is_set():
                print("teleop: terminated; stopping the processes", file=sys.stderr)
                return EXIT_INT
            done = [c for c in children if c.poll() is not None]
            for c in done:
                rc = c.poll()
                if rc != 0:
                    how = f"was killed by signal {-rc}" if rc is not None and rc < 0 \
                        else f"exited with {rc}"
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


def cmd_watch(a: argparse.Namespace) -> int:
    """Observe a run started by hand: collect both sites' telemetry, print the summary."""
    from teleop.net.link import install_signal_handlers, open_session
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
    if a.summary_json:
        Path(a.summary_json).write_text(json.dumps(summary, indent=2))
    if not a.quiet:
        from teleop.cli.console import print_summary

        print_summary(summary)
    hold_viewer(rec)
    return EXIT_OK if summary.get("sites_complete") else EXIT_PEER


def cmd_forward(module: str) -> Callable[[argparse.Namespace], int]:
    def run(a: argparse.Namespace) -> int:
        os.execv(sys.executable, [sys.executable, "-m", module, *a.rest])

    return run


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
    r.add_argument("--gui", action="store_true",
                   help="a PyBullet window per site (needs a display)")
    add_recording_args(r)
    r.set_defaults(fn=cmd_run)
    w = sub.add_parser("watch", help="observe a run started by hand and print its summary "
                                     "(start the middleman with --observers 1)")
    add_scenario_args(w)
    add_network_args(w)
    w.add_argument("--name", default="watch", help="observer name (unique per run)")
    w.add_argument("--summary-json", metavar="PATH", help="write the summary as JSON")
    w.add_argument("--start-timeout-s", type=float, default=120.0)
    add_recording_args(w)
    w.set_defaults(fn=cmd_watch)
    for name, module in (("netem", "netem"), ("master", "master_site"), ("slave", "slave_site")):
        f = sub.add_parser(name, help=f"run the {name} process by hand (python -m {module})",
                           add_help=False)
        f.add_argument("rest", nargs=argparse.REMAINDER)
        f.set_defaults(fn=cmd_forward(module))
