"""Zenoh plumbing over loopback: two real OS processes, and the helpers in one process.

The child processes are this file run as a script (`python tests/test_link.py sub|pub|idle`),
spawned with subprocess (never forked after zenoh.open). Readiness is a ready file; every wait
is bounded; children are always reaped in `finally`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":  # run as a child: make the project importable
    sys.path.insert(0, str(ROOT))

from teleop import lifecycle  # noqa: E402
from teleop.errors import ConfigError  # noqa: E402
from teleop.net import clocksync, link, samples  # noqa: E402

RUN = "linktest"
TOKEN = "t0k"
N_DOF = 7


# --- children ------------------------------------------------------------------------------------


def child_sub(ready: str, result: str, n: int) -> int:
    keys = link.Keys(RUN)
    stop = lifecycle.install_signal_handlers()
    with link.open_session(["tcp/127.0.0.1:0"], [], mode="peer") as ses:
        mb = link.Mailbox(ses, keys.m2s_tx, maxlen=None)
        tok = link.Token(ses, keys.alive("slave"))
        inbox = samples.Inbox(run=RUN, token=TOKEN, n=N_DOF, src="master")
        seqs: list[int] = []
        try:
            lifecycle.write_ready_file(ready, {"endpoints": link.bound_endpoints(ses)})
            deadline = time.monotonic() + 30.0
            while len(seqs) < n and time.monotonic() < deadline and not stop.is_set():
                buf = mb.get(0.5)
                if buf is None:
                    continue
                seqs.extend(inbox.receive(buf))
            Path(result).write_text(
                json.dumps({"seqs": seqs, "rejects": dict(inbox.rejects), "dropped": mb.dropped})
            )
        finally:
            tok.close()
            mb.close()
    return 0


def child_pub(endpoint: str, n: int) -> int:
    keys = link.Keys(RUN)
    with link.open_session([], [endpoint], mode="peer") as ses:
        watch = link.PeerWatch(ses, keys.alive_any)
        pub = link.Publisher(ses, keys.m2s_tx)
        try:
            if not (watch.wait_alive([keys.alive("slave")], 10.0) and pub.wait_matching(10.0)):
                return 4
            q = np.zeros(N_DOF)
            for j in range(n):
                q[0] = j
                pub.put(
                    samples.encode_samples(
                        run=RUN, token=TOKEN, src="master", seq0=j, t=[j * 1e-3], q=q, qd=q
                    )
                )
            # Stay until the subscriber has everything (it drops its token when done).
            return 0 if watch.wait_gone(keys.alive("slave"), 30.0) else 5
        finally:
            pub.close()
            watch.close()


def child_idle(ready: str) -> int:
    """Declare a callback subscriber and a queryable, then wait for SIGTERM (exit must not hang)."""
    keys = link.Keys(RUN)
    stop = lifecycle.install_signal_handlers()
    with link.open_session(["tcp/127.0.0.1:0"], [], mode="router") as ses:
        mb = link.Mailbox(ses, keys.m2s_tx)
        sync = clocksync.SyncServer(ses, keys, run=RUN, token=TOKEN)
        try:
            lifecycle.write_ready_file(ready, {"pid": os.getpid()})
            stop.wait(30.0)
        finally:
            sync.close()
            mb.close()
    return 0 if stop.is_set() else 6


def spawn(*args: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, __file__, *args], cwd=ROOT, env=env, stderr=subprocess.PIPE
    )


def reap(*procs: subprocess.Popen[bytes]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)
        if p.stderr is not None:
            err = p.stderr.read().decode(errors="replace")
            p.stderr.close()
            if err.strip():
                print(err, file=sys.stderr)


# --- tests ---------------------------------------------------------------------------------------

pytestmark = pytest.mark.slow



def close_wakes_a_waiter(mb: link.Mailbox) -> None:
    """close() from another thread ends a blocked get at once, twice is harmless, and the
    waiter sees no exception."""
    errors: list[BaseException] = []

    def waiter() -> None:
        try:
            mb.get(10.0)
        except BaseException as e:  # noqa: BLE001 - what the test looks for
            errors.append(e)

    t = threading.Thread(target=waiter)
    t.start()
    time.sleep(0.05)
    t0 = time.monotonic()
    mb.close()
    mb.close()
    t.join(2.0)
    assert not t.is_alive() and time.monotonic() - t0 < 1.0
    assert errors == []

def test_two_processes_all_samples_in_order(tmp_path: Path) -> None:
    n = 5000
    ready, result = tmp_path / "sub.ready", tmp_path / "result.json"
    sub = spawn("sub", str(ready), str(result), str(n))
    pub: subprocess.Popen[bytes] | None = None
    try:
        info = lifecycle.wait_ready_file(ready, 20.0, alive=sub)
        (endpoint,) = info["endpoints"]
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")
        pub = spawn("pub", endpoint, str(n))
        assert sub.wait(40.0) == 0
        assert pub.wait(20.0) == 0
        got = json.loads(result.read_text())
        assert got["seqs"] == list(range(n))
        assert got["rejects"] == {} and got["dropped"] == 0
    finally:
        reap(sub, *([pub] if pub is not None else []))


def test_sigterm_exits_cleanly_with_callbacks_declared(tmp_path: Path) -> None:
    ready = tmp_path / "idle.ready"
    p = spawn("idle", str(ready))
    try:
        lifecycle.wait_ready_file(ready, 20.0, alive=p)
        p.send_signal(signal.SIGTERM)
        assert p.wait(10.0) == 0
    finally:
        reap(p)


def test_helpers_in_one_process() -> None:
    keys = link.Keys(RUN)
    with link.open_session(["tcp/127.0.0.1:0"], [], mode="router") as hub:
        eps = link.bound_endpoints(hub)
        assert len(eps) == 1 and not eps[0].endswith(":0")
        sync = clocksync.SyncServer(hub, keys, run=RUN, token=TOKEN)
        watch = link.PeerWatch(hub, keys.alive_any)
        try:
            with (
                link.open_session([], eps, mode="client") as a,
                link.open_session([], eps, mode="client") as b,
            ):
                wake = threading.Event()
                mb = link.Mailbox(b, keys.s2m_rx, maxlen=3, wakeup=wake)
                tok = link.Token(a, keys.alive("master"))
                with link.Publisher(a, keys.s2m_rx) as pub:
                    assert pub.wait_matching(5.0)
                    assert watch.wait_alive([keys.alive("master")], 5.0)
                    assert mb.drain() == [] and mb.pop() is None
                    assert not mb.wait(0.01)
                    for i in range(5):
                        pub.put(bytes([i]))
                    deadline = time.monotonic() + 5.0
                    while mb.received < 5 and time.monotonic() < deadline:
                        mb.wait(0.1)
                    assert wake.is_set()
                    assert mb.drain() == [b"\x02", b"\x03", b"\x04"]  # bounded: oldest dropped
                    assert mb.dropped == 2
                off = clocksync.measure_clock_offset(a, keys, run=RUN, token=TOKEN, n=4)
                assert abs(off.offset_ns) < 5_000_000  # one host: one monotonic clock
                assert sync.served >= 1
                # close() is idempotent and wakes a blocked waiter
                close_wakes_a_waiter(mb)
                tok.close()
                assert watch.wait_gone(keys.alive("master"), 5.0)
                assert keys.alive("master") in watch.lost
        finally:
            watch.close()
            sync.close()
    with pytest.raises(TimeoutError), link.open_session([], [], mode="peer") as lonely:
        clocksync.measure_clock_offset(lonely, keys, run=RUN, token=TOKEN, n=1, timeout_s=0.2)


def test_keys() -> None:
    k = link.Keys("r1")
    assert k.m2s_tx == "teleop/r1/m2s/tx" and k.s2m_rx == "teleop/r1/s2m/rx"
    assert k.tx("master_to_slave") == k.m2s_tx and k.rx("slave_to_master") == k.s2m_rx
    assert k.net("m2s") == "teleop/r1/net/m2s" and k.tele("slave") == k.tele_slave
    assert k.hello("master") == "teleop/r1/ctl/hello/master"
    assert k.alive("netem") == "teleop/r1/alive/netem" and k.sync == "teleop/r1/ctl/sync"
    for bad in ("", "a/b", "a*", "x$y", "a b"):
        with pytest.raises(ConfigError):
            link.Keys(bad)
    with pytest.raises(ConfigError):
        link.session_config(["not-an-endpoint"], [])
    assert 1024 <= link.free_port() < 65536


def _main(argv: list[str]) -> int:
    role, *rest = argv
    if role == "sub":
        return child_sub(rest[0], rest[1], int(rest[2]))
    if role == "pub":
        return child_pub(rest[0], int(rest[1]))
    if role == "idle":
        return child_idle(rest[0])
    raise SystemExit(f"unknown child role {role!r}")


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))


def test_background_publisher_keeps_order_and_flushes_on_close() -> None:
    """Telemetry's publisher: put only queues (the loop never waits for Zenoh), a thread
    publishes in order, close() sends what is still queued, a put after close is an error."""
    keys = link.Keys(RUN)
    with link.open_session(["tcp/127.0.0.1:0"], [], mode="router") as hub:
        eps = link.bound_endpoints(hub)
        with link.open_session([], eps, mode="client") as a, \
                link.open_session([], eps, mode="client") as b:
            mb = link.Mailbox(b, keys.tele("master"))
            try:
                inner = link.Publisher(a, keys.tele("master"), express=False)
                assert inner.wait_matching(5.0)
                bg = link.BackgroundPublisher(inner)
                payloads = [bytes([i % 256]) * (1000 + i) for i in range(300)]
                for p in payloads:
                    bg.put(p)
                bg.close()  # flushes: everything queued is published before it returns
                assert bg.pending() == 0 and bg.errors == 0
                with pytest.raises(RuntimeError):
                    bg.put(b"late")
                got: list[bytes] = []
                deadline = time.monotonic() + 10.0
                while len(got) < len(payloads) and time.monotonic() < deadline:
                    if mb.wait(0.1):
                        got.extend(mb.drain())
                assert got == payloads
            finally:
                mb.close()


def test_pull_mailbox_takes_samples_from_zenohs_channel_on_the_readers_thread() -> None:
    """The wall loop's mailbox (pull=True): nothing runs on arrival; the reader takes every
    sample in order with len/pop/drain, `received` counts them, wait/get time out and return on
    close, and it refuses what needs a callback (a wakeup)."""
    keys = link.Keys(RUN)
    with link.open_session(["tcp/127.0.0.1:0"], [], mode="router") as hub:
        eps = link.bound_endpoints(hub)
        with link.open_session([], eps, mode="client") as a, \
                link.open_session([], eps, mode="client") as b:
            with pytest.raises(ValueError):
                link.Mailbox(b, keys.m2s_rx, pull=True, wakeup=threading.Event())
            with pytest.raises(ValueError):  # its channel is bounded
                link.Mailbox(b, keys.m2s_rx, pull=True, maxlen=None)
            mb = link.Mailbox(b, keys.m2s_rx, pull=True)
            try:
                with link.Publisher(a, keys.m2s_rx) as pub:
                    assert pub.wait_matching(5.0)
                    assert mb.drain() == [] and mb.pop() is None and len(mb) == 0
                    assert not mb.wait(0.01) and mb.get(0.01) is None
                    for i in range(5):
                        pub.put(bytes([i]))
                    assert mb.get(5.0) == b"\x00"  # waits for the first, takes one
                    deadline = time.monotonic() + 5.0
                    while len(mb) < 4 and time.monotonic() < deadline:
                        mb.wait(0.1)
                    assert mb.pop() == b"\x01"
                    assert mb.drain() == [b"\x02", b"\x03", b"\x04"]
                    assert mb.received == 5 and mb.dropped == 0 and len(mb) == 0
                    # a burst larger than one read, taken whole and in order by one drain
                    for i in range(300):
                        pub.put(i.to_bytes(2, "big"))
                    got: list[bytes] = []
                    deadline = time.monotonic() + 10.0
                    while len(got) < 300 and time.monotonic() < deadline:
                        if mb.wait(0.1):
                            got.extend(mb.drain())
                    assert got == [i.to_bytes(2, "big") for i in range(300)]
                    assert mb.received == 305
                # close() from another thread ends a wait at once and is idempotent; what
                # comes after is nothing, never an exception
                close_wakes_a_waiter(mb)
                assert mb.drain() == [] and mb.pop() is None and len(mb) == 0
            finally:
                mb.close()


def test_pull_mailbox_closed_under_a_reading_thread_never_raises_in_it() -> None:
    """close() on one thread while another drains with samples in flight: the reader sees an
    empty mailbox, never an exception (a try_recv racing the undeclare raised a borrow error
    in ~1 of 230 such trials before both took the mailbox's lock)."""
    keys = link.Keys(RUN)
    errors: list[str] = []
    with link.open_session(["tcp/127.0.0.1:0"], [], mode="router") as hub:
        eps = link.bound_endpoints(hub)
        with link.open_session([], eps, mode="client") as a, \
                link.open_session([], eps, mode="client") as b, \
                link.Publisher(a, keys.m2s_rx) as pub:
            for _ in range(150):
                mb = link.Mailbox(b, keys.m2s_rx, pull=True)
                assert pub.wait_matching(5.0)
                stop = threading.Event()

                def reader(mb: link.Mailbox = mb, stop: threading.Event = stop) -> None:
                    while not stop.is_set():
                        try:
                            mb.drain()
                            len(mb)
                        except Exception as e:  # noqa: BLE001 - what the test looks for
                            errors.append(repr(e))
                            return

                t = threading.Thread(target=reader)
                t.start()
                for _ in range(20):
                    pub.put(b"x")
                mb.close()
                stop.set()
                t.join(5.0)
                assert not t.is_alive()
    assert errors == []
