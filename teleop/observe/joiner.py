"""The joint view of a live run, as the sites' telemetry batches arrive.

The observer summarizes and records what needs both sites (error norms, V against its bound)
while the run goes on; the two sites' batches come in any order and either may run ahead, so the
ticks one site has wait here until the other's arrive. Each site's own batches come in tick order
(one publisher, a reliable channel), so a tick one site holds below the newest tick the other has
sent will never be matched: it is counted (``unmatched``) and dropped, and what waits here is
bounded by how far one site runs ahead of the other, never by the run's length. A site that runs
more than ``MAX_AHEAD_S`` ahead (the other frozen) has its oldest waiting ticks counted and dropped
too.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from teleop.net.roles import Site, other
from teleop.observe.telemetry import JointView, SiteTrace

#: the longest a tick waits for the other site's (simulated seconds of ticks)
MAX_AHEAD_S = 60.0


class LiveJoiner:
    """Joins site batches as they arrive (any order, either site) into JointViews of the ticks
    both sites have now, in increasing tick order. ``unmatched`` counts the ticks only one site
    has (waiting now, or dropped: one the other site has passed, or one that waited too long);
    ``late`` the ticks that arrived after the joined view had passed them (a batch re-sent)."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self._held: dict[Site, list[SiteTrace]] = {"master": [], "slave": []}
        self._newest: dict[Site, int] = {"master": -1, "slave": -1}  # newest tick received
        self._joined = -1  # newest tick joined
        self._dropped = 0
        self.late = 0  # ticks that came after the joined view had passed them (a batch re-sent)
        self._max_held = max(1, int(round(MAX_AHEAD_S / dt_s)))

    def add(self, batch: SiteTrace) -> JointView | None:
        if len(batch) == 0:
            return None
        site = batch.site
        fresh = batch.tick > self._joined
        if not fresh.all():  # re-sent (or late): the joined view has passed it
            self.late += int(np.sum(~fresh))
            batch = _keep(batch, fresh)
            if len(batch) == 0:
                return None
        self._newest[site] = max(self._newest[site], int(batch.tick[-1]))
        self._held[site].append(batch)
        view = None
        if self._held["master"] and self._held["slave"]:
            m = SiteTrace.concat(self._held["master"])
            s = SiteTrace.concat(self._held["slave"])
            joined = JointView.join(m, s, self.dt_s)
            if len(joined.t):
                both = joined.master.tick
                self._joined = int(both[-1])
                m, s = _keep(m, ~np.isin(m.tick, both)), _keep(s, ~np.isin(s.tick, both))
                view = JointView(joined.master, joined.slave, self.dt_s, 0)
            self._held = {"master": [m], "slave": [s]}
        for st in ("master", "slave"):
            self._prune(st)
        return view

    def _prune(self, site: Site) -> None:
        parts = [p for p in self._held[site] if len(p)]
        if not parts:
            self._held[site] = []
            return
        tr = SiteTrace.concat(parts) if len(parts) > 1 else parts[0]
        # below the newest tick the other site sent, or below the last joined: never matched
        keep = (tr.tick > self._newest[other(site)]) & (tr.tick > self._joined)
        if len(tr) - int(np.sum(keep)) > 0 or len(tr) > self._max_held:
            if int(np.sum(keep)) > self._max_held:
                keep &= np.cumsum(keep[::-1])[::-1] <= self._max_held  # the newest ones
            self._dropped += len(tr) - int(np.sum(keep))
            tr = _keep(tr, keep)
        self._held[site] = [tr] if len(tr) else []

    @property
    def unmatched(self) -> int:
        return self._dropped + sum(len(t) for parts in self._held.values() for t in parts)

    @property
    def held(self) -> int:
        """Ticks waiting for the other site's."""
        return sum(len(t) for parts in self._held.values() for t in parts)


def _keep(tr: SiteTrace, keep: npt.NDArray[np.bool_]) -> SiteTrace:
    return SiteTrace(tr.site, tr.n, tr.tick[keep], {k: v[keep] for k, v in tr.cols.items()})
