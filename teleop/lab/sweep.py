"""``teleop sweep``: a grid of lockstep runs, one table of results, resumable.

A sweep SPEC is a TOML file::

    base = "../scenarios/demo.toml"     # the scenario every cell starts from (relative to SPEC)
    name = "confinement"                # default: the SPEC file's stem
    title = "..."                       # optional, for the report
    seeds = [1, 2]                      # default: the base scenario's run.seed
    duration_s = 6.0                    # optional: run.duration_s of every cell
    allow_uncertified = false           # run cells whose certificate fails (else: "refused")
    keep_recordings = false             # keep each cell's .rrd in the results folder
    series_rate_hz = 100                # rate of the time series kept for the figures
    timeout_s = 600                     # per cell (default 120 s + 20 x duration)

    [set]                               # dotted scenario keys applied to every cell
    "operator.release_s" = 4.0

    [grid]                              # dotted scenario keys -> values; cells = the product
    "controller.type" = ["didi", "p+d"]
    "network.delay_max_s" = [0.02, 0.05]
    "controller.P,controller.P_hat" = [[5, 10], [10, 20]]   # keys set together (zipped)

    [scale]                             # dotted keys -> factors on the (resolved) base value
    "controller.omega" = [0.5, 1, 2]

    [cells.walk]                        # named variants, crossed with the grid and the seeds
    "network.model" = "walk"
    "network.step_s" = 0.0005
    [cells.constant]
    "network" = { delay_max_s = 0.05, model = "constant" }   # a whole table replaces the base's
    unset = ["operator.path"]           # keys removed from the base (optional)

    [claim]                             # optional: judge the error against the certificate of
    "network.delay_max_s" = 0.05        # these settings instead of the cell's own (a claimed dbar)

    [report]                            # optional: what ``teleop report`` draws (report_cli.py)

Order: base, ``[set]``, the variant, the grid, the scales, then ``duration_s`` and the seed; the
clock is always lockstep. Each cell is the fully validated scenario; its key is a hash of that
scenario (and of the content of every file it names), so a re-run skips the cells whose result is
already in the results folder and a changed cell runs again. File paths (``network.path``,
``operator.path``, ``operator.trace``, a ``robot.urdf`` file) are relative to the file they are
written in (the base scenario or the SPEC); their content travels with the cell, so a cluster
worker needs no shared file system.

Each cell is ``teleop run CELL.toml --quiet --summary-json ... --save ...`` in a fresh folder;
the summary, metrics computed from the recording (fitted decay rates, energies, the error
against the claimed and the paper's bounds) and a down-sampled time series are kept per cell, and
``results.csv`` / ``results.json`` hold one row per cell. Cells run in parallel on this machine
(``--jobs N``) or on a Dask cluster (``--scheduler ADDRESS``).

Results folder::

    sweep.json                 the spec and the list of cells (key, name, parameters)
    results.csv, results.json  one row per cell (flattened summary and metrics)
    cells/<key>/scenario.toml  the cell's effective scenario (runnable with ``teleop run``)
    cells/<key>/result.json    status, summary, metrics, wall time
    cells/<key>/series.npz     time series for the figures
    cells/<key>/recording.rrd  when keep_recordings
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import importlib
import io
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from teleop import __version__
from teleop.errors import ConfigError
from teleop.site.clock import LOCKSTEP_SPIN_ENV

SPEC_KEYS = ("base", "name", "title", "description", "seeds", "duration_s", "allow_uncertified",
             "keep_recordings", "series_rate_hz", "timeout_s", "set", "grid", "scale", "cells",
             "claim", "report")
#: scenario keys that name a file (their content is part of the cell)
FILE_KEYS = ("network.path", "network.master_to_slave.path", "network.slave_to_master.path",
             "operator.path", "operator.trace", "robot.urdf")
RESULT_VERSION = 1
DEFAULT_SERIES_RATE_HZ = 100.0


# --------------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Axis:
    """One grid or scale axis: the keys it sets (several: zipped) and its values."""

    keys: tuple[str, ...]
    values: tuple[Any, ...]
    scale: bool = False

    @property
    def column(self) -> str:
        name = ",".join(self.keys)
        return f"scale:{name}" if self.scale else name


@dataclass(frozen=True)
class Variant:
    name: str
    set: dict[str, Any]
    unset: tuple[str, ...] = ()


@dataclass
class SweepSpec:
    path: Path
    text: str
    name: str
    base: Path
    title: str | None
    description: str | None
    seeds: tuple[int, ...] | None
    duration_s: float | None
    allow_uncertified: bool
    keep_recordings: bool
    series_rate_hz: float
    timeout_s: float | None
    set: dict[str, Any]
    axes: tuple[Axis, ...]
    variants: tuple[Variant, ...]
    claim: dict[str, Any] | None
    report: dict[str, Any] = field(default_factory=dict)


def _flatten_table(t: Mapping[str, Any], where: str) -> dict[str, Any]:
    """``{"a.b": 1}`` and ``{"a": {"b": 1}}`` both mean key ``a.b`` in [set]/[claim]/cells:
    a quoted dotted key is kept as it is; a bare table is a value (a whole table replaced)."""
    out: dict[str, Any] = {}
    for k, v in t.items():
        if not isinstance(k, str) or not k:
            raise ConfigError(f"{where}: bad key {k!r}")
        out[k] = v
    return out


def _rel_value(key: str, value: Any, root: Path) -> Any:
    """A value written in the SPEC under ``key``, with every file path in it (the value itself,
    or inside a table value) made absolute relative to ``root``."""
    if isinstance(value, dict):
        return {k: _rel_value(f"{key}.{k}", v, root) for k, v in value.items()}
    if key in FILE_KEYS and isinstance(value, str) and not _named_robot(key, value) \
            and not Path(value).is_absolute():
        return str((root / value).resolve())
    return value


def _relpaths(values: dict[str, Any], root: Path) -> dict[str, Any]:
    """File keys written in the SPEC are relative to the SPEC's folder."""
    return {k: _rel_value(k, v, root) for k, v in values.items()}


def _named_robot(key: str, value: str) -> bool:
    if key != "robot.urdf":
        return False
    from teleop.robot.arm import SHIPPED

    return value in SHIPPED or not value.endswith(".urdf")


def parse_spec(text: str, path: Path) -> SweepSpec:
    src = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{src}: not valid TOML: {e}") from None
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise ConfigError(f"{src}: unknown key {unknown[0]!r} (known: {', '.join(SPEC_KEYS)})")
    if "base" not in data or not isinstance(data["base"], str):
        raise ConfigError(f"{src}: base: the base scenario path is required (a string)")
    root = path.parent
    base = (root / data["base"]).resolve()
    if not base.is_file():
        raise ConfigError(f"{src}: base: no such scenario file {base}")

    def typed(key: str, kind: type | tuple[type, ...], default: Any) -> Any:
        v = data.get(key, default)
        if v is None:
            return v
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(v, bool) and bool not in kinds) or not isinstance(v, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise ConfigError(f"{src}: {key}: expected {names}, got {v!r}")
        return v

    seeds = data.get("seeds")
    if seeds is not None:
        if isinstance(seeds, int) and not isinstance(seeds, bool):
            seeds = [seeds]
        if (not isinstance(seeds, list) or not seeds
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                           for s in seeds)):
            raise ConfigError(f"{src}: seeds: expected a non-empty list of integers >= 0")
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"{src}: seeds: repeated seed")
    dur = typed("duration_s", (int, float), None)
    if dur is not None and not (dur > 0 and math.isfinite(dur)):
        raise ConfigError(f"{src}: duration_s: must be > 0")
    rate = typed("series_rate_hz", (int, float), DEFAULT_SERIES_RATE_HZ)
    if not rate > 0:
        raise ConfigError(f"{src}: series_rate_hz: must be > 0")
    timeout = typed("timeout_s", (int, float), None)
    set_ = _relpaths(_flatten_table(typed("set", dict, {}), f"{src}: [set]"), root)

    axes: list[Axis] = []
    for table, is_scale in (("grid", False), ("scale", True)):
        for k, vals in typed(table, dict, {}).items():
            keys = tuple(x.strip() for x in k.split(","))
            if not all(keys):
                raise ConfigError(f"{src}: [{table}] {k!r}: empty key")
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"{src}: [{table}] {k!r}: expected a non-empty list of values")
            if len(keys) > 1 and not is_scale:
                for v in vals:
                    if not isinstance(v, list) or len(v) != len(keys):
                        raise ConfigError(
                            f"{src}: [grid] {k!r}: each value must be a list of {len(keys)} "
                            f"(one per key), got {v!r}")
            if is_scale:
                for v in vals:
                    if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                        raise ConfigError(f"{src}: [scale] {k!r}: factors must be numbers > 0, "
                                          f"got {v!r}")
            if not is_scale:
                vals = [_rel_value(keys[0], v, root) if len(keys) == 1 else
                        [_rel_value(k, x, root) for k, x in zip(keys, v, strict=True)]
                        for v in vals]
            axes.append(Axis(keys, tuple(vals), is_scale))
    seen: dict[str, str] = {}
    for ax in axes:
        for key in ax.keys:
            if key in seen:
                raise ConfigError(f"{src}: key {key!r} is on two axes ({seen[key]} and "
                                  f"{ax.column})")
            seen[key] = ax.column

    variants: list[Variant] = []
    cells = typed("cells", dict, {})
    for vname, body in cells.items():
        if not isinstance(body, dict):
            raise ConfigError(f"{src}: [cells.{vname}]: expected a table of dotted keys")
        body = dict(body)
        unset = body.pop("unset", [])
        if not isinstance(unset, list) or not all(isinstance(u, str) for u in unset):
            raise ConfigError(f"{src}: [cells.{vname}] unset: expected a list of dotted keys")
        variants.append(Variant(str(vname), _relpaths(
            _flatten_table(body, f"{src}: [cells.{vname}]"), root), tuple(unset)))
    claim = data.get("claim")
    if claim is not None:
        if not isinstance(claim, dict):
            raise ConfigError(f"{src}: [claim]: expected a table")
        claim = _flatten_table(claim, f"{src}: [claim]")
    report = typed("report", dict, {})
    allow = typed("allow_uncertified", bool, False)
    keep = typed("keep_recordings", bool, False)
    return SweepSpec(
        path=path, text=text, name=typed("name", str, None) or path.stem, base=base,
        title=typed("title", str, None), description=typed("description", str, None),
        seeds=tuple(seeds) if seeds is not None else None,
        duration_s=float(dur) if dur is not None else None, allow_uncertified=allow,
        keep_recordings=keep, series_rate_hz=float(rate),
        timeout_s=float(timeout) if timeout is not None else None, set=set_, axes=tuple(axes),
        variants=tuple(variants), claim=claim, report=report)


def load_spec(path: str | Path) -> SweepSpec:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the sweep spec: {e.strerror or e}") from None
    return parse_spec(text, p.resolve())


# --------------------------------------------------------------------------------------------
# dotted keys on plain data
# --------------------------------------------------------------------------------------------

def get_dotted(d: Mapping[str, Any], key: str, default: Any = None) -> Any:
    node: Any = d
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


def set_dotted(d: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = d
    for p in parts[:-1]:
        nxt = node.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            node[p] = nxt
        node = nxt
    node[parts[-1]] = _copy(value)


def unset_dotted(d: dict[str, Any], key: str) -> None:
    parts = key.split(".")
    node: Any = d
    for p in parts[:-1]:
        node = node.get(p) if isinstance(node, dict) else None
        if node is None:
            return
    if isinstance(node, dict):
        node.pop(parts[-1], None)


def _copy(v: Any) -> Any:
    return json.loads(json.dumps(v))


def _copy_dict(v: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(json.dumps(v))
    return out


def _scaled(value: Any, factor: float, key: str) -> Any:
    if isinstance(value, bool) or value is None:
        raise ConfigError(f"[scale] {key}: the base value {value!r} is not a number")
    if isinstance(value, int | float):
        return float(value) * factor
    if isinstance(value, list):
        return [_scaled(v, factor, key) for v in value]
    if isinstance(value, dict):
        return {k: _scaled(v, factor, key) for k, v in value.items()}
    raise ConfigError(f"[scale] {key}: cannot scale {value!r}")


# --------------------------------------------------------------------------------------------
# TOML out (the effective scenario: tables, numbers, strings, booleans, lists)
# --------------------------------------------------------------------------------------------

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML: non-finite number {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()
                                if x is not None) + " }"
    raise ValueError(f"TOML: cannot write {v!r}")


def to_toml(d: Mapping[str, Any], header: str = "") -> str:
    """A nested dict as TOML; ``None`` values are left out (they mean "default")."""
    lines: list[str] = []
    subs: list[tuple[str, Mapping[str, Any]]] = []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{json.dumps(k) if not k.isidentifier() else k} = {_toml_value(v)}")
    out = ""
    if header and (lines or not subs):
        out += f"[{header}]\n"
    if lines:
        out += "\n".join(lines) + "\n"
    for k, v in subs:
        name = f"{header}.{k}" if header else k
        out += ("\n" if out else "") + to_toml(v, name)
    return out


# --------------------------------------------------------------------------------------------
# cells
# --------------------------------------------------------------------------------------------

@dataclass
class Cell:
    index: int
    name: str
    variant: str | None
    params: dict[str, Any]  # column -> value (grid values, scale factors)
    seed: int
    scenario: dict[str, Any]  # the validated scenario, files as absolute paths
    files: dict[str, Path]  # dotted key -> the file it names
    key: str
    claim: dict[str, Any] | None  # the claim scenario (certificate only), or None
    spec: SweepSpec

    def effective(self) -> dict[str, Any]:
        """Plain columns taken from the effective scenario (whatever set them)."""
        s = self.scenario
        net = s.get("network", {})

        def direction(d: str, k: str) -> Any:
            sub = net.get(d) or {}
            return sub.get(k) if sub.get(k) is not None else net.get(k)

        return {
            "controller.type": get_dotted(s, "controller.type"),
            "dbar_m2s_s": direction("master_to_slave", "delay_max_s"),
            "dbar_s2m_s": direction("slave_to_master", "delay_max_s"),
            "model_m2s": direction("master_to_slave", "model") or "constant",
            "model_s2m": direction("slave_to_master", "model") or "constant",
            "duration_s": get_dotted(s, "run.duration_s"),
            "operator.model": get_dotted(s, "operator.model"),
            "environment.scene": get_dotted(s, "environment.scene"),
        }


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return "[" + ",".join(_fmt_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_fmt_value(x)}" for k, x in v.items()) + "}"
    return str(v)


def _label_value(v: Any) -> str:
    """A value as a cell name shows it (a file path by its file name)."""
    if isinstance(v, list):
        return "[" + ",".join(_label_value(x) for x in v) + "]"
    if isinstance(v, str) and os.sep in v and Path(v).is_absolute():
        return Path(v).name
    return _fmt_value(v)


def _short(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def _file_digest(p: Path) -> str:
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError as e:
        raise ConfigError(f"cannot read {p}: {e.strerror or e}") from None


def cell_key(scenario: Mapping[str, Any], files: Mapping[str, Path],
             claim: Mapping[str, Any] | None = None) -> str:
    """Hash of the effective scenario with every named file replaced by its content's hash
    (and of the claimed certificate's settings, which change the metrics)."""
    s = _copy(scenario)
    for k, p in files.items():
        set_dotted(s, k, "sha256:" + _file_digest(p))
    payload = {"scenario": s, "claim": claim}
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _validate(data: dict[str, Any], where: str) -> dict[str, Any]:
    """Validate as a scenario; return the validated dump (defaults filled, None left out)."""
    from teleop.scenario import validate_scenario

    # with the cross-field network checks (delay cap etc.); paths are absolute by now
    sc = validate_scenario(data, source=where).s
    out: dict[str, Any] = sc.model_dump(mode="json", exclude_none=True)
    return out


def _absolutize(data: dict[str, Any], root: Path) -> None:
    for k in FILE_KEYS:
        v = get_dotted(data, k)
        if isinstance(v, str) and not _named_robot(k, v) and not Path(v).is_absolute():
            set_dotted(data, k, str((root / v).resolve()))


def _files_of(data: Mapping[str, Any]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for k in FILE_KEYS:
        v = get_dotted(data, k)
        if isinstance(v, str) and not _named_robot(k, v):
            out[k] = Path(v)
    return out


def claim_scenario(effective: Mapping[str, Any], claim: Mapping[str, Any],
                   where: str) -> dict[str, Any]:
    """The scenario whose certificate the cell is judged against: the effective one with the
    claim's keys, and the network reduced to its delay bounds (only dbar enters a certificate,
    and the claimed dbar may be below the channel the cell actually runs)."""
    s = _copy(effective)
    for k, v in claim.items():
        set_dotted(s, k, v)
    net = s.get("network", {})
    red: dict[str, Any] = {"delay_max_s": net.get("delay_max_s", 0.05), "model": "constant",
                           "delay_s": 0.0, "margin_s": 0.0}
    for d in ("master_to_slave", "slave_to_master"):
        sub = net.get(d) or {}
        if sub.get("delay_max_s") is not None:
            red[d] = {"delay_max_s": sub["delay_max_s"]}
    s["network"] = red
    for k in ("operator.path", "operator.trace"):
        unset_dotted(s, k)
    if get_dotted(s, "operator.model") == "replay":
        set_dotted(s, "operator.model", "none")
    if get_dotted(s, "operator.reference") == "path":
        set_dotted(s, "operator.reference", "hold")
    return _validate(s, where)


def expand(spec: SweepSpec) -> list[Cell]:
    """Every cell of the spec, in order: variants x grid x scales x seeds."""
    base_text = spec.base.read_text()
    try:
        base = tomllib.loads(base_text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{spec.base}: not valid TOML: {e}") from None
    _absolutize(base, spec.base.parent)
    seeds = spec.seeds if spec.seeds is not None else (int(get_dotted(base, "run.seed", 0)),)
    variants: Sequence[Variant | None] = spec.variants or (None,)
    grid = [a for a in spec.axes if not a.scale]
    scales = [a for a in spec.axes if a.scale]
    shorts = [_short(k) for a in spec.axes for k in a.keys]
    collide = {s for s in shorts if shorts.count(s) > 1}
    cells: list[Cell] = []
    for var in variants:
        for gvals in itertools.product(*(a.values for a in grid)):
            for svals in itertools.product(*(a.values for a in scales)):
                for seed in seeds:
                    data = _copy(base)
                    for k, v in spec.set.items():
                        set_dotted(data, k, v)
                    params: dict[str, Any] = {}
                    label: list[str] = [var.name] if var else []
                    if var is not None:
                        for k in var.unset:
                            unset_dotted(data, k)
                        for k, v in var.set.items():
                            set_dotted(data, k, v)
                    for ax, v in zip(grid, gvals, strict=True):
                        vs = [v] if len(ax.keys) == 1 else list(v)
                        for k, x in zip(ax.keys, vs, strict=True):
                            set_dotted(data, k, x)
                        params[ax.column] = _label_value(v) if isinstance(v, str | list) else v
                        names = ",".join(k if _short(k) in collide else _short(k)
                                         for k in ax.keys)
                        label.append(f"{names}={_label_value(v)}")
                    if spec.duration_s is not None:
                        set_dotted(data, "run.duration_s", spec.duration_s)
                    set_dotted(data, "run.clock", "lockstep")
                    set_dotted(data, "run.seed", int(seed))
                    where = f"{spec.path}: cell {' '.join(label + [f'seed={seed}'])}"
                    if scales:
                        resolved = _validate(data, where)
                        for ax, f in zip(scales, svals, strict=True):
                            for k in ax.keys:
                                cur = get_dotted(resolved, k)
                                if cur is None:
                                    raise ConfigError(f"{where}: [scale] {k}: no such value "
                                                      f"in the scenario")
                                set_dotted(data, k, _scaled(cur, float(f), k))
                            params[ax.column] = f
                            names = ",".join(k if _short(k) in collide else _short(k)
                                             for k in ax.keys)
                            label.append(f"{names}x{_fmt_value(float(f))}")
                    eff = _validate(data, where)
                    files = _files_of(eff)
                    claim = claim_scenario(eff, spec.claim, where + " [claim]") \
                        if spec.claim is not None else None
                    name = " ".join(label + [f"seed={seed}"])
                    cells.append(Cell(len(cells), name, var.name if var else None, params,
                                      int(seed), eff, files, cell_key(eff, files, spec.claim),
                                      claim, spec))
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        same = [c.name for c in cells if c.key == dup]
        raise ConfigError(f"{spec.path}: cells {' and '.join(repr(n) for n in same)} are the "
                          f"same scenario (key {dup})")
    return cells


# --------------------------------------------------------------------------------------------
# running one cell (a function a Dask worker can run: plain data in, plain data out)
# --------------------------------------------------------------------------------------------

def payload_of(cell: Cell) -> dict[str, Any]:
    """What a worker needs, self-contained: the scenario, the content of its files."""
    files = {}
    for i, (k, p) in enumerate(sorted(cell.files.items())):
        files[k] = (f"f{i}_{p.name}", p.read_bytes())
    spec = cell.spec
    dur = float(cell.scenario["run"]["duration_s"])
    return {
        "key": cell.key, "name": cell.name, "scenario": cell.scenario, "files": files,
        "claim": cell.claim, "allow_uncertified": spec.allow_uncertified,
        "keep_recording": spec.keep_recordings, "series_rate_hz": spec.series_rate_hz,
        "timeout_s": spec.timeout_s if spec.timeout_s is not None else 120.0 + 20.0 * dur,
    }


def _place_files(scenario: dict[str, Any], files: Mapping[str, tuple[str, bytes]],
                 folder: Path) -> dict[str, Any]:
    s = _copy_dict(scenario)
    for k, (fname, blob) in files.items():
        p = folder / fname
        p.write_bytes(blob)
        set_dotted(s, k, str(p))
    return s


def run_cell(payload: Mapping[str, Any]) -> dict[str, Any]:
    """Run one cell with ``teleop run`` in a scratch folder; return its result (plain data, the
    series as .npz bytes, the recording as bytes when kept)."""
    t0 = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix=f"teleop-cell-{payload['key']}-"))
    out: dict[str, Any] = {"key": payload["key"], "name": payload["name"],
                           "host": os.uname().nodename, "teleop_version": __version__,
                           "git": _git_state()}
    try:
        sc = _place_files(payload["scenario"], payload["files"], work)
        (work / "scenario.toml").write_text(to_toml(sc))
        claim = None
        if payload.get("claim") is not None:
            claim = _place_files(payload["claim"], payload["files"], work)
            (work / "claim.toml").write_text(to_toml(claim))
        cmd = [sys.executable, "-m", "teleop.cli", "run", "scenario.toml", "--quiet",
               "--summary-json", "summary.json", "--save", "run.rrd"]
        if payload.get("allow_uncertified"):
            cmd.append("--allow-uncertified")
        try:
            env = dict(os.environ)
            spin = payload.get("lockstep_spin_s")
            if spin is not None and LOCKSTEP_SPIN_ENV not in os.environ:
                env[LOCKSTEP_SPIN_ENV] = str(spin)
            p = subprocess.run(cmd, cwd=work, capture_output=True, text=True, env=env,
                               timeout=float(payload["timeout_s"]), stdin=subprocess.DEVNULL)
            rc, err_text = p.returncode, p.stderr
        except subprocess.TimeoutExpired as e:
            rc = -1
            err_text = (e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes)
                        else (e.stderr or "")) + f"\ntimed out after {payload['timeout_s']} s"
        out["returncode"] = rc
        out["stderr_tail"] = "\n".join(
            line for line in err_text.strip().splitlines()[-12:]
            if "pybullet build time" not in line)
        summ = work / "summary.json"
        if summ.is_file():
            out["summary"] = json.loads(summ.read_text())
        if rc == 2 and "--allow-uncertified" in err_text:
            out["status"] = "refused"
        elif "summary" in out and rc in (0, 3):
            complete = out["summary"].get("complete", True) is not False
            out["status"] = "ok" if rc == 0 and complete else "incomplete"
        else:
            out["status"] = "failed"
        rrd = work / "run.rrd"
        if rrd.is_file() and out["status"] in ("ok", "incomplete"):
            try:
                metrics, series = analyse(rrd, work / "claim.toml" if claim else None,
                                          float(payload["series_rate_hz"]))
                out["metrics"] = metrics
                buf = io.BytesIO()
                np.savez_compressed(buf, **series)  # type: ignore[arg-type]
                out["series"] = buf.getvalue()
            except Exception as e:  # a broken recording must not lose the summary
                out["analysis_error"] = f"{type(e).__name__}: {e}"
            if payload.get("keep_recording"):
                out["recording"] = rrd.read_bytes()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out["wall_s"] = time.monotonic() - t0
    return out


# --------------------------------------------------------------------------------------------
# metrics and series from a recording
# --------------------------------------------------------------------------------------------

def _fin(x: float | np.floating[Any] | None) -> float | None:
    if x is None:
        return None
    xf = float(x)
    return xf if math.isfinite(xf) else None


def _fit_rate(t: np.ndarray, y: np.ndarray, floor_rel: float) -> float | None:
    """-slope of a least-squares line through log y, from t[0] until y first drops below
    floor_rel * y[0] (the numerical floor); None without enough points."""
    if len(y) < 3 or not y[0] > 0:
        return None
    below = np.nonzero(~(y > floor_rel * y[0]))[0]
    end = int(below[0]) if len(below) else len(y)
    if end < 3:
        return None
    tt, ly = t[:end], np.log(y[:end])
    slope = np.polyfit(tt - tt[0], ly, 1)[0]
    return _fin(-slope)


def _paper_bounds(cert: Any, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V bound and error envelope with the paper's printed constants (eq. 59-62: p'/4 and
    kappa from the printed conditions)."""
    k = cert.kappa_paper
    if cert.theorem != "2" or not (k > 0) or not (cert.omega > 0):
        inf = np.full(len(t), math.inf)
        return inf, inf
    vb = np.exp(-k * t) * cert.V0 + cert.tau2 / (4 * k * cert.omega)
    return vb, np.sqrt(4.0 / cert.p_prime * vb)


def analyse(rrd: Path, claim_toml: Path | None,
            series_rate_hz: float = DEFAULT_SERIES_RATE_HZ) -> tuple[dict[str, Any],
                                                                      dict[str, np.ndarray]]:
    """Metrics at full rate and a down-sampled series from a cell's recording."""
    from teleop.observe.summary import bound_series, lyapunov_series
    from teleop.plan import make_plan
    from teleop.recording.reader import read_recording
    from teleop.scenario import load_scenario

    data = read_recording(rrd)
    view = data.view()
    plan = data.plan()
    cert = plan.cert
    sc = plan.scenario.s
    t = view.t
    dt = plan.dt_s
    m, s = view.master, view.slave
    err = view.error_norm()
    V = lyapunov_series(view, plan)
    b = bound_series(view, plan)
    vbp, envp = _paper_bounds(cert, t)
    M: dict[str, Any] = {}

    def ratio_max(a: np.ndarray | None, bnd: np.ndarray) -> float | None:
        if a is None or not len(a) or not np.all(np.isfinite(bnd)):
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            return _fin(np.nanmax(a / bnd))

    M["err_over_envelope_max"] = ratio_max(err, b["envelope"])
    M["paper.envelope_ticks"] = int(np.sum(err > envp * (1 + 1e-9) + 1e-12)) \
        if np.all(np.isfinite(envp)) else None
    M["paper.V_over_bound_ticks"] = int(np.sum(V > vbp * (1 + 1e-6) + 1e-12)) \
        if V is not None and np.all(np.isfinite(vbp)) else None
    M["paper.V_max_ratio_to_bound"] = ratio_max(V, vbp)
    M["paper.err_over_envelope_max"] = ratio_max(err, envp)
    M["paper.outside_S_I_ticks"] = int(np.sum(err > cert.r_I_paper * (1 + 1e-9))) \
        if math.isfinite(cert.r_I_paper) else None
    M["paper.kappa"] = _fin(cert.kappa_paper)
    M["sampled_value"] = _fin(max(c.value for c in cert.sampled.values()))
    speed = np.maximum(np.linalg.norm(m["qd"], axis=1), np.linalg.norm(s["qd"], axis=1))
    M["max_speed_rad_s"] = _fin(float(np.nanmax(speed))) if len(speed) else None
    # diverged: a non-finite state, an error past 10 rad, or a speed 20x the declared bound
    M["diverged"] = bool(not np.all(np.isfinite(err)) or not np.all(np.isfinite(speed))
                         or (len(err) and float(np.nanmax(err)) > 10.0)
                         or (len(speed) and float(np.nanmax(speed))
                             > 20.0 * max(plan.vbar.values())))
    env_claim = vb_claim = None
    if claim_toml is not None:
        cp = make_plan(load_scenario(claim_toml))
        cc = cp.cert
        if cc.theorem != "none" and cc.kappa > 0:
            vb_claim = np.exp(-cc.kappa * t) * cc.V0 + cc.tau2 / (4 * cc.kappa * cc.omega)
            env_claim = np.sqrt(cc.envelope_factor * vb_claim)
        M["claim.feasible"] = cc.feasible
        M["claim.feasible_paper"] = cc.feasible_paper
        M["claim.sampled_ok"] = cc.sampled_ok
        M["claim.kappa"] = _fin(cc.kappa)
        M["claim.r_I"] = _fin(cc.r_I)
        M["claim.r_A"] = _fin(cc.r_A)
        M["claim.dbar_m2s_s"] = cp.dbar["master"]
        M["claim.dbar_s2m_s"] = cp.dbar["slave"]
        if env_claim is not None:
            M["claim.envelope_ticks"] = int(np.sum(err > env_claim * (1 + 1e-9) + 1e-12))
            M["claim.outside_S_I_ticks"] = int(np.sum(err > cc.r_I * (1 + 1e-9)))
            M["claim.err_over_envelope_max"] = ratio_max(err, env_claim)
            if vb_claim is not None:
                M["claim.V_over_bound_ticks"] = int(np.sum(V > vb_claim * (1 + 1e-6) + 1e-12)) \
                    if V is not None else None
                M["claim.V_max_ratio_to_bound"] = ratio_max(V, vb_claim)
    # energy: power into each robot from each source, summed over ticks (rectangle rule)
    tau_h, tau_e = m["tau_ext"], s["tau_ext"]
    E_h = float(np.sum(np.einsum("ij,ij->i", tau_h, m["qd"])) * dt)
    E_e = float(np.sum(np.einsum("ij,ij->i", tau_e, s["qd"])) * dt)
    p_ctrl = -(np.einsum("ij,ij->i", m["tau"], m["qd"]) + np.einsum("ij,ij->i", s["tau"],
                                                                       s["qd"]))
    M["energy.operator_in_J"] = _fin(E_h)
    M["energy.environment_in_J"] = _fin(E_e)
    M["energy.controllers_absorbed_J"] = _fin(float(np.sum(p_ctrl) * dt))
    M["torque.tau_m_rms"] = _fin(float(np.sqrt(np.mean(np.sum(m["tau"] ** 2, axis=1)))))
    M["torque.tau_m_max_norm"] = _fin(float(np.max(np.linalg.norm(m["tau"], axis=1))))
    M["torque.tau_s_max_norm"] = _fin(float(np.max(np.linalg.norm(s["tau"], axis=1))))
    # after release: the decay (the input is zero from the release on, in free space)
    rel = sc.operator.release_s
    if rel is not None and rel < t[-1] - 0.5:
        i0 = int(np.searchsorted(t, rel - 1e-12))
        tr = t[i0:]
        M["decay.release_s"] = float(t[i0])
        if V is not None and cert.theorem != "none":
            Vr = V[i0:]
            M["decay.V_at_release"] = _fin(Vr[0])
            M["decay.V_rate_fit"] = _fit_rate(tr, Vr, 1e-6)
            if Vr[0] > 0 and cert.kappa > 0:
                with np.errstate(divide="ignore", invalid="ignore"):
                    guar = Vr / (Vr[0] * np.exp(-cert.kappa * (tr - tr[0])))
                M["decay.V_ratio_to_guarantee_max"] = _fin(np.nanmax(guar))
                # the rate the run shows at its slowest: min over t of -log(V/V_r)/(t - t_r),
                # from 0.2 s after release on (earlier, the ratio is noise over a short time)
                sel = (tr - tr[0]) >= 0.2
                okv = sel & (Vr > 1e-6 * Vr[0])
                if np.any(okv):
                    M["decay.V_rate_min"] = _fin(np.min(-np.log(Vr[okv] / Vr[0])
                                                        / (tr[okv] - tr[0])))
        M["decay.err_at_release"] = _fin(err[i0])
        M["decay.err_rate_fit"] = _fit_rate(tr, err[i0:], 1e-3)
    # ratios to the radii
    e_steady = _steady(err, t, rel)
    M["steady_error"] = _fin(e_steady)
    for nm, r in (("r_A", cert.r_A), ("r_A_paper", cert.r_A_paper), ("r_I", cert.r_I)):
        M[f"ratio.steady_over_{nm}"] = _fin(e_steady / r) if math.isfinite(r) and r > 0 \
            else None
    M["ratio.max_over_r_I"] = _fin(float(np.max(err)) / cert.r_I) \
        if math.isfinite(cert.r_I) and cert.r_I > 0 else None
    # the series, down-sampled (every k-th tick and the last)
    k = max(1, int(round(1.0 / (series_rate_hz * dt))))
    idx = np.unique(np.r_[np.arange(0, len(t), k), len(t) - 1]) if len(t) else np.zeros(0, int)
    ser: dict[str, np.ndarray] = {
        "t": t[idx], "err": err[idx], "envelope": b["envelope"][idx],
        "envelope_paper": envp[idx], "V_bound": b["V_bound"][idx], "V_bound_paper": vbp[idx],
        "q_m": m["q"][idx], "q_s": s["q"][idx], "qd_m": m["qd"][idx], "qd_s": s["qd"][idx],
        "tau_h": tau_h[idx], "tau_e": tau_e[idx], "tau_m": m["tau"][idx], "tau_s": s["tau"][idx],
        "age_m2s": s["age_s"][idx], "age_s2m": m["age_s"][idx],
        "E_ctrl": np.cumsum(p_ctrl)[idx] * dt,
        "E_h": np.cumsum(np.einsum("ij,ij->i", tau_h, m["qd"]))[idx] * dt,
        "saturated": (m["saturated"] + s["saturated"])[idx],
        "radii": np.array([cert.r_I, cert.r_A, cert.r_I_paper, cert.r_A_paper, cert.kappa,
                           cert.kappa_paper], float),
    }
    if V is not None:
        ser["V"] = V[idx]
    if env_claim is not None and vb_claim is not None:
        ser["envelope_claim"] = env_claim[idx]
        ser["V_bound_claim"] = vb_claim[idx]
    return M, ser


def _steady(err: np.ndarray, t: np.ndarray, release: float | None) -> float:
    """Max error over the second before the release (or the run's last second)."""
    if not len(err):
        return math.nan
    end = release if release is not None else float(t[-1]) + 1e-9
    sel = (t >= end - 1.0 - 1e-12) & (t < end - 1e-12)
    return float(np.max(err[sel])) if np.any(sel) else float(err[-1])


# --------------------------------------------------------------------------------------------
# the results folder
# --------------------------------------------------------------------------------------------

def _flatten(prefix: str, d: Any, out: dict[str, Any]) -> None:
    if isinstance(d, dict):
        for k, v in d.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = d


#: summary entries copied into a row (flattened)
SUMMARY_PARTS = ("error", "bounds", "violations", "V", "torque")


def row_of(cell: Cell, result: Mapping[str, Any] | None) -> dict[str, Any]:
    row: dict[str, Any] = {"name": cell.name, "key": cell.key, "variant": cell.variant,
                           "seed": cell.seed}
    for k, v in cell.params.items():
        row[k] = _fmt_value(v) if isinstance(v, list | dict) else v
    row.update(cell.effective())
    if result is None:
        row["status"] = "pending"
        return row
    row["status"] = result.get("status")
    row["wall_s"] = result.get("wall_s")
    g = result.get("git")
    row["code"] = (g["commit"][:10] + ("+changes" if g.get("dirty") else "")) \
        if isinstance(g, dict) and g.get("commit") else None
    summ = result.get("summary") or {}
    for part in SUMMARY_PARTS:
        if part in summ:
            _flatten(part, summ[part], row)
    for d, short in (("master_to_slave", "m2s"), ("slave_to_master", "s2m")):
        dl = (summ.get("delay") or {}).get(d) or {}
        row[f"delay.{short}.max_s"] = dl.get("max_s")
        row[f"delay.{short}.mean_s"] = dl.get("mean_s")
        nw = (summ.get("network") or {}).get(d) or {}
        row[f"network.{short}.lost"] = nw.get("lost")
    row["complete"] = summ.get("complete")
    row["trajectory_digest"] = summ.get("trajectory_digest")
    for k, v in (result.get("metrics") or {}).items():
        row[f"m.{k}"] = v
    if result.get("status") not in ("ok", None):
        row["message"] = (result.get("stderr_tail") or "").strip().splitlines()[-1:] or None
        if isinstance(row["message"], list):
            row["message"] = row["message"][0] if row["message"] else None
    return row


class Results:
    """The results folder of one sweep."""

    def __init__(self, folder: str | Path) -> None:
        self.dir = Path(folder)

    def cell_dir(self, key: str) -> Path:
        return self.dir / "cells" / key

    def result(self, key: str) -> dict[str, Any] | None:
        f = self.cell_dir(key) / "result.json"
        if not f.is_file():
            return None
        try:
            r: dict[str, Any] = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return r

    def done(self, key: str) -> bool:
        r = self.result(key)
        return r is not None and r.get("status") == "ok" and r.get("version") == RESULT_VERSION

    def series(self, key: str) -> dict[str, np.ndarray] | None:
        f = self.cell_dir(key) / "series.npz"
        if not f.is_file():
            return None
        with np.load(f) as z:
            return {k: z[k] for k in z.files}

    def write_cell(self, cell: Cell, res: Mapping[str, Any]) -> dict[str, Any]:
        d = self.cell_dir(cell.key)
        d.mkdir(parents=True, exist_ok=True)
        if "series" in res:
            (d / "series.npz").write_bytes(res["series"])
        if res.get("recording") is not None:
            (d / "recording.rrd").write_bytes(res["recording"])
        keep = {k: v for k, v in res.items() if k not in ("series", "recording")}
        keep.update(version=RESULT_VERSION, params=cell.params, seed=cell.seed,
                    variant=cell.variant, recording="recording.rrd"
                    if res.get("recording") is not None else None)
        tmp = d / "result.json.tmp"
        tmp.write_text(json.dumps(keep, indent=1, default=_json_default))
        tmp.replace(d / "result.json")  # a killed sweep never leaves half a result
        return keep

    def write_scenarios(self, cells: Iterable[Cell]) -> None:
        for c in cells:
            d = self.cell_dir(c.key)
            d.mkdir(parents=True, exist_ok=True)
            (d / "scenario.toml").write_text(f"# sweep {c.spec.name}: {c.name}\n"
                                             + to_toml(c.scenario))

    def write_index(self, spec: SweepSpec, cells: Sequence[Cell]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        idx = {
            "version": RESULT_VERSION, "teleop_version": __version__, "git": _git_state(),
            "name": spec.name,
            "title": spec.title, "description": spec.description,
            "spec_path": str(spec.path), "spec_text": spec.text, "base": str(spec.base),
            "report": spec.report, "claim": spec.claim,
            "axes": [{"keys": list(a.keys), "values": list(a.values), "scale": a.scale,
                      "column": a.column} for a in spec.axes],
            "variants": [v.name for v in spec.variants],
            "cells": [{"key": c.key, "name": c.name, "variant": c.variant, "params": c.params,
                       "seed": c.seed} for c in cells],
        }
        (self.dir / "sweep.json").write_text(json.dumps(idx, indent=1, default=_json_default))

    def write_table(self, cells: Sequence[Cell]) -> list[dict[str, Any]]:
        rows = [row_of(c, self.result(c.key)) for c in cells]
        cols: list[str] = []
        for r in rows:
            for k in r:
                if k not in cols:
                    cols.append(k)
        (self.dir / "results.json").write_text(json.dumps({"columns": cols, "rows": rows},
                                                          indent=1, default=_json_default))
        with (self.dir / "results.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
        return rows


def _git_state() -> dict[str, Any] | None:
    """The commit of the teleop package's checkout and whether it has local changes."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=10)
        return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return None


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON: {type(x).__name__}")


def load_rows(results: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(sweep index, rows) of a results folder (or of its results.json)."""
    p = Path(results)
    folder = p.parent if p.is_file() else p
    try:
        idx = json.loads((folder / "sweep.json").read_text())
        tab = json.loads((folder / "results.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{folder}: not a sweep results folder ({e})") from None
    return idx, list(tab["rows"])


# --------------------------------------------------------------------------------------------
# running a sweep
# --------------------------------------------------------------------------------------------

class _Reporter:
    """Progress on stderr: a bar on a terminal, one line per finished cell otherwise."""

    def __init__(self, total: int, skipped: int, *, quiet: bool) -> None:
        self.total, self.done, self.quiet = total, skipped, quiet
        self.bar: Any = None
        self.t0 = time.monotonic()
        if quiet:
            return
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TimeRemainingColumn(),
                                TextColumn("{task.description}"), console=Console(stderr=True))
            self.bar.start()
            self.task = self.bar.add_task("", total=total, completed=skipped)
        if skipped:
            self._say(f"{skipped} of {total} cells already done: skipped")

    def _say(self, msg: str) -> None:
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.console.print(msg)
        else:
            print(f"teleop sweep: {msg}", file=sys.stderr, flush=True)

    def cell(self, cell: Cell, res: Mapping[str, Any]) -> None:
        self.done += 1
        st = res.get("status")
        e = ((res.get("summary") or {}).get("error") or {}).get("max")
        extra = f"max error {e:.4g} rad" if isinstance(e, float) else \
            (res.get("stderr_tail") or "").strip().splitlines()[-1:] or [""]
        if isinstance(extra, list):
            extra = extra[0][:120]
        msg = f"[{self.done}/{self.total}] {st:<10} {cell.name}  {extra} " \
              f"({res.get('wall_s', 0):.1f} s)"
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done, description=cell.name[:40])
        self._say(msg)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
        if not self.quiet:
            print(f"teleop sweep: {self.done}/{self.total} cells in "
                  f"{time.monotonic() - self.t0:.1f} s", file=sys.stderr)


def _local_executor(jobs: int) -> ProcessPoolExecutor:
    import multiprocessing as mp

    return ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"))


def _run_local(payloads: list[dict[str, Any]], jobs: int,
               on_result: Callable[[dict[str, Any]], None]) -> None:
    if jobs <= 1:
        for p in payloads:
            on_result(run_cell(p))
        return
    with _local_executor(jobs) as ex:
        pending: set[Future[dict[str, Any]]] = set()
        todo = iter(payloads)
        for p in itertools.islice(todo, jobs * 2):
            pending.add(ex.submit(run_cell, p))
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                on_result(f.result())
                nxt = next(todo, None)
                if nxt is not None:
                    pending.add(ex.submit(run_cell, nxt))


def _run_dask(payloads: list[dict[str, Any]], scheduler: str,
              on_result: Callable[[dict[str, Any]], None]) -> None:
    try:
        distributed: Any = importlib.import_module("distributed")
    except ModuleNotFoundError:
        raise ConfigError("--scheduler needs Dask distributed "
                          "(pip install distributed)") from None
    with distributed.Client(scheduler, timeout="30s") as client:
        futs = [client.submit(run_cell, p, key=f"teleop-cell-{p['key']}", pure=False)
                for p in payloads]
        try:
            for fut in distributed.as_completed(futs):
                on_result(fut.result())
        finally:
            for f in futs:
                f.release()


def run_sweep(spec: SweepSpec, out: str | Path, *, jobs: int = 1, scheduler: str | None = None,
              force: bool = False, quiet: bool = False,
              only: Callable[[Cell], bool] | None = None) -> list[dict[str, Any]]:
    """Run every cell not yet done; return the table's rows (one per cell)."""
    cells = expand(spec)
    res = Results(out)
    res.write_index(spec, cells)
    res.write_scenarios(cells)
    chosen = [c for c in cells if only is None or only(c)]
    todo = [c for c in chosen if force or not res.done(c.key)]
    by_key = {c.key: c for c in cells}
    rep = _Reporter(len(chosen), len(chosen) - len(todo), quiet=quiet)
    res.write_table(cells)

    def on_result(r: dict[str, Any]) -> None:
        cell = by_key[r["key"]]
        res.write_cell(cell, r)
        res.write_table(cells)
        rep.cell(cell, r)

    try:
        payloads = [payload_of(c) for c in todo]
        if scheduler or jobs > 1:
            # cells share the host's cores: a lockstep site that polls while it waits would take
            # CPU from the other cells' processes (measured: two concurrent runs at 2.4-2.9x real
            # time each with the poll, 4.3-4.7x without), so it blocks at once
            for p in payloads:
                p["lockstep_spin_s"] = 0.0
        if scheduler:
            _run_dask(payloads, scheduler, on_result)
        else:
            _run_local(payloads, jobs, on_result)
    finally:
        rep.close()
    return res.write_table(cells)


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------

def cmd_sweep(a: argparse.Namespace) -> int:
    spec = load_spec(a.spec)
    out = Path(a.out) if a.out else Path("results") / spec.name
    if a.list:
        cells = expand(spec)
        res = Results(out)
        for c in cells:
            st = (res.result(c.key) or {}).get("status", "pending")
            print(f"{c.key}  {st:<10} {c.name}")
        return 0
    if a.jobs < 1:
        raise ConfigError("--jobs: must be >= 1")
    rows = run_sweep(spec, out, jobs=a.jobs, scheduler=a.scheduler, force=a.force,
                     quiet=a.quiet)
    bad = [r for r in rows if r.get("status") not in ("ok", "incomplete", "refused")]
    if not a.quiet:
        print(f"results: {out / 'results.csv'} ({len(rows)} cells, "
              f"{sum(r.get('status') == 'ok' for r in rows)} ok, "
              f"{sum(r.get('status') == 'refused' for r in rows)} refused, {len(bad)} failed)")
    return 1 if bad else 0


def add_sweep_parser(sub: Any) -> None:
    p = sub.add_parser("sweep", help="run a grid of lockstep experiments (resumable)")
    p.add_argument("spec", help="sweep SPEC.toml")
    p.add_argument("--out", metavar="DIR", help="results folder (default results/<name>)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="cells in parallel here")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cells on a Dask cluster (tcp://HOST:PORT)")
    p.add_argument("--force", action="store_true", help="re-run cells already done")
    p.add_argument("--list", action="store_true", help="list the cells and their status")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_sweep)


def iter_cells(results: str | Path) -> Iterator[tuple[dict[str, Any], dict[str, Any] | None]]:
    """(cell entry of sweep.json, its result.json or None) for every cell of a results folder."""
    folder = Path(results)
    idx = json.loads((folder / "sweep.json").read_text())
    r = Results(folder)
    for c in idx["cells"]:
        yield c, r.result(c["key"])
