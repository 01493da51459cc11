"""``teleop.observe.telemetry``: a site's columns (SiteTrace), their wire form, and the joint
view of both sites by tick."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from synthetic import trace

from teleop.observe.telemetry import (
    SCALAR_FIELDS,
    VEC_FIELDS,
    JointView,
    SiteTrace,
    decode_tele,
    encode_tele,
)


def _random(site: str, ticks: range, seed: int = 0) -> SiteTrace:
    rng = np.random.default_rng(seed)
    tr = trace(site, ticks, n=3)
    return SiteTrace(tr.site, tr.n, tr.tick,
                     {k: rng.standard_normal(v.shape) for k, v in tr.cols.items()})


def _same(a: SiteTrace, b: SiteTrace) -> None:
    assert (a.site, a.n) == (b.site, b.n)
    assert np.array_equal(a.tick, b.tick) and a.tick.dtype == np.int64
    assert a.cols.keys() == b.cols.keys()
    for k in a.cols:
        assert a[k].dtype == np.float64 and np.array_equal(a[k], b[k]), k


def test_batch_round_trip_is_bit_exact() -> None:
    tr = _random("slave", range(5, 25))
    back = SiteTrace.from_batch(msgpack.unpackb(msgpack.packb(tr.to_batch()), raw=False))
    _same(back, tr)
    assert back["M"].shape == (20, 3, 3) and back["q"].shape == (20, 3)
    assert back["age_s"].shape == (20,)


def test_slice_and_len() -> None:
    tr = _random("master", range(10))
    s = tr.slice(3, 7)
    assert len(s) == 4 and list(s.tick) == [3, 4, 5, 6]
    assert np.array_equal(s["qd"], tr["qd"][3:7])


def test_concat_sorts_and_keeps_one_copy_of_a_resent_tick() -> None:
    tr = _random("master", range(30))
    resent = SiteTrace("master", 3, tr.tick[10:20].copy(),
                       {k: v[10:20] + 1.0 for k, v in tr.cols.items()})  # a later copy differs
    got = SiteTrace.concat([tr.slice(20, 30), tr.slice(0, 20), resent])
    _same(got, tr)  # in tick order, the first copy of ticks 10-19 kept
    with pytest.raises(ValueError):
        SiteTrace.concat([])


def test_join_keeps_the_ticks_both_have() -> None:
    m = trace("master", range(0, 10), q=[1.0, 0.0])
    s = trace("slave", range(3, 12), q=[0.0, 2.0])
    v = JointView.join(m, s, 0.01)
    assert list(v.master.tick) == list(v.slave.tick) == list(range(3, 10))
    assert v.missing_ticks == 3 + 2  # 0-2 only the master has, 10-11 only the slave
    assert np.allclose(v.t, np.arange(3, 10) * 0.01)
    assert np.allclose(v.error_norm(), np.sqrt(5.0))


def test_tele_round_trip() -> None:
    tr = _random("slave", range(4))
    buf = encode_tele(run="r1", token="tok", site="slave", trace=tr, final={"ticks": 4})
    got = decode_tele(buf, run="r1", token="tok")
    assert got is not None
    site, batch, final = got
    assert site == "slave" and final == {"ticks": 4} and batch is not None
    _same(batch, tr)
    only_final = decode_tele(encode_tele(run="r1", token="tok", site="master",
                                         final={"complete": True}), run="r1", token="tok")
    assert only_final == ("master", None, {"complete": True})


@pytest.mark.parametrize("change", ["run", "token", "version", "kind", "site", "garbage"])
def test_decode_drops_what_is_not_this_runs_telemetry(change: str) -> None:
    buf = encode_tele(run="r1", token="tok", site="master", trace=_random("master", range(2)))
    run, token = "r1", "tok"
    if change == "run":
        run = "r2"
    elif change == "token":
        token = "other"
    elif change in ("version", "kind", "site"):
        obj = msgpack.unpackb(buf, raw=False)
        obj[{"version": "v", "kind": "kind", "site": "site"}[change]] = \
            {"version": 99, "kind": "ctl", "site": "middleman"}[change]
        buf = msgpack.packb(obj, use_bin_type=True)
    else:
        buf = b"\x93not msgpack of ours"
    assert decode_tele(buf, run=run, token=token) is None


def test_field_lists_are_disjoint() -> None:
    """A field is a vector or a scalar, never both (the buffer lays them out apart)."""
    assert not set(VEC_FIELDS) & set(SCALAR_FIELDS)
    assert "M" not in VEC_FIELDS and "M" not in SCALAR_FIELDS
