"""The machine's floor: what a thread wake-up and a Zenoh message cost here, before any of the
testbed's own code. The goals not met in bench/README.md are explained by these figures.

    python bench/wakeup.py [--ticks 3000] [--reps 3] [--realtime off,on]

Measured side by side, interleaved, medians of the repetitions (CPU of the whole process):
  1. timer wake-up: a loop of `time.sleep(0.0009)`: CPU per wake;
  2. thread hand-off: two Python threads ping-ponging through `threading.Condition`: CPU per
     round trip (two wake-ups);
  3. Zenoh put, back to back vs one per millisecond (the thread idle in between): CPU of the
     calling thread and of the whole process per put;
  4. a 1 kHz loop that receives one 200 B message and publishes one per tick (Zenoh, loopback,
     a peer process publishing at 1 kHz) and does no work: CPU per tick. A wall-clock site does
     this plus its control step; the middleman does it twice per millisecond. Received by a
     callback on Zenoh's thread (how a site read before issue 15, session 6);
  5. the same loop taking the message from Zenoh's channel at the tick (`FifoChannel`,
     `try_recv`; no Python on Zenoh's thread): how a wall site reads now (`link.Mailbox` pull).

``--realtime off,on``: the same figures at SCHED_OTHER and at SCHED_FIFO (this process and its
peer at the sites' priority, under RLIMIT_RTTIME: ``teleop.realtime``, as ``teleop run
--realtime`` runs a site), each repetition a fresh pair of processes, the modes interleaved:
the floor to hold a ``--realtime`` run's CPU per tick against.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import median, print_machine, save_json, table  # noqa: E402


def _cpu_s() -> float:
    return time.process_time()  # every thread of this process (Zenoh's included), in ns steps


def timer_wake_us(n: int) -> float:
    c0 = time.thread_time()
    for _ in range(n):
        time.sleep(0.0009)
    return (time.thread_time() - c0) / n * 1e6


def handoff_us(n: int) -> float:
    cond = threading.Condition()
    turn = [0]

    def other() -> None:
        for _ in range(n):
            with cond:
                cond.wait_for(lambda: turn[0] == 1)
                turn[0] = 0
                cond.notify()

    t = threading.Thread(target=other)
    c0 = _cpu_s()
    t.start()
    for _ in range(n):
        with cond:
            turn[0] = 1
            cond.notify()
            cond.wait_for(lambda: turn[0] == 0)
    t.join()
    return (_cpu_s() - c0) / n * 1e6


def _config(listen: str | None = None, connect: str | None = None) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def zenoh_figures(n: int, fifo: bool = False) -> dict[str, float]:
    """3 and 4, against a peer process (this script with --peer) on loopback."""
    import zenoh

    ep = _free_endpoint()
    out: dict[str, float] = {}
    with zenoh.open(_config(listen=ep)) as ses:
        got = [0]

        def on_sample(_s: Any) -> None:
            got[0] += 1

        sub: Any = ses.declare_subscriber("wakeup/down", zenoh.handlers.Callback(on_sample,
                                                                            indirect=False))
        pub: Any = ses.declare_publisher(
            "wakeup/up", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        peer = subprocess.Popen([sys.executable, __file__, "--peer", ep,
                             *(["--fifo"] if fifo else [])], stdout=subprocess.PIPE, text=True)
        try:
            assert peer.stdout is not None
            if peer.stdout.readline().strip() != "ready":
                raise RuntimeError("the peer process did not start")
            deadline = time.monotonic() + 10.0
            while got[0] == 0 and time.monotonic() < deadline:  # the peer's stream flows
                time.sleep(0.01)
            payload = bytes(200)
            for label, gap in (("back to back", 0.0), ("one per ms", 0.001)):
                t_thr, c0 = 0.0, _cpu_s()
                for i in range(n):
                    a = time.thread_time()
                    pub.put(payload)
                    t_thr += time.thread_time() - a
                    if gap:
                        time.sleep(gap)
                    elif fifo and i % FIFO_BURST == FIFO_BURST - 1:
                        time.sleep(0.001)  # no FIFO busy loop: a pause every FIFO_BURST puts
                c = _cpu_s() - c0
                out[f"put {label}: calling thread"] = t_thr / n * 1e6
                if not gap:
                    out[f"put {label}: process"] = c / n * 1e6

            def one_khz(at_tick: Callable[[], object]) -> float:
                """CPU of this process per tick (us) of a 1 kHz loop: at each deadline
                ``at_tick()``, then one put."""
                t0, c0 = time.monotonic_ns(), _cpu_s()
                for k in range(n):
                    left = t0 + k * 1_000_000 - time.monotonic_ns()
                    if left > 0:
                        time.sleep(left / 1e9)
                    at_tick()
                    pub.put(payload)
                return (_cpu_s() - c0) / n * 1e6

            # 4. the 1 kHz receive-one / send-one loop (received on Zenoh's thread)
            g0 = got[0]
            out["1 kHz loop, 1 in + 1 out, no work: process"] = one_khz(lambda: None)
            out["messages received per tick"] = (got[0] - g0) / n
            # 5. the same loop taking the sample from Zenoh's channel at the tick (no Python on
            # Zenoh's thread: how a wall site reads since issue 15 session 6, link.Mailbox pull)
            sub.undeclare()
            sub = ses.declare_subscriber("wakeup/down", zenoh.handlers.FifoChannel(100_000))
            time.sleep(0.05)
            while sub.try_recv() is not None:  # what queued while it was declared
                pass
            pulled = [0]

            def pull() -> None:
                while (smp := sub.try_recv()) is not None:
                    smp.payload.to_bytes()
                    pulled[0] += 1

            out["1 kHz loop, 1 pulled at the tick + 1 out, no work: process"] = one_khz(pull)
            out["messages pulled per tick"] = pulled[0] / n
        finally:
            peer.terminate()
            peer.wait(10.0)
            with contextlib.suppress(Exception):
                sub.undeclare()
            pub.undeclare()
    return out


#: at SCHED_FIFO, "back to back" puts come in bursts of this many with a 1 ms sleep between
#: (one wake-up per burst, ~1 % of its CPU): a FIFO loop that never blocks starves the host
FIFO_BURST = 50


def _fifo() -> None:
    """This process at the sites' SCHED_FIFO priority (before Zenoh opens: its threads too)."""
    from teleop import realtime

    realtime.enter("wakeup", realtime.SITE_PRIORITY)


def _peer(ep: str, fifo: bool) -> int:
    """Publish at 1 kHz until terminated (the other end of 3 and 4)."""
    import signal

    import zenoh

    if fifo:
        _fifo()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(_config(connect=ep)) as ses:
        pub: Any = ses.declare_publisher("wakeup/down",
                                    congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        def ignore(_s: Any) -> None:
            pass

        sub: Any = ses.declare_subscriber("wakeup/up",
                                          zenoh.handlers.Callback(ignore, indirect=False))
        print("ready", flush=True)
        t0, k = time.monotonic_ns(), 0
        while not stop.is_set():
            left = t0 + k * 1_000_000 - time.monotonic_ns()
            if left > 0:
                time.sleep(left / 1e9)
            pub.put(bytes(200))
            k += 1
        sub.undeclare()
        pub.undeclare()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--json", help="write the raw figures here")
    ap.add_argument("--realtime", default="off",
                    help="off, on or off,on: the figures at SCHED_OTHER and/or SCHED_FIFO")
    ap.add_argument("--peer", help=argparse.SUPPRESS)
    ap.add_argument("--fifo", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--one", help=argparse.SUPPRESS)  # one repetition, its figures to this file
    a = ap.parse_args(argv)
    if a.peer:
        return _peer(a.peer, a.fifo)
    if a.one:
        if a.fifo:
            _fifo()
        Path(a.one).write_text(json.dumps(_figures(a.ticks, a.fifo)))
        return 0
    modes = a.realtime.split(",")
    if any(m not in ("off", "on") for m in modes):
        ap.error("--realtime: off, on or off,on")
    print_machine("the machine's floor: thread wake-ups and Zenoh messages")
    runs: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    for i in range(a.reps):
        for m in (modes if i % 2 == 0 else modes[::-1]):
            if modes == ["off"]:
                runs[m].append(_figures(a.ticks, False))
                continue
            if m == "on":
                from teleop.realtime import host_refusal

                why = host_refusal()
                if why is not None:
                    raise SystemExit(f"--realtime on: {why}")
            out = Path(tempfile.mkdtemp(prefix="wakeup-")) / "one.json"
            subprocess.run([sys.executable, __file__, "--ticks", str(a.ticks), "--one",
                            str(out), *(["--fifo"] if m == "on" else [])], check=True)
            runs[m].append(json.loads(out.read_text()))
    keys = list(next(iter(runs.values()))[0])
    rows = []
    for k in keys:
        row = [k]
        for m in modes:
            row += [f"{median([r[k] for r in runs[m]]):.1f}",
                    " / ".join(f"{r[k]:.1f}" for r in runs[m])]
        rows.append(row)
    print(f"\n{a.ticks} iterations per figure, median of {a.reps} interleaved repetitions "
          "(us of CPU; the rows 'messages ... per tick' are counts)")
    head = ["figure"]
    for m in modes:
        tag = "" if modes == ["off"] else (" (FIFO)" if m == "on" else " (OTHER)")
        head += [f"median{tag}", f"runs{tag}"]
    print(table(head, rows))
    for m in modes:
        back = median([r["put back to back: calling thread"] for r in runs[m]])
        idle = median([r["put one per ms: calling thread"] for r in runs[m]])
        print(f"\n{'' if modes == ['off'] else f'realtime {m}: '}a put after an idle "
              f"millisecond costs {idle / back:.1f}x a put back to back "
              "(waking Zenoh's send thread, cold caches)")
    save_json(a.json, {"runs": runs["off"] if modes == ["off"] else runs})
    return 0


def _figures(ticks: int, fifo: bool) -> dict[str, float]:
    r = {"timer wake-up (sleep 0.9 ms)": timer_wake_us(ticks),
         "thread hand-off round trip (2 wake-ups)": handoff_us(ticks)}
    r.update(zenoh_figures(ticks, fifo))
    return r


if __name__ == "__main__":
    raise SystemExit(main())
