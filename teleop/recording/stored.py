"""What a new run takes from an old recording: its scenario (``teleop run --from RUN.rrd``) and
its operator's torque (the ``replay`` operator model). Each reads only the chunks it needs."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from teleop.observe.telemetry import Arr
from teleop.recording import entities as ent
from teleop.recording.columns import ns
from teleop.recording.rrd import RecordingError, dt_ns_of, open_rrd, rows_of, sim_ns, text_of


@dataclass(frozen=True)
class StoredScenario:
    """The scenario a recording was made with: the TOML text as loaded, the overrides of its
    command line (``run.duration_s`` ...), and its name and path at the time."""

    text: str
    name: str
    overrides: dict[str, Any]
    path: str | None

    def write(self, folder: str | Path) -> Path:
        """The text as ``<folder>/<name>.toml`` (the name is the scenario's: summaries and
        recordings of the new run say ``demo``, not ``tmpXYZ``)."""
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.name) or "scenario"
        p = Path(folder) / f"{safe}.toml"
        p.write_text(self.text)
        return p


def _meta_texts(path: str | Path, recording_id: str | None = None) -> tuple[dict[str, str], Path]:
    """The static ``/meta`` text documents of a recording (cheap: only those chunks)."""
    reader, store, p = open_rrd(path, recording_id)
    texts: dict[str, str] = {}
    for ch in reader.stream(store=store).filter(content=f"{ent.META}/**", is_static=True):
        t = text_of(ch.to_record_batch())
        if t is not None:
            texts[ch.entity_path] = t
    return texts, p


def stored_scenario(path: str | Path, *, recording_id: str | None = None) -> StoredScenario:
    """The scenario stored in a recording (``/meta/scenario``, ``/meta/run``)."""
    texts, p = _meta_texts(path, recording_id)
    text = texts.get(ent.META_SCENARIO)
    if text is None:
        raise RecordingError(f"{p}: no scenario stored in the recording ({ent.META_SCENARIO}); "
                             f"was it made by `teleop run --save`?")
    try:
        run = json.loads(texts.get(ent.META_RUN, "{}"))
    except ValueError:
        run = {}
    sp = run.get("scenario_path")
    name = run.get("scenario_name") or (Path(sp).stem if sp else "scenario")
    return StoredScenario(text=text, name=str(name), overrides=dict(run.get("overrides") or {}),
                          path=str(sp) if sp else None)


def scenario_text_of(path: str | Path, *, recording_id: str | None = None) -> str:
    """The scenario TOML a recording was made with, exactly as it was loaded."""
    return stored_scenario(path, recording_id=recording_id).text


def operator_trace_of(path: str | Path, *, site: str = "master",
                      recording_id: str | None = None) -> tuple[Arr, Arr]:
    """The operator's torque of a recorded run: ``(t, tau)`` with ``t = tick * dt`` in seconds
    (shape ``(N,)``) and ``tau`` the master's ``tau_ext`` per tick (``(N, n)``, float64,
    exactly as logged: after the operator model's norm clip and release). For the ``replay``
    operator model, which holds each sample from its time on: replayed at the same control rate
    it gives the recorded input tick for tick. ``site="slave"`` gives the environment's torque.
    With ``robot.gravity_error`` set, ``tau_ext`` also holds that error's torque (what the bound
    checks see), so the trace is the operator's torque only where it is 0 (the default).
    """
    reader, store, p = open_rrd(path, recording_id)
    want = ent.site_vector(site, "tau_ext")
    dt_ns, dt_s = 0, 0.0
    ticks: list[Any] = []
    vals: list[Arr] = []
    for ch in reader.stream(store=store).filter(content=[want, ent.META_RUN]):
        rb = ch.to_record_batch()
        if ch.entity_path == ent.META_RUN:
            t = text_of(rb)
            if t is not None:
                run = json.loads(t)
                dt_s = float(run.get("dt_s") or 0.0)
                dt_ns = int(run.get("dt_ns") or ns(dt_s))
            continue
        if ch.is_static or ent.SIM_TIME not in rb.schema.names or \
                "Scalars:scalars" not in rb.schema.names:
            continue
        v = rows_of(rb.column("Scalars:scalars"))
        if v is None:
            continue
        ticks.append(sim_ns(rb))
        vals.append(v)
    if not ticks:
        raise RecordingError(f"{p}: no {want} in the recording (the {site}'s external torque)")
    if len({v.shape[1] for v in vals}) != 1:
        raise RecordingError(f"{p}: {want} changes width within the recording")
    ns_u, first = np.unique(np.concatenate(ticks), return_index=True)
    if dt_ns <= 0:
        dt_ns = dt_ns_of(ns_u)
    tick = ns_u // dt_ns
    # t = tick * dt with the run's own float dt: the very times the site asks the operator at
    times = tick.astype(np.float64) * (dt_s if dt_s > 0 else dt_ns * 1e-9)
    return times, np.ascontiguousarray(np.concatenate(vals)[first], np.float64)
