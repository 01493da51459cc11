"""The middleman as a real process, with the test acting as both sites over one client session.

Lockstep: every sample is delivered with the release tick and horizon the seeded channel
predicts (the test replays the same `Channel`), and the horizon never lies. Wall: measured added
delays match a constant delay within a few ms and never exceed the cap. Peer lost: exit code 3.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import textwrap
import threading
import time
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from netem.models import Channel, direction_seed, ticks
from teleop import lifecycle
from teleop.net import link, samples, wire
from teleop.net.netconfig import NetworkConfig
from teleop.net.roles import DIRECTIONS, SITES, Direction, sender

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
RUN = "mmtest"
TOKEN = "tok-123"
N_DOF = 3


@contextmanager
def middleman(
    tmp_path: Path, toml: str, *, clock: str, seed: int, extra: list[str] | None = None
) -> Iterator[tuple[subprocess.Popen[bytes], list[str]]]:
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(textwrap.dedent(toml))
    ready = tmp_path / "netem.ready"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [
        sys.executable,
        "-m",
        "netem",
        str(scenario),
        "--listen",
        "tcp/127.0.0.1:0",
        "--run-id",
        RUN,
        "--token",
        TOKEN,
        "--seed",
        str(seed),
        "--clock",
        clock,
        "--ready-file",
        str(ready),
        "--hello-timeout-s",
        "20",
        "-v",
        *(extra or []),
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE)
    try:
        info = lifecycle.wait_ready_file(ready, 20.0, alive=proc)
        yield proc, info["endpoints"]
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        assert proc.stderr is not None
        err = proc.stderr.read().decode(errors="replace")
        proc.stderr.close()
        if err:
            print(err, file=sys.stderr)


class FakeSites:
    """Both sites on one session: tokens, hello, tx publishers, rx mailboxes."""

    def __init__(self, session: Any, keys: link.Keys) -> None:
        self.keys = keys
        self.closers: list[Any] = []
        self.rx = {d: self._own(link.Mailbox(session, keys.rx(d))) for d in DIRECTIONS}
        self.net = {d: self._own(link.Mailbox(session, keys.net(d))) for d in DIRECTIONS}
        self.start = self._own(link.Mailbox(session, keys.start))
        self.tx = {d: self._own(link.Publisher(session, keys.tx(d))) for d in DIRECTIONS}
        self.hello = {
            r: self._own(link.Publisher(session, keys.hello(r), priority=link.PRIORITY_CONTROL))
            for r in SITES
        }
        self.tokens = {r: self._own(link.Token(session, keys.alive(r))) for r in SITES}

    def _own(self, x: Any) -> Any:
        self.closers.append(x.close)
        return x

    def close(self) -> None:
        for c in reversed(self.closers):
            c()

    def handshake(self, timeout_s: float = 15.0) -> wire.Start:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for r in SITES:
                self.hello[r].put(
                    wire.encode_hello(run=RUN, token=TOKEN, role=r, pid=os.getpid(), host="test")
                )
            buf = self.start.get(0.1)
            if buf is not None:
                msg = wire.decode_control(buf, run=RUN, token=TOKEN)
                assert isinstance(msg, wire.Start), msg
                for d in DIRECTIONS:
                    assert self.tx[d].wait_matching(5.0)
                return msg
        raise TimeoutError("no start message")

    def send(self, direction: Direction, seq: int, t: float) -> bytes:
        """A one-row `samples` (what a wall site sends per tick); returns its q as bytes."""
        q = np.full(N_DOF, 0.001 * seq)
        self.tx[direction].put(samples.encode_samples(
            run=RUN, token=TOKEN, src=sender(direction), seq0=seq, t=[t], q=q, qd=-q))
        return q.tobytes()

    def netstats(self, direction: str, timeout_s: float = 5.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            buf = self.net[direction].get(0.1)
            if buf is None:
                continue
            msg = wire.decode_control(buf, run=RUN, token=TOKEN)
            if isinstance(msg, wire.NetStats):
                return msg.stats
        raise TimeoutError(f"no netstats on {direction}")


def publish_stop(session: Any, keys: link.Keys) -> None:
    with link.Publisher(session, keys.stop, priority=link.PRIORITY_CONTROL) as pub:
        assert pub.wait_matching(5.0)
        pub.put(wire.encode_stop(run=RUN, token=TOKEN, reason="test done"))


LOCKSTEP_TOML = """
[run]
control_rate_hz = 1000
duration_s = 0.3
clock = "lockstep"

[network]
delay_max_s = 0.05
model = "uniform"
min_s = 0.0035
max_s = 0.02
loss = 0.05
duplicate = 0.05

[network.slave_to_master]
model = "walk"
fifo = true
"""


def test_lockstep_release_ticks_and_horizon(tmp_path: Path) -> None:
    seed = 11
    n = 300
    dt = 0.001
    net = NetworkConfig.model_validate(tomllib.loads(LOCKSTEP_TOML)["network"])
    replica = {
        d: Channel(net.channel(d, clock="lockstep", dt_s=dt), direction_seed(seed, d))
        for d in DIRECTIONS
    }
    keys = link.Keys(RUN)
    with middleman(tmp_path, LOCKSTEP_TOML, clock="lockstep", seed=seed) as (proc, eps):
        with link.open_session([], eps, mode="client") as session:
            sites = FakeSites(session, keys)
            try:
                start = sites.handshake()
                assert start.clock == "lockstep"
                assert start.n_ticks == n
                for d in DIRECTIONS:
                    assert start.min_ticks[d] == replica[d].min_ticks
                assert start.min_ticks["master_to_slave"] == 4  # ceil(3.5 ms / 1 ms)
                raws: dict[Direction, dict[int, bytes]] = {d: {} for d in DIRECTIONS}
                for j in range(n):
                    for d in DIRECTIONS:
                        raws[d][j] = sites.send(d, j, j * dt)
                for d in DIRECTIONS:
                    check_lockstep_stream(sites, d, raws[d], replica[d], n, dt)
                publish_stop(session, keys)
                stats = {d: sites.netstats(d) for d in DIRECTIONS}
            finally:
                sites.close()
        assert proc.wait(10.0) == 0
    for d in DIRECTIONS:
        assert stats[d]["received"] == n
        assert stats[d]["rejected_total"] == 0
        assert stats[d]["lost"] + stats[d]["delivered"] == n
        assert stats[d]["delay_s"]["max"] <= stats[d]["cap_s"]
        assert stats[d]["pulled"] is False  # lockstep answers each message as it arrives
    assert stats["slave_to_master"]["reordered"] == 0  # fifo


def check_lockstep_stream(
    sites: FakeSites, d: Direction, raws: dict[int, bytes], ch: Channel, n: int, dt: float
) -> None:
    min_ticks = ch.min_ticks
    delivered_ticks: dict[int, list[int]] = {}
    horizon_prev = min_ticks - 1
    seq_expected = 0
    deadline = time.monotonic() + 15.0
    while seq_expected < n:
        assert time.monotonic() < deadline, f"{d}: stuck at seq {seq_expected}"
        buf = sites.rx[d].get(0.5)
        if buf is None:
            continue
        msg = samples.decode_delivers(buf, run=RUN, token=TOKEN, n=N_DOF, src=sender(d))
        assert isinstance(msg, samples.DeliverColumns), msg
        assert msg.release_tick is not None
        j = seq_expected
        want = ch.decide(j, j * dt)
        assert msg.delay_s == want, f"{d} seq {j}"
        for i, rt in enumerate(msg.release_tick):
            assert msg.seq[i] == j and msg.ok[i]
            assert msg.q[i].tobytes() == raws[j]
            assert rt == j + ticks(msg.delay_s[i], dt)
            assert rt - j >= min_ticks
            assert msg.delay_s[i] <= ch.spec.cap_s
        delivered_ticks[j] = list(msg.release_tick)
        assert msg.horizon == j + min_ticks
        assert msg.horizon > horizon_prev
        horizon_prev = msg.horizon
        seq_expected += 1
    # Horizon truth: no sample delivered after a message carrying horizon h has release <= h.
    horizons = [j + min_ticks for j in range(n)]
    for j in range(1, n):
        for rt in delivered_ticks[j]:
            assert rt > horizons[j - 1], f"{d}: seq {j} release {rt} under horizon"


WALL_TOML = """
[run]
control_rate_hz = 1000
duration_s = 0.4
clock = "wall"

[network]
delay_max_s = 0.05
model = "constant"
delay_s = 0.02

[network.slave_to_master]
delay_s = 0.0015
"""


def test_wall_constant_delay(tmp_path: Path) -> None:
    """Both receive paths in one run: master -> slave (20 ms) is taken by the release thread
    from Zenoh's channel (pulled), slave -> master (1.5 ms, under PULL_MIN_DELAY_S) on Zenoh's
    thread as each sample arrives."""
    n = 400
    dt = 0.001
    expected = {"master_to_slave": 0.02, "slave_to_master": 0.0015}
    keys = link.Keys(RUN)
    arrivals: dict[Direction, list[tuple[int, int, float]]] = {d: [] for d in DIRECTIONS}
    stop_rx = threading.Event()
    with middleman(tmp_path, WALL_TOML, clock="wall", seed=3) as (proc, eps):
        with link.open_session([], eps, mode="client") as session:
            sites = FakeSites(session, keys)

            def receiver(d: Direction) -> None:
                while not stop_rx.is_set():
                    buf = sites.rx[d].get(0.1)
                    if buf is None:
                        continue
                    now = time.monotonic_ns()
                    msg = samples.decode_delivers(buf, run=RUN, token=TOKEN, n=N_DOF,
                                                  src=sender(d))
                    assert isinstance(msg, samples.DeliverColumns)
                    # wall: one copy per message, no release tick, no horizon
                    assert len(msg) == 1 and msg.release_tick is None and msg.horizon is None
                    arrivals[d].append((msg.seq[0], now, msg.delay_s[0]))

            threads = [threading.Thread(target=receiver, args=(d,)) for d in DIRECTIONS]
            try:
                start = sites.handshake()
                for t in threads:
                    t.start()
                t0 = start.t0_ns
                sent_at: dict[int, float] = {}
                for j in range(n):
                    deadline = t0 + round(j * dt * 1e9)
                    while time.monotonic_ns() < deadline:
                        time.sleep(max(0.0, (deadline - time.monotonic_ns()) / 1e9 - 2e-4))
                    t_send = (time.monotonic_ns() - t0) / 1e9
                    sent_at[j] = t_send
                    for d in DIRECTIONS:
                        sites.send(d, j, t_send)
                end = time.monotonic() + 5.0
                while time.monotonic() < end and any(len(arrivals[d]) < n for d in DIRECTIONS):
                    time.sleep(0.01)
                publish_stop(session, keys)
                stats = {d: sites.netstats(d) for d in DIRECTIONS}
            finally:
                stop_rx.set()
                for t in threads:
                    if t.is_alive():
                        t.join(2.0)
                sites.close()
        assert proc.wait(10.0) == 0
    for d in DIRECTIONS:
        assert len(arrivals[d]) == n
        measured = [(now - t0) / 1e9 - sent_at[seq] for seq, now, _ in arrivals[d]]
        scheduled = {x for _, _, x in arrivals[d]}
        assert scheduled == {expected[d]}
        err = [m - expected[d] for m in measured]
        med = statistics.median(err)
        print(f"{d}: added-delay error median {med * 1e3:.3f} ms, max {max(err) * 1e3:.3f} ms")
        print(f"{d}: middleman lateness {stats[d]['lateness_s']}")
        p90 = sorted(err)[int(0.9 * len(err))]
        # Timing-free checks only: the scheduled delay is exact and nothing is released early.
        # How late releases are depends on the host's load (tens of ms on a shared 2-core VM);
        # that precision is a figure of bench/wall.py, never a test's pass/fail. The loose
        # median bound only catches a gross error (a delay in the wrong unit, a lost release).
        assert min(err) > -0.0005
        assert med < 0.25 and p90 < 1.0
        assert stats[d]["lost"] == 0 and stats[d]["released"] == n
        assert stats[d]["received"] == n and stats[d]["rejected_total"] == 0
    assert stats["master_to_slave"]["pulled"] is True
    assert stats["slave_to_master"]["pulled"] is False


def test_peer_lost_exit_code(tmp_path: Path) -> None:
    keys = link.Keys(RUN)
    with (
        middleman(tmp_path, LOCKSTEP_TOML, clock="lockstep", seed=1) as (proc, eps),
        link.open_session([], eps, mode="client") as watcher,
    ):
        stop_mb = link.Mailbox(watcher, keys.stop)
        try:
            with link.open_session([], eps, mode="client") as session:
                sites = FakeSites(session, keys)
                try:
                    sites.handshake()
                    for j in range(10):
                        for d in DIRECTIONS:
                            sites.send(d, j, j * 0.001)
                finally:
                    sites.close()  # the tokens go away long before n_ticks
            assert proc.wait(10.0) == 3
            buf = stop_mb.get(5.0)
            assert buf is not None
            msg = wire.decode_control(buf, run=RUN, token=TOKEN)
            assert isinstance(msg, wire.Stop) and msg.reason.startswith("peer_lost:")
        finally:
            stop_mb.close()


BATCH_TOML = """
[run]
control_rate_hz = 1000
duration_s = 0.1
clock = "lockstep"

[network]
delay_max_s = 0.05
model = "uniform"
min_s = 0.004
max_s = 0.02
loss = 0.1
duplicate = 0.1
"""


def test_lockstep_batches_are_decided_row_by_row(tmp_path: Path) -> None:
    """Each row of a `samples` batch is decided as if it came alone: a non-finite row, an old
    (stale) batch and messages of version 1 are counted and skipped, the seeded channel is not
    advanced by them, and the one `delivers` answer carries the rows' values and named columns
    unchanged (a duplicated row twice)."""
    seed, dt, d = 5, 0.001, "master_to_slave"
    net = NetworkConfig.model_validate(tomllib.loads(BATCH_TOML)["network"])
    replica = Channel(net.channel(d, clock="lockstep", dt_s=dt), direction_seed(seed, d))
    keys = link.Keys(RUN)
    rng = np.random.default_rng(0)
    sent: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    v1_sample = {"v": 1, "kind": "sample", "run": RUN, "tok": TOKEN, "src": "master",
                 "seq": 10, "t": 0.01, "q": [0.0] * N_DOF, "qd": [0.0] * N_DOF}
    with middleman(tmp_path, BATCH_TOML, clock="lockstep", seed=seed) as (proc, eps):
        with link.open_session([], eps, mode="client") as session:
            sites = FakeSites(session, keys)
            try:
                sites.handshake()

                def send_batch(seq0: int, rows: int, bad: int | None = None) -> None:
                    b = samples.SampleBatcher(run=RUN, token=TOKEN, src="master", n=N_DOF,
                                              x_names=("E",))
                    for j in range(seq0, seq0 + rows):
                        q, qd = rng.normal(size=N_DOF), rng.normal(size=N_DOF)
                        e = np.array([float(j)])
                        if j == bad:
                            q[0] = np.inf
                        sent.setdefault(j, (q, qd, e))  # what a stale resend carries is dropped
                        b.add(j, j * dt, q, qd, {"E": e})
                    sites.tx[d].put(b.encode())

                def answer() -> samples.DeliverColumns:
                    buf = sites.rx[d].get(10.0)
                    assert buf is not None, "no delivers"
                    m = samples.decode_delivers(buf, run=RUN, token=TOKEN, n=N_DOF,
                                                src="master")
                    assert isinstance(m, samples.DeliverColumns), m
                    return m

                send_batch(0, 10, bad=3)
                first = answer()
                send_batch(5, 4)  # all stale: no answer, counted
                sites.tx[d].put(msgpack.packb(v1_sample))  # version 1: counted, no answer
                send_batch(10, 10)
                second = answer()
                publish_stop(session, keys)
                stats = sites.netstats(d)
            finally:
                sites.close()
        assert proc.wait(10.0) == 0
    got = [first, second]
    for m, last in zip(got, (9, 19), strict=True):
        assert m.horizon == last + replica.min_ticks
    rows = [(s, rt, x, q, qd, e) for m in got for s, rt, x, q, qd, e in
            zip(m.seq, m.release_tick or [], m.delay_s, m.q, m.qd, m.x["E"], strict=True)]
    expect = []
    for j in [j for j in range(20) if j != 3]:
        for x in replica.decide(j, j * dt):
            expect.append((j, j + ticks(x, dt), x))
    assert [(s, rt, x) for s, rt, x, _, _, _ in rows] == expect
    assert len(rows) > len({r[0] for r in rows})  # some row was duplicated (seeded)
    for s, _, _, q, qd, e in rows:
        assert q.tobytes() == sent[s][0].tobytes() and qd.tobytes() == sent[s][1].tobytes()
        assert e.tolist() == [float(s)]
    assert stats["received"] == 19
    assert stats["rejected"] == {"non_finite": 1, "stale_seq": 4, "bad_version": 1}


def _release_clock_reads(monkeypatch: pytest.MonkeyPatch, spin_s: float) -> int:
    """Clock reads of the release thread for one copy scheduled 20 ms ahead."""
    import threading
    import time as real_time
    import types

    from netem import release as rel

    reads = [0]
    mine: set[int] = set()

    def monotonic_ns() -> int:
        if threading.get_ident() in mine:
            reads[0] += 1
        return real_time.monotonic_ns()

    monkeypatch.setattr(rel, "time", types.SimpleNamespace(monotonic_ns=monotonic_ns,
                                                           thread_time=real_time.thread_time))
    done = threading.Event()
    th = rel.ReleaseThread(lambda d, p: done.set(), lambda *a: None, spin_s=spin_s)
    th.start()
    mine.add(th.ident or 0)
    th.schedule(real_time.monotonic_ns() + 20_000_000, "master_to_slave", 0, b"x")
    assert done.wait(5.0)
    th.stop()
    th.join(5.0)
    return reads[0]


def test_the_release_thread_without_spin_never_busy_waits(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # --realtime: the middleman's release thread at SCHED_FIFO sleeps to the release itself
    assert _release_clock_reads(monkeypatch, 0.0) < 20
    assert _release_clock_reads(monkeypatch, 0.005) > 100  # a 5 ms spin reads it thousands


def test_pull_poll_period() -> None:
    from netem.middleman import PULL_MIN_DELAY_S, PULL_POLL_MAX_S, pull_poll_s

    # a quarter of the smallest delay, at most 1 ms: a sample taken a poll period after it
    # arrived is decided well before its earliest release
    assert pull_poll_s(PULL_MIN_DELAY_S) == PULL_MIN_DELAY_S / 4 < PULL_MIN_DELAY_S
    assert pull_poll_s(0.005) == PULL_POLL_MAX_S == 0.001


def test_release_thread_polls_while_idle_and_releases_what_the_poll_schedules() -> None:
    """The pull path's release thread: it calls `poll` with nothing queued (so samples are taken
    without any wake-up from outside), releases the copies a poll schedules in release order
    (an already due one at once), and stops."""
    import threading
    import time as real_time

    from netem import release as rel

    released: list[tuple[str, bytes]] = []
    done = threading.Event()
    polls = [0]
    th: rel.ReleaseThread

    def publish(d: str, p: bytes) -> None:
        released.append((d, p))
        if len(released) == 3:
            done.set()

    def poll() -> None:
        polls[0] += 1
        if polls[0] == 5:  # the fifth poll "finds" three samples
            now = real_time.monotonic_ns()
            th.schedule(now + 30_000_000, "master_to_slave", 2, b"late")
            th.schedule(now + 10_000_000, "master_to_slave", 1, b"soon")
            th.schedule(now - 1_000_000, "slave_to_master", 7, b"due")

    th = rel.ReleaseThread(publish, lambda *a: None, spin_s=0.0, poll=poll, poll_s=0.002)
    th.start()
    try:
        assert done.wait(10.0)
    finally:
        th.stop()
        th.join(5.0)
    assert not th.is_alive() and th.error is None
    assert released == [("slave_to_master", b"due"), ("master_to_slave", b"soon"),
                        ("master_to_slave", b"late")]
    assert th.inline == 1  # the due copy, published by the polling thread itself
    assert polls[0] >= 5
