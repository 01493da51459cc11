"""The logging side of a run's recording: ``Recorder`` and, off the control loop,
``AsyncRecorder``.

Every process of a run (master, slave, middleman, launcher) may open its own ``Recorder`` with
the run's ``recording_id``: the viewer merges them into one recording, and
``teleop.recording.viewer.merge_recordings`` makes one file of the per-process files. A recorder
owns its own ``rr.RecordingStream`` (never the global one). Logging takes whole batches (a
flushed telemetry batch, a joined view, one ``netrec`` batch) and uses ``send_columns``;
``AsyncRecorder`` moves that work to a thread behind a bounded queue that drops (and counts)
rather than block a control loop.

Lossless: Rerun's ``Scalars`` are float64 and the ``sim_time`` timeline is integer nanoseconds
(``tick * dt_ns``, exact); every SiteTrace column is stored exactly once
(``teleop.recording.entities`` names where), so ``teleop.recording.reader`` gives back the same
float64 columns and the same trajectory digest.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teleop import __version__
from teleop.lifecycle import need_teardown, steady_heap
from teleop.observe.telemetry import Arr, JointView, SiteTrace
from teleop.recording import entities as ent
from teleop.recording.columns import Columns, concat, json_default, ns
from teleop.recording.network import NetLog, NetPiece
from teleop.recording.sdk import rr
from teleop.recording.series import log_joint, log_site
from teleop.recording.viewer import SPAWN_PORT, ViewerServer, has_display, reachable
from teleop.recording.world import WORLD_RATE_HZ, World

#: ticks gathered before one send_columns per entity: each call costs ~0.2-0.4 ms and each chunk
#: carries its schema (~1.5 KB), so 100-tick batches would cost ~10x more per tick
COALESCE_TICKS = 1000
MAX_LATENCY_S = 0.5  # ... or this long (wall) after the first held batch, for a live viewer
#: With only a file to write (no viewer to keep current), batches are held longer: fewer chunks
#: (~165 chunks/s at the live coalescing above, ~60 entities; ~2 chunks/s at these) cost the
#: Rerun SDK less CPU and memory. Before ``sdk.SDK_ALLOCATOR``, what its allocator kept grew
#: with the chunk rate (a 1 kHz wall run, launcher RSS from t = 60 s: +0.040 MiB/s at a 10 s
#: hold, +0.025 at 30 s; bench/README "Soak"). What a killed (SIGKILL) process loses of its
#: file is at most this much more.
FILE_COALESCE_TICKS = 30_000
FILE_MAX_LATENCY_S = 30.0
#: ... or once this much telemetry is held for one key (a site, the joined view): what the hold
#: costs in memory stays bounded whatever the robot (the planar arm's 464 B per tick and site
#: are 14 MB in 30 s; the iiwa's 1.8 KB would be 54 MB, and is cut at ~9 s)
FILE_HOLD_BYTES = 16 << 20
#: the columns of a held joined view: what ``series.log_joint`` reads (the error norms, V); the
#: view as joined is a copy of every column of both sites
JOINT_COLUMNS = ("q", "qd", "qh", "qhd", "M", "V2")


def _text(obj: Any) -> rr.TextDocument:
    return rr.TextDocument(obj if isinstance(obj, str) else json.dumps(
        obj, indent=1, default=json_default), media_type="text/plain")


def _nbytes(trace: SiteTrace) -> int:
    return int(trace.tick.nbytes + sum(v.nbytes for v in trace.cols.values()))


def _only(trace: SiteTrace, keys: Iterable[str]) -> SiteTrace:
    """The trace with only the columns ``keys`` it has (the arrays shared, not copied)."""
    return SiteTrace(trace.site, trace.n, trace.tick,
                     {k: trace.cols[k] for k in keys if k in trace.cols})


class _Lane:
    """One recording stream and what it holds before it sends: a recorder has one, or two when
    it feeds a viewer and a file (each at its own coalescing: the viewer kept current, the file
    in few chunks, whose footer index the SDK keeps in memory until close)."""

    def __init__(self, rec: rr.RecordingStream, what: str, *, coalesce_ticks: int,
                 max_latency_s: float, hold_bytes: int, world_rate_hz: float,
                 say: Callable[[str], None], net_counts: dict[str, Any]) -> None:
        self.rec = rec
        self.what = what  # "the file" or "the viewer": what a failed flush leaves short
        self.coalesce_ticks = coalesce_ticks
        self.max_latency_s = max_latency_s
        self.hold_bytes = hold_bytes
        self.cols = Columns(rec)
        self.world = World(self.cols, world_rate_hz, say)
        # the lanes share one tally of the records (counted once, on arrival)
        self.net = NetLog(self.cols, counts=net_counts)
        self._pending_site: dict[str, list[tuple[SiteTrace, Arr | None, float]]] = {}
        self._pending_joint: list[tuple[JointView, Any]] = []
        self._pending_net: dict[str, list[tuple[NetPiece, float]]] = {}
        #: per held key (a site, "joint", "net/<direction>"): [since (monotonic s), ticks, bytes]
        self._held: dict[str, list[float]] = {}

    def site(self, trace: SiteTrace, wall: Arr | None, dt: float, plan: Any) -> None:
        self._pending_site.setdefault(trace.site, []).append((trace, wall, dt))
        if self._hold(trace.site, len(trace), _nbytes(trace)):
            self._flush_site(trace.site, plan)

    def joint(self, view: JointView, plan: Any) -> None:
        self._pending_joint.append((view, plan))
        if self._hold("joint", len(view.t), _nbytes(view.master) + _nbytes(view.slave)):
            self._flush_joint()

    def net_piece(self, direction: str, piece: NetPiece, dt: float) -> None:
        """One batch of records as ``NetLog.take`` made it (once, for every lane)."""
        self._pending_net.setdefault(direction, []).append((piece, dt))
        if self._hold(f"net/{direction}", piece.records):
            self._flush_net(direction)

    def flush_held(self, plan: Any) -> None:
        for site in list(self._pending_site):
            self._flush_site(site, plan)
        self._flush_joint()
        for direction in list(self._pending_net):
            self._flush_net(direction)

    def _hold(self, key: str, ticks: int, nbytes: int = 0) -> bool:
        """One more batch held for ``key``: whether its hold is due (``coalesce_ticks`` ticks,
        ``hold_bytes`` or ``max_latency_s`` since its first batch). The flush drops the tally."""
        now = time.monotonic()
        h = self._held.setdefault(key, [now, 0, 0])
        h[1] += ticks
        h[2] += nbytes
        return h[1] >= self.coalesce_ticks or h[2] >= self.hold_bytes or \
            now - h[0] >= self.max_latency_s

    def _flush_site(self, site: str, plan: Any) -> None:
        self._held.pop(site, None)
        held = self._pending_site.pop(site, [])
        if not held:
            return
        trace, wall = concat([t for t, _, _ in held], [w for _, w, _ in held])
        dt = held[0][2]
        log_site(self.cols, trace, dt, wall, plan)
        self.world.log_poses(trace, dt, wall)

    def _flush_net(self, direction: str) -> None:
        self._held.pop(f"net/{direction}", None)
        held = self._pending_net.pop(direction, [])
        if held:
            self.net.log(direction, [r for r, _ in held], held[0][1])

    def _flush_joint(self) -> None:
        self._held.pop("joint", None)
        held, self._pending_joint = self._pending_joint, []
        if not held:
            return
        m, _ = concat([v.master for v, _ in held], [None] * len(held))
        s, _ = concat([v.slave for v, _ in held], [None] * len(held))
        view = JointView(m, s, held[0][0].dt_s, sum(v.missing_ticks for v, _ in held))
        log_joint(self.cols, view, held[-1][1])


class Recorder:
    """One process's view of a run's recording.

    Sinks (any combination): ``save`` a file, ``viewer`` a running viewer's gRPC URL, ``spawn`` a
    native viewer (only where a display exists; otherwise a message and nothing else), ``serve``
    a web viewer on loopback (True) or on the given bind address (its URL is printed and in
    ``web_url``). With no sink the recorder is disabled and every method is a no-op. Batches
    are held before they are sent: for a viewer up to ``COALESCE_TICKS`` / ``MAX_LATENCY_S``,
    for a file alone up to ``FILE_COALESCE_TICKS`` / ``FILE_MAX_LATENCY_S`` / ``hold_bytes``;
    a file beside a viewer has its own stream at the file's coalescing (``_Lane``).
    ``blueprint``: an ``rrb.Blueprint`` (the command line takes it from the ``dashboards``
    package) or the path of an ``.rbl`` file, sent as the default.
    """

    def __init__(self, *, run_id: str | None = None, recording_id: str | None = None,
                 role: str = "main", save: str | Path | None = None, viewer: str | None = None,
                 spawn: bool = False, serve: bool | str = False, blueprint: Any = None,
                 world_rate_hz: float = WORLD_RATE_HZ, write_footer: bool = True,
                 coalesce_ticks: int | None = None, max_latency_s: float | None = None,
                 hold_bytes: int | None = None, out: Any = None) -> None:
        self.run_id = run_id or f"r{int(time.time())}-{uuid.uuid4().hex[:6]}"
        self.recording_id = recording_id or self.run_id
        self.role = role
        self.world_rate_hz = world_rate_hz
        self._out = out if out is not None else sys.stderr
        self.server: ViewerServer | None = None
        self.spawned = False
        self.spawn_skipped = False
        self.save_path = Path(save) if save is not None else None
        self.plan: Any = None
        self.dt_s: float | None = None
        self._lock = threading.Lock()
        self._closed = False

        file_sinks, viewer_sinks = self._sinks(viewer=viewer, spawn=spawn, serve=serve,
                                               write_footer=write_footer)
        self.enabled = bool(file_sinks or viewer_sinks)
        #: a viewer is fed (not only a file): its batches are sent at the live coalescing
        self.live = bool(viewer_sinks)
        self.coalesce_ticks = max(1, int(coalesce_ticks if coalesce_ticks is not None else (
            COALESCE_TICKS if self.live else FILE_COALESCE_TICKS)))
        self.max_latency_s = float(max_latency_s if max_latency_s is not None else (
            MAX_LATENCY_S if self.live else FILE_MAX_LATENCY_S))
        self.hold_bytes = int(hold_bytes if hold_bytes is not None else FILE_HOLD_BYTES)
        #: one stream per coalescing: the viewers', then the file's (only when a viewer is fed
        #: too: at the live coalescing the file's footer index, kept in memory until close,
        #: grew ~74 MiB per 1000 s of a 1 kHz run, bench/README "Soak, session 8").
        #: ``coalesce_ticks`` and ``max_latency_s`` given here set the first lane's.
        self._lanes: list[_Lane] = []
        self._unflushed: list[str] = []
        # only when enabled (a disabled stream warns on every call)
        self.rec: rr.RecordingStream
        if not self.enabled:
            return
        steady_heap()
        bp = None if blueprint is None or isinstance(blueprint, str | Path) else blueprint
        counts: dict[str, Any] = {}
        lanes = [("the viewer", viewer_sinks, self.coalesce_ticks, self.max_latency_s),
                 ("the file", file_sinks, FILE_COALESCE_TICKS if self.live else
                  self.coalesce_ticks, FILE_MAX_LATENCY_S if self.live else self.max_latency_s)]
        try:
            for what, sinks, ticks, latency in lanes:
                if not sinks:
                    continue
                rec = rr.RecordingStream(ent.APPLICATION_ID, recording_id=self.recording_id)
                rec.set_sinks(*sinks, default_blueprint=bp)
                self._lanes.append(_Lane(
                    rec, what, coalesce_ticks=ticks, max_latency_s=latency,
                    hold_bytes=self.hold_bytes, world_rate_hz=world_rate_hz,
                    say=self._say if not self._lanes else lambda _m: None, net_counts=counts))
                if isinstance(blueprint, str | Path):
                    rec.log_file_from_path(Path(blueprint))
                rec.send_recording_name(self.run_id)
        except BaseException:
            # a lane that could not start (a file that cannot be created): nothing is left
            # connected or served behind the error
            for lane in self._lanes:
                with contextlib.suppress(Exception):
                    lane.rec.disconnect()
            if self.server is not None:
                self.server.stop()
            raise
        self.rec = self._lanes[0].rec

    def _sinks(self, *, viewer: str | None, spawn: bool, serve: bool | str,
               write_footer: bool) -> tuple[list[Any], list[Any]]:
        """The file's sink and the viewers' sinks."""
        files: list[Any] = []
        sinks: list[Any] = []
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            files.append(rr.FileSink(str(self.save_path), write_footer=write_footer))
        if viewer:
            # a GrpcSink to nobody blocks set_sinks ~5 s and close ~6 s: probe first
            if reachable(viewer):
                sinks.append(rr.GrpcSink(viewer))
            else:
                self._say(f"rerun: no viewer listening at {viewer}; not streaming to it")
        if spawn:
            if has_display():
                # the default port: a viewer already there (another process of the run) is
                # reused instead of a second one started
                rr.spawn(port=SPAWN_PORT, connect=False, hide_welcome_screen=True)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"))
                self.spawned = True
            else:
                self.spawn_skipped = True
                hint = f"rerun {self.save_path}" if self.save_path else "rerun RUN.rrd"
                where = f" open {self.save_path} later with `{hint}`" \
                    if self.save_path else " use serve=True (web viewer) or save=PATH.rrd"
                self._say(f"rerun: no display (DISPLAY/WAYLAND_DISPLAY unset): not starting a "
                          f"viewer;{where}")
        if serve:
            bind = serve if isinstance(serve, str) else "127.0.0.1"
            self.server = ViewerServer(bind=bind)
            sinks.append(rr.GrpcSink(self.server.grpc_url))
            self._say(f"rerun: web viewer at {self.server.web_url}")
        return files, sinks

    # -- lifecycle --------------------------------------------------------------------------

    @property
    def web_url(self) -> str | None:
        return self.server.web_url if self.server else None

    @property
    def grpc_url(self) -> str | None:
        return self.server.grpc_url if self.server else None

    def _say(self, msg: str) -> None:
        print(msg, file=self._out, flush=True)

    def flush(self, timeout_s: float = 10.0) -> None:
        """Send every held batch and wait for the sinks, within ``timeout_s`` for all; the
        file's first, so that a stalled viewer does not keep the file from its data. Every
        lane is tried; then the first error is raised (``_unflushed`` names what it left
        short)."""
        if not self.enabled:
            return
        deadline = time.monotonic() + timeout_s
        first: Exception | None = None
        self._unflushed = []
        for lane in sorted(self._lanes, key=lambda ln: ln.what != "the file"):
            try:
                with self._lock:
                    lane.flush_held(self.plan)
                lane.rec.flush(timeout_sec=max(0.1, deadline - time.monotonic()))
            except Exception as e:  # noqa: BLE001 - the other lane is still flushed
                self._unflushed.append(lane.what)
                first = first or e
        if first is not None:
            raise first

    def close(self, *, keep_serving: bool = False) -> None:
        """Flush and close the sinks (the file gets its footer). A served viewer is stopped
        unless ``keep_serving`` (then ``self.server`` is the caller's to stop)."""
        if self._closed:
            return
        self._closed = True
        if self.enabled:
            try:
                self.flush()
            except Exception as e:  # noqa: BLE001 - said in one line, never a traceback
                # said, and the process leaves through the interpreter's teardown (no fast
                # exit), where the SDK's own shutdown flushes once more
                short = [str(self.save_path) if w == "the file" and self.save_path else w
                         for w in self._unflushed or ["the recording"]]
                where = f" {' and '.join(short)} may lack its last data"
                self._say(f"rerun: the recording could not be flushed ({type(e).__name__}: "
                          f"{e});{where}")
                need_teardown("recording not flushed")
            for lane in self._lanes:
                lane.rec.disconnect()
        if self.server is not None and not keep_serving:
            self.server.stop()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _dt(self, dt_s: float | None, what: str) -> float:
        dt = float(dt_s if dt_s is not None else (self.dt_s or 0.0))
        if dt <= 0:
            raise ValueError(f"{what}: dt_s unknown (pass it or call log_metadata)")
        return dt

    # -- metadata ---------------------------------------------------------------------------

    def log_event(self, kind: str, tick: int, text: str, *, level: str = "WARN",
                  dt_s: float | None = None) -> None:
        """One event at one tick (e.g. the launcher: a peer lost)."""
        if not self.enabled:
            return
        dt = dt_s or self.dt_s or 1.0
        for lane in self._lanes:
            lane.cols.events(kind, np.array([tick], np.int64), dt, [text], level)

    def log_metadata(self, plan: Any, *, overrides: Mapping[str, Any] | None = None,
                     extra: Mapping[str, Any] | None = None) -> None:
        """Static: how the recording was made (scenario text, overrides, certificate, version,
        run id) and this process. Remembers the plan for bounds and events."""
        self.plan = plan
        self.dt_s = float(plan.dt_s)
        if not self.enabled:
            return
        ls = plan.scenario
        sc = ls.s
        run = {
            "teleop_version": __version__, "rerun_sdk_version": rr.__version__,
            "run_id": self.run_id, "recording_id": self.recording_id,
            "scenario_name": ls.name, "scenario_path": str(ls.path) if ls.path else None,
            "overrides": dict(overrides or {}), "dt_s": float(plan.dt_s),
            "dt_ns": ns(float(plan.dt_s)),
            "n_ticks": int(sc.run.n_ticks), "n": int(plan.n), "robot": plan.robot.name,
            "urdf_path": str(plan.robot.urdf_path), "controller": plan.gains.type,
            "clock": sc.run.clock, "seed": sc.run.seed,
            "dbar": {"master_to_slave": plan.dbar["master"],
                     "slave_to_master": plan.dbar["slave"]},
            "tau_h_max": sc.operator.tau_max_nm, "tau_e_max": sc.environment.tau_max_nm,
        }
        run.update(extra or {})
        for lane in self._lanes:
            lane.rec.log(ent.META_SCENARIO, _text(ls.text), static=True)
            lane.rec.log(ent.META_SCENARIO_EFFECTIVE, _text(sc.model_dump()), static=True)
            lane.rec.log(ent.META_CERTIFICATE, _text(plan.cert.to_dict()), static=True)
            lane.rec.log(ent.META_RUN, _text(run), static=True)
            lane.rec.send_property("teleop", rr.AnyValues(
                version=__version__, run_id=self.run_id, scenario=ls.name,
                controller=plan.gains.type))
        self.log_process()

    def log_process(self, **info: Any) -> None:
        if not self.enabled:
            return
        d = {"role": self.role, "pid": os.getpid(), "host": socket.gethostname(),
             "started_unix_s": time.time(), **info}
        # one line, unlike the other documents (what a reader of an old file also finds)
        doc = rr.TextDocument(json.dumps(d, default=json_default), media_type="text/plain")
        for lane in self._lanes:
            lane.rec.log(ent.meta_process(self.role), doc, static=True)

    def log_summary(self, summary: Mapping[str, Any]) -> None:
        """The live summary (with network and timing, which the telemetry does not carry)."""
        if not self.enabled:
            return
        doc = _text(dict(summary))
        for lane in self._lanes:
            lane.rec.log(ent.META_SUMMARY, doc, static=True)

    def log_world(self, plan: Any, sites: Iterable[str] = ent.SITES) -> None:
        """Both robots and the slave's wall in 3D (``teleop.recording.world``); joint poses
        follow in ``log_site_batch`` at ``world_rate_hz``."""
        if not self.enabled:
            return
        self.plan = self.plan or plan
        for lane in self._lanes:
            lane.world.log_static(plan, sites)

    # -- telemetry, held until coalesce_ticks or max_latency_s ------------------------------

    def log_site_batch(self, trace: SiteTrace, dt_s: float | None = None, *,
                       wall_time_s: Arr | None = None) -> None:
        """One flushed telemetry batch of one site: every column, once, on sim_time/tick
        (wall_time where given: epoch seconds per tick). With a plan (``log_metadata``), also
        the bounds at the batch edges and violation events. Batches are held until
        ``coalesce_ticks`` ticks, ``hold_bytes`` or ``max_latency_s`` have gathered (``flush``
        sends them)."""
        if not self.enabled or len(trace) == 0:
            return
        dt = self._dt(dt_s, "log_site_batch")
        wall = None if wall_time_s is None else np.asarray(wall_time_s)
        with self._lock:
            for lane in self._lanes:
                lane.site(trace, wall, dt, self.plan)

    def log_joint(self, view: JointView, plan: Any = None) -> None:
        """What needs both sites, on the ticks both have (``series.log_joint``). Any tick range
        (a live launcher logs each newly joined range); held like site batches."""
        plan = plan or self.plan
        if not self.enabled or plan is None or len(view.t) == 0:
            return
        view = JointView(_only(view.master, JOINT_COLUMNS), _only(view.slave, JOINT_COLUMNS),
                         view.dt_s, view.missing_ticks)
        with self._lock:
            for lane in self._lanes:
                lane.joint(view, plan)

    def log_net_records(self, direction: str, records: Any, dt_s: float | None = None) -> None:
        """One ``wire.NetRecords`` batch (``teleop.recording.network``), held like site batches
        (the middleman reports ~12 times a second per direction)."""
        if not self.enabled:
            return
        dt = self._dt(dt_s, "log_net_records")
        with self._lock:
            piece = self._lanes[0].net.take(direction, records)
            for lane in self._lanes:
                lane.net_piece(direction, piece, dt)


class AsyncRecorder:
    """A writer thread in front of a ``Recorder``: ``submit`` never blocks; when the bounded
    queue is full the batch is dropped and counted (``dropped``). Errors in the writer are
    counted (``errors``, ``last_error``), never raised into the caller."""

    def __init__(self, recorder: Recorder, *, maxsize: int = 64) -> None:
        self.recorder = recorder
        self._q: queue.Queue[tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]] | None] \
            = queue.Queue(maxsize=maxsize)
        self.submitted = 0
        self.dropped = 0
        self.errors = 0
        self.last_error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="teleop-recorder", daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> bool:
        try:
            self._q.put_nowait((fn, args, kwargs))
        except queue.Full:
            self.dropped += 1
            return False
        self.submitted += 1
        return True

    def log_site_batch(self, trace: SiteTrace, dt_s: float | None = None, *,
                       wall_time_s: Arr | None = None) -> bool:
        return self.submit(self.recorder.log_site_batch, trace, dt_s, wall_time_s=wall_time_s)

    def log_joint(self, view: JointView, plan: Any = None) -> bool:
        return self.submit(self.recorder.log_joint, view, plan)

    def log_net_records(self, direction: str, records: Any, dt_s: float | None = None) -> bool:
        return self.submit(self.recorder.log_net_records, direction, records, dt_s)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                fn, args, kwargs = item
                try:
                    fn(*args, **kwargs)
                except Exception as e:  # the recording is best effort; the run goes on
                    self.errors += 1
                    self.last_error = e
            finally:
                self._q.task_done()

    @property
    def alive(self) -> bool:
        """The writer thread still runs (``close`` ends it)."""
        return self._thread.is_alive()

    def close(self, *, timeout_s: float = 10.0, close_recorder: bool = True,
              keep_serving: bool = False) -> None:
        """Write what is queued (up to ``timeout_s``), stop the thread, close the recorder."""
        deadline = time.monotonic() + timeout_s
        while self._thread.is_alive():
            try:
                self._q.put(None, timeout=0.1)
                break
            except queue.Full:
                if time.monotonic() > deadline:
                    break
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if close_recorder:
            self.recorder.close(keep_serving=keep_serving)

    def __enter__(self) -> AsyncRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
