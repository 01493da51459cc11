"""Zenoh plumbing: sessions, key expressions, publishers, mailboxes, liveliness.

The only module of the shared package that imports zenoh. Topology (FACTS): a star around the
middleman. The middleman opens its session in `router` mode and listens; every other process
connects to it in `client` mode (a router forwards between its clients; two *peers* behind a
router do not reach each other, because a router never routes between peers of one subsystem
and, with gossip off, the peers never learn of each other). Two processes that only talk to each
other (tests) can both be peers, one listening and one connecting. Multicast scouting and gossip
are always off; endpoints are explicit. A listen endpoint may use port 0: `bound_endpoints()`
reads the actual port back from the session's admin space.

Shutdown rules this module follows (FACTS): every subscriber, queryable and token is undeclared
by its owner's `close()` (idempotent, never raises), sessions are closed by `open_session`'s
context manager, and processes are spawned, never forked after `zenoh.open`.

Clock synchronisation over these sessions is `teleop.net.clocksync`; stop signals and ready
files, which every process needs whatever its transport, are `teleop.lifecycle`.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import zenoh

from teleop.errors import ConfigError

Mode = Literal["peer", "client", "router"]
PriorityName = Literal[
    "real_time",
    "interactive_high",
    "interactive_low",
    "data_high",
    "data",
    "data_low",
    "background",
]
_PRIORITY: Final[dict[str, Any]] = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}
# What each stream uses. Zenoh keeps order only within one priority: every key is published at
# one priority, so each stream stays ordered.
PRIORITY_SAMPLES: Final[PriorityName] = "real_time"
PRIORITY_CONTROL: Final[PriorityName] = "interactive_high"
PRIORITY_TELEMETRY: Final[PriorityName] = "data_low"

#: how long a connecting session keeps trying to reach its endpoints at open
CONNECT_TIMEOUT_MS: Final = 30_000

_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")


# ------------------------------------------------------------------------------------------------
# sessions


def session_config(
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    mode: Mode = "peer",
    lease_ms: int | None = None,
    base_file: str | os.PathLike[str] | None = None,
) -> Any:
    """A zenoh.Config with explicit endpoints, multicast scouting and gossip off.

    `lease_ms`: the link lease (how long a silent peer stays alive; zenoh's default is 10 s, FACTS:
    1000 on both sides detects a stopped peer in ~0.75 s). None keeps zenoh's default.
    """
    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh mode {mode!r}: expected peer, client or router")
    base_file = base_file or os.environ.get("TELEOP_ZENOH_CONFIG") or None
    if base_file:
        # a user's Zenoh config (TLS certificates, access control, ...); the endpoints, mode
        # and scouting below still come from the command line
        try:
            conf = zenoh.Config.from_file(str(base_file))
        except (zenoh.ZError, OSError) as exc:
            raise ConfigError(f"zenoh config {base_file}: {exc}") from None
    else:
        conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(mode))
        # Always set listen explicitly: a peer's default is tcp/[::]:0 on every interface.
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        # no scouting to wait for (both kinds are off): a router's open otherwise waits the
        # default 500 ms for it (issue 15, start-up: half of the middleman's start)
        conf.insert_json5("scouting/delay", "0")
        # Read-only admin space: lets bound_endpoints() read back a port-0 listener.
        conf.insert_json5("adminspace/enabled", "true")
        if lease_ms is not None:
            conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
            # Not shortened: block/wait_before_close (5 s). A put blocked (CongestionControl.
            # BLOCK) on a peer that reads nothing - a frozen router - holds the link open that
            # long whatever the lease says (measured: a SIGSTOPped middleman seen lost after
            # 5-12 s); at 2 s, a loaded machine (load 17 on 2 cores) closed a live site's link
            # mid-run. The launcher sees a frozen child itself (teleop.cli.run).
        if connect:
            # processes started by hand come up in any order: keep trying to reach the hub
            # (a client's default is to fail at once) and retry fast
            conf.insert_json5("connect/timeout_ms", str(int(CONNECT_TIMEOUT_MS)))
            conf.insert_json5("connect/exit_on_failure", "true")
            conf.insert_json5(
                "connect/retry",
                "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}")
    except zenoh.ZError as exc:
        raise ConfigError(
            f"bad zenoh endpoint in listen={listen} connect={connect}: {exc}"
        ) from exc
    return conf


@contextlib.contextmanager
def open_session(
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    mode: Mode = "peer",
    lease_ms: int | None = None,
) -> Iterator[Any]:
    """Open a Zenoh session (see the module docstring for the topology); closed on exit."""
    conf = session_config(listen, connect, mode=mode, lease_ms=lease_ms)
    try:
        session: Any = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(
            f"cannot open a zenoh {mode} session (listen={list(listen)}, "
            f"connect={list(connect)}): {exc}"
        ) from exc
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()


def bound_endpoints(session: Any, *, timeout_s: float = 2.0) -> list[str]:
    """The endpoints the session actually listens on (a port-0 listener shows its real port)."""
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout_s):
        ok = reply.ok
        if ok is None:
            continue
        try:
            info = json.loads(ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(info, dict) and isinstance(info.get("locators"), list):
            return [str(x) for x in info["locators"]]
    return []


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (prefer port 0 + bound_endpoints where possible)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


# ------------------------------------------------------------------------------------------------
# key expressions


@dataclass(frozen=True)
class Keys:
    """Every key expression of one run, all under `teleop/<run_id>/`."""

    run_id: str
    prefix: str = field(init=False)
    m2s_tx: str = field(init=False)  # master -> netem
    m2s_rx: str = field(init=False)  # netem -> slave
    s2m_tx: str = field(init=False)  # slave -> netem
    s2m_rx: str = field(init=False)  # netem -> master
    tele_master: str = field(init=False)  # undelayed telemetry batches (never read by a controller)
    tele_slave: str = field(init=False)
    net_m2s: str = field(init=False)  # middleman per-message record batches and final stats
    net_s2m: str = field(init=False)
    hello_any: str = field(init=False)  # ctl/hello/<role>
    start: str = field(init=False)
    stop: str = field(init=False)
    sync: str = field(init=False)  # queryable: clock offset
    alive_any: str = field(init=False)  # liveliness tokens alive/<role>

    def __post_init__(self) -> None:
        if not _RUN_ID.match(self.run_id):
            raise ConfigError(
                f"run id {self.run_id!r}: use 1-128 letters, digits, '_', '-' or '.' "
                "(it becomes a Zenoh key chunk)"
            )
        p = f"teleop/{self.run_id}"
        values = {
            "prefix": p,
            "m2s_tx": f"{p}/m2s/tx",
            "m2s_rx": f"{p}/m2s/rx",
            "s2m_tx": f"{p}/s2m/tx",
            "s2m_rx": f"{p}/s2m/rx",
            "tele_master": f"{p}/tele/master",
            "tele_slave": f"{p}/tele/slave",
            "net_m2s": f"{p}/net/m2s",
            "net_s2m": f"{p}/net/s2m",
            "hello_any": f"{p}/ctl/hello/*",
            "start": f"{p}/ctl/start",
            "stop": f"{p}/ctl/stop",
            "sync": f"{p}/ctl/sync",
            "alive_any": f"{p}/alive/*",
        }
        for k, v in values.items():
            object.__setattr__(self, k, v)

    def hello(self, role: str) -> str:
        return f"{self.prefix}/ctl/hello/{_chunk(role)}"

    def alive(self, role: str) -> str:
        return f"{self.prefix}/alive/{_chunk(role)}"

    def tele(self, role: str) -> str:
        return f"{self.prefix}/tele/{_chunk(role)}"

    def tx(self, direction: str) -> str:
        """Where the sending site publishes (`master_to_slave` -> m2s/tx)."""
        return self.m2s_tx if _short(direction) == "m2s" else self.s2m_tx

    def rx(self, direction: str) -> str:
        """Where the middleman delivers (`master_to_slave` -> m2s/rx, read by the slave)."""
        return self.m2s_rx if _short(direction) == "m2s" else self.s2m_rx

    def net(self, direction: str) -> str:
        return self.net_m2s if _short(direction) == "m2s" else self.net_s2m


def _chunk(name: str) -> str:
    if not _RUN_ID.match(name):
        raise ConfigError(f"{name!r} cannot be a Zenoh key chunk")
    return name


def _short(direction: str) -> str:
    if direction in ("master_to_slave", "m2s"):
        return "m2s"
    if direction in ("slave_to_master", "s2m"):
        return "s2m"
    raise ValueError(f"unknown direction {direction!r}")


# ------------------------------------------------------------------------------------------------
# publishing and receiving


class Publisher:
    """A declared publisher: reliable, `CongestionControl.BLOCK` (FACTS: DROP loses messages at
    1 kHz under load), `express` (no batching delay) and a fixed priority per stream."""

    def __init__(
        self,
        session: Any,
        key: str,
        *,
        priority: PriorityName = PRIORITY_SAMPLES,
        express: bool = True,
    ) -> None:
        self.key = key
        self._pub: Any = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=_PRIORITY[priority],
            express=express,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._lock = threading.Lock()
        self._closed = False
        self.sent = 0

    def put(self, payload: bytes) -> None:
        if self._closed:
            raise RuntimeError(f"publisher {self.key} is closed")
        self._pub.put(payload)
        self.sent += 1

    def matching(self) -> bool:
        """Whether a subscriber for this key is known (a put would reach someone)."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout: float, *, poll_s: float = 0.001) -> bool:
        """Block until a matching subscriber is known (True) or the timeout passes (False)."""
        deadline = time.monotonic() + timeout
        while not self.matching():
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
        return True

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        with contextlib.suppress(Exception):
            self._pub.undeclare()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class BackgroundPublisher:
    """A `Publisher` whose `put` only queues: a thread of its own publishes, in order.

    For a stream the control loop must never wait for: with `CongestionControl.BLOCK` a put of a
    telemetry batch (~80 KB) waits whenever an observer reads slowly, measured up to 12 ms on the
    2-core VM (a dozen missed 1 kHz deadlines); here the loop pays one queue append. `close()`
    publishes what is queued (at most `flush_s`), then closes the publisher; `errors` counts
    failed puts (the first is kept in `error`). Never raises from `put` or `close`.
    """

    def __init__(self, pub: Publisher, *, flush_s: float = 10.0) -> None:
        self.pub = pub
        self.key = pub.key
        self.flush_s = flush_s
        self._q: deque[bytes | None] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.errors = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"bg-put {pub.key}", daemon=True)
        self._thread.start()

    def put(self, payload: bytes) -> None:
        with self._cond:
            if self._closed:
                raise RuntimeError(f"publisher {self.key} is closed")
            self._q.append(payload)
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._q:
                    self._cond.wait()
                item = self._q.popleft()
            if item is None:
                return
            try:
                self.pub.put(item)
            except BaseException as exc:  # kept for the owner, never lost in this thread
                self.errors += 1
                if self.error is None:
                    self.error = exc

    def pending(self) -> int:
        with self._cond:
            return sum(1 for x in self._q if x is not None)

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._q.append(None)
            self._cond.notify()
        self._thread.join(self.flush_s)
        self.pub.close()


class Mailbox:
    """A subscriber whose callback queues payload bytes for a loop that drains without blocking.

    `drain()` / `pop()` never block (the fixed-rate wall loop); `wait(timeout)` / `get(timeout)`
    block for lockstep. `wakeup`, when given, is set on every arrival so that one thread can wait
    for several mailboxes at once. The queue is bounded (`maxlen`); what overflows drops the
    oldest payload and is counted in `dropped`. `close()` undeclares the subscriber (a callback
    subscriber left declared hangs interpreter exit) and wakes every waiter; it never raises.

    `direct=True` runs the (short) callback on Zenoh's receive thread instead of a Python thread
    of its own: one thread wake-up less per message (~50 us of CPU each on the 2-core VM, see
    bench/README.md). Only for a process whose other threads release the GIL often (a site
    loop with a short switch interval): while the callback waits for the GIL, that session
    receives nothing else.

    `pull=True` calls no Python on arrival at all: the subscriber queues the samples in Zenoh's
    own channel (`zenoh.handlers.FifoChannel(maxlen)`, in Rust) and the reading thread takes
    them with `try_recv` when it asks (`drain`, `pop`, `len`): for a fixed-rate loop that reads
    once per tick (the wall clock), one wake-up per tick instead of one more per message and
    its GIL hand-off (bench/README.md, "Issue 15, session 6"). The channel blocks Zenoh's
    receive thread when full instead of dropping (`dropped` stays 0): `maxlen` must cover what
    arrives between two reads (the default, 100 000, is 100 s at 1 kHz). `wait`/`get` poll
    there (sleeps of `POLL_S`; zenoh 1.10 has no `recv` with a timeout, and a blocked `recv`
    cannot be undeclared): correct, but for blocking waits prefer the callback kinds. One
    reading thread only; `wakeup` cannot be used with it (nothing runs on arrival).
    """

    #: the pull kind's wait/get poll period
    POLL_S: Final = 0.0005

    def __init__(
        self,
        session: Any,
        key: str,
        *,
        maxlen: int | None = 100_000,
        wakeup: threading.Event | None = None,
        direct: bool = False,
        pull: bool = False,
    ) -> None:
        self.key = key
        self._cond = threading.Condition()
        self._wakeup = wakeup
        self._closed = False
        self.received = 0
        self.dropped = 0
        self.pull = pull
        handler: Any
        if pull:
            if wakeup is not None or direct or maxlen is None:
                raise ValueError("Mailbox(pull=True) runs nothing on arrival (no wakeup, no "
                                 "direct callback) and its channel is bounded (a maxlen)")
            # what was taken from the channel and not yet handed out (pop takes one at a
            # time); unbounded here: the channel's capacity bounds what comes in
            self._q: deque[bytes] = deque()
            handler = zenoh.handlers.FifoChannel(maxlen)
        else:
            self._q = deque(maxlen=maxlen)
            handler = zenoh.handlers.Callback(self._on_sample, indirect=False) if direct \
                else self._on_sample
        self._sub: Any = session.declare_subscriber(key, handler)

    def _on_sample(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        with self._cond:
            if self._closed:
                return
            if self._q.maxlen is not None and len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(payload)
            self.received += 1
            self._cond.notify_all()
        if self._wakeup is not None:
            self._wakeup.set()

    def _pull(self, limit: int = -1) -> None:
        """Pull kind: move what the channel holds (at most `limit`; -1: all) into the queue.
        Under `_cond`, which `close()` holds to undeclare: a `try_recv` racing an `undeclare`
        raised a borrow error in the reader (~1 in 230 tries, an adversarial review)."""
        with self._cond:
            if self._closed:
                return
            q, recv = self._q, self._sub.try_recv
            n = 0
            try:
                while n != limit:
                    sample = recv()
                    if sample is None:
                        break
                    q.append(sample.payload.to_bytes())
                    n += 1
            except zenoh.ZError:  # undeclared: nothing more comes
                pass
            self.received += n

    def __len__(self) -> int:
        if self.pull:
            self._pull()
        return len(self._q)

    def pop(self) -> bytes | None:
        if self.pull and not self._q:
            self._pull(1)
        with self._cond:
            return self._q.popleft() if self._q else None

    def drain(self) -> list[bytes]:
        if self.pull:
            self._pull()
        with self._cond:
            out = list(self._q)
            self._q.clear()
        return out

    def wait(self, timeout: float) -> bool:
        """Block until a payload is queued (True), or the timeout passes / close (False)."""
        if self.pull:
            deadline = time.monotonic() + timeout
            while True:
                if len(self) or self._closed:
                    return bool(self._q)
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                time.sleep(min(left, self.POLL_S))
        with self._cond:
            if not self._q and not self._closed:
                self._cond.wait_for(lambda: bool(self._q) or self._closed, timeout)
            return bool(self._q)

    def get(self, timeout: float) -> bytes | None:
        """The next payload, waiting at most `timeout` seconds."""
        if self.pull:
            return self.pop() if self.wait(timeout) else None
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._q and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            return self._q.popleft() if self._q else None

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
            if self.pull:  # undeclared where no reader is in it (`_pull` holds the lock)
                with contextlib.suppress(Exception):
                    # a full channel blocks Zenoh's receive thread, and undeclare might wait
                    # for it: emptied first (what is left after close is nobody's)
                    while self._sub.try_recv() is not None:
                        pass
                    self._sub.undeclare()
                return
        # a callback kind outside the lock: undeclare waits for a callback that may want it
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    def __enter__(self) -> Mailbox:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class Listener:
    """A subscriber that hands every payload to `on_payload(bytes)` on Zenoh's own receive
    thread (no queue, no Python callback thread, no wakeup of another thread): for a process
    whose work per message is short and is the whole job (the middleman forwarding samples).

    An exception raised by `on_payload` is kept in `error` (the first one) and counted in
    `errors`; the owner checks it. `close()` undeclares (never raises); no call starts after it.
    """

    def __init__(self, session: Any, key: str, on_payload: Any) -> None:
        self.key = key
        self._fn = on_payload
        self._closed = False
        self.received = 0
        self.errors = 0
        self.error: BaseException | None = None
        # indirect=False: run on the network thread instead of a dedicated Python thread
        self._sub: Any = session.declare_subscriber(
            key, zenoh.handlers.Callback(self._on_sample, indirect=False)
        )

    def _on_sample(self, sample: Any) -> None:
        if self._closed:
            return
        self.received += 1
        try:
            self._fn(sample.payload.to_bytes())
        except BaseException as exc:  # surfaced by the owner, never lost in Zenoh's thread
            self.errors += 1
            if self.error is None:
                self.error = exc

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._sub.undeclare()


# ------------------------------------------------------------------------------------------------
# liveliness


class Token:
    """A liveliness token (`Keys.alive(role)`): gone when closed or when the process dies."""

    def __init__(self, session: Any, key: str) -> None:
        self.key = key
        self._tok: Any = session.liveliness().declare_token(key)
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._tok.undeclare()


class PeerWatch:
    """Tracks which liveliness tokens under `key_expr` are alive (tokens present at declaration
    included). `alive` holds full keys; `lost` the keys that were seen and then disappeared."""

    def __init__(
        self, session: Any, key_expr: str, *, wakeup: threading.Event | None = None
    ) -> None:
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.seen: set[str] = set()
        self.lost: set[str] = set()
        self._wakeup = wakeup
        self._closed = False
        self._sub: Any = session.liveliness().declare_subscriber(
            key_expr, self._on_sample, history=True
        )

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                self.seen.add(key)
                self.lost.discard(key)
            else:
                if key in self.alive:
                    self.lost.add(key)
                self.alive.discard(key)
            self._cond.notify_all()
        if self._wakeup is not None:
            self._wakeup.set()

    def is_alive(self, key: str) -> bool:
        with self._cond:
            return key in self.alive

    def wait_alive(self, keys: Iterable[str], timeout: float) -> bool:
        """Block until every key is alive (True) or the timeout passes (False)."""
        want = set(keys)
        with self._cond:
            return self._cond.wait_for(lambda: want <= self.alive or self._closed, timeout) and (
                want <= self.alive
            )

    def wait_gone(self, key: str, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: key not in self.alive, timeout)

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        with contextlib.suppress(Exception):
            self._sub.undeclare()
