"""The opt-in lockstep timeline: off by default (records nothing, writes nothing), and what it
writes is what bench/lockstep_timeline.py reads back and joins into the cycle's segments."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from teleop.net import timeline

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def test_off_unless_the_directory_is_set(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(timeline.ENV, raising=False)
    tl = timeline.timeline("master")
    tl.record("flush", "", 19)
    tl.write()
    assert not tl.enabled and tl.events == [] and list(tmp_path.iterdir()) == []


def test_segments_of_a_cycle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bench.lockstep_timeline import segments

    monkeypatch.setenv(timeline.ENV, str(tmp_path))
    us = 1000  # ns
    tls = {n: timeline.timeline(n) for n in ("master", "slave", "netem")}
    # one cycle, both sites alike: take at 0, flush at 900 us, wait at 910 us, the middleman
    # gets the batch at 1000 us and answers at 1100 us, the other site takes it at 1300 us
    for t in (0, 2000):
        for site, d in (("master", "master_to_slave"), ("slave", "slave_to_master")):
            tls[site].events += [(t * us, "take", "", 1), ((t + 900) * us, "flush", "", 19),
                                 ((t + 910) * us, "wait", "", 20)]
            tls["netem"].events += [((t + 1000) * us, "in", d, 0), ((t + 1100) * us, "out", d, 0)]
    for site in ("master", "slave"):  # the delivery of the second cycle's batch
        tls[site].events.append((3300 * us, "take", "", 1))
    for tl in tls.values():
        tl.events.sort()
        tl.write()
    assert timeline.load(tmp_path, "netem")[0] == (1000 * us, "in", "master_to_slave", 0)
    s = segments(str(tmp_path))
    assert set(s["compute a batch"]) == {900.0}
    assert set(s["site -> middleman"]) == {100.0}
    assert set(s["middleman"]) == {100.0}
    assert set(s["middleman -> site"]) == {900.0, 200.0}  # 1100 -> 2000, 3100 -> 3300
    assert set(s["cycle"]) == {2000.0}
    assert set(s["site blocked"]) == {1090.0, 390.0}
