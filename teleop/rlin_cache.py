"""The certificate's ``r_lin`` (``teleop.theory.linear.r_lin``), cached on disk beside the robot
constants: it is a pure function of the gains and the certificate's inputs, and computing it
costs every run's summary 0.1-1.5 s plus ~0.5 s of importing scipy.optimize (issue 15, start-up).

One JSON file per key under ``$TELEOP_CACHE_DIR/r_lin/`` (default ``~/.cache/teleop/r_lin/``);
the key hashes what ``r_lin`` reads (the pickled gains, the start mass matrices, the delay and
torque bounds) and ``VERSION``. ``prime`` puts a cached value into a certificate before anyone
asks for it (``make_plan``), ``store`` writes the value a run computed (the launchers, after the
summary). A missing, unreadable or read-only cache only costs the computation.
"""

from __future__ import annotations

import hashlib
import json
import math
import pathlib
import pickle
from typing import Any

from teleop.robot.constants import cache_dir as constants_dir
from teleop.robot.constants import store_json
from teleop.theory.certificate import Certificate

#: bump when linear.r_lin changes, so stale numbers are not reused
VERSION = 1


def _file(cert: Certificate) -> pathlib.Path | None:
    src = cert.lin_source
    if src is None:
        return None
    g, x = src
    try:
        blob = pickle.dumps((VERSION, g, x.M0, x.dbar, x.tau_h_max, x.tau_e_max), protocol=4)
    except (pickle.PicklingError, TypeError, AttributeError):
        return None
    return constants_dir().parent / "r_lin" / f"{hashlib.sha256(blob).hexdigest()[:32]}.json"


def prime(cert: Certificate) -> bool:
    """Put the cached r_lin into ``cert`` (True), or leave it to be computed (False)."""
    f = _file(cert)
    if f is None:
        return False
    try:
        d = json.loads(f.read_text())
        r = d["r_lin"]
        at = {str(k): float(v) for k, v in d["at"].items()}
        value = (None if r is None else float(r), at)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    cert.__dict__["_r_lin"] = value  # the cached_property's slot: r_lin, r_lin_at read it
    return True


def store(cert: Certificate) -> None:
    """Write the r_lin that ``cert`` has computed (nothing when it has not, or is cached)."""
    value: Any = cert.__dict__.get("_r_lin")
    f = _file(cert)
    if value is None or f is None or f.exists():
        return
    r, at = value
    if r is not None and not math.isfinite(r):
        return
    store_json(f, {"r_lin": r, "at": dict(at)})
