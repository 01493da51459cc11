"""Opening a ``.rrd`` and reading its chunks' columns: what the reader and the stored-run
helpers share (``rerun.chunk.RrdReader``, FACTS: ``rerun.dataframe`` is gone in 0.41)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from teleop.errors import ConfigError
from teleop.observe.telemetry import Arr
from teleop.recording import entities as ent
from teleop.recording.sdk import RrdReader, pa


class RecordingError(ConfigError, ValueError):
    """A file that is not a recording, or lacks what was asked of it (a ConfigError for the
    command line, a ValueError for callers that caught the reader's errors as such)."""


def open_rrd(path: str | Path, recording_id: str | None = None) -> tuple[Any, Any, Path]:
    """``(reader, store, path)``: the file's reader and the recording asked for (the first one
    where ``recording_id`` is None)."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such recording")
    try:
        reader = RrdReader(p)
        recs = reader.recordings()
    except Exception as e:  # not an .rrd
        raise RecordingError(f"{p}: not a Rerun recording ({e})") from None
    if not recs:
        raise RecordingError(f"{p}: no recording in the file")
    if recording_id is None:
        return reader, recs[0], p
    for r in recs:
        if r.recording_id == recording_id:
            return reader, r, p
    raise RecordingError(f"{p}: no recording {recording_id!r} "
                         f"(has {', '.join(r.recording_id for r in recs)})")


def list_values(col: Any) -> tuple[Arr, npt.NDArray[np.int64]]:
    """A list<double> arrow column -> (flat float64 values, per-row lengths)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    offsets = np.asarray(col.offsets.to_numpy(zero_copy_only=False), np.int64)
    flat = col.flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, np.float64), np.diff(offsets)


def rows_of(col: Any) -> Arr | None:
    """A list<double> column whose rows all have one width -> ``(rows, width)``; else None."""
    flat, lens = list_values(col)
    if len(lens) == 0 or not np.all(lens == lens[0]):
        return None
    return flat.reshape(len(lens), int(lens[0]))


def sim_ns(rb: Any) -> npt.NDArray[np.int64]:
    """The ``sim_time`` of each row of a record batch, in integer nanoseconds."""
    return np.asarray(rb.column(ent.SIM_TIME).to_numpy(zero_copy_only=False)
                      .astype("timedelta64[ns]").astype(np.int64), np.int64)


def text_of(rb: Any) -> str | None:
    """The last TextDocument of a record batch, if any."""
    if "TextDocument:text" not in rb.schema.names:
        return None
    v = rb.column("TextDocument:text").to_pylist()
    if not v or not v[-1]:
        return None
    return str(v[-1][0])


def dt_ns_of(every_ns: npt.NDArray[np.int64]) -> int:
    """Without the run's info: the largest step that every time stamp is a multiple of."""
    pos = every_ns[every_ns > 0]
    return int(np.gcd.reduce(pos)) if len(pos) else 1
