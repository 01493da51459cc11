"""Fuzz of the two decoders production uses: `decode_samples` (the middleman's uplink) and
`decode_delivers` (the site's downlink), 10,000 cases each, batches of 1 to 9 rows included;
and of `decode_control` on the stop key (`stop` and `diverged`), which every site and the
middleman read, 5,000 cases.

Four kinds of payload: random bytes; a valid message of either kind with one byte replaced; a
valid message with its keys perturbed (dropped, added, or given values of random types: bins
and lists of wrong lengths, NaN, version 1, ...); and valid messages, which must decode to what
was encoded. The perturbed maps are built with `random` from one drawn seed: hypothesis'
recursive strategies cost ~16 ms each. Beyond "never raises", every accepted message is checked
against its own invariants (shapes, row verdicts), so a decoder that let a malformed batch
through would fail here.
"""

from __future__ import annotations

import math
import random
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleop.net import samples, wire

RUN = "run-1"
TOK = "secret"
N = 3
NOW_S = 1.0
TOL_S = 0.05

_KEYS = ["v", "kind", "run", "tok", "src", "seq0", "seq", "t", "q", "qd", "x", "release_tick",
         "delay_s", "horizon"]


def pack(m: Any) -> bytes:
    out = msgpack.packb(m, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def valid_map(r: random.Random, kind: str) -> dict[str, Any]:
    rows = r.randint(1, 9)
    q = np.array([[r.uniform(-2, 2) for _ in range(N)] for _ in range(rows)])
    qd = np.array([[r.uniform(-2, 2) for _ in range(N)] for _ in range(rows)])
    if r.random() < 0.2:  # a bad value in one row
        q[r.randrange(rows), r.randrange(N)] = r.choice([math.nan, math.inf, -math.inf])
    m: dict[str, Any] = {"v": wire.WIRE_VERSION, "kind": kind, "run": RUN, "tok": TOK,
                         "src": "master", "t": [r.uniform(0, 1.1) for _ in range(rows)],
                         "q": q.tobytes(), "qd": qd.tobytes(), "x": {}}
    if r.random() < 0.3:
        m["x"] = {"E": np.array([[r.uniform(-1, 1)] for _ in range(rows)]).tobytes()}
    if kind == "samples":
        m["seq0"] = r.randrange(0, 10_000)
    else:
        m.update(seq=[r.randrange(0, 10_000) for _ in range(rows)],
                 release_tick=None if r.random() < 0.3 else [r.randrange(0, 10_000)
                                                             for _ in range(rows)],
                 delay_s=[r.uniform(0, 0.1) for _ in range(rows)],
                 horizon=None if r.random() < 0.3 else r.randrange(-1, 10_000))
    return m


def _random_value(r: random.Random, depth: int = 0) -> Any:
    k = r.randrange(11 if depth < 2 else 8)
    if k == 0:
        return None
    if k == 1:
        return r.random() < 0.5
    if k == 2:
        return r.choice([0, 1, -1, 2, 2**62, 2**63 - 1, -(2**63), 2**64 - 1,
                         r.randrange(-1000, 1000)])
    if k == 3:
        return r.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, r.uniform(-10, 10)])
    if k == 4:
        return r.choice(["", "samples", "delivers", "sample", "deliver", "master", "slave",
                         RUN, TOK, "\u00e9\u2603"])
    if k == 5:  # a bin column of some length: right, off by a few bytes, or a row more
        return bytes(r.choice([0, 7, 8, 8 * N, 8 * N + 1, 16 * N, r.randrange(200)]))
    if k == 6:
        return [r.uniform(-1, 1) for _ in range(r.choice([0, 1, 2, N, 9, 10]))]
    if k == 7:
        return [r.choice([0.0, 1, -1, "a", None, True, math.nan, 2**63]) for _ in range(3)]
    if k == 8:
        return [_random_value(r, depth + 1) for _ in range(r.randrange(4))]
    if k == 9:
        return {r.choice(_KEYS + ["E", ""]): _random_value(r, depth + 1)
                for _ in range(r.randrange(4))}
    return pack(valid_map(r, r.choice(["samples", "delivers"])))  # a message as a bin


def perturbed(seed: int, kind: str) -> bytes:
    r = random.Random(seed)
    m = valid_map(r, kind)
    for _ in range(r.randrange(1, 4)):
        key = r.choice(_KEYS)
        if r.random() < 0.2:
            m.pop(key, None)
        elif key == "v" and r.random() < 0.5:
            m[key] = 1  # version 1
        else:
            m[key] = _random_value(r)
    return pack(m)


def mutated(seed: int, kind: str) -> bytes:
    r = random.Random(seed)
    b = bytearray(pack(valid_map(r, kind)))
    b[r.randrange(len(b))] = r.randrange(256)
    return bytes(b)


def valid(seed: int, kind: str) -> bytes:
    return pack(valid_map(random.Random(seed), kind))


def payloads(kind: str) -> st.SearchStrategy[tuple[str, bytes]]:
    seeds = st.integers(0, 2**32)
    return st.one_of(
        st.binary(max_size=300).map(lambda b: ("bytes", b)),
        seeds.map(lambda s: ("mutated", mutated(s, kind))),
        seeds.map(lambda s: ("perturbed", perturbed(s, kind))),
        seeds.map(lambda s: ("valid", valid(s, kind))),
    )


FUZZ = settings(max_examples=10_000, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def check_rows(reason: list[wire.RejectReason | None], t: list[float], q: np.ndarray,
               qd: np.ndarray, x: Any, rows: int) -> None:
    assert len(reason) == len(t) == rows
    assert q.shape == qd.shape == (rows, N) and q.dtype == np.float64
    assert all(c.shape[0] == rows and c.shape[1] >= 1 for c in x.values())
    assert all(math.isfinite(v) for v in t)
    for i in range(rows):
        finite = bool(np.isfinite(q[i]).all() and np.isfinite(qd[i]).all()
                      and all(np.isfinite(c[i]).all() for c in x.values()))
        want = None if finite else "non_finite"
        if want is None and t[i] > NOW_S + TOL_S:
            want = "future_time"
        assert reason[i] == want, (i, reason[i], want)


def accepted(what: str, got: object) -> bool:
    """A reject names a known reason, and is never the answer to a valid message."""
    if isinstance(got, wire.Reject):
        assert got.reason in wire.REJECT_REASONS
        assert what != "valid", got
        return False
    return True


@pytest.mark.slow
@FUZZ
@given(payloads("samples"))
def test_fuzz_decode_samples(case: tuple[str, bytes]) -> None:
    what, buf = case
    m = samples.decode_samples(buf, run=RUN, token=TOK, n=N, src="master", now_s=NOW_S,
                               future_tolerance_s=TOL_S)
    if not accepted(what, m):
        return
    assert isinstance(m, samples.SampleBatch)
    assert 1 <= len(m) <= samples.MAX_BATCH_ROWS and 0 <= m.seq0 < wire.MAX_SEQ - len(m)
    check_rows(m.reason, m.t, m.q, m.qd, m.x, len(m))
    if what == "valid":
        obj = msgpack.unpackb(buf)
        assert m.seq0 == obj["seq0"] and m.t == obj["t"] and m.q.tobytes() == obj["q"]
    inbox = samples.Inbox(run=RUN, token=TOK, n=N, src="master")
    verdicts = inbox.admit(m)
    assert verdicts.count(None) == inbox.accepted
    assert sum(inbox.rejects.values()) + inbox.accepted == len(m)


@pytest.mark.slow
@FUZZ
@given(payloads("delivers"))
def test_fuzz_decode_delivers(case: tuple[str, bytes]) -> None:
    what, buf = case
    d = samples.decode_delivers(buf, run=RUN, token=TOK, n=N, src="master", now_s=NOW_S,
                                future_tolerance_s=TOL_S)
    if not accepted(what, d):
        return
    assert isinstance(d, samples.DeliverColumns)
    rows = len(d)
    check_rows(d.reason, d.t, d.q, d.qd, d.x, rows)
    assert d.ok == [r is None for r in d.reason]
    assert len(d.delay_s) == rows and all(v >= 0 and math.isfinite(v) for v in d.delay_s)
    assert d.release_tick is None or len(d.release_tick) == rows
    assert d.horizon is None or d.horizon >= -1
    if what == "valid":
        obj = msgpack.unpackb(buf)
        assert (d.seq, d.horizon, d.release_tick) == (obj["seq"], obj["horizon"],
                                                      obj["release_tick"])


_STOP_KEYS = ["v", "kind", "run", "tok", "site", "tick", "reason"]


def stop_key_map(r: random.Random) -> dict[str, Any]:
    """A valid `diverged` or `stop` message, as a map."""
    m: dict[str, Any] = {"v": wire.WIRE_VERSION, "run": RUN, "tok": TOK}
    if r.random() < 0.7:
        m.update(kind="diverged", site=r.choice(["master", "slave"]),
                 tick=r.randrange(0, 2**40), reason=r.choice(["", "non-finite torque", "x" * 1024]))
    else:
        m.update(kind="stop", reason=r.choice(["", "peer_lost:slave"]))
    return m


def stop_key_payload(seed: int) -> tuple[str, bytes]:
    r = random.Random(seed)
    m = stop_key_map(r)
    what = r.choice(["valid", "perturbed", "mutated"])
    if what == "perturbed":
        for _ in range(r.randrange(1, 4)):
            key = r.choice(_STOP_KEYS)
            if r.random() < 0.2:
                m.pop(key, None)
            else:
                m[key] = r.choice([_random_value(r), "diverged", "stop", "x" * 1025, -1,
                                   2**63, "netem", 7.0])
    b = pack(m)
    if what == "mutated":
        ba = bytearray(b)
        ba[r.randrange(len(ba))] = r.randrange(256)
        b = bytes(ba)
    return what, b


@pytest.mark.slow
@settings(max_examples=5_000, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32).map(stop_key_payload))
def test_fuzz_decode_control_on_the_stop_key(case: tuple[str, bytes]) -> None:
    """Whatever arrives on the stop key decodes to a well-formed Stop or Diverged, or to a
    known reject; a valid one decodes to what was encoded."""
    what, buf = case
    m = wire.decode_control(buf, run=RUN, token=TOK)
    if not accepted(what, m):
        return
    if isinstance(m, wire.Diverged):
        assert m.site in ("master", "slave") and type(m.tick) is int and 0 <= m.tick < 2**63
        assert type(m.reason) is str and len(m.reason) <= 1024
    elif not isinstance(m, wire.Stop):  # a perturbed kind can name another control message
        assert what != "valid" and isinstance(m, wire.Control), m
    if what == "valid":
        obj = msgpack.unpackb(buf)
        if obj["kind"] == "diverged":
            assert m == wire.Diverged(obj["site"], obj["tick"], obj["reason"])
        else:
            assert m == wire.Stop(obj["reason"] or "")
