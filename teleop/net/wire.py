"""Versioned msgpack messages and their validation.

Everything a site or the middleman receives goes through a decoder here before it reaches a
controller. Decoders never raise on arbitrary bytes: they return the message or a `Reject` whose
`reason` is one of `REJECT_REASONS`. Encoders return bytes.

Every message is a msgpack map with the envelope `v` (schema version, 1), `kind`, `run` (run id)
and `tok` (the run token, shared by the processes of one run). Per kind, the other keys (a map
must hold exactly these keys):

    sample    src "master"|"slave", seq int >= 0 (= tick), t float (send time, s since run
              start), q, qd lists of n floats
    deliver   samples [{sample: bin (an encoded sample, forwarded verbatim), release_tick:
              int >= 0 | nil (nil in wall), delay_s: float >= 0 (the added delay scheduled)}],
              horizon int >= -1 | nil (lockstep: every sample of this stream with
              release_tick <= horizon has been delivered; nil in wall)
    samples   (lockstep batch) src, seq0 int, t [float], q, qd bin (rows x n float64 LE)
    delivers  (lockstep batch) src, seq [int], t [float], release_tick [int] | nil, delay_s
              [float], q, qd bin, horizon int | nil (see "batches" below)
    hello     role str, pid int, host str
    start     t0_ns int (time.monotonic_ns of the middleman host at tick 0), dt_s float,
              clock "wall"|"lockstep", seed int, n_ticks int, min_ticks {"master_to_slave": int,
              "slave_to_master": int} (lockstep lookahead per direction, >= 1)
    stop      reason str
    ping      t_client_ns int
    pong      t_client_ns int, t_server_ns int
    netrec    dir, seq [int], t_send_s [float], t_recv_s [float], delays_s [[float]] ([] = lost),
              release_tick [[int]] | nil, released_seq [int], lateness_s [float],
              rejected {reason: count}  (the middleman's per-message records, one batch)
    netstats  dir, stats {str: number | map}  (the middleman's totals at stop)

Reject reasons: `not_msgpack`, `bad_version`, `bad_schema` (missing/extra keys, wrong types,
wrong kind or src), `bad_length`, `non_finite`, `wrong_run`, `bad_token`, `stale_seq` (applied by
`Inbox`, which holds the receiver state), `future_time` (applied when the receiver passes `now_s`).
"""

from __future__ import annotations

import hmac
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal, TypeAlias, get_args

import msgpack
import numpy as np
import numpy.typing as npt

WIRE_VERSION: Final = 1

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
Role = Literal["master", "slave"]
ROLES: Final[tuple[Role, Role]] = ("master", "slave")
DirectionName = Literal["master_to_slave", "slave_to_master"]
_DIRECTIONS: Final = ("master_to_slave", "slave_to_master")

# A sample of a 7-DOF arm is ~170 bytes; anything much larger is not ours and is not unpacked.
MAX_SAMPLE_BYTES: Final = 16 * 1024
MAX_MESSAGE_BYTES: Final = 4 * 1024 * 1024
# How far ahead of the receiver's clock a send time may be before it is rejected (wall mode).
DEFAULT_FUTURE_TOLERANCE_S: Final = 0.05
_MAX_SEQ: Final = 2**62

Buffer: TypeAlias = bytes | bytearray | memoryview
FloatArray: TypeAlias = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Reject:
    """Why a message was not accepted. `reason` is one of REJECT_REASONS."""

    reason: RejectReason
    detail: str = ""


@dataclass(frozen=True, slots=True, eq=False)
class Sample:
    """One site's proxy state at one tick. `q`, `qd` are read-only float64 arrays of length n."""

    src: Role
    seq: int
    t: float
    q: FloatArray
    qd: FloatArray

    def encode(self, *, run: str, token: str) -> bytes:
        return encode_sample(self, run=run, token=token)


@dataclass(frozen=True, slots=True)
class Delivered:
    """One copy inside a deliver message. `sample` is already validated (or a Reject)."""

    sample: Sample | Reject
    release_tick: int | None
    delay_s: float
    raw: bytes = field(repr=False)


@dataclass(frozen=True, slots=True)
class Deliver:
    items: tuple[Delivered, ...]
    horizon: int | None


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
class Ping:
    t_client_ns: int


@dataclass(frozen=True, slots=True)
class Pong:
    t_client_ns: int
    t_server_ns: int


@dataclass(frozen=True, slots=True)
class NetRecords:
    """One batch of the middleman's per-message records for one direction."""

    direction: DirectionName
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
    direction: DirectionName
    stats: dict[str, Any]


Control: TypeAlias = Hello | Start | Stop | Ping | Pong | NetRecords | NetStats

# ------------------------------------------------------------------------------------------------
# encoding


def _envelope(kind: str, run: str, token: str) -> dict[str, Any]:
    return {"v": WIRE_VERSION, "kind": kind, "run": run, "tok": token}


def _pack(obj: dict[str, Any]) -> bytes:
    out = msgpack.packb(obj, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def encode_sample_values(
    *,
    run: str,
    token: str,
    src: str,
    seq: int,
    t: float,
    q: Sequence[float] | FloatArray,
    qd: Sequence[float] | FloatArray,
) -> bytes:
    """Encode a sample from plain values (what a site calls once per tick)."""
    ql = q.tolist() if isinstance(q, np.ndarray) else [float(x) for x in q]
    qdl = qd.tolist() if isinstance(qd, np.ndarray) else [float(x) for x in qd]
    return _pack(
        {
            "v": WIRE_VERSION,
            "kind": "sample",
            "run": run,
            "tok": token,
            "src": src,
            "seq": int(seq),
            "t": float(t),
            "q": ql,
            "qd": qdl,
        }
    )


def encode_sample(sample: Sample, *, run: str, token: str) -> bytes:
    return encode_sample_values(
        run=run, token=token, src=sample.src, seq=sample.seq, t=sample.t, q=sample.q, qd=sample.qd
    )


def encode_deliver(
    *,
    run: str,
    token: str,
    samples: Sequence[tuple[bytes, int | None, float]],
    horizon: int | None,
) -> bytes:
    """`samples`: (encoded sample, release_tick or None, delay_s) per copy."""
    obj = _envelope("deliver", run, token)
    obj["samples"] = [
        {"sample": bytes(raw), "release_tick": rt, "delay_s": float(d)} for raw, rt, d in samples
    ]
    obj["horizon"] = horizon
    return _pack(obj)


def encode_hello(*, run: str, token: str, role: str, pid: int, host: str) -> bytes:
    obj = _envelope("hello", run, token)
    obj.update(role=role, pid=int(pid), host=host)
    return _pack(obj)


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
    obj = _envelope("start", run, token)
    obj.update(
        t0_ns=int(t0_ns),
        dt_s=float(dt_s),
        clock=clock,
        seed=int(seed),
        n_ticks=int(n_ticks),
        min_ticks={k: int(v) for k, v in min_ticks.items()},
    )
    return _pack(obj)


def encode_stop(*, run: str, token: str, reason: str) -> bytes:
    obj = _envelope("stop", run, token)
    obj["reason"] = reason
    return _pack(obj)


def encode_ping(*, run: str, token: str, t_client_ns: int) -> bytes:
    obj = _envelope("ping", run, token)
    obj["t_client_ns"] = int(t_client_ns)
    return _pack(obj)


def encode_pong(*, run: str, token: str, t_client_ns: int, t_server_ns: int) -> bytes:
    obj = _envelope("pong", run, token)
    obj.update(t_client_ns=int(t_client_ns), t_server_ns=int(t_server_ns))
    return _pack(obj)


def encode_netrec(*, run: str, token: str, rec: NetRecords) -> bytes:
    obj = _envelope("netrec", run, token)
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
    return _pack(obj)


def encode_netstats(*, run: str, token: str, direction: str, stats: Mapping[str, Any]) -> bytes:
    obj = _envelope("netstats", run, token)
    obj.update(dir=direction, stats=dict(stats))
    return _pack(obj)


# ------------------------------------------------------------------------------------------------
# decoding


def _unpack(buf: object, limit: int) -> object | Reject:
    if not isinstance(buf, bytes | bytearray | memoryview):
        return Reject("not_msgpack", f"payload of type {type(buf).__name__}")
    if len(buf) > limit:
        return Reject("bad_schema", f"{len(buf)} bytes is larger than {limit}")
    try:
        out: object = msgpack.unpackb(buf, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        return Reject("not_msgpack", type(exc).__name__)
    return out


def _is_int(x: object) -> bool:
    return type(x) is int


def _is_num(x: object) -> bool:
    return type(x) is float or type(x) is int


def _check_envelope(obj: object, run: str, token: str) -> dict[str, Any] | Reject:
    """Version, run and token, in that order; `kind` is checked by the caller."""
    if not isinstance(obj, dict):
        return Reject("bad_schema", "not a map")
    v = obj.get("v")
    if not _is_int(v) or v != WIRE_VERSION:
        return Reject("bad_version", f"v = {v!r}")
    r = obj.get("run")
    tok = obj.get("tok")
    if type(r) is not str or type(tok) is not str or type(obj.get("kind")) is not str:
        return Reject("bad_schema", "envelope: kind, run and tok must be strings")
    if r != run:
        return Reject("wrong_run", f"run {r[:64]!r}")
    if not hmac.compare_digest(tok.encode(), token.encode()):
        return Reject("bad_token")
    return obj


_SAMPLE_KEYS: Final = frozenset({"v", "kind", "run", "tok", "src", "seq", "t", "q", "qd"})


def _vector(x: object, n: int | None, name: str) -> FloatArray | Reject:
    if type(x) is not list:
        return Reject("bad_schema", f"{name} is not a list")
    if n is not None and len(x) != n:
        return Reject("bad_length", f"{name} has {len(x)} values, expected {n}")
    for e in x:
        if type(e) is not float and type(e) is not int:
            return Reject("bad_schema", f"{name} holds a {type(e).__name__}")
    if not all(map(math.isfinite, x)):
        return Reject("non_finite", f"{name} is not finite")
    arr = np.array(x, dtype=np.float64)
    arr.flags.writeable = False
    return arr


def _sample_from_obj(
    obj: object,
    *,
    run: str,
    token: str,
    n: int | None,
    src: str | None,
    now_s: float | None,
    future_tolerance_s: float,
) -> Sample | Reject:
    env = _check_envelope(obj, run, token)
    if isinstance(env, Reject):
        return env
    if env["kind"] != "sample":
        return Reject("bad_schema", f"kind {env['kind'][:32]!r}, expected 'sample'")
    if env.keys() != _SAMPLE_KEYS:
        missing = sorted(_SAMPLE_KEYS - env.keys())
        extra = sorted(map(str, env.keys() - _SAMPLE_KEYS))
        return Reject("bad_schema", f"missing {missing} extra {extra[:4]}")
    s = env["src"]
    if s not in ROLES:
        return Reject("bad_schema", f"src {s!r:.40}")
    if src is not None and s != src:
        return Reject("bad_schema", f"src {s!r} on a {src!r} stream")
    seq = env["seq"]
    if not _is_int(seq) or not 0 <= seq < _MAX_SEQ:
        return Reject("bad_schema", f"seq {seq!r:.40}")
    t = env["t"]
    if not _is_num(t):
        return Reject("bad_schema", f"t of type {type(t).__name__}")
    t = float(t)
    q = _vector(env["q"], n, "q")
    if isinstance(q, Reject):
        return q
    qd = _vector(env["qd"], len(q), "qd")
    if isinstance(qd, Reject):
        return qd
    if not math.isfinite(t):
        return Reject("non_finite", "t is not finite")
    if now_s is not None and t > now_s + future_tolerance_s:
        return Reject("future_time", f"t = {t:.6f} s, now {now_s:.6f} s")
    return Sample(src=s, seq=seq, t=t, q=q, qd=qd)


def decode_sample(
    buf: Buffer,
    *,
    run: str,
    token: str,
    n: int | None,
    src: str | None = None,
    now_s: float | None = None,
    future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
) -> Sample | Reject:
    """Validate an encoded sample. `n`: the length of q and qd (None: any, but equal).
    `src`: the role this stream must carry (None: either).

    `now_s` (the receiver's clock in the same time base as `t`; None skips the check) rejects a
    send time more than `future_tolerance_s` ahead as `future_time`. Sequence checks need state:
    pass the result through an `Inbox`.
    """
    obj = _unpack(buf, MAX_SAMPLE_BYTES)
    if isinstance(obj, Reject):
        return obj
    return _sample_from_obj(
        obj,
        run=run,
        token=token,
        n=n,
        src=src,
        now_s=now_s,
        future_tolerance_s=future_tolerance_s,
    )


_DELIVER_KEYS: Final = frozenset({"v", "kind", "run", "tok", "samples", "horizon"})
_ITEM_KEYS: Final = frozenset({"sample", "release_tick", "delay_s"})


def decode_deliver(
    buf: Buffer,
    *,
    run: str,
    token: str,
    n: int | None,
    src: str | None = None,
    now_s: float | None = None,
    future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
) -> Deliver | Reject:
    """Validate a deliver message and every sample inside it (`src`: the sending site's role).
    A `delivers` batch gives the same `Deliver` (its items' `raw` is empty).

    A bad envelope rejects the whole message; a bad inner sample is kept as a `Reject` in its
    `Delivered.sample` so that the receiver can count it and still use the horizon.
    """
    return _deliver_from_unpacked(_unpack(buf, MAX_MESSAGE_BYTES), run, token, n, src, now_s,
                                  future_tolerance_s)


def _deliver_from_unpacked(obj: object, run: str, token: str, n: int | None, src: str | None,
                           now_s: float | None, future_tolerance_s: float) -> Deliver | Reject:
    if isinstance(obj, Reject):
        return obj
    env = _check_envelope(obj, run, token)
    if isinstance(env, Reject):
        return env
    if env["kind"] == "delivers":
        return _delivers_from_obj(env, n, src, now_s, future_tolerance_s)
    if env["kind"] != "deliver":
        return Reject("bad_schema", f"kind {env['kind'][:32]!r}, expected 'deliver'")
    if env.keys() != _DELIVER_KEYS:
        return Reject("bad_schema", "deliver keys")
    horizon = env["horizon"]
    if horizon is not None and (not _is_int(horizon) or not -1 <= horizon < _MAX_SEQ):
        return Reject("bad_schema", f"horizon {horizon!r:.40}")
    raw_items = env["samples"]
    if type(raw_items) is not list:
        return Reject("bad_schema", "samples is not a list")
    items: list[Delivered] = []
    for it in raw_items:
        if type(it) is not dict or it.keys() != _ITEM_KEYS:
            return Reject("bad_schema", "deliver item keys")
        raw, rt, d = it["sample"], it["release_tick"], it["delay_s"]
        if type(raw) is not bytes:
            return Reject("bad_schema", "deliver item sample is not bin")
        if rt is not None and (not _is_int(rt) or not 0 <= rt < _MAX_SEQ):
            return Reject("bad_schema", f"release_tick {rt!r:.40}")
        if not _is_num(d):
            return Reject("bad_schema", "delay_s is not a number")
        d = float(d)
        if not math.isfinite(d):
            return Reject("non_finite", "delay_s is not finite")
        if d < 0.0:
            return Reject("bad_schema", f"delay_s = {d} < 0")
        s = decode_sample(
            raw,
            run=run,
            token=token,
            n=n,
            src=src,
            now_s=now_s,
            future_tolerance_s=future_tolerance_s,
        )
        items.append(Delivered(sample=s, release_tick=rt, delay_s=d, raw=raw))
    return Deliver(items=tuple(items), horizon=horizon)


# ------------------------------------------------------------------------------------------------
# batches (lockstep): many samples of one stream in one message, columns instead of maps
#
#     samples   src, seq0 int >= 0 (the first seq; the rows are seq0, seq0 + 1, ...), t [float]
#               (one send time per row), q, qd bin (rows x n float64 little-endian, row-major)
#     delivers  src, seq [int], t [float], release_tick [int] | nil, delay_s [float] (one row
#               per copy: a lost sample has none, a duplicate two), q, qd bin as in `samples`,
#               horizon int >= -1 | nil (as in `deliver`)
#
# A site that can run ahead (a channel of k ticks minimum delay gives k ticks of lookahead)
# publishes its samples in batches, and the middleman answers each batch with one `delivers`:
# one message per direction per batch instead of one per tick. The values are the same float64
# numbers as in single `sample` messages, so a batched run computes the same trajectory.

MAX_BATCH_ROWS: Final = 4096
_SAMPLES_KEYS: Final = frozenset({"v", "kind", "run", "tok", "src", "seq0", "t", "q", "qd"})
_DELIVERS_KEYS: Final = frozenset(
    {"v", "kind", "run", "tok", "src", "seq", "t", "release_tick", "delay_s", "q", "qd",
     "horizon"}
)


@dataclass(frozen=True, slots=True, eq=False)
class SampleBatch:
    """Consecutive samples of one stream: row i is seq `seq0 + i`. Arrays are read-only."""

    src: Role
    seq0: int
    t: tuple[float, ...]
    q: FloatArray  # (rows, n)
    qd: FloatArray
    q_raw: bytes = field(repr=False)  # the bin columns as received (forwarded when unchanged)
    qd_raw: bytes = field(repr=False)

    def __len__(self) -> int:
        return len(self.t)

    def samples(
        self, *, now_s: float | None = None,
        future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
    ) -> list[Sample | Reject]:
        """One `Sample` per row (or a `Reject`: non-finite values, a send time in the future)."""
        return _rows(self.src, [self.seq0 + i for i in range(len(self.t))], self.t, self.q,
                     self.qd, now_s, future_tolerance_s)


def _rows(src: Role, seqs: Sequence[int], ts: Sequence[float], q: FloatArray, qd: FloatArray,
          now_s: float | None, tol: float) -> list[Sample | Reject]:
    ok = np.isfinite(q).all(axis=1) & np.isfinite(qd).all(axis=1)
    finite: list[bool] = np.asarray(ok).tolist()
    out: list[Sample | Reject] = []
    for i, (seq, t) in enumerate(zip(seqs, ts, strict=True)):
        if not finite[i]:
            out.append(Reject("non_finite", f"row {i}: q or qd is not finite"))
        elif now_s is not None and t > now_s + tol:
            out.append(Reject("future_time", f"t = {t:.6f} s, now {now_s:.6f} s"))
        else:
            out.append(Sample(src=src, seq=seq, t=t, q=q[i], qd=qd[i]))
    return out


class SampleBatcher:
    """Collects one site's consecutive samples for one `samples` message."""

    def __init__(self, *, run: str, token: str, src: Role, n: int) -> None:
        self.run, self.token, self.src, self.n = run, token, src, n
        self._seq0 = -1
        self._t: list[float] = []
        self._q: list[Sequence[float] | FloatArray] = []
        self._qd: list[Sequence[float] | FloatArray] = []

    def __len__(self) -> int:
        return len(self._t)

    def add(self, seq: int, t: float, q: Sequence[float] | FloatArray,
            qd: Sequence[float] | FloatArray) -> None:
        if not self._t:
            self._seq0 = int(seq)
        elif seq != self._seq0 + len(self._t):
            raise ValueError(f"seq {seq} does not follow {self._seq0 + len(self._t) - 1}")
        self._t.append(float(t))
        self._q.append(q)
        self._qd.append(qd)

    def encode(self) -> bytes:
        """The batch as one message (then empty): a single `sample` for one row (cheaper to
        encode and decode at both ends; with 1 tick of lookahead every batch is one row),
        `samples` for more. Raises ValueError when empty."""
        if not self._t:
            raise ValueError("empty batch")
        if len(self._t) == 1:
            out = encode_sample_values(run=self.run, token=self.token, src=self.src,
                                       seq=self._seq0, t=self._t[0], q=self._q[0],
                                       qd=self._qd[0])
            self._t, self._q, self._qd = [], [], []
            return out
        q = np.asarray(self._q, dtype="<f8").reshape(len(self._t), self.n)
        qd = np.asarray(self._qd, dtype="<f8").reshape(len(self._t), self.n)
        obj = _envelope("samples", self.run, self.token)
        obj.update(src=self.src, seq0=self._seq0, t=self._t, q=q.tobytes(), qd=qd.tobytes())
        self._t, self._q, self._qd = [], [], []
        return _pack(obj)


def encode_samples(
    *, run: str, token: str, src: str, seq0: int, t: Sequence[float],
    q: FloatArray, qd: FloatArray,
) -> bytes:
    """A `samples` message from (rows, n) arrays (`SampleBatcher` builds it row by row)."""
    q = np.ascontiguousarray(q, dtype="<f8")
    qd = np.ascontiguousarray(qd, dtype="<f8")
    obj = _envelope("samples", run, token)
    obj.update(src=src, seq0=int(seq0), t=[float(x) for x in t], q=q.tobytes(),
               qd=qd.tobytes())
    return _pack(obj)


def encode_delivers(
    *, run: str, token: str, src: str, seq: Sequence[int], t: Sequence[float],
    release_tick: Sequence[int] | None, delay_s: Sequence[float], q: bytes, qd: bytes,
    horizon: int | None,
) -> bytes:
    """A `delivers` message: one row per copy; `q`, `qd` are rows x n float64 LE bytes."""
    obj = _envelope("delivers", run, token)
    obj.update(src=src, seq=list(seq), t=list(t),
               release_tick=None if release_tick is None else list(release_tick),
               delay_s=[float(x) for x in delay_s], q=bytes(q), qd=bytes(qd), horizon=horizon)
    return _pack(obj)


def _matrix(raw: object, rows: int, n: int | None, name: str) -> tuple[FloatArray, int] | Reject:
    """A bin column of `rows` x n float64 LE -> a read-only (rows, n) array and n."""
    if type(raw) is not bytes:
        return Reject("bad_schema", f"{name} is not bin")
    if rows == 0:
        return np.zeros((0, n or 0)), n or 0
    if len(raw) % (8 * rows):
        return Reject("bad_length", f"{name}: {len(raw)} bytes for {rows} rows")
    width = len(raw) // (8 * rows)
    if width == 0 or (n is not None and width != n):
        return Reject("bad_length", f"{name} has {width} values per row, expected {n}")
    return np.frombuffer(raw, dtype="<f8").reshape(rows, width), width


def _float_column(x: object, rows: int | None, name: str) -> list[float] | Reject:
    if type(x) is not list or (rows is not None and len(x) != rows):
        return Reject("bad_length" if type(x) is list else "bad_schema", f"{name} column")
    for e in x:
        if type(e) is not float and type(e) is not int:
            return Reject("bad_schema", f"{name} holds a {type(e).__name__}")
    if not all(map(math.isfinite, x)):
        return Reject("non_finite", f"{name} is not finite")
    return [float(e) for e in x]


def _src_field(env: dict[str, Any], src: str | None) -> Role | Reject:
    s = env["src"]
    if s not in ROLES:
        return Reject("bad_schema", f"src {s!r:.40}")
    if src is not None and s != src:
        return Reject("bad_schema", f"src {s!r} on a {src!r} stream")
    return s  # type: ignore[no-any-return]


def _batch_from_obj(env: dict[str, Any], n: int | None, src: str | None) -> SampleBatch | Reject:
    if env.keys() != _SAMPLES_KEYS:
        return Reject("bad_schema", "samples keys")
    s = _src_field(env, src)
    if isinstance(s, Reject):
        return s
    seq0 = env["seq0"]
    t = _float_column(env["t"], None, "t")
    if isinstance(t, Reject):
        return t
    rows = len(t)
    if not _is_int(seq0) or not 0 <= seq0 < _MAX_SEQ - rows:
        return Reject("bad_schema", f"seq0 {seq0!r:.40}")
    if not 0 < rows <= MAX_BATCH_ROWS:
        return Reject("bad_length", f"{rows} rows")
    q = _matrix(env["q"], rows, n, "q")
    if isinstance(q, Reject):
        return q
    qd = _matrix(env["qd"], rows, q[1], "qd")
    if isinstance(qd, Reject):
        return qd
    return SampleBatch(src=s, seq0=seq0, t=tuple(t), q=q[0], qd=qd[0], q_raw=env["q"],
                       qd_raw=env["qd"])


def decode_uplink(
    buf: Buffer,
    *,
    run: str,
    token: str,
    n: int | None,
    src: str | None = None,
    now_s: float | None = None,
    future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
) -> Sample | SampleBatch | Reject:
    """What a site publishes to the middleman: a single `sample` (validated as `decode_sample`)
    or a `samples` batch (its rows are checked by `SampleBatch.samples`)."""
    big = isinstance(buf, bytes | bytearray | memoryview) and len(buf) > MAX_SAMPLE_BYTES
    obj = _unpack(buf, MAX_MESSAGE_BYTES)
    if isinstance(obj, dict) and obj.get("kind") == "samples":
        env = _check_envelope(obj, run, token)
        return env if isinstance(env, Reject) else _batch_from_obj(env, n, src)
    if big:  # a single sample is checked exactly as decode_sample does
        return Reject("bad_schema", f"{len(buf)} bytes is larger than {MAX_SAMPLE_BYTES}")
    if isinstance(obj, Reject):
        return obj
    return _sample_from_obj(obj, run=run, token=token, n=n, src=src, now_s=now_s,
                            future_tolerance_s=future_tolerance_s)


@dataclass(frozen=True, slots=True, eq=False)
class DeliverColumns:
    """A validated `delivers` batch as columns (one row per copy), for a receiver that adds the
    rows to its buffer without a `Sample` and a `Delivered` object per row (the lockstep hot
    path: `decode_deliver` builds those from the same columns). `ok[i]` is False for a row whose
    q or qd is not finite (`non_finite`) or whose send time is in the future (`future_time`):
    `reason[i]` says which; the receiver counts it and still uses the horizon."""

    src: Role
    seq: list[int]
    t: list[float]
    release_tick: list[int] | None
    delay_s: list[float]
    q: FloatArray  # (rows, n), read-only
    qd: FloatArray
    ok: list[bool]
    reason: list[RejectReason | None]
    horizon: int | None

    def __len__(self) -> int:
        return len(self.seq)


def _delivers_columns(
    env: dict[str, Any], n: int | None, src: str | None, now_s: float | None, tol: float
) -> DeliverColumns | Reject:
    if env.keys() != _DELIVERS_KEYS:
        return Reject("bad_schema", "delivers keys")
    s = _src_field(env, src)
    if isinstance(s, Reject):
        return s
    horizon = env["horizon"]
    if horizon is not None and (not _is_int(horizon) or not -1 <= horizon < _MAX_SEQ):
        return Reject("bad_schema", f"horizon {horizon!r:.40}")
    seqs = env["seq"]
    if type(seqs) is not list or len(seqs) > MAX_BATCH_ROWS:
        return Reject("bad_schema", "seq column")
    rows = len(seqs)
    if not all(_is_int(x) and 0 <= x < _MAX_SEQ for x in seqs):
        return Reject("bad_schema", "seq column")
    t = _float_column(env["t"], rows, "t")
    if isinstance(t, Reject):
        return t
    d = _float_column(env["delay_s"], rows, "delay_s")
    if isinstance(d, Reject):
        return d
    if any(x < 0.0 for x in d):
        return Reject("bad_schema", "delay_s < 0")
    rt = env["release_tick"]
    if rt is not None and (type(rt) is not list or len(rt) != rows
                           or not all(_is_int(x) and 0 <= x < _MAX_SEQ for x in rt)):
        return Reject("bad_schema", "release_tick column")
    q = _matrix(env["q"], rows, n, "q")
    if isinstance(q, Reject):
        return q
    qd = _matrix(env["qd"], rows, q[1], "qd")
    if isinstance(qd, Reject):
        return qd
    finite: list[bool] = np.asarray(np.isfinite(q[0]).all(axis=1)
                                    & np.isfinite(qd[0]).all(axis=1)).tolist()
    reason: list[RejectReason | None] = [None if f else "non_finite" for f in finite]
    if now_s is not None:
        limit = now_s + tol
        for i, ti in enumerate(t):
            if reason[i] is None and ti > limit:
                reason[i] = "future_time"
    ok = [r is None for r in reason]
    return DeliverColumns(src=s, seq=seqs, t=t, release_tick=rt, delay_s=d, q=q[0], qd=qd[0],
                          ok=ok, reason=reason, horizon=horizon)


def _delivers_from_obj(
    env: dict[str, Any], n: int | None, src: str | None, now_s: float | None, tol: float
) -> Deliver | Reject:
    c = _delivers_columns(env, n, src, now_s, tol)
    if isinstance(c, Reject):
        return c
    samples = _rows(c.src, c.seq, c.t, c.q, c.qd, now_s, tol)
    rts: list[int | None] = list(c.release_tick) if c.release_tick is not None \
        else [None] * len(c)
    items = tuple(Delivered(sample=smp, release_tick=r, delay_s=x, raw=b"")
                  for smp, r, x in zip(samples, rts, c.delay_s, strict=True))
    return Deliver(items=items, horizon=c.horizon)


def decode_deliver_columns(
    buf: Buffer,
    *,
    run: str,
    token: str,
    n: int | None,
    src: str | None = None,
    now_s: float | None = None,
    future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
) -> DeliverColumns | Deliver | Reject:
    """As `decode_deliver`, but a `delivers` batch comes back as `DeliverColumns` (same checks,
    no per-row objects); a single `deliver` as a `Deliver`."""
    obj = _unpack(buf, MAX_MESSAGE_BYTES)
    if isinstance(obj, dict) and obj.get("kind") == "delivers":
        env = _check_envelope(obj, run, token)
        if isinstance(env, Reject):
            return env
        return _delivers_columns(env, n, src, now_s, future_tolerance_s)
    return _deliver_from_unpacked(obj, run, token, n, src, now_s, future_tolerance_s)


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
    if type(x) is not list or not all(_is_num(e) for e in x):
        return Reject("bad_schema", f"{name} must be a list of numbers")
    return [float(e) for e in x]


_CONTROL_KEYS: Final[dict[str, frozenset[str]]] = {
    "hello": frozenset({"role", "pid", "host"}),
    "start": frozenset({"t0_ns", "dt_s", "clock", "seed", "n_ticks", "min_ticks"}),
    "stop": frozenset({"reason"}),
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
    """Decode any non-sample message: hello, start, stop, ping, pong, netrec, netstats."""
    obj = _unpack(buf, MAX_MESSAGE_BYTES)
    if isinstance(obj, Reject):
        return obj
    env = _check_envelope(obj, run, token)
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
        if not _is_num(dt) or not (math.isfinite(dt) and dt > 0):
            return Reject("bad_schema", "dt_s must be a positive number")
        clock = env["clock"]
        if clock not in ("wall", "lockstep"):
            return Reject("bad_schema", f"clock {clock!r:.40}")
        mt = env["min_ticks"]
        if (
            type(mt) is not dict
            or set(mt) != set(_DIRECTIONS)
            or not all(_is_int(v) and v >= 1 for v in mt.values())
        ):
            return Reject("bad_schema", "min_ticks must map both directions to integers >= 1")
        return Start(
            t0_ns=t0, dt_s=float(dt), clock=clock, seed=seed, n_ticks=n_ticks, min_ticks=dict(mt)
        )
    if kind == "stop":
        reason = _str_field(env, "reason", 1024)
        return reason if isinstance(reason, Reject) else Stop(reason=reason)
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
    if direction not in _DIRECTIONS:
        return Reject("bad_schema", f"dir {direction!r:.40}")
    if kind == "netstats":
        stats = env["stats"]
        if type(stats) is not dict:
            return Reject("bad_schema", "stats must be a map")
        return NetStats(direction=direction, stats=stats)
    return _netrec_body(direction, env)


def _netrec_body(direction: DirectionName, env: dict[str, Any]) -> NetRecords | Reject:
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


# ------------------------------------------------------------------------------------------------
# receiver state


class Inbox:
    """Newest-sequence filter per stream (`src`), and reject counts per reason.

    With `n=None` the first admitted sample fixes n. Apply `admit` when a sample is handed to
    the controller (in lockstep: at its release tick,
    not when the bytes arrive early): a sample whose seq is not newer than the newest admitted
    one of its stream is `stale_seq` (a duplicate, or overtaken by a newer one), so the send time
    of the sample in use never goes backwards.
    """

    def __init__(self, *, run: str, token: str, n: int | None, src: str | None = None) -> None:
        self.run = run
        self.token = token
        self.n = n
        self.src = src
        self.newest: dict[str, int] = {}
        self.rejects: Counter[str] = Counter()
        self.accepted = 0

    def admit(self, sample: Sample | Reject) -> Sample | Reject:
        if isinstance(sample, Reject):
            self.rejects[sample.reason] += 1
            return sample
        last = self.newest.get(sample.src, -1)
        reason = self.admit_seq(sample.src, sample.seq, len(sample.q))
        if reason == "stale_seq":
            return Reject(reason, f"seq {sample.seq} <= newest {last}")
        if reason == "bad_length":
            return Reject(reason, f"q has {len(sample.q)} values, expected {self.n}")
        return sample

    def admit_seq(self, src: str, seq: int, n: int) -> RejectReason | None:
        """`admit` of a valid sample known by its stream, seq and length only (a batch row):
        None when admitted, else the reason (counted)."""
        if seq <= self.newest.get(src, -1):
            reason: RejectReason = "stale_seq"
        elif self.n is not None and n != self.n:
            reason = "bad_length"
        else:
            if self.n is None:
                self.n = n  # the first admitted sample fixes n for this inbox
            self.newest[src] = seq
            self.accepted += 1
            return None
        self.rejects[reason] += 1
        return reason

    def receive(
        self,
        buf: Buffer,
        *,
        now_s: float | None = None,
        future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
    ) -> Sample | Reject:
        """Decode one encoded sample and admit it."""
        s = decode_sample(
            buf,
            run=self.run,
            token=self.token,
            n=self.n,
            src=self.src,
            now_s=now_s,
            future_tolerance_s=future_tolerance_s,
        )
        return self.admit(s)
