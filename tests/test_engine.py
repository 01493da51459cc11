"""ReleaseBuffer (the sample in use at each tick) and the telemetry row of a tick."""

from __future__ import annotations

import numpy as np
import pytest

from teleop.control.base import Remote
from teleop.observe.telemetry import SCALAR_FIELDS, VEC_FIELDS, TraceBuffer
from teleop.site.engine import Held, ReleaseBuffer


def sample(seq: int) -> Remote:
    return Remote([float(seq)], [0.0])


def initial() -> Held:
    return Held(-1, 0.0, Remote([9.0], [0.0]))


def test_nothing_due_keeps_the_initial_sample() -> None:
    box = ReleaseBuffer(initial())
    assert box.take(0).seq == -1
    box.add(3, 0, 0.0, sample(0))
    assert box.take(2).seq == -1
    assert box.used == 0 and box.pending


def test_fifo_samples_are_used_at_their_release_tick_and_held_until_the_next() -> None:
    box = ReleaseBuffer(initial())
    r0, r1 = sample(0), sample(1)
    box.add(3, 0, 0.0, r0)
    box.add(5, 1, 0.001, r1)
    assert box.take(3).remote is r0
    assert box.take(4).remote is r0  # held, not re-used
    h = box.take(5)
    assert (h.seq, h.t_send_s, h.remote) == (1, 0.001, r1)
    assert (box.used, box.discarded, box.pending) == (2, 0, [])


def test_several_due_at_once_leave_the_newest_in_use() -> None:
    box = ReleaseBuffer(initial())
    for seq in range(3):
        box.add(2, seq, seq * 1e-3, sample(seq))
    box.add(7, 3, 3e-3, sample(3))
    assert box.take(6).seq == 2
    assert (box.used, len(box.pending)) == (3, 1)


def test_an_older_sample_released_after_a_newer_one_is_discarded() -> None:
    box = ReleaseBuffer(initial())
    box.add(2, 5, 5e-3, sample(5))
    box.take(2)
    box.add(3, 4, 4e-3, sample(4))  # reordered by the network: released later, sent earlier
    h = box.take(3)
    assert h.seq == 5 and h.t_send_s == 5e-3  # the send time in use never goes backwards
    assert (box.used, box.discarded) == (1, 1)


def test_out_of_order_release_ticks_are_each_taken_when_due() -> None:
    box = ReleaseBuffer(initial())
    box.add(5, 0, 0.0, sample(0))  # a slow copy ...
    box.add(3, 1, 1e-3, sample(1))  # ... overtaken by a faster one
    assert box.take(3).seq == 1
    assert box.take(5).seq == 1  # seq 0 came out after seq 1: discarded
    assert (box.used, box.discarded, box.pending) == (1, 1, [])


@pytest.mark.parametrize("shuffle", [False, True])
def test_random_streams_keep_the_newest_released_sample(shuffle: bool) -> None:
    """At every tick the sample in use is the newest (by seq) of those released so far, and
    every released sample is counted once, as used or discarded."""
    rng = np.random.default_rng(3 + shuffle)
    box = ReleaseBuffer(initial())
    added: list[tuple[int, int]] = []  # (release tick, seq)
    seq = 0
    for k in range(400):
        for _ in range(rng.integers(0, 3)):
            rt = k + int(rng.integers(0, 30)) if shuffle else k + 10
            box.add(rt, seq, seq * 1e-3, sample(seq))
            added.append((rt, seq))
            seq += 1
        h = box.take(k)
        released = [s for rt, s in added if rt <= k]
        assert h.seq == max(released, default=-1)
        assert box.used + box.discarded == len(released)
        assert h.remote.q == [float(h.seq)] or h.seq == -1


def test_trace_row_holds_every_field_and_the_overrun_is_amended_on_the_last_row() -> None:
    n = 2
    buf = TraceBuffer("master", n, 3)
    vec = [float(i) for i in range(len(VEC_FIELDS) * n + n * n)]
    scal = tuple(float(10 + i) for i in range(len(SCALAR_FIELDS)))
    buf.put(7, vec, scal)
    buf.put(8, [-x for x in vec], scal)
    buf.set_last(8, "overrun", True)
    with pytest.raises(ValueError):
        buf.set_last(7, "overrun", True)  # not the last row: refused, nothing written
    tr = buf.flush()
    assert tr is not None and list(tr.tick) == [7, 8]
    for j, name in enumerate(VEC_FIELDS):
        assert tr[name][0].tolist() == vec[j * n:(j + 1) * n]
    assert tr["M"][0].tolist() == [vec[-4:-2], vec[-2:]]
    assert tr["M"][1, 1, 0] == -vec[-2]
    for j, name in enumerate(SCALAR_FIELDS):
        want = 1.0 if (name == "overrun") else scal[j]
        assert tr[name][0] == scal[j] and tr[name][1] == want
    assert buf.flush() is None and not buf.full
