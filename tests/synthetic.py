"""Synthetic telemetry for the observation room's unit tests: a site's columns at rest, with the
fields a test cares about set by hand (no robot, no network)."""

from __future__ import annotations

from typing import Any

import numpy as np

from teleop.observe.telemetry import SCALAR_FIELDS, VEC_FIELDS, JointView, SiteTrace


def trace(site: Any, ticks: Any, n: int = 2, **cols: Any) -> SiteTrace:
    """A SiteTrace on ``ticks``: zeros, M the identity, and ``cols`` where given (a scalar or
    a vector is broadcast over the ticks)."""
    tick = np.asarray(ticks, np.int64)
    N = len(tick)
    out: dict[str, np.ndarray] = {f: np.zeros((N, n)) for f in VEC_FIELDS}
    out.update({f: np.zeros(N) for f in SCALAR_FIELDS})
    out["M"] = np.broadcast_to(np.eye(n), (N, n, n)).copy()
    for k, v in cols.items():
        out[k] = np.broadcast_to(np.asarray(v, float), out[k].shape).copy()
    return SiteTrace(site, n, tick, out)


def view(N: int, dt_s: float = 1e-3, master: dict[str, Any] | None = None,
         slave: dict[str, Any] | None = None) -> JointView:
    """Both sites on ticks 0..N-1."""
    return JointView.join(trace("master", range(N), **(master or {})),
                          trace("slave", range(N), **(slave or {})), dt_s)
