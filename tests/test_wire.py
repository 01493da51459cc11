"""The envelope and the control messages: round trips, every envelope reject, version 1 refused.

The proxy samples (`samples`, `delivers`) are tested in test_samples.py, their fuzz in
test_wire_fuzz.py.
"""

from __future__ import annotations

from typing import Any

import msgpack
import pytest

from teleop.net import samples, wire

RUN = "run-1"
TOK = "secret"


def pack(m: Any) -> bytes:
    out = msgpack.packb(m, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def reason(x: object) -> str:
    assert isinstance(x, wire.Reject), x
    return x.reason


def stop_map(**over: Any) -> dict[str, Any]:
    m: dict[str, Any] = {"v": wire.WIRE_VERSION, "kind": "stop", "run": RUN, "tok": TOK,
                         "reason": "done"}
    m.update(over)
    return {k: v for k, v in m.items() if v is not _DROP}


_DROP = object()


def ctl(buf: object) -> object:
    return wire.decode_control(buf, run=RUN, token=TOK)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "buf",
    [b"", b"\xc1", b"\x92\x01", pack(stop_map())[:-3], pack(stop_map()) + b"\x00", b"\xff" * 9,
     pack({1: 2})],
    ids=["empty", "reserved-byte", "truncated-array", "truncated-map", "trailing", "junk",
         "int-map-key"],
)
def test_not_msgpack(buf: bytes) -> None:
    assert reason(ctl(buf)) == "not_msgpack"


def test_not_msgpack_other_types() -> None:
    assert reason(ctl("text")) == "not_msgpack"
    assert reason(ctl(None)) == "not_msgpack"


@pytest.mark.parametrize("v", [1, 0, 3, True, "2", 2.0, None, _DROP])
def test_bad_version(v: object) -> None:
    assert reason(ctl(pack(stop_map(v=v)))) == "bad_version"


def test_version_1_messages_are_bad_version_everywhere() -> None:
    """Version 1's four sample formats (and its control messages) are refused by version 2."""
    v1_sample = {"v": 1, "kind": "sample", "run": RUN, "tok": TOK, "src": "master", "seq": 1,
                 "t": 0.0, "q": [0.0] * 2, "qd": [0.0] * 2}
    v1_deliver = {"v": 1, "kind": "deliver", "run": RUN, "tok": TOK,
                  "samples": [{"sample": pack(v1_sample), "release_tick": 3, "delay_s": 0.0}],
                  "horizon": 5}
    v1_samples = {"v": 1, "kind": "samples", "run": RUN, "tok": TOK, "src": "master",
                  "seq0": 1, "t": [0.0], "q": bytes(16), "qd": bytes(16)}
    kw: dict[str, Any] = {"run": RUN, "token": TOK, "n": 2}
    assert reason(samples.decode_samples(pack(v1_sample), **kw)) == "bad_version"
    assert reason(samples.decode_samples(pack(v1_samples), **kw)) == "bad_version"
    assert reason(samples.decode_delivers(pack(v1_deliver), **kw)) == "bad_version"
    assert reason(ctl(pack(stop_map(v=1)))) == "bad_version"
    inbox = samples.Inbox(run=RUN, token=TOK, n=2)
    assert inbox.receive(pack(v1_samples)) == []
    assert inbox.rejects == {"bad_version": 1}  # refused and counted as such


@pytest.mark.parametrize(
    "over",
    [{"kind": 3}, {"run": 5}, {"tok": None}, {"kind": "samples"}, {"kind": "nope"},
     {"extra": 1}, {"reason": _DROP}, {"reason": 5}, {"reason": "x" * 2000}],
)
def test_bad_schema(over: dict[str, Any]) -> None:
    assert reason(ctl(pack(stop_map(**over)))) == "bad_schema"


def test_bad_schema_not_a_map_or_too_large() -> None:
    assert reason(ctl(pack([1, 2, 3]))) == "bad_schema"
    assert reason(ctl(b"\x00" * (wire.MAX_MESSAGE_BYTES + 1))) == "bad_schema"


def test_wrong_run_and_bad_token() -> None:
    assert reason(ctl(pack(stop_map(run="other")))) == "wrong_run"
    assert reason(ctl(pack(stop_map(tok="guess")))) == "bad_token"
    assert reason(wire.decode_control(pack(stop_map()), run=RUN, token="other")) == "bad_token"
    # the run is checked before the token: a wrong run says nothing about the token
    assert reason(ctl(pack(stop_map(run="other", tok="guess")))) == "wrong_run"


def test_control_round_trips() -> None:
    kw = {"run": RUN, "token": TOK}
    cases: list[tuple[bytes, object]] = [
        (wire.encode_hello(**kw, role="master", pid=42, host="h"), wire.Hello("master", 42, "h")),
        (wire.encode_stop(**kw, reason="done"), wire.Stop("done")),
        (wire.encode_diverged(**kw, site="slave", tick=7, reason="non-finite torque"),
         wire.Diverged("slave", 7, "non-finite torque")),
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
        base = {"v": wire.WIRE_VERSION, "run": RUN, "tok": TOK}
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
    div = {"kind": "diverged", "site": "master", "tick": 3, "reason": "r"}
    assert isinstance(wire.decode_control(pack({"v": wire.WIRE_VERSION, "run": RUN,
                                                "tok": TOK, **div}), **kw), wire.Diverged)
    for bad in ({"site": "netem"}, {"site": 1}, {"tick": -1}, {"tick": 2.0}, {"tick": "3"},
                {"tick": True}, {"reason": None}, {"reason": "x" * 1025}, {"extra": 1}):
        assert ctl({**div, **bad}) == "bad_schema", bad
    assert ctl({k: v for k, v in div.items() if k != "tick"}) == "bad_schema"
    # a stop with a divergence's keys is neither
    assert ctl({**div, "kind": "stop"}) == "bad_schema"
    assert ctl({"kind": "netstats", "dir": "sideways", "stats": {}}) == "bad_schema"
    assert reason(wire.decode_control(b"\xc1", **kw)) == "not_msgpack"
    assert reason(wire.decode_control(wire.encode_stop(run="x", token=TOK, reason=""), **kw)) == (
        "wrong_run"
    )
