"""Rerun recordings of a run: the logging side (``Recorder``, ``AsyncRecorder``) and the reading
side (``read_recording``), so that a run's summary can be recomputed from its ``.rrd`` alone.

Every process of a run (master, slave, middleman, launcher) may open its own ``Recorder`` with
the run's ``recording_id``: the viewer merges them into one recording, and ``merge_recordings``
makes one file of the per-process files. A recorder owns its own ``rr.RecordingStream`` (never
the global one). Logging takes whole batches (a flushed telemetry batch, a joined view, one
``netrec`` batch) and uses ``send_columns``; ``AsyncRecorder`` moves that work to a thread behind
a bounded queue that drops (and counts) rather than block a control loop.

Lossless: Rerun's ``Scalars`` are float64 and the ``sim_time`` timeline is integer nanoseconds
(``tick * dt_ns``, exact), with the integer ``tick`` timeline alongside; every SiteTrace column is
stored exactly once (``teleop.recording.entities`` names where), so ``read_recording`` gives
back the same
float64 columns and the same trajectory digest.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa  # type: ignore[import-untyped]
import rerun as rr

from teleop import __version__
from teleop.errors import ConfigError
from teleop.observe.telemetry import SCALAR_FIELDS, VEC_FIELDS, Arr, JointView, SiteTrace
from teleop.recording import entities as ent
from teleop.robot.geometry import quat_x_to

#: 3D joint poses per second of simulated time (the plots get every tick)
WORLD_RATE_HZ = 50.0
#: where the two robots stand in the 3D view (m along y), so that their reaches do not overlap
WORLD_OFFSET_M: dict[str, tuple[float, float, float]] = {
    "master": (0.0, 2.25, 0.0), "slave": (0.0, -2.25, 0.0)}
#: drawn size of the slave's wall / soft object (the physics box in slave_site is larger)
WALL_DRAW_HALF_THICKNESS_M = 0.05
WALL_DRAW_HALF_SIZE_M = (1.5, 0.5)  # in the wall plane: along y, along z
ROBOT_LABEL_HEIGHT_M = 0.3  # the "master" / "slave" label above each base
#: ticks gathered before one send_columns per entity: each call costs ~0.2-0.4 ms and each chunk
#: carries its schema (~1.5 KB), so 100-tick batches would cost ~10x more per tick
COALESCE_TICKS = 1000
MAX_LATENCY_S = 0.5  # ... or this long (wall) after the first held batch, for a live viewer
SERVER_MEMORY_LIMIT = "256MiB"  # what a served viewer keeps for late viewers (FACTS)
SERVER_START_TIMEOUT_S = 15.0
SPAWN_PORT = 9876  # rerun's default viewer port

# fields of SiteTrace stored under /data (AnyValues, not plotted)
_DATA_FIELDS = ("M", "V2")

_COLORS = {
    "master": [(31, 119, 180), (174, 199, 232), (23, 190, 207), (158, 218, 229),
               (44, 160, 44), (152, 223, 138), (188, 189, 34)],
    "slave": [(255, 127, 14), (255, 187, 120), (214, 39, 40), (255, 152, 150),
              (148, 103, 189), (197, 176, 213), (140, 86, 75)],
}
_BOUND = (200, 60, 60)
_PAPER = (150, 150, 150)
_BAND_I = (60, 160, 60)
_BAND_A = (40, 110, 200)
#: primitive shapes of a URDF's visuals (component prefix -> archetype)
_SHAPES: dict[str, Any] = {"Boxes3D": rr.Boxes3D, "Cylinders3D": rr.Cylinders3D,
                           "Ellipsoids3D": rr.Ellipsoids3D, "Capsules3D": rr.Capsules3D}


def has_display() -> bool:
    """A native viewer can open here (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def dashboard_blueprint(name: str = ent.DEFAULT_DASHBOARD) -> Any:
    """A dashboard's ``rrb.Blueprint`` from the dashboards package, for a live recording's
    default blueprint; None where that package is not installed (a site-only install)."""
    try:
        import dashboards
    except ImportError:
        return None
    return dashboards.blueprint(name)


def rerun_cli_path() -> Path:
    """The real ``rerun`` binary of the rerun_cli package (the ``rerun`` on PATH is a Python
    wrapper that starts it as a child, FACTS)."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return Path(env)
    try:
        import rerun_cli  # type: ignore[import-untyped]

        p = Path(rerun_cli.__file__).parent / "rerun"
        if p.is_file():
            return p
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found:
        return Path(found)
    raise FileNotFoundError("the rerun CLI binary (package rerun-cli / rerun-sdk) is not installed")


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def _reachable(url: str, timeout_s: float = 0.5) -> bool:
    """Something accepts TCP connections at a ``rerun+http://host:port/proxy`` URL."""
    u = urllib.parse.urlparse(url)
    port = u.port or (443 if u.scheme.endswith("https") else 9876)
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _wait_port(host: str, port: int, timeout_s: float, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the rerun viewer server exited with {proc.returncode}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"the rerun viewer server did not listen on {host}:{port} "
                       f"within {timeout_s:.0f} s")


class ViewerServer:
    """``rerun --serve-web`` bound to one address (loopback by default): a gRPC proxy that
    loggers connect to and a web viewer page. Headless-safe; stop it with ``stop()``."""

    def __init__(self, *, bind: str = "127.0.0.1", grpc_port: int | None = None,
                 web_port: int | None = None, memory_limit: str = SERVER_MEMORY_LIMIT,
                 log_path: Path | None = None) -> None:
        self.bind = bind
        host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
        self.host = host
        self.grpc_port = grpc_port or free_port(host)
        self.web_port = web_port or free_port(host)
        argv = [str(rerun_cli_path()), "--serve-web", "--bind", bind,
                "--port", str(self.grpc_port), "--web-viewer-port", str(self.web_port),
                "--server-memory-limit", memory_limit]
        out: Any = log_path.open("wb") if log_path else subprocess.DEVNULL
        self._log = out if log_path else None
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        try:
            _wait_port(host, self.grpc_port, SERVER_START_TIMEOUT_S, self.proc)
        except BaseException:
            self.stop()
            raise

    @property
    def grpc_url(self) -> str:
        """What loggers pass to ``Recorder(viewer=...)`` / ``rr.connect_grpc``."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        """The page to open: it must carry the data address itself (FACTS)."""
        q = urllib.parse.quote(self.grpc_url, safe="")
        return f"http://{self.host}:{self.web_port}/?url={q}"

    def wait(self) -> int:
        return self.proc.wait()

    def hold(self, *, out: Any = None, timeout_s: float | None = None) -> int:
        """Keep serving until Ctrl-C or SIGTERM (or ``timeout_s``, or the server's own exit),
        then stop the server: what ``teleop run --serve`` does once the run is over, so that
        the page keeps its data and no server outlives the command. Returns 0, or the
        server's exit code if it ended by itself."""
        print(f"rerun: the web viewer stays at {self.web_url} (Ctrl-C to stop)",
              file=out if out is not None else sys.stderr, flush=True)
        stop = threading.Event()
        old: dict[signal.Signals, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda *_: stop.set())
        rc = 0
        try:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not stop.is_set():
                if self.proc.poll() is not None:
                    rc = int(self.proc.returncode)
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop.wait(0.2)
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            self.stop()
        return rc

    def stop(self, timeout_s: float = 3.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(2.0)
        if self._log is not None:
            self._log.close()
            self._log = None


# ------------------------------------------------------------------------------------------------
# helpers


def _ns(dt_s: float) -> int:
    return int(round(dt_s * 1e9))


def _edges(n: int) -> npt.NDArray[np.intp]:
    return np.array([0] if n == 1 else [0, n - 1], dtype=np.intp)


def _rising(flag: Arr, prev: float) -> npt.NDArray[np.intp]:
    """Indices where ``flag`` turns on (a violation starts), given the value before the batch."""
    on = np.asarray(flag, float) > 0.5
    before = np.concatenate([[prev > 0.5], on[:-1]])
    return np.flatnonzero(on & ~before)


def _finite(x: float) -> bool:
    return x is not None and math.isfinite(x)


@dataclass
class _World:
    joints: list[Any]  # rr.urdf.UrdfJoint, one per controlled joint, in q order
    stride: int


@dataclass
class _NetState:
    received: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    rejected: int = 0
    max_release: float = -math.inf
    hist: dict[int, int] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------
# logging


class Recorder:
    """One process's view of a run's recording.

    Sinks (any combination): ``save`` a file, ``viewer`` a running viewer's gRPC URL, ``spawn`` a
    native viewer (only where a display exists; otherwise a message and nothing else), ``serve``
    a web viewer on loopback (True) or on the given bind address (its URL is printed and in
    ``web_url``). With no sink the recorder is disabled and every method is a no-op.
    ``blueprint``: an ``rrb.Blueprint`` or the path of an ``.rbl`` file, sent as the default.
    """

    def __init__(self, *, run_id: str | None = None, recording_id: str | None = None,
                 role: str = "main", save: str | Path | None = None, viewer: str | None = None,
                 spawn: bool = False, serve: bool | str = False, blueprint: Any = None,
                 world_rate_hz: float = WORLD_RATE_HZ, write_footer: bool = True,
                 coalesce_ticks: int = COALESCE_TICKS, max_latency_s: float = MAX_LATENCY_S,
                 out: Any = None) -> None:
        self.run_id = run_id or f"r{int(time.time())}-{uuid.uuid4().hex[:6]}"
        self.recording_id = recording_id or self.run_id
        self.role = role
        self.world_rate_hz = world_rate_hz
        self.coalesce_ticks = max(1, int(coalesce_ticks))
        self.max_latency_s = max_latency_s
        self._pending_site: dict[str, list[tuple[SiteTrace, Arr | None, float]]] = {}
        self._pending_joint: list[tuple[JointView, Any]] = []
        self._since: dict[str, float] = {}
        self._out = out if out is not None else sys.stderr
        self.server: ViewerServer | None = None
        self.spawned = False
        self.spawn_skipped = False
        self.save_path = Path(save) if save is not None else None
        self.plan: Any = None
        self.dt_s: float | None = None
        self._styled: set[str] = set()
        self._prev: dict[tuple[str, str], float] = {}
        self._world: dict[str, _World] = {}
        self._net: dict[str, _NetState] = {}
        self._lock = threading.Lock()
        self._closed = False

        sinks: list[Any] = []
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save_path), write_footer=write_footer))
        if viewer:
            # a GrpcSink to nobody blocks set_sinks ~5 s and close ~6 s: probe first
            if _reachable(viewer):
                sinks.append(rr.GrpcSink(viewer))
            else:
                self._say(f"rerun: no viewer listening at {viewer}; not streaming to it")
        if spawn:
            if has_display():
                # the default port: a viewer already there (another process of the run) is
                # reused instead of a second one started
                port = SPAWN_PORT
                rr.spawn(port=port, connect=False, hide_welcome_screen=True)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
                self.spawned = True
            else:
                self.spawn_skipped = True
                where = f" open {self.save_path} later with `{_replay_hint(self.save_path)}`" \
                    if self.save_path else " use serve=True (web viewer) or save=PATH.rrd"
                self._say(f"rerun: no display (DISPLAY/WAYLAND_DISPLAY unset): not starting a "
                          f"viewer;{where}")
        if serve:
            bind = serve if isinstance(serve, str) else "127.0.0.1"
            self.server = ViewerServer(bind=bind)
            sinks.append(rr.GrpcSink(self.server.grpc_url))
            self._say(f"rerun: web viewer at {self.server.web_url}")
        self.enabled = bool(sinks)
        self.rec: rr.RecordingStream  # only when enabled (a disabled stream warns on every call)
        if not self.enabled:
            return
        self.rec = rr.RecordingStream(ent.APPLICATION_ID, recording_id=self.recording_id)
        bp = None if blueprint is None or isinstance(blueprint, str | Path) else blueprint
        self.rec.set_sinks(*sinks, default_blueprint=bp)
        if isinstance(blueprint, str | Path):
            self.rec.log_file_from_path(Path(blueprint))
        self.rec.send_recording_name(self.run_id)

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
        """Send every held batch and wait for the sinks."""
        if not self.enabled:
            return
        with self._lock:
            for site in list(self._pending_site):
                self._flush_site(site)
            self._flush_joint()
        self.rec.flush(timeout_sec=timeout_s)

    def close(self, *, keep_serving: bool = False) -> None:
        """Flush and close the sinks (the file gets its footer). A served viewer is stopped
        unless ``keep_serving`` (then ``self.server`` is the caller's to stop)."""
        if self._closed:
            return
        self._closed = True
        if self.enabled:
            with contextlib.suppress(Exception):
                self.flush()
            self.rec.disconnect()
        if self.server is not None and not keep_serving:
            self.server.stop()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- low-level --------------------------------------------------------------------------

    def _index(self, tick: npt.NDArray[np.int64], dt_s: float,
               wall_time_s: Arr | None = None) -> list[Any]:
        tick = np.asarray(tick, np.int64)
        # integer nanoseconds tick * dt_ns: exact, so the reader gets the tick back by division
        # (a separate tick timeline would cost ~15% of the file)
        idx = [rr.TimeColumn(ent.SIM_TIME, duration=(tick * _ns(dt_s)).astype("timedelta64[ns]"))]
        if wall_time_s is not None:
            idx.append(rr.TimeColumn(ent.WALL_TIME, timestamp=np.asarray(wall_time_s, float)))
        return idx

    def _scalars(self, path: str, idx: list[Any], values: Arr) -> None:
        self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(
            scalars=np.ascontiguousarray(values, dtype=np.float64)))

    def _any(self, path: str, idx: list[Any], name: str, flat: Arr, width: int) -> None:
        """Raw float64 rows of ``width`` values as an AnyValues component (not plotted)."""
        col = next(iter(rr.AnyValues.columns(**{name: pa.array(np.ascontiguousarray(
            flat, np.float64))})))
        rows = len(flat) // width
        offsets = np.arange(0, rows * width + 1, width, dtype=np.int32)
        self.rec.send_columns(path, indexes=idx, columns=[rr.ComponentColumn(
            col.descriptor, col.component_batch, offsets=offsets)])

    def _style(self, path: str, names: Sequence[str], colors: Sequence[tuple[int, int, int]],
               width: float | None = None) -> None:
        if path in self._styled:
            return
        self._styled.add(path)
        widths = None if width is None else [width] * len(names)
        self.rec.log(path, rr.SeriesLines(names=list(names), colors=list(colors),
                                          widths=widths), static=True)

    def _events(self, kind: str, tick: npt.NDArray[np.int64], dt_s: float, texts: list[str],
                level: str = "WARN") -> None:
        if not texts:
            return
        self.rec.send_columns(ent.event(kind), indexes=self._index(tick, dt_s),
                              columns=rr.TextLog.columns(text=texts, level=[level] * len(texts)))

    def log_event(self, kind: str, tick: int, text: str, *, level: str = "WARN",
                  dt_s: float | None = None) -> None:
        """One event at one tick (e.g. the launcher: a peer lost)."""
        if not self.enabled:
            return
        dt = dt_s or self.dt_s or 1.0
        self._events(kind, np.array([tick], np.int64), dt, [text], level)

    # -- metadata ---------------------------------------------------------------------------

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
            "dt_ns": _ns(float(plan.dt_s)),
            "n_ticks": int(sc.run.n_ticks), "n": int(plan.n), "robot": plan.robot.name,
            "urdf_path": str(plan.robot.urdf_path), "controller": plan.gains.type,
            "clock": sc.run.clock, "seed": sc.run.seed,
            "dbar": {"master_to_slave": plan.dbar["master"],
                     "slave_to_master": plan.dbar["slave"]},
            "tau_h_max": sc.operator.tau_max_nm, "tau_e_max": sc.environment.tau_max_nm,
        }
        run.update(extra or {})
        cert = plan.cert.to_dict()
        self.rec.log(ent.META_SCENARIO, rr.TextDocument(ls.text, media_type="text/plain"),
                     static=True)
        self.rec.log(ent.META_SCENARIO_EFFECTIVE, rr.TextDocument(json.dumps(
            sc.model_dump(), indent=1, default=_json_default), media_type="text/plain"),
            static=True)
        self.rec.log(ent.META_CERTIFICATE, rr.TextDocument(json.dumps(cert, indent=1,
                     default=_json_default), media_type="text/plain"), static=True)
        self.rec.log(ent.META_RUN, rr.TextDocument(json.dumps(run, indent=1, default=_json_default),
                                                 media_type="text/plain"), static=True)
        self.log_process()
        self.rec.send_property("teleop", rr.AnyValues(
            version=__version__, run_id=self.run_id, scenario=ls.name,
            controller=plan.gains.type))

    def log_process(self, **info: Any) -> None:
        if not self.enabled:
            return
        d = {"role": self.role, "pid": os.getpid(), "host": socket.gethostname(),
             "started_unix_s": time.time(), **info}
        self.rec.log(ent.meta_process(self.role), rr.TextDocument(
            json.dumps(d, default=_json_default), media_type="text/plain"), static=True)

    def log_summary(self, summary: Mapping[str, Any]) -> None:
        """The live summary (with network and timing, which the telemetry does not carry)."""
        if self.enabled:
            self.rec.log(ent.META_SUMMARY, rr.TextDocument(json.dumps(
                summary, indent=1, default=_json_default), media_type="text/plain"), static=True)

    # -- 3D ---------------------------------------------------------------------------------

    def log_world(self, plan: Any, sites: Iterable[str] = ent.SITES) -> None:
        """Static robot geometry from the URDF (distinct entity and frame prefixes per robot),
        each base placed in /world, and the slave's wall. Joint poses follow in
        ``log_site_batch`` at ``world_rate_hz``."""
        if not self.enabled:
            return
        self.plan = self.plan or plan
        dt = float(plan.dt_s)
        stride = max(1, int(round(1.0 / (dt * self.world_rate_hz))))
        urdf = Path(plan.robot.urdf_path)
        # "package://meshes/..." (the panda of pybullet_data) resolves through ROS_PACKAGE_PATH:
        # let it find packages next to the URDF
        rpp = os.environ.get("ROS_PACKAGE_PATH", "")
        if str(urdf.parent) not in rpp.split(os.pathsep):
            os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(p for p in (str(urdf.parent), rpp)
                                                             if p)
        for site in sites:
            tree = rr.urdf.UrdfTree.from_file_path(
                urdf, frame_prefix=ent.world_frame_prefix(site),
                static_transform_entity_path=f"{ent.world_site(site)}/tf_static")
            root = ent.world_site(site)
            robot = ent.world_robot(site)
            # entity_path_prefix takes one path part (a "/" in it is escaped): move the geometry
            # to /world/<site>/robot ourselves (frames, not entity paths, place it). Collision
            # shapes are left out: the visuals show the robot, the physics is not in the viewer.
            chunks = []
            solid: list[tuple[str, Any]] = []
            for ch in tree.stream():
                p = ch.entity_path
                if p.startswith(root + "/"):
                    chunks.append(ch)
                    continue
                rest = p.split("/", 2)[2] if p.count("/") >= 2 else ""
                if rest.startswith("collision_geometries"):
                    continue
                new_path = robot + ("/" + rest if rest else "")
                chunks.append(ch.with_entity_path(new_path))
                names = ch.to_record_batch().schema.names
                solid += [(new_path, arch) for prefix, arch in _SHAPES.items()
                          if any(n.startswith(prefix + ":") for n in names)]
            self.rec.send_chunks(chunks)
            # the URDF's boxes, cylinders and spheres come as primitives, which Rerun draws as
            # wireframes by default: fill them (meshes are solid anyway)
            for path, arch in solid:
                self.rec.log(path, arch.from_fields(fill_mode="solid"), static=True)
            base = f"{ent.world_frame_prefix(site)}{tree.root_link().name}"
            self.rec.log(f"{root}/base_pose", rr.Transform3D(
                translation=WORLD_OFFSET_M.get(site, (0.0, 0.0, 0.0)),
                parent_frame=ent.WORLD_FRAME, child_frame=base), static=True)
            # which robot is which (both come from one URDF, so they look the same)
            self.rec.log(f"{root}/label", rr.Points3D(
                [[0.0, 0.0, ROBOT_LABEL_HEIGHT_M]], radii=[0.03],
                colors=[_COLORS.get(site, _COLORS["master"])[0]], labels=[site],
                show_labels=True), rr.CoordinateFrame(base), static=True)
            movable = [j for j in tree.joints()
                       if j.joint_type in ("revolute", "continuous")]
            for j in tree.joints():  # PyBullet locks prismatic joints (fingers): draw them so
                if j.joint_type == "prismatic":
                    lo, hi = j.limit_lower, j.limit_upper
                    pos = min(max(0.0, lo), hi) if lo <= hi else 0.0
                    self.rec.log(ent.world_joint(site, j.name), j.compute_transform(pos, False),
                                 static=True)
            if len(movable) == plan.n:
                self._world[site] = _World(movable, stride)
            else:
                self._say(f"rerun: {urdf.name}: {len(movable)} revolute joints in the URDF, "
                          f"{plan.n} controlled; no joint poses in 3D")
            if site == "slave":
                self._log_wall(plan, base)

    def _log_wall(self, plan: Any, base_frame: str) -> None:
        env = plan.scenario.s.environment
        if env.scene not in ("wall", "soft"):
            return
        n = np.asarray(env.normal, float)
        nn = float(np.linalg.norm(n))
        n = n / nn if nn > 0 else np.array([-1.0, 0.0, 0.0])
        point = np.asarray(env.position_m, float)
        center = point - n * WALL_DRAW_HALF_THICKNESS_M  # the face lies in the plane
        color = (200, 80, 80, 90) if env.scene == "wall" else (80, 160, 200, 90)
        self.rec.log(ent.WORLD_WALL, rr.Boxes3D(
            centers=[center.tolist()],
            half_sizes=[[WALL_DRAW_HALF_THICKNESS_M, *WALL_DRAW_HALF_SIZE_M]],
            quaternions=[quat_x_to(n)], colors=[color], fill_mode="solid",
            labels=[env.scene]), rr.CoordinateFrame(base_frame), static=True)

    # -- one site's telemetry ---------------------------------------------------------------

    def log_site_batch(self, trace: SiteTrace, dt_s: float | None = None, *,
                       wall_time_s: Arr | None = None) -> None:
        """One flushed telemetry batch of one site: every column, once, on sim_time/tick
        (wall_time where given: epoch seconds per tick). With a plan (``log_metadata``), also
        the bounds at the batch edges and violation events. Batches are held until
        ``coalesce_ticks`` ticks or ``max_latency_s`` have gathered (``flush`` sends them)."""
        if not self.enabled or len(trace) == 0:
            return
        dt = float(dt_s if dt_s is not None else (self.dt_s or 0.0))
        if dt <= 0:
            raise ValueError("log_site_batch: dt_s unknown (pass it or call log_metadata)")
        with self._lock:
            site = trace.site
            held = self._pending_site.setdefault(site, [])
            if not held:
                self._since[site] = time.monotonic()
            held.append((trace, None if wall_time_s is None else np.asarray(wall_time_s), dt))
            if sum(len(t) for t, _, _ in held) >= self.coalesce_ticks or \
                    time.monotonic() - self._since[site] >= self.max_latency_s:
                self._flush_site(site)

    def _flush_site(self, site: str) -> None:
        held = self._pending_site.pop(site, [])
        if not held:
            return
        trace, wall = _concat([t for t, _, _ in held], [w for _, w, _ in held])
        self._send_site(trace, held[0][2], wall)

    def _send_site(self, trace: SiteTrace, dt: float, wall_time_s: Arr | None) -> None:
        site, n, c = trace.site, trace.n, trace.cols
        idx = self._index(trace.tick, dt, wall_time_s)
        joints = [f"{site} q{i + 1}" for i in range(n)]
        colors = (_COLORS.get(site, _COLORS["master"]) * (n // 7 + 1))[:n]
        for f in ent.SITE_VECTORS:
            if f in c:
                path = ent.site_vector(site, f)
                self._style(path, [j.replace(" q", f" {f}") for j in joints], colors)
                self._scalars(path, idx, c[f])
        flags = [f for f in ent.FLAG_FIELDS if f in c]
        if flags:
            self._style(ent.site_flags(site), flags,
                        [(214, 39, 40), (255, 127, 14), (148, 103, 189), (127, 127, 127),
                         (23, 190, 207)][: len(flags)])
            self._scalars(ent.site_flags(site), idx, np.stack([c[f] for f in flags], axis=1))
        d_in = ent.direction_into(site)
        if "age_s" in c:
            self._style(ent.delay_age(d_in), [f"age {d_in}"], [colors[0]])
            self._scalars(ent.delay_age(d_in), idx, c["age_s"])
        if "tau_ext_norm" in c:
            path = ent.ext_torque_norm(site)
            self._style(path, ["||tau_h||" if site == "master" else "||tau_e||"], [colors[0]])
            self._scalars(path, idx, c["tau_ext_norm"])
        if "period_s" in c:
            self._style(ent.timing_period(site), [f"{site} period"], [colors[0]])
            self._scalars(ent.timing_period(site), idx, c["period_s"])
        if "M" in c:
            M = np.asarray(c["M"], np.float64)
            if np.array_equal(M, M.transpose(0, 2, 1)):  # PyBullet's M is exactly symmetric
                iu = np.triu_indices(n)
                self._any(ent.data(site, "M"), idx, "M", M[:, iu[0], iu[1]].reshape(-1),
                          n * (n + 1) // 2)
            else:
                self._any(ent.data(site, "M"), idx, "M", M.reshape(-1), n * n)
        if "V2" in c:
            self._any(ent.data(site, "V2"), idx, "V2", c["V2"], 1)
        self._site_bounds(trace, dt)
        self._site_events(trace, dt)
        self._site_world(trace, dt, wall_time_s)

    def _site_bounds(self, trace: SiteTrace, dt: float) -> None:
        plan = self.plan
        if plan is None:
            return
        site = trace.site
        e = _edges(len(trace))
        idx = self._index(trace.tick[e], dt)
        d_in = ent.direction_into(site)
        dbar = float(plan.dbar["slave" if site == "master" else "master"])
        self._style(ent.delay_dbar(d_in), [f"dbar {d_in}"], [_BOUND], 2.0)
        self._scalars(ent.delay_dbar(d_in), idx, np.full(len(e), dbar))
        sc = plan.scenario.s
        bound = sc.operator.tau_max_nm if site == "master" else sc.environment.tau_max_nm
        path = ent.ext_torque_max(site)
        self._style(path, ["taubar_h" if site == "master" else "taubar_e"], [_BOUND], 2.0)
        self._scalars(path, idx, np.full(len(e), float(bound)))
        self._style(ent.timing_nominal(site), ["dt"], [_BOUND], 2.0)
        self._scalars(ent.timing_nominal(site), idx, np.full(len(e), dt))

    def _site_events(self, trace: SiteTrace, dt: float) -> None:
        site, c, tick = trace.site, trace.cols, trace.tick
        checks: list[tuple[str, Arr, str]] = []
        for f in ("saturated", "speed_over", "joint_limit", "overrun"):
            if f in c:
                checks.append((f, c[f], f))
        plan = self.plan
        if plan is not None and "age_s" in c:
            dbar = float(plan.dbar["slave" if site == "master" else "master"])
            # the held sample is used until the next tick: the proof needs age + dt <= dbar
            over = c["age_s"] + dt > dbar * (1 + 1e-9) + 1e-12
            checks.append(("age_over_dbar", over.astype(float), f"age + dt > dbar {dbar:.4g} s"))
        if plan is not None and "tau_ext_norm" in c:
            sc = plan.scenario.s
            b = sc.operator.tau_max_nm if site == "master" else sc.environment.tau_max_nm
            checks.append(("tau_over_bound",
                           (c["tau_ext_norm"] > b * (1 + 1e-9)).astype(float),
                           f"||tau_{'h' if site == 'master' else 'e'}|| > {b:.4g} N m"))
        for kind, flag, what in checks:
            key = (site, kind)
            on = _rising(flag, self._prev.get(key, 0.0))
            self._prev[key] = float(flag[-1])
            if len(on):
                self._events(kind, tick[on], dt,
                             [f"{site}: {what} from tick {int(tick[i])}" for i in on])

    def _site_world(self, trace: SiteTrace, dt: float, wall_time_s: Arr | None) -> None:
        w = self._world.get(trace.site)
        if w is None or "q" not in trace.cols:
            return
        sel = np.flatnonzero(trace.tick % w.stride == 0)
        if len(sel) == 0:
            return
        idx = self._index(trace.tick[sel], dt, None if wall_time_s is None
                          else np.asarray(wall_time_s)[sel])
        q = trace.cols["q"][sel]
        for i, j in enumerate(w.joints):
            self.rec.send_columns(ent.world_joint(trace.site, j.name), indexes=idx,
                                  columns=j.compute_transform_columns(q[:, i].tolist(),
                                                                      clamp=False))

    # -- both sites -------------------------------------------------------------------------

    def log_joint(self, view: JointView, plan: Any = None) -> None:
        """What needs both sites, on the ticks both have: error norms, S_I / S_A bands
        (corrected and as printed), the envelope, V against its bound, their violations.
        Any tick range (a live launcher logs each newly joined range); held like site batches."""
        plan = plan or self.plan
        if not self.enabled or plan is None or len(view.t) == 0:
            return
        with self._lock:
            if not self._pending_joint:
                self._since["joint"] = time.monotonic()
            self._pending_joint.append((view, plan))
            if sum(len(v.t) for v, _ in self._pending_joint) >= self.coalesce_ticks or \
                    time.monotonic() - self._since["joint"] >= self.max_latency_s:
                self._flush_joint()

    def _flush_joint(self) -> None:
        held, self._pending_joint = self._pending_joint, []
        if not held:
            return
        m, _ = _concat([v.master for v, _ in held], [None] * len(held))
        s, _ = _concat([v.slave for v, _ in held], [None] * len(held))
        view = JointView(m, s, held[0][0].dt_s, sum(v.missing_ticks for v, _ in held))
        self._send_joint(view, held[-1][1])

    def _send_joint(self, view: JointView, plan: Any) -> None:
        from teleop.observe.summary import V_REL_TOL, bound_series, lyapunov_series

        dt = float(view.dt_s)
        m, s = view.master, view.slave
        tick = m.tick
        idx = self._index(tick, dt)
        cert = plan.cert
        err = view.error_norm()
        self._style(ent.ERROR_NORM, ["||q_m - q_s||"], [(0, 0, 0)], 2.0)
        self._scalars(ent.ERROR_NORM, idx, err)
        self._style(ent.ERROR_PROXY_PROXY, ["||qh_m - qh_s||"], [(120, 120, 120)])
        self._scalars(ent.ERROR_PROXY_PROXY, idx,
                      np.linalg.norm(m["qh"] - s["qh"], axis=1))
        for tr in (m, s):
            path = ent.error_robot_proxy(tr.site)
            self._style(path, [f"||q - qh|| {tr.site}"], [_COLORS[tr.site][0]])
            self._scalars(path, idx, np.linalg.norm(tr["q"] - tr["qh"], axis=1))
        e = _edges(len(tick))
        eidx = self._index(tick[e], dt)
        for path, r, name, col in ((ent.BAND_S_I, cert.r_I, "S_I", _BAND_I),
                                   (ent.BAND_S_A, cert.r_A, "S_A", _BAND_A),
                                   (ent.BAND_S_I_PAPER, cert.r_I_paper, "S_I paper", _PAPER),
                                   (ent.BAND_S_A_PAPER, cert.r_A_paper, "S_A paper", _PAPER)):
            if _finite(r):
                self._style(path, [f"{name} lo", f"{name} r"], [col, col], 1.5)
                self._scalars(path, eidx, np.tile([0.0, float(r)], (len(e), 1)))
        b = bound_series(view, plan)
        V = lyapunov_series(view, plan)
        env = b["envelope"]
        if np.all(np.isfinite(env)):
            self._style(ent.ERROR_ENVELOPE, ["envelope"], [_BOUND], 2.0)
            self._scalars(ent.ERROR_ENVELOPE, idx, env)
        if V is not None:
            self._style(ent.STABILITY_V, ["V"], [(0, 0, 0)], 2.0)
            self._scalars(ent.STABILITY_V, idx, V)
        if np.all(np.isfinite(b["V_bound"])):
            self._style(ent.STABILITY_V_BOUND, ["V bound (eq. 61)"], [_BOUND], 2.0)
            self._scalars(ent.STABILITY_V_BOUND, idx, b["V_bound"])
        # violations: the same comparisons as the summary
        tol = 1e-9
        checks: list[tuple[str, Arr, str]] = [
            ("envelope", (err > env * (1 + tol) + 1e-12).astype(float),
             "||q_m - q_s|| above the envelope")]
        if _finite(cert.r_I):
            checks.append(("outside_S_I", (err > cert.r_I * (1 + tol) + 1e-12).astype(float),
                           f"||q_m - q_s|| outside S_I (r_I {cert.r_I:.4g})"))
        if V is not None:
            checks.append(("V_over_bound",
                           (V > b["V_bound"] * (1 + V_REL_TOL) + 1e-12).astype(float),
                           "V above its bound"))
        for kind, flag, what in checks:
            key = ("joint", kind)
            f = np.asarray(flag, float)
            on = _rising(f, self._prev.get(key, 0.0))
            self._prev[key] = float(f[-1])
            if len(on):
                self._events(kind, tick[on], dt,
                             [f"{what} from tick {int(tick[i])}" for i in on])
        if view.missing_ticks and ("joint", "missing") not in self._prev:
            self._prev[("joint", "missing")] = 1.0
            self._events("missing", tick[:1], dt,
                         [f"{view.missing_ticks} ticks only one site has"], "INFO")

    # -- the middleman's records ------------------------------------------------------------

    def log_net_records(self, direction: str, records: Any, dt_s: float | None = None) -> None:
        """One ``wire.NetRecords`` batch: added delay per message (first copy) on its send tick,
        release lateness (wall), cumulative counts, the delay histogram so far."""
        if not self.enabled:
            return
        dt = float(dt_s if dt_s is not None else (self.dt_s or 0.0))
        if dt <= 0:
            raise ValueError("log_net_records: dt_s unknown (pass it or call log_metadata)")
        st = self._net.setdefault(direction, _NetState())
        seq = np.asarray(records.seq, np.int64)
        with self._lock:
            if len(seq):
                delays = records.delays_s
                got = np.array([len(d) > 0 for d in delays], bool)
                if np.any(got):
                    first = np.array([d[0] for d, g in zip(delays, got, strict=True) if g])
                    path = ent.net_added_delay(direction)
                    self._style(path, [f"added delay {direction}"], [(31, 119, 180)])
                    self._scalars(path, self._index(seq[got], dt), first)
                    for d in first:
                        b = int(d // ent.NET_HIST_BIN_S)
                        st.hist[b] = st.hist.get(b, 0) + 1
                rts = records.release_tick
                for i, d in enumerate(delays):
                    st.received += 1
                    if not d:
                        st.lost += 1
                        continue
                    if len(d) > 1:
                        st.duplicated += 1
                    pts = [float(x) for x in rts[i]] if rts is not None and rts[i] else \
                        [records.t_recv_s[i] + x for x in d]
                    if min(pts) < st.max_release:
                        st.reordered += 1
                    st.max_release = max(st.max_release, max(pts))
            if records.released_seq and records.lateness_s:
                path = ent.net_lateness(direction)
                self._style(path, [f"release lateness {direction}"], [(127, 127, 127)])
                rs = np.asarray(records.released_seq, np.int64)
                order = np.argsort(rs, kind="stable")
                self._scalars(path, self._index(rs[order], dt),
                              np.asarray(records.lateness_s, float)[order])
            st.rejected += int(sum(records.rejected.values()))
            last = int(seq.max()) if len(seq) else (
                int(max(records.released_seq)) if records.released_seq else 0)
            idx = self._index(np.array([last], np.int64), dt)
            path = ent.net_counts(direction)
            self._style(path, list(ent.NET_COUNT_FIELDS),
                        [(31, 119, 180), (214, 39, 40), (255, 127, 14), (148, 103, 189),
                         (127, 127, 127)])
            self._scalars(path, idx, np.array([[st.received, st.lost, st.duplicated,
                                                st.reordered, st.rejected]], float))
            if st.hist:
                hi = max(st.hist)
                counts = np.zeros(hi + 1)
                for b, k in st.hist.items():
                    if b >= 0:
                        counts[b] = k
                self.rec.send_columns(
                    ent.net_histogram(direction), indexes=idx,
                    columns=rr.BarChart.columns(
                        values=counts[None, :],
                        abscissa=(np.arange(hi + 1) * ent.NET_HIST_BIN_S * 1e3)[None, :]))


def _concat(parts: list[SiteTrace], walls: list[Arr | None]) -> tuple[SiteTrace, Arr | None]:
    """Held batches of one site -> one trace by tick (a re-sent tick once)."""
    if len(parts) == 1:
        return parts[0], walls[0]
    tick = np.concatenate([p.tick for p in parts])
    _, first = np.unique(tick, return_index=True)
    keys = parts[0].cols.keys()
    cols = {k: np.concatenate([p.cols[k] for p in parts])[first] for k in keys}
    wall = None
    if all(w is not None for w in walls):
        wall = np.concatenate([np.asarray(w) for w in walls])[first]
    return SiteTrace(parts[0].site, parts[0].n, tick[first], cols), wall


def _replay_hint(path: Path | None) -> str:
    return f"rerun {path}" if path else "rerun RUN.rrd"


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


class LiveJoiner:
    """Joins site batches as they arrive (any order, either site) into JointViews of the ticks
    both sites have now, for ``Recorder.log_joint`` in a live launcher. Unmatched ticks wait;
    ``unmatched`` counts them (at the end: the ticks only one site has)."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self._held: dict[str, list[SiteTrace]] = {"master": [], "slave": []}

    def add(self, batch: SiteTrace) -> JointView | None:
        if len(batch) == 0:
            return None
        self._held[batch.site].append(batch)
        if not self._held["master"] or not self._held["slave"]:
            return None
        m, _ = _concat(self._held["master"], [None] * len(self._held["master"]))
        s, _ = _concat(self._held["slave"], [None] * len(self._held["slave"]))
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


# ------------------------------------------------------------------------------------------------
# off the control loop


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


# ------------------------------------------------------------------------------------------------
# files


def merge_recordings(paths: Sequence[str | Path], out: str | Path) -> Path:
    """One file of the per-process files of a run (same application and recording id):
    ``rerun rrd merge a.rrd b.rrd -o out.rrd``."""
    if not paths:
        raise ValueError("merge_recordings: no input files")
    out = Path(out)
    argv = [str(rerun_cli_path()), "rrd", "merge", *[str(p) for p in paths], "-o", str(out)]
    r = subprocess.run(argv, stdin=subprocess.DEVNULL, capture_output=True, timeout=300)
    if r.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed ({r.returncode}): "
                           f"{r.stderr.decode(errors='replace').strip()[-500:]}")
    return out


# ------------------------------------------------------------------------------------------------
# reading


@dataclass
class RecordingData:
    """What a recording holds, recovered: its metadata and the site columns by tick."""

    path: Path
    application_id: str
    recording_id: str
    scenario_text: str | None
    scenario_effective: dict[str, Any] | None  # the validated scenario, overrides applied
    certificate: dict[str, Any] | None
    run: dict[str, Any]
    summary: dict[str, Any] | None  # the live summary, if the launcher logged it
    processes: dict[str, dict[str, Any]]
    sites: dict[str, SiteTrace]
    #: per site: field -> ticks that field lacks among the ticks any field of the site has
    missing: dict[str, dict[str, int]]
    entities: dict[str, int]  # entity path -> rows (everything time-varying)
    events: dict[str, list[tuple[int, str]]]  # kind -> (tick, text)
    #: per direction: the last cumulative counts of the middleman's records (NET_COUNT_FIELDS)
    net_counts: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def version(self) -> str | None:
        v = self.run.get("teleop_version")
        return str(v) if v is not None else None

    @property
    def dt_s(self) -> float:
        return float(self.run["dt_s"])

    def view(self) -> JointView:
        if "master" not in self.sites or "slave" not in self.sites:
            raise ValueError(f"{self.path}: the recording lacks "
                             f"{' and '.join(s for s in ent.SITES if s not in self.sites)} "
                             f"telemetry")
        return JointView.join(self.sites["master"], self.sites["slave"], self.dt_s)

    def plan(self) -> Any:
        """The plan rebuilt from the stored scenario: the validated values where stored (they
        carry the overrides), else the text with the stored overrides."""
        from teleop.plan import make_plan
        from teleop.scenario import LoadedScenario, Scenario, parse_scenario

        if self.scenario_text is None:
            raise ValueError(f"{self.path}: no scenario text in the recording "
                             f"({ent.META_SCENARIO})")
        sp = self.run.get("scenario_path")
        name = self.run.get("scenario_name") or "scenario"
        path = Path(sp) if sp else Path(f"{name}.toml")
        if self.scenario_effective is not None:
            try:
                sc = Scenario.model_validate(self.scenario_effective)
            except ValueError as e:
                raise ValueError(f"{self.path}:{ent.META_SCENARIO_EFFECTIVE}: {e}") from None
            return make_plan(LoadedScenario(sc, self.scenario_text, path))
        ls = parse_scenario(self.scenario_text, source=f"{self.path}:{ent.META_SCENARIO}",
                            overrides=self.run.get("overrides") or {}, path=path)
        return make_plan(ls)


def _list_values(col: Any) -> tuple[Arr, npt.NDArray[np.int64]]:
    """A list<double> arrow column -> (flat float64 values, per-row lengths)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    offsets = np.asarray(col.offsets.to_numpy(zero_copy_only=False), np.int64)
    flat = col.flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, np.float64), np.diff(offsets)


def _text_of(rb: Any) -> str | None:
    if "TextDocument:text" not in rb.schema.names:
        return None
    v = rb.column("TextDocument:text").to_pylist()
    if not v or not v[-1]:
        return None
    return str(v[-1][0])


def read_recording(path: str | Path, *, recording_id: str | None = None) -> RecordingData:
    """Read a ``.rrd`` (with or without footer) back into metadata and SiteTraces."""
    from rerun.chunk import RrdReader

    path = Path(path)
    reader = RrdReader(path)
    recs = reader.recordings()
    if not recs:
        raise ValueError(f"{path}: no recording in the file")
    store = recs[0]
    if recording_id is not None:
        match = [r for r in recs if r.recording_id == recording_id]
        if not match:
            raise ValueError(f"{path}: no recording {recording_id!r} "
                             f"(has {', '.join(r.recording_id for r in recs)})")
        store = match[0]
    texts: dict[str, str] = {}
    # entity -> list of (ticks, values (rows, k))
    cols: dict[str, list[tuple[npt.NDArray[np.int64], Arr]]] = {}
    rows: dict[str, int] = {}
    events: dict[str, list[tuple[int, str]]] = {}
    wanted_data = {ent.data(s, f) for s in ent.SITES for f in _DATA_FIELDS}
    for ch in reader.stream(store=store):
        ep = ch.entity_path
        rb = ch.to_record_batch()
        names = rb.schema.names
        if ch.is_static:
            if ep.startswith(ent.META):
                t = _text_of(rb)
                if t is not None:
                    texts[ep] = t
            continue
        rows[ep] = rows.get(ep, 0) + rb.num_rows
        if ent.SIM_TIME not in names:
            continue
        tick = np.asarray(rb.column(ent.SIM_TIME).to_numpy(zero_copy_only=False)
                          .astype("timedelta64[ns]").astype(np.int64), np.int64)  # ns for now
        if ep.startswith(ent.EVENTS_ROOT + "/") and "TextLog:text" in names:
            kind = ep.rsplit("/", 1)[-1]
            for k, txt in zip(tick, rb.column("TextLog:text").to_pylist(), strict=True):
                events.setdefault(kind, []).append((int(k), str(txt[0]) if txt else ""))
            continue
        comp = None
        if "Scalars:scalars" in names:
            comp = "Scalars:scalars"
        elif ep in wanted_data:
            comp = ep.rsplit("/", 1)[-1]
            if comp not in names:
                comp = None
        if comp is None:
            continue
        flat, lens = _list_values(rb.column(comp))
        if len(lens) == 0:
            continue
        k = int(lens[0])
        if not np.all(lens == k):  # a ragged column is not ours
            continue
        cols.setdefault(ep, []).append((tick, flat.reshape(len(lens), k)))

    run = json.loads(texts[ent.META_RUN]) if ent.META_RUN in texts else {}
    dt_ns = int(run.get("dt_ns") or (_ns(float(run["dt_s"])) if "dt_s" in run else 0))
    if dt_ns <= 0:  # no run info: the largest step every time stamp is a multiple of
        every_ns = np.concatenate([t for parts in cols.values() for t, _ in parts] or
                                  [np.zeros(1, np.int64)])
        dt_ns = int(np.gcd.reduce(every_ns[every_ns > 0])) if np.any(every_ns > 0) else 1
        run.setdefault("dt_s", dt_ns / 1e9)
    for parts in cols.values():
        for i, (ns, v) in enumerate(parts):
            parts[i] = (ns // dt_ns, v)
    events = {k: [(int(ns // dt_ns), txt) for ns, txt in ev] for k, ev in events.items()}
    cert = json.loads(texts[ent.META_CERTIFICATE]) if ent.META_CERTIFICATE in texts else None
    summary = json.loads(texts[ent.META_SUMMARY]) if ent.META_SUMMARY in texts else None
    procs = {p.rsplit("/", 1)[-1]: json.loads(t) for p, t in texts.items()
             if p.startswith("/meta/process/")}

    def gather(ep: str) -> tuple[npt.NDArray[np.int64], Arr] | None:
        parts = cols.get(ep)
        if not parts:
            return None
        tick = np.concatenate([p[0] for p in parts])
        vals = np.concatenate([p[1] for p in parts])
        tick_u, first = np.unique(tick, return_index=True)  # sorted, a re-sent batch once
        return tick_u, vals[first]

    net_counts: dict[str, dict[str, int]] = {}
    for d in ent.DIRECTIONS:
        g = gather(ent.net_counts(d))
        if g is not None and len(g[0]):
            last = g[1][-1]
            net_counts[d] = {f: int(last[i]) for i, f in enumerate(ent.NET_COUNT_FIELDS)
                             if i < len(last)}

    sites: dict[str, SiteTrace] = {}
    missing: dict[str, dict[str, int]] = {}
    for site in ent.SITES:
        got: dict[str, tuple[npt.NDArray[np.int64], Arr]] = {}
        for f in VEC_FIELDS:
            g = gather(ent.site_vector(site, f))
            if g is not None:
                got[f] = g
        g = gather(ent.site_flags(site))
        if g is not None:
            for i, f in enumerate(ent.FLAG_FIELDS):
                if i < g[1].shape[1]:
                    got[f] = (g[0], g[1][:, i])
        for f, ep in (("age_s", ent.delay_age(ent.direction_into(site))),
                      ("tau_ext_norm", ent.ext_torque_norm(site)),
                      ("period_s", ent.timing_period(site)),
                      ("V2", ent.data(site, "V2")), ("M", ent.data(site, "M"))):
            g = gather(ep)
            if g is not None:
                got[f] = g
        if "q" not in got:
            continue
        n = int(got["q"][1].shape[1])
        if "M" in got and got["M"][1].shape[1] == n * (n + 1) // 2 != n * n:
            t_m, tri = got["M"]  # the upper triangle of a symmetric M: mirror it
            full = np.zeros((len(t_m), n, n))
            iu = np.triu_indices(n)
            full[:, iu[0], iu[1]] = tri
            full[:, iu[1], iu[0]] = tri
            got["M"] = (t_m, full.reshape(len(t_m), n * n))
        every = np.unique(np.concatenate([t for t, _ in got.values()]))
        miss: dict[str, int] = {}
        common = every
        for f in (*VEC_FIELDS, "M", *SCALAR_FIELDS):
            if f not in got:
                miss[f] = len(every)
                continue
            miss[f] = int(len(every) - len(got[f][0]))
            common = np.intersect1d(common, got[f][0])
        trace_cols: dict[str, Arr] = {}
        for f, (tk, v) in got.items():
            sel = np.searchsorted(tk, common)
            a = v[sel]
            if f == "M":
                a = a.reshape(len(common), n, n)
            elif f in SCALAR_FIELDS and a.ndim == 2:
                a = a[:, 0]
            trace_cols[f] = np.ascontiguousarray(a, np.float64)
        for f in (*VEC_FIELDS, "M", *SCALAR_FIELDS):  # absent entirely: NaN, said in missing
            if f not in trace_cols:
                shape = (len(common), n, n) if f == "M" else (
                    (len(common), n) if f in VEC_FIELDS else (len(common),))
                trace_cols[f] = np.full(shape, np.nan)
        sites[site] = SiteTrace(site, n, common.astype(np.int64), trace_cols)
        missing[site] = {f: k for f, k in miss.items() if k}
    return RecordingData(path=path, application_id=store.application_id,
                         recording_id=store.recording_id,
                         scenario_text=texts.get(ent.META_SCENARIO),
                         scenario_effective=json.loads(texts[ent.META_SCENARIO_EFFECTIVE])
                         if ent.META_SCENARIO_EFFECTIVE in texts else None,
                         certificate=cert, run=run, summary=summary, processes=procs,
                         sites=sites, missing=missing, entities=rows, events=events,
                         net_counts=net_counts)


def summarize_recording(data: RecordingData) -> dict[str, Any]:
    """The run summary from the recording alone (``teleop.observe.summary.summarize`` on the stored
    scenario and the recovered telemetry), with ``recording``: what it was made from and how
    much of the run the file holds. Network and timing come from the live summary where the
    launcher stored one, else from the middleman's records and the tick periods."""
    from teleop.observe.summary import summarize

    plan = data.plan()
    view = data.view()
    stored = data.summary or {}
    if stored.get("network"):
        network, net_from = stored["network"], "stored summary"
    elif data.net_counts:
        network = {d: {"sent": None, "delivered": c.get("received", 0) - c.get("lost", 0),
                       "lost": c.get("lost"), "duplicated": c.get("duplicated"),
                       "reordered": c.get("reordered"), "rejected": c.get("rejected")}
                   for d, c in data.net_counts.items()}
        net_from = "middleman records"
    else:
        network, net_from = {}, None
    timing = stored.get("timing") or _timing_of(view)
    out = summarize(view, plan, network=network, timing=timing,
                    clock=data.run.get("clock"), seed=data.run.get("seed"))
    expected = int(data.run.get("n_ticks") or len(view.t))
    got = len(view.t)
    missing_fields = {s: m for s, m in data.missing.items() if m}
    out["complete"] = got >= expected and view.missing_ticks == 0 and not missing_fields
    if "safe_hold" in stored:
        out["safe_hold"] = stored["safe_hold"]
    out["recording"] = {
        "path": str(data.path), "recording_id": data.recording_id,
        "teleop_version": data.version, "run_id": data.run.get("run_id"),
        "ticks": got, "expected_ticks": expected,
        "missing_ticks": max(0, expected - got),
        "missing_fraction": (max(0, expected - got) / expected) if expected else 0.0,
        "one_site_only_ticks": view.missing_ticks, "missing_fields": missing_fields,
        "network_from": net_from, "timing_from": "stored summary" if stored.get("timing")
        else "tick periods",
    }
    return out


# ------------------------------------------------------------------------------------------------
# what a new run takes from an old recording (`teleop run --from`, the operator `replay` model)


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


def _recording_store(reader: Any, path: Path, recording_id: str | None) -> Any:
    recs = reader.recordings()
    if not recs:
        raise ConfigError(f"{path}: no recording in the file")
    if recording_id is None:
        return recs[0]
    for r in recs:
        if r.recording_id == recording_id:
            return r
    raise ConfigError(f"{path}: no recording {recording_id!r} "
                      f"(has {', '.join(r.recording_id for r in recs)})")


def _open_rrd(path: str | Path) -> tuple[Any, Path]:
    from rerun.chunk import RrdReader

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such recording")
    try:
        return RrdReader(p), p
    except Exception as e:  # not an .rrd
        raise ConfigError(f"{p}: not a Rerun recording ({e})") from None


def _meta_texts(path: str | Path, recording_id: str | None = None) -> tuple[dict[str, str], Path]:
    """The static ``/meta`` text documents of a recording (cheap: only those chunks)."""
    reader, p = _open_rrd(path)
    store = _recording_store(reader, p, recording_id)
    texts: dict[str, str] = {}
    for ch in reader.stream(store=store).filter(content=f"{ent.META}/**", is_static=True):
        t = _text_of(ch.to_record_batch())
        if t is not None:
            texts[ch.entity_path] = t
    return texts, p


def stored_scenario(path: str | Path, *, recording_id: str | None = None) -> StoredScenario:
    """The scenario stored in a recording (``/meta/scenario``, ``/meta/run``)."""
    texts, p = _meta_texts(path, recording_id)
    text = texts.get(ent.META_SCENARIO)
    if text is None:
        raise ConfigError(f"{p}: no scenario stored in the recording ({ent.META_SCENARIO}); "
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
    reader, p = _open_rrd(path)
    store = _recording_store(reader, p, recording_id)
    want = ent.site_vector(site, "tau_ext")
    dt_ns, dt_s = 0, 0.0
    ticks: list[npt.NDArray[np.int64]] = []
    vals: list[Arr] = []
    for ch in reader.stream(store=store).filter(content=[want, ent.META_RUN]):
        rb = ch.to_record_batch()
        if ch.entity_path == ent.META_RUN:
            t = _text_of(rb)
            if t is not None:
                run = json.loads(t)
                dt_s = float(run.get("dt_s") or 0.0)
                dt_ns = int(run.get("dt_ns") or _ns(dt_s))
            continue
        if ch.is_static or ent.SIM_TIME not in rb.schema.names or \
                "Scalars:scalars" not in rb.schema.names:
            continue
        ns = np.asarray(rb.column(ent.SIM_TIME).to_numpy(zero_copy_only=False)
                        .astype("timedelta64[ns]").astype(np.int64), np.int64)
        flat, lens = _list_values(rb.column("Scalars:scalars"))
        if len(lens) == 0 or not np.all(lens == lens[0]):
            continue
        ticks.append(ns)
        vals.append(flat.reshape(len(lens), int(lens[0])))
    if not ticks:
        raise ConfigError(f"{p}: no {want} in the recording (the {site}'s external torque)")
    ns_all = np.concatenate(ticks)
    v_all = np.concatenate(vals) if len({v.shape[1] for v in vals}) == 1 else None
    if v_all is None:
        raise ConfigError(f"{p}: {want} changes width within the recording")
    ns_u, first = np.unique(ns_all, return_index=True)
    if dt_ns <= 0:
        pos = ns_u[ns_u > 0]
        dt_ns = int(np.gcd.reduce(pos)) if len(pos) else 1
    tick = ns_u // dt_ns
    # t = tick * dt with the run's own float dt: the very times the site asks the operator at
    times = tick.astype(np.float64) * (dt_s if dt_s > 0 else dt_ns * 1e-9)
    return times, np.ascontiguousarray(v_all[first], np.float64)


def _timing_of(view: JointView) -> dict[str, Any]:
    t: dict[str, Any] = {}
    for tr in (view.master, view.slave):
        per = tr["period_s"][1:]
        per = per[np.isfinite(per) & (per > 0)]
        n = max(1, len(tr))
        t[tr.site] = {
            "period_p50_s": float(np.percentile(per, 50)) if len(per) else None,
            "period_p99_s": float(np.percentile(per, 99)) if len(per) else None,
            "period_p999_s": float(np.percentile(per, 99.9)) if len(per) else None,
            "overruns": int(np.nansum(tr["overrun"])),
            "deadline_miss_fraction": float(np.nansum(tr["overrun"])) / n,
        }
    return t


__all__ = ["AsyncRecorder", "LiveJoiner", "Recorder", "RecordingData", "StoredScenario",
           "ViewerServer", "dashboard_blueprint", "has_display", "merge_recordings",
           "operator_trace_of", "read_recording", "rerun_cli_path", "scenario_text_of",
           "stored_scenario", "summarize_recording"]
