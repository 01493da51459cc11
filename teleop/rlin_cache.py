"""The certificate's ``r_lin`` (``teleop.theory.linear.r_lin``), cached on disk beside the robot
constants: it is a pure function of the gains and the certificate's inputs, and computing it
costs every run's summary 0.1-1.5 s plus ~0.5 s of importing scipy.optimize (issue 15, start-up).

One JSON file per key under ``$TELEOP_CACHE_DIR/r_lin/`` (default ``~/.cache/teleop/r_lin/``);
the key hashes what ``r_lin`` reads (the pickled gains, the start mass matrices, the delay and
torque bounds) and ``VERSION``. ``prime`` puts a cached value into a certificate before anyone
asks for it (``make_plan``), ``store`` writes the value a run computed (the launchers, after the
summary). A missing, unreadable or read-only cache only costs the computation.

The proxy's exact ZOH rows (``teleop.control.proxy.zoh_rows``: one ``scipy.linalg.expm`` per
joint, and ~0.2-0.6 s of every site's start-up to import scipy.linalg) are cached the same way,
under ``zoh/``, keyed by the gains and dt they depend on and by the numpy and scipy that
computed them, and stored as the exact floats (JSON floats round-trip): ``prime_zoh``
(``make_plan``, in every process that plans a run) reads them into where ``zoh_rows`` looks
first, or on a miss computes and stores them.
"""

from __future__ import annotations

import hashlib
import json
import math
import pathlib
import pickle
from typing import Any

from teleop.control import proxy
from teleop.net.roles import SITES
from teleop.robot.constants import cache_dir as constants_dir
from teleop.robot.constants import compute_once, store_json
from teleop.theory.certificate import Certificate
from teleop.theory.gains import Gains

#: bump when linear.r_lin changes, so stale numbers are not reused
VERSION = 1
#: bump when proxy.zoh_rows changes
ZOH_VERSION = 1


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


def _libraries() -> str:
    """What the rows' floats also depend on: numpy's version and scipy's (read from its
    version.py, 1-2 ms, where importing scipy to ask costs 0.2-0.6 s), so that an upgraded
    scipy computes its own rows instead of reading another version's."""
    import importlib.util

    import numpy as np

    spec = importlib.util.find_spec("scipy")
    try:
        sp = (pathlib.Path(spec.origin).parent / "version.py").read_bytes() \
            if spec is not None and spec.origin else b""
    except OSError:
        sp = b""
    return f"numpy {np.__version__}, scipy {hashlib.sha256(sp).hexdigest()[:16]}"


def _zoh_file(key: proxy.ZohKey) -> pathlib.Path:
    blob = json.dumps([ZOH_VERSION, _libraries(), list(key)]).encode()
    return constants_dir().parent / "zoh" / f"{hashlib.sha256(blob).hexdigest()[:32]}.json"


def prime_zoh(gains: Gains, dt_s: float) -> int:
    """The ZOH rows of both sites' proxies (a ``didi`` controller) where ``proxy.zoh_rows``
    finds them: read from the cache, or (a miss) computed with scipy and stored, so that the
    sites planning after this process read them. Returns how many were read from the cache."""
    if gains.type != "didi":
        return 0
    hits = 0
    for site in SITES:
        inputs = proxy.zoh_inputs(gains, site, dt_s)
        key = proxy.zoh_key(**inputs)
        if key in proxy.known_rows:
            continue
        hits += _zoh_cached(key, inputs)
    return hits


def _zoh_cached(key: proxy.ZohKey, inputs: dict[str, Any]) -> bool:
    """One proxy's rows into ``proxy.known_rows``: read from the cache (True), or computed
    and stored (``compute_once``: the processes of a run that miss at once take turns)."""
    f = _zoh_file(key)
    hit = True

    def compute() -> list[proxy.ZohRow]:
        nonlocal hit
        hit = False
        rows = proxy.zoh_rows(**inputs)  # the miss: scipy.linalg.expm, bit for bit as ever
        store_json(f, {"key": list(key), "rows": [list(r) for r in rows]})
        return rows

    rows = compute_once(f, lambda: _load_zoh(f, key), compute)
    if hit:
        proxy.known_rows[key] = rows
    return hit


def _load_zoh(f: pathlib.Path, key: proxy.ZohKey) -> list[proxy.ZohRow] | None:
    try:
        d = json.loads(f.read_text())
        if tuple(float(x) for x in d["key"]) != key:
            return None  # another key under this name: not believed
        rows = [_row(r) for r in d["rows"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return rows if len(rows) * 5 + 2 == len(key) else None


def _row(r: Any) -> proxy.ZohRow:
    a0, a1, a2, a3, b0, b1, b2, b3 = (float(x) for x in r)
    if not all(math.isfinite(x) for x in (a0, a1, a2, a3, b0, b1, b2, b3)):
        raise ValueError("a row that is not finite")
    return (a0, a1, a2, a3, b0, b1, b2, b3)
