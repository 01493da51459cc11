"""Wire format: round trips, every reject reason, and a fuzz that nothing raises."""

from __future__ import annotations

import math
import random
import time
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleop.net import wire

RUN = "run-1"
TOK = "secret"
N = 7


def sample_map(**over: Any) -> dict[str, Any]:
    m: dict[str, Any] = {
        "v": 1,
        "kind": "sample",
        "run": RUN,
        "tok": TOK,
        "src": "master",
        "seq": 12,
        "t": 0.012,
        "q": [0.1 * i for i in range(N)],
        "qd": [-0.1 * i for i in range(N)],
    }
    m.update(over)
    return {k: v for k, v in m.items() if v is not _DROP}


_DROP = object()


def pack(m: Any) -> bytes:
    out = msgpack.packb(m, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def dec(buf: bytes, **kw: Any) -> wire.Sample | wire.Reject:
    args: dict[str, Any] = {"run": RUN, "token": TOK, "n": N, "src": "master"}
    args.update(kw)
    return wire.decode_sample(buf, **args)


def reason(x: object) -> str:
    assert isinstance(x, wire.Reject), x
    return x.reason


def test_sample_round_trip() -> None:
    q = np.linspace(-1, 1, N)
    s = wire.Sample(src="slave", seq=5, t=0.005, q=q, qd=2 * q)
    buf = s.encode(run=RUN, token=TOK)
    got = dec(buf, src="slave")
    assert isinstance(got, wire.Sample)
    assert (got.src, got.seq, got.t) == ("slave", 5, 0.005)
    np.testing.assert_array_equal(got.q, q)
    np.testing.assert_array_equal(got.qd, 2 * q)
    assert got.q.dtype == np.float64 and not got.q.flags.writeable
    # plain sequences encode the same way; ints are accepted as numbers
    buf2 = wire.encode_sample_values(
        run=RUN, token=TOK, src="slave", seq=5, t=0.005, q=list(q), qd=list(2 * q)
    )
    assert buf2 == buf
    assert isinstance(dec(pack(sample_map(q=[1] * N, t=0))), wire.Sample)
    # n=None: any length, equal for q and qd
    assert isinstance(dec(pack(sample_map(q=[0.0] * 3, qd=[0.0] * 3)), n=None), wire.Sample)
    assert reason(dec(pack(sample_map(q=[0.0] * 3, qd=[0.0] * 4)), n=None)) == "bad_length"


@pytest.mark.parametrize(
    "buf",
    [b"", b"\xc1", b"\x92\x01", pack(sample_map())[:-3], pack(sample_map()) + b"\x00", b"\xff" * 9],
    ids=["empty", "reserved-byte", "truncated-array", "truncated-map", "trailing", "junk"],
)
def test_not_msgpack(buf: bytes) -> None:
    assert reason(dec(buf)) == "not_msgpack"


def test_not_msgpack_other_types() -> None:
    assert reason(wire.decode_sample("text", run=RUN, token=TOK, n=N)) == "not_msgpack"  # type: ignore[arg-type]
    assert reason(dec(pack({1: 2}))) == "not_msgpack"  # non-string map key


@pytest.mark.parametrize("v", [2, 0, True, "1", 1.0, _DROP])
def test_bad_version(v: object) -> None:
    assert reason(dec(pack(sample_map(v=v)))) == "bad_version"


@pytest.mark.parametrize(
    "over",
    [
        {"kind": "deliver"},
        {"kind": 3},
        {"seq": -1},
        {"seq": 1.0},
        {"seq": True},
        {"seq": 2**63},
        {"src": "netem"},
        {"src": "slave"},  # on a master stream
        {"t": "0.1"},
        {"t": None},
        {"q": (1.0,) * N and "abc"},
        {"q": [0.1] * (N - 1) + ["x"]},
        {"qd": [0.1] * (N - 1) + [True]},
        {"q": {"a": 1}},
        {"extra": 1},
        {"qd": _DROP},
        {"run": 5},
        {"tok": None},
    ],
)
def test_bad_schema(over: dict[str, Any]) -> None:
    assert reason(dec(pack(sample_map(**over)))) == "bad_schema"


def test_bad_schema_not_a_map_or_too_large() -> None:
    assert reason(dec(pack([1, 2, 3]))) == "bad_schema"
    assert reason(dec(pack(sample_map(q=[0.0] * 5000)))) == "bad_schema"


def test_bad_length() -> None:
    assert reason(dec(pack(sample_map(q=[0.0] * (N + 1))))) == "bad_length"
    assert reason(dec(pack(sample_map(qd=[])))) == "bad_length"


@pytest.mark.parametrize(
    "over",
    [
        {"t": math.nan},
        {"t": math.inf},
        {"q": [0.0] * (N - 1) + [math.nan]},
        {"qd": [-math.inf] + [0.0] * (N - 1)},
    ],
)
def test_non_finite(over: dict[str, Any]) -> None:
    assert reason(dec(pack(sample_map(**over)))) == "non_finite"


def test_wrong_run_and_bad_token() -> None:
    assert reason(dec(pack(sample_map(run="other")))) == "wrong_run"
    assert reason(dec(pack(sample_map(tok="guess")))) == "bad_token"
    assert reason(dec(pack(sample_map()), token="other")) == "bad_token"


def test_future_time() -> None:
    buf = pack(sample_map(t=1.0))
    assert isinstance(dec(buf, now_s=0.99), wire.Sample)  # within the tolerance
    assert reason(dec(buf, now_s=0.9)) == "future_time"
    assert reason(dec(buf, now_s=0.99, future_tolerance_s=0.0)) == "future_time"


def test_inbox_stale_seq_and_counts() -> None:
    inbox = wire.Inbox(run=RUN, token=TOK, n=N, src="master")
    assert isinstance(inbox.receive(pack(sample_map(seq=3))), wire.Sample)
    assert reason(inbox.receive(pack(sample_map(seq=3)))) == "stale_seq"  # duplicate
    assert reason(inbox.receive(pack(sample_map(seq=2)))) == "stale_seq"  # overtaken
    assert isinstance(inbox.receive(pack(sample_map(seq=9))), wire.Sample)
    assert reason(inbox.receive(b"\xc1")) == "not_msgpack"
    assert inbox.newest == {"master": 9}
    assert inbox.accepted == 2
    assert inbox.rejects == {"stale_seq": 2, "not_msgpack": 1}
    # n learnt from the first sample
    learn = wire.Inbox(run=RUN, token=TOK, n=None)
    assert isinstance(
        learn.receive(pack(sample_map(seq=0, q=[0.0] * 2, qd=[0.0] * 2))), wire.Sample
    )
    assert learn.n == 2
    assert reason(learn.receive(pack(sample_map(seq=1)))) == "bad_length"


def test_every_reason_is_reachable() -> None:
    seen = {
        reason(dec(b"\xc1")),
        reason(dec(pack(sample_map(v=9)))),
        reason(dec(pack(sample_map(seq=-1)))),
        reason(dec(pack(sample_map(q=[])))),
        reason(dec(pack(sample_map(t=math.nan)))),
        reason(dec(pack(sample_map(run="x")))),
        reason(dec(pack(sample_map(tok="x")))),
        reason(dec(pack(sample_map(t=5.0)), now_s=0.0)),
    }
    inbox = wire.Inbox(run=RUN, token=TOK, n=N)
    inbox.receive(pack(sample_map()))
    seen.add(reason(inbox.receive(pack(sample_map()))))
    assert seen == set(wire.REJECT_REASONS)


def test_deliver_round_trip_and_rejects() -> None:
    s1 = pack(sample_map(seq=1))
    s2 = pack(sample_map(seq=2, q=[math.nan] * N))
    buf = wire.encode_deliver(
        run=RUN, token=TOK, samples=[(s1, 7, 0.004), (s2, 9, 0.006)], horizon=5
    )
    d = wire.decode_deliver(buf, run=RUN, token=TOK, n=N, src="master")
    assert isinstance(d, wire.Deliver)
    assert d.horizon == 5
    assert [(it.release_tick, it.delay_s) for it in d.items] == [(7, 0.004), (9, 0.006)]
    assert isinstance(d.items[0].sample, wire.Sample) and d.items[0].sample.seq == 1
    assert reason(d.items[1].sample) == "non_finite"  # kept, so the horizon still counts
    assert d.items[0].raw == s1
    wall = wire.encode_deliver(run=RUN, token=TOK, samples=[(s1, None, 0.01)], horizon=None)
    d = wire.decode_deliver(wall, run=RUN, token=TOK, n=N)
    assert isinstance(d, wire.Deliver) and d.horizon is None and d.items[0].release_tick is None
    empty = wire.encode_deliver(run=RUN, token=TOK, samples=[], horizon=-1)
    d = wire.decode_deliver(empty, run=RUN, token=TOK, n=N)
    assert isinstance(d, wire.Deliver) and d.items == () and d.horizon == -1

    def bad(**over: Any) -> str:
        m: dict[str, Any] = {
            "v": 1,
            "kind": "deliver",
            "run": RUN,
            "tok": TOK,
            "samples": [{"sample": s1, "release_tick": 3, "delay_s": 0.001}],
            "horizon": 2,
        }
        m.update(over)
        return reason(wire.decode_deliver(pack(m), run=RUN, token=TOK, n=N))

    assert bad(horizon=-2) == "bad_schema"
    assert bad(horizon=1.5) == "bad_schema"
    assert bad(samples={}) == "bad_schema"
    assert bad(samples=[{"sample": "str", "release_tick": 3, "delay_s": 0.0}]) == "bad_schema"
    assert bad(samples=[{"sample": s1, "release_tick": -3, "delay_s": 0.0}]) == "bad_schema"
    assert bad(samples=[{"sample": s1, "release_tick": 3, "delay_s": -1.0}]) == "bad_schema"
    assert bad(samples=[{"sample": s1, "release_tick": 3, "delay_s": math.nan}]) == "non_finite"
    assert bad(samples=[{"sample": s1, "release_tick": 3}]) == "bad_schema"
    assert bad(kind="sample") == "bad_schema"
    assert bad(tok="x") == "bad_token"
    assert bad(run="x") == "wrong_run"
    assert bad(v=0) == "bad_version"


def test_control_round_trips() -> None:
    kw = {"run": RUN, "token": TOK}
    cases: list[tuple[bytes, object]] = [
        (wire.encode_hello(**kw, role="master", pid=42, host="h"), wire.Hello("master", 42, "h")),
        (wire.encode_stop(**kw, reason="done"), wire.Stop("done")),
        (wire.encode_ping(**kw, t_client_ns=123), wire.Ping(123)),
        (wire.encode_pong(**kw, t_client_ns=1, t_server_ns=-2), wire.Pong(1, -2)),
    ]
    for buf, want in cases:
        assert wire.decode_control(buf, **kw) == want
    start = wire.encode_start(
        **kw,
        t0_ns=10**15,
        dt_s=0.001,
        clock="lockstep",
        seed=3,
        n_ticks=100,
        min_ticks={"master_to_slave": 4, "slave_to_master": 1},
    )
    got = wire.decode_control(start, **kw)
    assert isinstance(got, wire.Start)
    assert (got.t0_ns, got.dt_s, got.clock, got.seed, got.n_ticks) == (
        10**15,
        0.001,
        "lockstep",
        3,
        100,
    )
    assert dict(got.min_ticks) == {"master_to_slave": 4, "slave_to_master": 1}
    rec = wire.NetRecords(
        direction="slave_to_master",
        seq=[1, 2],
        t_send_s=[0.001, 0.002],
        t_recv_s=[0.0011, 0.0021],
        delays_s=[[0.01], []],
        release_tick=[[12], []],
        released_seq=[1],
        lateness_s=[1e-5],
        rejected={"bad_token": 1},
    )
    assert wire.decode_control(wire.encode_netrec(**kw, rec=rec), **kw) == rec
    stats = wire.decode_control(
        wire.encode_netstats(**kw, direction="master_to_slave", stats={"lost": 3}), **kw
    )
    assert stats == wire.NetStats("master_to_slave", {"lost": 3})


def test_control_rejects() -> None:
    kw = {"run": RUN, "token": TOK}

    def ctl(m: dict[str, Any]) -> str:
        base = {"v": 1, "run": RUN, "tok": TOK}
        base.update(m)
        return reason(wire.decode_control(pack(base), **kw))

    assert ctl({"kind": "nope"}) == "bad_schema"
    assert ctl({"kind": "hello", "role": "m", "pid": -1, "host": "h"}) == "bad_schema"
    assert ctl({"kind": "hello", "role": "m", "pid": 1}) == "bad_schema"
    start = {"kind": "start", "t0_ns": 1, "dt_s": 0.001, "clock": "wall", "seed": 1, "n_ticks": 5}
    assert ctl({**start, "min_ticks": {"master_to_slave": 0, "slave_to_master": 1}}) == "bad_schema"
    assert ctl({**start, "min_ticks": {"master_to_slave": 1}}) == "bad_schema"
    good_mt = {"master_to_slave": 1, "slave_to_master": 1}
    assert ctl({**start, "dt_s": 0.0, "min_ticks": good_mt}) == "bad_schema"
    assert ctl({**start, "clock": "fast", "min_ticks": good_mt}) == "bad_schema"
    assert ctl({"kind": "stop", "reason": 5}) == "bad_schema"
    assert ctl({"kind": "netstats", "dir": "sideways", "stats": {}}) == "bad_schema"
    assert reason(wire.decode_control(b"\xc1", **kw)) == "not_msgpack"
    assert reason(wire.decode_control(wire.encode_stop(run="x", token=TOK, reason=""), **kw)) == (
        "wrong_run"
    )


# --- fuzz -----------------------------------------------------------------------------------------
# Three kinds of payload: random bytes, a valid sample with one byte replaced, and a sample map
# perturbed by a seeded generator (keys dropped, added or given values of random types). The last
# is built with `random` from one drawn seed: hypothesis' recursive strategies cost ~16 ms each.

_KEYS = ["v", "kind", "run", "tok", "src", "seq", "t", "q", "qd", "samples", "horizon", "x"]


def _random_value(r: random.Random, depth: int = 0) -> Any:
    k = r.randrange(12 if depth < 2 else 9)
    if k == 0:
        return None
    if k == 1:
        return r.random() < 0.5
    if k == 2:
        return r.choice([0, 1, -1, 2**63 - 1, -(2**63), 2**64 - 1, r.randrange(-1000, 1000)])
    if k == 3:
        return r.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, r.uniform(-10, 10)])
    if k == 4:
        return r.choice(["", "sample", "deliver", "master", "slave", RUN, TOK, "\u00e9\u2603"])
    if k == 5:
        return bytes(r.randrange(256) for _ in range(r.randrange(12)))
    if k == 6:
        return [r.uniform(-1, 1) for _ in range(r.choice([0, N - 1, N, N + 1]))]
    if k == 7:
        return [r.choice([0.0, 1, "a", None, True, math.nan]) for _ in range(N)]
    if k == 8:
        return pack(sample_map())  # a valid sample as bin
    if k == 9:
        return [_random_value(r, depth + 1) for _ in range(r.randrange(4))]
    if k == 10:
        return {r.choice(_KEYS): _random_value(r, depth + 1) for _ in range(r.randrange(4))}
    return [
        {
            "sample": pack(sample_map()),
            "release_tick": _random_value(r, depth + 1),
            "delay_s": _random_value(r, depth + 1),
        }
    ]


def _perturbed(seed: int) -> bytes:
    r = random.Random(seed)
    m: dict[str, Any] = sample_map()
    if r.random() < 0.3:
        m = {
            "v": 1,
            "kind": r.choice(["deliver", "hello", "start", "netrec"]),
            "run": RUN,
            "tok": TOK,
        }
    for _ in range(r.randrange(1, 4)):
        key = r.choice(_KEYS)
        if r.random() < 0.2:
            m.pop(key, None)
        else:
            m[key] = _random_value(r)
    return pack(m)


_mutated = st.tuples(st.integers(0, 190), st.integers(0, 255)).map(
    lambda ib: (lambda b: b[: ib[0]] + bytes([ib[1]]) + b[ib[0] + 1 :])(pack(sample_map()))
)
_payloads = st.one_of(st.binary(max_size=300), _mutated, st.integers(0, 2**32).map(_perturbed))


@settings(
    max_examples=10_000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)
@given(_payloads)
def test_fuzz_decoders_never_raise(buf: bytes) -> None:
    s = dec(buf, now_s=1.0)
    assert isinstance(s, wire.Sample | wire.Reject)
    if isinstance(s, wire.Reject):
        assert s.reason in wire.REJECT_REASONS
    d = wire.decode_deliver(buf, run=RUN, token=TOK, n=N)
    assert isinstance(d, wire.Deliver | wire.Reject)
    c = wire.decode_control(buf, run=RUN, token=TOK)
    assert isinstance(c, wire.Reject) or type(c).__name__ in {
        "Hello",
        "Start",
        "Stop",
        "Ping",
        "Pong",
        "NetRecords",
        "NetStats",
    }
    inbox = wire.Inbox(run=RUN, token=TOK, n=N)
    inbox.receive(buf)


# --- speed ----------------------------------------------------------------------------------------


def _us_per_op(f: Any, n: int = 5000) -> float:
    f()
    t = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t) / n * 1e6


def test_speed_is_fine_for_1khz(capsys: pytest.CaptureFixture[str]) -> None:
    q = np.random.default_rng(0).normal(size=N)
    s = wire.Sample("master", 1, 0.001, q, q)
    buf = s.encode(run=RUN, token=TOK)
    deliver = wire.encode_deliver(run=RUN, token=TOK, samples=[(buf, 3, 0.002)], horizon=2)
    enc = _us_per_op(lambda: s.encode(run=RUN, token=TOK))
    decs = _us_per_op(lambda: dec(buf))
    decd = _us_per_op(lambda: wire.decode_deliver(deliver, run=RUN, token=TOK, n=N, src="master"))
    with capsys.disabled():
        print(f"\nwire: encode {enc:.1f} us, decode {decs:.1f} us, decode_deliver {decd:.1f} us")
    assert enc < 100 and decs < 200 and decd < 400  # 1 kHz needs << 1000 us; catches blunders


def _delivers(rows: int = 5, *, bad_row: int | None = None, t0: float = 0.0) -> bytes:
    q = np.arange(rows * N, dtype=float).reshape(rows, N) * 0.01
    qd = -q
    if bad_row is not None:
        q[bad_row, 1] = np.nan
    return wire.encode_delivers(
        run=RUN, token=TOK, src="master", seq=list(range(10, 10 + rows)),
        t=[t0 + 0.001 * i for i in range(rows)], release_tick=[30 + i for i in range(rows)],
        delay_s=[0.02] * rows, q=q.tobytes(), qd=qd.tobytes(), horizon=10 + rows + 19)


def test_sample_batches_round_trip_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    b = wire.SampleBatcher(run=RUN, token=TOK, src="slave", n=N)
    rows = [(rng.normal(size=N), rng.normal(size=N)) for _ in range(6)]
    for i, (q, qd) in enumerate(rows):
        b.add(40 + i, (40 + i) * 1e-3, q, qd)
    m = wire.decode_uplink(b.encode(), run=RUN, token=TOK, n=N, src="slave")
    assert isinstance(m, wire.SampleBatch) and len(b) == 0
    assert m.seq0 == 40 and len(m) == 6
    for i, s in enumerate(m.samples()):
        assert isinstance(s, wire.Sample)
        assert s.seq == 40 + i and s.t == (40 + i) * 1e-3
        assert s.q.tobytes() == rows[i][0].tobytes() and s.qd.tobytes() == rows[i][1].tobytes()
    b.add(7, 0.007, rows[0][0], rows[0][1])  # one row travels as a plain sample
    one = wire.decode_uplink(b.encode(), run=RUN, token=TOK, n=N, src="slave")
    assert isinstance(one, wire.Sample) and one.seq == 7
    b.add(9, 0.009, rows[0][0], rows[0][1])
    with pytest.raises(ValueError):  # rows of a batch are consecutive
        b.add(11, 0.011, rows[0][0], rows[0][1])


def test_deliver_columns_agree_with_deliver_objects() -> None:
    """The receiver's column fast path keeps every row, value and reject of decode_deliver."""
    cases = [(_delivers(), None), (_delivers(bad_row=2), None),
             (_delivers(t0=5.0), 5.0015)]  # rows 2.. are in the future at now = 5.0015 s
    for buf, now in cases:
        objs = wire.decode_deliver(buf, run=RUN, token=TOK, n=N, src="master", now_s=now,
                                   future_tolerance_s=0.0)
        cols = wire.decode_deliver_columns(buf, run=RUN, token=TOK, n=N, src="master",
                                           now_s=now, future_tolerance_s=0.0)
        assert isinstance(objs, wire.Deliver) and isinstance(cols, wire.DeliverColumns)
        assert cols.horizon == objs.horizon and len(cols) == len(objs.items)
        for i, it in enumerate(objs.items):
            assert cols.release_tick is not None
            assert (cols.release_tick[i], cols.delay_s[i]) == (it.release_tick, it.delay_s)
            if isinstance(it.sample, wire.Reject):
                assert not cols.ok[i] and cols.reason[i] == it.sample.reason
            else:
                assert cols.ok[i] and cols.reason[i] is None
                assert (cols.seq[i], cols.t[i]) == (it.sample.seq, it.sample.t)
                assert cols.q[i].tobytes() == it.sample.q.tobytes()
                assert cols.qd[i].tobytes() == it.sample.qd.tobytes()
    assert cols.reason.count("future_time") == 3  # type: ignore[union-attr]
    assert wire.decode_deliver_columns(_delivers(bad_row=2), run=RUN, token=TOK, n=N,
                                       src="master").reason[2] == "non_finite"  # type: ignore[union-attr]


def test_deliver_columns_reject_what_decode_deliver_rejects() -> None:
    good = msgpack.unpackb(_delivers(), raw=False)
    bad: list[dict[str, Any]] = []
    for key, value in [("seq", [1, 2]), ("t", "x"), ("delay_s", [-1.0] * 5),
                       ("release_tick", [1]), ("q", b"\x00" * 7), ("horizon", -5),
                       ("src", "ghost"), ("extra", 1)]:
        m = dict(good)
        m[key] = value
        bad.append(m)
    for m in bad:
        buf = msgpack.packb(m, use_bin_type=True)
        a = wire.decode_deliver(buf, run=RUN, token=TOK, n=N, src="master")
        b = wire.decode_deliver_columns(buf, run=RUN, token=TOK, n=N, src="master")
        assert isinstance(a, wire.Reject) and isinstance(b, wire.Reject), m
        assert a.reason == b.reason
    single = wire.encode_deliver(run=RUN, token=TOK, samples=[], horizon=3)
    assert isinstance(wire.decode_deliver_columns(single, run=RUN, token=TOK, n=N), wire.Deliver)
