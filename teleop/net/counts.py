"""How a direction's messages are counted by what became of their copies: lost, delivered,
duplicated, reordered. One rule for the middleman's totals (``netem.stats.DirectionStats``) and
for the recording, which counts the middleman's per-message records again
(``teleop.recording.network``): two copies of it drifted apart once (arrival against send time)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass
class ReleaseCounts:
    """Messages accounted by their copies' release points (s or ticks, one clock per instance:
    lockstep release ticks, or wall send time + delay, as the middleman schedules them)."""

    lost: int = 0
    delivered: int = 0  # messages with at least one copy
    copies: int = 0  # copies scheduled
    duplicated: int = 0
    reordered: int = 0  # messages released before an earlier one
    _max_release: float = -math.inf

    def decided(self, release_points: Sequence[float]) -> None:
        """Account one message whose copies are released at `release_points` (none: lost)."""
        if not release_points:
            self.lost += 1
            return
        self.delivered += 1
        self.copies += len(release_points)
        if len(release_points) > 1:
            self.duplicated += 1
        if min(release_points) < self._max_release:
            self.reordered += 1
        self._max_release = max(self._max_release, max(release_points))
