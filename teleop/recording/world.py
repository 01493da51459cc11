"""The 3D view of a run: both robots from the URDF (static geometry, then joint transforms at
``WORLD_RATE_HZ`` of simulated time), side by side, labelled, and the slave's wall."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from teleop.observe.telemetry import Arr, SiteTrace
from teleop.recording import entities as ent
from teleop.recording.columns import COLORS, Columns
from teleop.recording.sdk import rr
from teleop.robot.geometry import quat_x_to, wall_plane

#: 3D joint poses per second of simulated time (the plots get every tick)
WORLD_RATE_HZ = 50.0
#: where the two robots stand in the 3D view (m along y), so that their reaches do not overlap
WORLD_OFFSET_M: dict[str, tuple[float, float, float]] = {
    "master": (0.0, 2.25, 0.0), "slave": (0.0, -2.25, 0.0)}
#: drawn size of the slave's wall / soft object (the physics box in slave_site is larger)
WALL_DRAW_HALF_THICKNESS_M = 0.05
WALL_DRAW_HALF_SIZE_M = (1.5, 0.5)  # in the wall plane: along y, along z
ROBOT_LABEL_HEIGHT_M = 0.3  # the "master" / "slave" label above each base
#: primitive shapes of a URDF's visuals (component prefix -> archetype)
_SHAPES: dict[str, Any] = {"Boxes3D": rr.Boxes3D, "Cylinders3D": rr.Cylinders3D,
                           "Ellipsoids3D": rr.Ellipsoids3D, "Capsules3D": rr.Capsules3D}


@dataclass
class _Posed:
    joints: list[Any]  # rr.urdf.UrdfJoint, one per controlled joint, in q order
    stride: int  # ticks between two poses


class World:
    """What one recorder draws in 3D: ``log_static`` once per site, ``log_poses`` per batch."""

    def __init__(self, cols: Columns, rate_hz: float = WORLD_RATE_HZ,
                 say: Callable[[str], None] = print) -> None:
        self.cols = cols
        self.rate_hz = rate_hz
        self._say = say
        self._posed: dict[str, _Posed] = {}

    def log_static(self, plan: Any, sites: Iterable[str] = ent.SITES) -> None:
        """Static robot geometry from the URDF (distinct entity and frame prefixes per robot),
        each base placed in /world, and the slave's wall."""
        rec = self.cols.rec
        stride = max(1, int(round(1.0 / (float(plan.dt_s) * self.rate_hz))))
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
            self._geometry(tree, root, ent.world_robot(site))
            base = f"{ent.world_frame_prefix(site)}{tree.root_link().name}"
            rec.log(f"{root}/base_pose", rr.Transform3D(
                translation=WORLD_OFFSET_M.get(site, (0.0, 0.0, 0.0)),
                parent_frame=ent.WORLD_FRAME, child_frame=base), static=True)
            # which robot is which (both come from one URDF, so they look the same)
            rec.log(f"{root}/label", rr.Points3D(
                [[0.0, 0.0, ROBOT_LABEL_HEIGHT_M]], radii=[0.03],
                colors=[COLORS.get(site, COLORS["master"])[0]], labels=[site],
                show_labels=True), rr.CoordinateFrame(base), static=True)
            movable = [j for j in tree.joints()
                       if j.joint_type in ("revolute", "continuous")]
            for j in tree.joints():  # PyBullet locks prismatic joints (fingers): draw them so
                if j.joint_type == "prismatic":
                    lo, hi = j.limit_lower, j.limit_upper
                    pos = min(max(0.0, lo), hi) if lo <= hi else 0.0
                    rec.log(ent.world_joint(site, j.name), j.compute_transform(pos, False),
                            static=True)
            if len(movable) == plan.n:
                self._posed[site] = _Posed(movable, stride)
            else:
                self._say(f"rerun: {urdf.name}: {len(movable)} revolute joints in the URDF, "
                          f"{plan.n} controlled; no joint poses in 3D")
            if site == "slave":
                self._wall(plan, base)

    def _geometry(self, tree: Any, root: str, robot: str) -> None:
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
        self.cols.rec.send_chunks(chunks)
        # the URDF's boxes, cylinders and spheres come as primitives, which Rerun draws as
        # wireframes by default: fill them (meshes are solid anyway)
        for path, arch in solid:
            self.cols.rec.log(path, arch.from_fields(fill_mode="solid"), static=True)

    def _wall(self, plan: Any, base_frame: str) -> None:
        env = plan.scenario.s.environment
        if env.scene not in ("wall", "soft"):
            return
        point, n = wall_plane(env.position_m, env.normal)
        center = point - n * WALL_DRAW_HALF_THICKNESS_M  # the face lies in the plane
        color = (200, 80, 80, 90) if env.scene == "wall" else (80, 160, 200, 90)
        self.cols.rec.log(ent.WORLD_WALL, rr.Boxes3D(
            centers=[center.tolist()],
            half_sizes=[[WALL_DRAW_HALF_THICKNESS_M, *WALL_DRAW_HALF_SIZE_M]],
            quaternions=[quat_x_to(n)], colors=[color], fill_mode="solid",
            labels=[env.scene]), rr.CoordinateFrame(base_frame), static=True)

    def log_poses(self, trace: SiteTrace, dt: float, wall_time_s: Arr | None) -> None:
        """The joint transforms of the batch's ticks on the pose stride."""
        w = self._posed.get(trace.site)
        if w is None or "q" not in trace.cols:
            return
        sel = np.flatnonzero(trace.tick % w.stride == 0)
        if len(sel) == 0:
            return
        idx = self.cols.index(trace.tick[sel], dt, None if wall_time_s is None
                              else np.asarray(wall_time_s)[sel])
        q = trace.cols["q"][sel]
        for i, j in enumerate(w.joints):
            self.cols.rec.send_columns(ent.world_joint(trace.site, j.name), indexes=idx,
                                       columns=j.compute_transform_columns(q[:, i].tolist(),
                                                                           clamp=False))
