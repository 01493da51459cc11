"""Versioned msgpack messages: the envelope every message carries, the reject reasons, and the
control messages (hello, start, stop, diverged, ping, pong, netrec, netstats).

The proxy samples themselves (`samples` up, `delivers` down) are in `teleop.net.samples`, on
the envelope defined here. Decoders never raise on arbitrary bytes: they return the message or a
`Reject` whose `reason` is one of `REJECT_REASONS`. Encoders return bytes.

Every message is a msgpack map with the envelope `v` (schema version, `WIRE_VERSION`), `kind`,
`run` (run id) and `tok` (the run token, shared by the processes of one run). Per kind, the other
keys (a map must hold exactly these keys):

    hello     role str, pid int, host str
    start     t0_ns int (time.monotonic_ns of the middleman host at tick 0), dt_s float,
              clock "wall"|"lockstep", seed int, n_ticks int, min_ticks {"master_to_slave": int,
              "slave_to_master": int} (lockstep lookahead per direction, >= 1)
    stop      reason str
    diverged  site "master"|"slave", tick int, reason str  (on the stop key: the run ends after
              `tick`, both sites together; see below)
    ping      t_client_ns int
    pong      t_client_ns int, t_server_ns int
    netrec    dir, seq [int], t_send_s [float], t_recv_s [float], delays_s [[float]] ([] = lost),
              release_tick [[int]] | nil, released_seq [int], lateness_s [float],
              rejected {reason: count}  (the middleman's per-message records, one batch)
    netstats  dir, stats {str: number | map}  (the middleman's totals at stop)

Version 2 carries one sample format each way; a message of any other version (version 1 had
four sample formats) is `bad_version`, and counted as such by the receiver.

`diverged` (added within version 2: no existing message changed, and a receiver that predates
it rejects it as `bad_schema`, an unknown kind, as it always rejected unknown kinds) is the stop
of a diverging run (issue 11, item 5): the site whose state, torque or proxy went non-finite or
whose joint reached the velocity clamp at tick `tick` says so; the other site runs up to that
tick and stops, the middleman forwards until both have left, and neither counts as lost.

Reject reasons: `not_msgpack`, `bad_version`, `bad_schema` (missing/extra keys, wrong types,
wrong kind or src), `bad_length`, `non_finite`, `wrong_run`, `bad_token`, `stale_seq` (applied by
the receiver's sequence filter), `future_time` (applied when the receiver passes `now_s`).
"""

from __future__ import annotations

import hmac
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal, TypeAlias, get_args

import msgpack

from teleop.net.roles import DIRECTIONS, SITES, Direction

WIRE_VERSION: Final = 2

RejectReason = Literal[
    "not_msgpack",
    "bad_version",
    "bad_schema",
    "bad_length",
    "non_finite",
    "wrong_run",
    "bad_token",
    "stale_seq",
    "future_time",
]
REJECT_REASONS: Final[tuple[RejectReason, ...]] = get_args(RejectReason)

MAX_MESSAGE_BYTES: Final = 4 * 1024 * 1024
MAX_SEQ: Final = 2**62

Buffer: TypeAlias = bytes | bytearray | memoryview


@dataclass(frozen=True, slots=True)
class Reject:
    """Why a message was not accepted. `reason` is one of REJECT_REASONS."""

    reason: RejectReason
    detail: str = ""


@dataclass(frozen=True, slots=True)
class Hello:
    role: str
    pid: int
    host: str


@dataclass(frozen=True, slots=True)
class Start:
    t0_ns: int
    dt_s: float
    clock: Literal["wall", "lockstep"]
    seed: int
    n_ticks: int
    min_ticks: Mapping[str, int]


@dataclass(frozen=True, slots=True)
class Stop:
    reason: str


@dataclass(frozen=True, slots=True)
class Diverged:
    site: str
    tick: int
    reason: str


@dataclass(frozen=True, slots=True)
class Ping:
    t_client_ns: int


@dataclass(frozen=True, slots=True)
class Pong:
    t_client_ns: int
    t_server_ns: int


@dataclass(frozen=True, slots=True)
class NetRecords:
    """One batch of the middleman's per-message records for one direction."""

    direction: Direction
    seq: list[int]
    t_send_s: list[float]
    t_recv_s: list[float]
    delays_s: list[list[float]]
    release_tick: list[list[int]] | None
    released_seq: list[int]
    lateness_s: list[float]
    rejected: dict[str, int]


@dataclass(frozen=True, slots=True)
class NetStats:
    direction: Direction
    stats: dict[str, Any]


Control: TypeAlias = Hello | Start | Stop | Diverged | Ping | Pong | NetRecords | NetStats

# ------------------------------------------------------------------------------------------------
# the envelope (shared with teleop.net.samples)


def envelope(kind: str, run: str, token: str) -> dict[str, Any]:
    return {"v": WIRE_VERSION, "kind": kind, "run": run, "tok": token}


_local = threading.local()


def pack(obj: dict[str, Any]) -> bytes:
    # One Packer per thread (the middleman encodes on each direction's receive thread):
    # `msgpack.packb` builds a new one per call, ~1.5 us of a one-row sample's ~3 us.
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    out = packer.pack(obj)
    assert isinstance(out, bytes)
    return out


def unpack(buf: object, limit: int = MAX_MESSAGE_BYTES) -> object | Reject:
    if not isinstance(buf, bytes | bytearray | memoryview):
        return Reject("not_msgpack", f"payload of type {type(buf).__name__}")
    if len(buf) > limit:
        return Reject("bad_schema", f"{len(buf)} bytes is larger than {limit}")
    try:
        out: object = msgpack.unpackb(buf, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        return Reject("not_msgpack", type(exc).__name__)
    return out


def is_int(x: object) -> bool:
    return type(x) is int


def is_num(x: object) -> bool:
    return type(x) is float or type(x) is int


def check_envelope(obj: object, run: str, token: str) -> dict[str, Any] | Reject:
    """Version, run and token, in that order; `kind` is checked by the caller."""
    if not isinstance(obj, dict):
        return Reject("bad_schema", "not a map")
    v = obj.get("v")
    if not is_int(v) or v != WIRE_VERSION:
        return Reject("bad_version", f"v = {v!r:.40}")
    r = obj.get("run")
    tok = obj.get("tok")
    if type(r) is not str or type(tok) is not str or type(obj.get("kind")) is not str:
        return Reject("bad_schema", "envelope: kind, run and tok must be strings")
    if r != run:
        return Reject("wrong_run", f"run {r[:64]!r}")
    if not hmac.compare_digest(tok.encode(), token.encode()):
        return Reject("bad_token")
    return obj


def open_envelope(buf: object, *, run: str, token: str) -> dict[str, Any] | Reject:
    """Unpack one message and check its envelope."""
    obj = unpack(buf)
    if isinstance(obj, Reject):
        return obj
    return check_envelope(obj, run, token)


def open_message(buf: object, kind: str, keys: frozenset[str], *, run: str, token: str
                 ) -> dict[str, Any] | Reject:
    """`open_envelope`, then the kind and the exact key set of one message."""
    env = open_envelope(buf, run=run, token=token)
    if isinstance(env, Reject):
        return env
    if env["kind"] != kind:
        return Reject("bad_schema", f"kind {env['kind'][:32]!r}, expected {kind!r}")
    if env.keys() != keys:
        missing = sorted(keys - env.keys())
        extra = sorted(map(str, env.keys() - keys))
        return Reject("bad_schema", f"{kind}: missing {missing} extra {extra[:4]}")
    return env


# ------------------------------------------------------------------------------------------------
# control messages: encoding


def encode_hello(*, run: str, token: str, role: str, pid: int, host: str) -> bytes:
    obj = envelope("hello", run, token)
    obj.update(role=role, pid=int(pid), host=host)
    return pack(obj)


def encode_start(
    *,
    run: str,
    token: str,
    t0_ns: int,
    dt_s: float,
    clock: str,
    seed: int,
    n_ticks: int,
    min_ticks: Mapping[str, int],
) -> bytes:
    obj = envelope("start", run, token)
    obj.update(
        t0_ns=int(t0_ns),
        dt_s=float(dt_s),
        clock=clock,
        seed=int(seed),
        n_ticks=int(n_ticks),
        min_ticks={k: int(v) for k, v in min_ticks.items()},
    )
    return pack(obj)


def encode_stop(*, run: str, token: str, reason: str) -> bytes:
    obj = envelope("stop", run, token)
    obj["reason"] = reason
    return pack(obj)


def encode_diverged(*, run: str, token: str, site: str, tick: int, reason: str) -> bytes:
    obj = envelope("diverged", run, token)
    obj.update(site=site, tick=int(tick), reason=reason)
    return pack(obj)


def encode_ping(*, run: str, token: str, t_client_ns: int) -> bytes:
    obj = envelope("ping", run, token)
    obj["t_client_ns"] = int(t_client_ns)
    return pack(obj)


def encode_pong(*, run: str, token: str, t_client_ns: int, t_server_ns: int) -> bytes:
    obj = envelope("pong", run, token)
    obj.update(t_client_ns=int(t_client_ns), t_server_ns=int(t_server_ns))
    return pack(obj)


def encode_netrec(*, run: str, token: str, rec: NetRecords) -> bytes:
    obj = envelope("netrec", run, token)
    obj.update(
        dir=rec.direction,
        seq=rec.seq,
        t_send_s=rec.t_send_s,
        t_recv_s=rec.t_recv_s,
        delays_s=rec.delays_s,
        release_tick=rec.release_tick,
        released_seq=rec.released_seq,
        lateness_s=rec.lateness_s,
        rejected=rec.rejected,
    )
    return pack(obj)


def encode_netstats(*, run: str, token: str, direction: str, stats: Mapping[str, Any]) -> bytes:
    obj = envelope("netstats", run, token)
    obj.update(dir=direction, stats=dict(stats))
    return pack(obj)


# ------------------------------------------------------------------------------------------------
# control messages: decoding


def _str_field(env: dict[str, Any], key: str, limit: int = 256) -> str | Reject:
    x = env.get(key)
    if type(x) is not str or len(x) > limit:
        return Reject("bad_schema", f"{key} must be a string of at most {limit} characters")
    return x


def _int_field(env: dict[str, Any], key: str, lo: int = 0) -> int | Reject:
    x = env.get(key)
    if type(x) is not int or not lo <= x < 2**63:
        return Reject("bad_schema", f"{key} must be an integer >= {lo}")
    return x


def _int_list(x: object, name: str) -> list[int] | Reject:
    if type(x) is not list or not all(type(e) is int for e in x):
        return Reject("bad_schema", f"{name} must be a list of integers")
    return x


def _float_list(x: object, name: str) -> list[float] | Reject:
    if type(x) is not list or not all(is_num(e) for e in x):
        return Reject("bad_schema", f"{name} must be a list of numbers")
    return [float(e) for e in x]


_CONTROL_KEYS: Final[dict[str, frozenset[str]]] = {
    "hello": frozenset({"role", "pid", "host"}),
    "start": frozenset({"t0_ns", "dt_s", "clock", "seed", "n_ticks", "min_ticks"}),
    "stop": frozenset({"reason"}),
    "diverged": frozenset({"site", "tick", "reason"}),
    "ping": frozenset({"t_client_ns"}),
    "pong": frozenset({"t_client_ns", "t_server_ns"}),
    "netrec": frozenset(
        {
            "dir",
            "seq",
            "t_send_s",
            "t_recv_s",
            "delays_s",
            "release_tick",
            "released_seq",
            "lateness_s",
            "rejected",
        }
    ),
    "netstats": frozenset({"dir", "stats"}),
}
_ENVELOPE_KEYS: Final = frozenset({"v", "kind", "run", "tok"})


def decode_control(buf: Buffer, *, run: str, token: str) -> Control | Reject:
    """Decode any non-sample message: hello, start, stop, diverged, ping, pong, netrec,
    netstats."""
    env = open_envelope(buf, run=run, token=token)
    if isinstance(env, Reject):
        return env
    kind = env["kind"]
    keys = _CONTROL_KEYS.get(kind)
    if keys is None:
        return Reject("bad_schema", f"unknown kind {kind[:32]!r}")
    if env.keys() != keys | _ENVELOPE_KEYS:
        return Reject("bad_schema", f"{kind} keys")
    return _control_body(kind, env)


def _control_body(kind: str, env: dict[str, Any]) -> Control | Reject:
    if kind == "hello":
        role = _str_field(env, "role", 64)
        pid = _int_field(env, "pid")
        host = _str_field(env, "host")
        for x in (role, pid, host):
            if isinstance(x, Reject):
                return x
        assert isinstance(role, str) and isinstance(pid, int) and isinstance(host, str)
        return Hello(role=role, pid=pid, host=host)
    if kind == "start":
        t0 = _int_field(env, "t0_ns", lo=-(2**63))
        seed = _int_field(env, "seed")
        n_ticks = _int_field(env, "n_ticks")
        for x in (t0, seed, n_ticks):
            if isinstance(x, Reject):
                return x
        assert isinstance(t0, int) and isinstance(seed, int) and isinstance(n_ticks, int)
        dt = env["dt_s"]
        if not is_num(dt) or not (math.isfinite(dt) and dt > 0):
            return Reject("bad_schema", "dt_s must be a positive number")
        clock = env["clock"]
        if clock not in ("wall", "lockstep"):
            return Reject("bad_schema", f"clock {clock!r:.40}")
        mt = env["min_ticks"]
        if (
            type(mt) is not dict
            or set(mt) != set(DIRECTIONS)
            or not all(is_int(v) and v >= 1 for v in mt.values())
        ):
            return Reject("bad_schema", "min_ticks must map both directions to integers >= 1")
        return Start(
            t0_ns=t0, dt_s=float(dt), clock=clock, seed=seed, n_ticks=n_ticks, min_ticks=dict(mt)
        )
    if kind == "stop":
        reason = _str_field(env, "reason", 1024)
        return reason if isinstance(reason, Reject) else Stop(reason=reason)
    if kind == "diverged":
        site = env["site"]
        if site not in SITES:
            return Reject("bad_schema", f"site {site!r:.40}")
        tick = _int_field(env, "tick")
        if isinstance(tick, Reject):
            return tick
        why = _str_field(env, "reason", 1024)
        if isinstance(why, Reject):
            return why
        return Diverged(site=site, tick=tick, reason=why)
    if kind == "ping":
        tc = _int_field(env, "t_client_ns", lo=-(2**63))
        return tc if isinstance(tc, Reject) else Ping(t_client_ns=tc)
    if kind == "pong":
        tc = _int_field(env, "t_client_ns", lo=-(2**63))
        ts = _int_field(env, "t_server_ns", lo=-(2**63))
        if isinstance(tc, Reject):
            return tc
        if isinstance(ts, Reject):
            return ts
        return Pong(t_client_ns=tc, t_server_ns=ts)
    direction = env["dir"]
    if direction not in DIRECTIONS:
        return Reject("bad_schema", f"dir {direction!r:.40}")
    if kind == "netstats":
        stats = env["stats"]
        if type(stats) is not dict:
            return Reject("bad_schema", "stats must be a map")
        return NetStats(direction=direction, stats=stats)
    return _netrec_body(direction, env)


def _netrec_body(direction: Direction, env: dict[str, Any]) -> NetRecords | Reject:
    seq = _int_list(env["seq"], "seq")
    released = _int_list(env["released_seq"], "released_seq")
    t_send = _float_list(env["t_send_s"], "t_send_s")
    t_recv = _float_list(env["t_recv_s"], "t_recv_s")
    late = _float_list(env["lateness_s"], "lateness_s")
    for x in (seq, released, t_send, t_recv, late):
        if isinstance(x, Reject):
            return x
    assert isinstance(seq, list) and isinstance(released, list)
    assert isinstance(t_send, list) and isinstance(t_recv, list) and isinstance(late, list)
    raw_delays = env["delays_s"]
    if type(raw_delays) is not list:
        return Reject("bad_schema", "delays_s must be a list")
    delays: list[list[float]] = []
    for row in raw_delays:
        r = _float_list(row, "delays_s[i]")
        if isinstance(r, Reject):
            return r
        delays.append(r)
    rt_raw = env["release_tick"]
    rts: list[list[int]] | None = None
    if rt_raw is not None:
        if type(rt_raw) is not list:
            return Reject("bad_schema", "release_tick must be a list or nil")
        rts = []
        for row in rt_raw:
            ri = _int_list(row, "release_tick[i]")
            if isinstance(ri, Reject):
                return ri
            rts.append(ri)
    n = len(seq)
    if not (len(t_send) == len(t_recv) == len(delays) == n) or len(late) != len(released):
        return Reject("bad_length", "netrec columns differ in length")
    if rts is not None and len(rts) != n:
        return Reject("bad_length", "release_tick column length")
    rej = env["rejected"]
    if type(rej) is not dict or not all(
        k in REJECT_REASONS and type(v) is int for k, v in rej.items()
    ):
        return Reject("bad_schema", "rejected must map reasons to counts")
    return NetRecords(
        direction=direction,
        seq=seq,
        t_send_s=t_send,
        t_recv_s=t_recv,
        delays_s=delays,
        release_tick=rts,
        released_seq=released,
        lateness_s=late,
        rejected=rej,
    )
