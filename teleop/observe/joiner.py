"""The joint view of a live run, as the sites' telemetry batches arrive.

The launcher records what needs both sites (error norms, V against its bound) while the run goes
on; the two sites' batches come in any order and either may run ahead, so the ticks one site has
wait here until the other's arrive.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from teleop.net.roles import Site
from teleop.observe.telemetry import JointView, SiteTrace


class LiveJoiner:
    """Joins site batches as they arrive (any order, either site) into JointViews of the ticks
    both sites have now, for ``Recorder.log_joint`` in a live launcher. Unmatched ticks wait;
    ``unmatched`` counts them (at the end: the ticks only one site has)."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self._held: dict[Site, list[SiteTrace]] = {"master": [], "slave": []}

    def add(self, batch: SiteTrace) -> JointView | None:
        if len(batch) == 0:
            return None
        self._held[batch.site].append(batch)
        if not self._held["master"] or not self._held["slave"]:
            return None
        m = SiteTrace.concat(self._held["master"])
        s = SiteTrace.concat(self._held["slave"])
        view = JointView.join(m, s, self.dt_s)
        if len(view.t) == 0:
            return None
        both = view.master.tick
        self._held["master"] = [_drop(m, both)]
        self._held["slave"] = [_drop(s, both)]
        return JointView(view.master, view.slave, self.dt_s, 0)

    @property
    def unmatched(self) -> int:
        return sum(len(t) for parts in self._held.values() for t in parts)


def _drop(tr: SiteTrace, ticks: npt.NDArray[np.int64]) -> SiteTrace:
    keep = ~np.isin(tr.tick, ticks)
    return SiteTrace(tr.site, tr.n, tr.tick[keep], {k: v[keep] for k, v in tr.cols.items()})
