"""PyBullet facade: one robot, one private physics client, named accessors in joint space.

Set up for torque control as FACTS.md ("PyBullet") requires: default motors disabled
(VELOCITY_CONTROL with zero force), joint damping and linear / angular damping zeroed on every link
and the base, inertia taken from the URDF. Torques are cleared by every `stepSimulation`, so
`apply_torque` must be called before every `step`.

Controlled joints are the revolute joints. Any other movable joint (the panda's two prismatic
fingers) is *locked*: reset to a fixed position (its lower limit if 0 is outside its range, else
0), held there by a stiff position motor, and padded with that position and zero velocity into
every inverse-dynamics, mass-matrix and Jacobian call. M, g, C and J returned here are the blocks
of the controlled joints, i.e. the dynamics of the arm with the locked joints rigid.

Every PyBullet call gets plain lists (numpy arrays can segfault the process) and the client id.
"""

from __future__ import annotations

import contextlib
import math
import os
import pathlib
from collections.abc import Sequence
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
import pybullet_data

from teleop.errors import ConfigError
from teleop.robot.stdio import native_stdout_to_stderr
from teleop.theory.constants import christoffel_matrix, christoffel_tensor

FloatArray = npt.NDArray[np.float64]
#: a joint-space vector: a list of floats (the engine's own, used as it is) or anything numpy
#: reads as one (converted, its shape checked)
Joints = list[float] | npt.ArrayLike

ASSETS_DIR = pathlib.Path(__file__).resolve().parent / "assets"

# Shipped names -> (root, relative path). Root "assets" is this package, "data" is pybullet_data.
SHIPPED: dict[str, tuple[str, str]] = {
    "planar2": ("assets", "planar2.urdf"),
    "kuka_iiwa": ("data", "kuka_iiwa/model.urdf"),
    "franka_panda": ("data", "franka_panda/panda.urdf"),
}

# Used when the URDF gives no (or a zero) limit; reported through the properties, never hidden.
DEFAULT_QDOT_MAX_RAD_S = 2.0
DEFAULT_TORQUE_LIMIT_NM = 100.0
# Force of the position motor that locks the non-controlled joints (fingers): large against
# anything an arm motion asks of a 0.1 kg finger, so the lock is effectively rigid.
LOCK_FORCE = 1000.0
# PyBullet's joint velocity clamp, lifted from its silent default of 100 rad/s (see the
# constructor): a speed past this is a divergence, not a motion
MAX_JOINT_VELOCITY_RAD_S = 1e4
GRAVITY_M_S2 = 9.81

#: pybullet, imported with the first robot: its import prints a banner, which a command that never
#: loads a robot (``--help``, a scenario error) must not print
p: Any = None


def pybullet() -> Any:
    """The pybullet module (imported on first use)."""
    global p
    if p is None:
        with native_stdout_to_stderr():
            import pybullet as _p
        p = _p
    return p


_EE_NAMES = ("ee", "ee_link", "end_effector", "tool", "tool0", "tcp", "grasptarget")


def resolve_urdf(spec: str) -> pathlib.Path:
    """A shipped name, a path relative to pybullet_data, or a file path -> an existing URDF file."""
    if spec in SHIPPED:
        root, rel = SHIPPED[spec]
        base = ASSETS_DIR if root == "assets" else pathlib.Path(pybullet_data.getDataPath())
        path = base / rel
        if not path.is_file():
            raise ConfigError(f"shipped robot {spec!r}: file {path} is missing")
        return path
    direct = pathlib.Path(spec).expanduser()
    if direct.is_file():
        return direct.resolve()
    in_data = pathlib.Path(pybullet_data.getDataPath()) / spec
    if not direct.is_absolute() and in_data.is_file():
        return in_data
    known = ", ".join(sorted(SHIPPED))
    raise ConfigError(
        f"robot URDF {spec!r} not found (not a file, not in pybullet_data, not one of: {known})"
    )


def _ee_link_index(link_names: list[str]) -> int:
    """A link named like an end effector (last match wins), else the last link."""
    best = -1
    for i, name in enumerate(link_names):
        low = name.lower()
        if low in _EE_NAMES or any(low.endswith("_" + t) for t in _EE_NAMES):
            best = i
    return best if best >= 0 else len(link_names) - 1


class Robot:
    """One fixed-base robot in its own PyBullet client, torque-controlled in joint space."""

    def __init__(
        self,
        urdf: str,
        *,
        gui: bool = False,
        time_step_s: float = 1e-3,
        gravity: bool = True,
    ) -> None:
        self._urdf_path = resolve_urdf(urdf)
        if not (time_step_s > 0.0 and math.isfinite(time_step_s)):
            raise ConfigError(f"time_step_s must be a positive number, got {time_step_s}")
        if gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # A GUI client without a display kills the process with no exception (FACTS.md).
            raise ConfigError("gui=True needs a display (DISPLAY/WAYLAND_DISPLAY is not set)")
        pb = pybullet()
        # what PyBullet's C code prints while it connects and loads (warnings about the URDF)
        # goes to stderr, never into a command's machine-readable stdout
        with native_stdout_to_stderr():
            self._cid: int = pb.connect(pb.GUI if gui else pb.DIRECT)
            if self._cid < 0:
                raise ConfigError("could not start a PyBullet client")
            self._closed = False
            try:
                self._setup(time_step_s, gravity)
            except BaseException:
                self.close()
                raise

    def _setup(self, time_step_s: float, gravity: bool) -> None:
        cid = self._cid
        self.time_step_s = float(time_step_s)
        p.setTimeStep(self.time_step_s, physicsClientId=cid)
        p.setGravity(0.0, 0.0, -GRAVITY_M_S2 if gravity else 0.0, physicsClientId=cid)
        # Meshes resolve relative to the URDF's directory; pybullet_data as a fallback.
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        try:
            body = p.loadURDF(
                str(self._urdf_path),
                useFixedBase=True,
                flags=p.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        except p.error as exc:
            raise ConfigError(
                f"robot URDF {self._urdf_path}: PyBullet cannot load it ({exc})"
            ) from None
        if body < 0:
            raise ConfigError(f"robot URDF {self._urdf_path}: PyBullet cannot load it")
        self._body: int = body
        self._name: str = p.getBodyInfo(body, physicsClientId=cid)[1].decode("utf-8", "replace")

        n_joints = p.getNumJoints(body, physicsClientId=cid)
        link_names: list[str] = []
        movable: list[int] = []  # every 1-DOF joint, in joint order = PyBullet's DOF order
        controlled: list[int] = []
        locked: list[int] = []
        lower: list[float] = []
        upper: list[float] = []
        qdot: list[float] = []
        effort: list[float] = []
        locked_pos: list[float] = []
        for j in range(n_joints):
            info = p.getJointInfo(body, j, physicsClientId=cid)
            jtype, name = info[2], info[1].decode("utf-8", "replace")
            link_names.append(info[12].decode("utf-8", "replace"))
            if jtype == p.JOINT_FIXED:
                continue
            if jtype not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                raise ConfigError(
                    f"robot URDF {self._urdf_path}: joint {name!r} has an unsupported type "
                    f"(only revolute, prismatic and fixed joints)"
                )
            movable.append(j)
            lo, hi = float(info[8]), float(info[9])
            if jtype == p.JOINT_REVOLUTE:
                controlled.append(j)
                # PyBullet reports lower > upper (0, -1) for a joint without limits (continuous).
                if lo >= hi:
                    lo, hi = -math.inf, math.inf
                lower.append(lo)
                upper.append(hi)
                vmax, fmax = float(info[11]), float(info[10])
                qdot.append(vmax if vmax > 0.0 else DEFAULT_QDOT_MAX_RAD_S)
                effort.append(fmax if fmax > 0.0 else DEFAULT_TORQUE_LIMIT_NM)
            else:
                locked.append(j)
                locked_pos.append(min(max(0.0, lo), hi) if lo <= hi else 0.0)
        if not controlled:
            raise ConfigError(f"robot URDF {self._urdf_path}: no revolute joint to control")

        self._link_names = link_names
        self._movable = movable
        self._controlled = controlled
        self._locked = locked
        self._locked_pos = locked_pos
        self._n = len(controlled)
        self._ndof = len(movable)
        # Positions of the controlled / locked joints inside the full DOF vector.
        self._ctrl_in_full = np.array([movable.index(j) for j in controlled], dtype=np.intp)
        self._lock_in_full = np.array([movable.index(j) for j in locked], dtype=np.intp)
        self._padded = self._ndof != self._n
        # every DOF at its lock position (controlled ones filled in per call), and all at 0
        full_template = np.zeros(self._ndof)
        full_template[self._lock_in_full] = locked_pos
        self._full_template: list[float] = full_template.tolist()
        self._zeros_full = [0.0] * self._ndof
        self._ctrl_pos: list[int] = self._ctrl_in_full.tolist()

        self._lower = np.array(lower)
        self._upper = np.array(upper)
        self._qdot_max = np.array(qdot)
        self._torque_limit = np.array(effort)
        self._ee_link = _ee_link_index(link_names)
        # The Jacobian's localPosition is an offset in the link's inertial-frame axes (FACTS.md,
        # bullet3 #4668): keep each link's inertial orientation to rotate a link-frame offset.
        self._inertial_rot = [
            np.array(
                p.getMatrixFromQuaternion(
                    p.getDynamicsInfo(body, j, physicsClientId=cid)[4], physicsClientId=cid
                )
            ).reshape(3, 3)
            for j in range(n_joints)
        ]

        # Torque control (FACTS.md): no damping anywhere, default motors off, fingers locked.
        for link in range(-1, n_joints):
            p.changeDynamics(
                body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                physicsClientId=cid,
            )
        # PyBullet silently clamps every joint at 100 rad/s (FACTS.md): a runaway loop would
        # look pinned there instead of diverging. Lift it far above any real arm; the URDF's
        # own limits are counted in the summary (velocity_limit_ticks), not enforced.
        for j in range(n_joints):
            p.changeDynamics(body, j, maxJointVelocity=MAX_JOINT_VELOCITY_RAD_S,
                             physicsClientId=cid)
        p.setJointMotorControlArray(
            body, controlled, p.VELOCITY_CONTROL, forces=[0.0] * self._n, physicsClientId=cid
        )
        if locked:
            for j, q0 in zip(locked, locked_pos, strict=True):
                p.resetJointState(body, j, q0, 0.0, physicsClientId=cid)
            p.setJointMotorControlArray(
                body, locked, p.POSITION_CONTROL, targetPositions=locked_pos,
                targetVelocities=[0.0] * len(locked), forces=[LOCK_FORCE] * len(locked),
                physicsClientId=cid,
            )

    # -- identity -----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of controlled joints."""
        return self._n

    @property
    def name(self) -> str:
        return self._name

    @property
    def urdf_path(self) -> pathlib.Path:
        return self._urdf_path

    @property
    def client_id(self) -> int:
        return self._cid

    @property
    def body_id(self) -> int:
        return self._body

    @property
    def ee_link(self) -> int:
        return self._ee_link

    @property
    def link_names(self) -> list[str]:
        return list(self._link_names)

    @property
    def locked_joints(self) -> dict[int, float]:
        """PyBullet joint index -> locked position of the movable joints that are not controlled."""
        return dict(zip(self._locked, self._locked_pos, strict=True))

    @property
    def joint_lower(self) -> FloatArray:
        """Lower joint limits (rad); -inf for a joint without limits."""
        return self._lower.copy()

    @property
    def joint_upper(self) -> FloatArray:
        return self._upper.copy()

    @property
    def qdot_max(self) -> FloatArray:
        """URDF velocity limits (rad/s); DEFAULT_QDOT_MAX_RAD_S where the URDF gives none or 0."""
        return self._qdot_max.copy()

    @property
    def torque_limit(self) -> FloatArray:
        """URDF effort limits (N m); DEFAULT_TORQUE_LIMIT_NM where the URDF gives none or 0."""
        return self._torque_limit.copy()

    # -- state ----------------------------------------------------------------------------------
    def reset(self, q: npt.ArrayLike, qd: npt.ArrayLike | None = None) -> None:
        """Teleport the controlled joints to `q` (rad) with velocity `qd` (default 0)."""
        qv = self._vec(q, "q")
        qdv = np.zeros(self._n) if qd is None else self._vec(qd, "qd")
        cid, body = self._cid, self._body
        for j, qj, vj in zip(self._controlled, qv.tolist(), qdv.tolist(), strict=True):
            p.resetJointState(body, j, qj, vj, physicsClientId=cid)
        for j, q0 in zip(self._locked, self._locked_pos, strict=True):
            p.resetJointState(body, j, q0, 0.0, physicsClientId=cid)

    def state(self) -> tuple[list[float], list[float]]:
        """`(q, qd)` of the controlled joints."""
        states = p.getJointStates(self._body, self._controlled, physicsClientId=self._cid)
        return [s[0] for s in states], [s[1] for s in states]

    # -- dynamics -------------------------------------------------------------------------------
    def mass_matrix(self, q: Joints) -> Sequence[Sequence[float]]:
        """`M(q)` (n rows of n) of the controlled joints, locked joints at their lock positions
        (`np.array(...)` makes it a matrix)."""
        M = p.calculateMassMatrix(self._body, self._full(q), physicsClientId=self._cid)
        if self._padded:
            cp = self._ctrl_pos
            return [[M[a][b] for b in cp] for a in cp]
        return M  # type: ignore[no-any-return]

    def _mass_matrix_array(self, q: FloatArray) -> FloatArray:
        return np.array(self.mass_matrix(q), dtype=np.float64)

    def inverse_dynamics(
        self, q: npt.ArrayLike, qd: npt.ArrayLike, qdd: npt.ArrayLike
    ) -> FloatArray:
        """`M(q) qdd + C(q, qd) qd + g(q)` for the controlled joints (simulation gravity)."""
        tau = p.calculateInverseDynamics(
            self._body, self._full(q), self._full(qd, vel=True), self._full(qdd, vel=True),
            physicsClientId=self._cid,
        )
        return self._ctrl(tau)

    def gravity(self, q: Joints) -> list[float]:
        """`g(q) = ID(q, 0, 0)`; zero if the robot was made with `gravity=False`."""
        tau = p.calculateInverseDynamics(
            self._body, self._full(q), self._zeros_full, self._zeros_full,
            physicsClientId=self._cid,
        )
        if self._padded:
            return [tau[j] for j in self._ctrl_pos]
        return list(tau)

    def coriolis(self, q: npt.ArrayLike, qd: npt.ArrayLike) -> FloatArray:
        """`C(q, qd) qd = ID(q, qd, 0) - g(q)`."""
        qf = self._full(q)
        cid, body, z = self._cid, self._body, self._zeros_full
        h = p.calculateInverseDynamics(body, qf, self._full(qd, vel=True), z, physicsClientId=cid)
        g = p.calculateInverseDynamics(body, qf, z, z, physicsClientId=cid)
        return self._ctrl(h) - self._ctrl(g)

    def christoffel_tensor(self, q: npt.ArrayLike) -> FloatArray:
        """`Gamma[k, j, l]` at `q` by central differences of M (eps 1e-6)."""
        return christoffel_tensor(self._mass_matrix_array, self._vec(q, "q"))

    def christoffel(self, q: npt.ArrayLike, x: npt.ArrayLike) -> FloatArray:
        """The Christoffel matrix `C(q, x)` (n x n): `M' - 2 C(q, q')` is skew (THEORY.md P.2)."""
        return christoffel_matrix(self.christoffel_tensor(q), self._vec(x, "x"))

    def jacobian(
        self,
        q: npt.ArrayLike,
        link: int | None = None,
        local_position: tuple[float, float, float] | npt.ArrayLike = (0.0, 0.0, 0.0),
    ) -> FloatArray:
        """Geometric Jacobian (6 x n, linear rows first, world axes) of a point on `link`.

        `local_position` is in the link frame (the URDF link origin's axes; default the origin),
        `link` defaults to `ee_link`.
        """
        li = self._ee_link if link is None else int(link)
        if not 0 <= li < len(self._link_names):
            raise ValueError(f"link index {li} out of range 0..{len(self._link_names) - 1}")
        off = np.asarray(local_position, dtype=np.float64).reshape(3)
        # PyBullet wants the offset in the inertial frame's axes: rotate link -> inertial.
        off_inertial = self._inertial_rot[li].T @ off
        lin, ang = p.calculateJacobian(
            self._body, li, off_inertial.tolist(), self._full(q), self._zeros_full,
            self._zeros_full, physicsClientId=self._cid,
        )
        J = np.vstack([np.array(lin, dtype=np.float64), np.array(ang, dtype=np.float64)])
        return J[:, self._ctrl_in_full] if self._padded else J

    def link_pose(self, link: int | None = None) -> tuple[FloatArray, FloatArray]:
        """World position and quaternion (x, y, z, w) of a link frame (URDF origin; float32)."""
        li = self._ee_link if link is None else int(link)
        st = p.getLinkState(
            self._body, li, computeForwardKinematics=True, physicsClientId=self._cid
        )
        return np.array(st[4], dtype=np.float64), np.array(st[5], dtype=np.float64)

    def ee_position(self) -> FloatArray:
        """World position of the end-effector link frame in the current state."""
        return self.link_pose(self._ee_link)[0]

    # -- actuation ------------------------------------------------------------------------------
    def apply_torque(self, tau: Joints) -> None:
        """Joint torques (N m) for the next `step` only; not saturated here (the caller counts)."""
        t = tau if type(tau) is list else np.asarray(tau, dtype=np.float64).tolist()
        if len(t) != self._n:
            raise ValueError(f"tau has {len(t)} entries, robot {self._name} has {self._n} joints")
        p.setJointMotorControlArray(
            self._body, self._controlled, p.TORQUE_CONTROL, forces=t, physicsClientId=self._cid
        )

    def step(self) -> None:
        """Advance the simulation by `time_step_s` (semi-implicit Euler)."""
        p.stepSimulation(physicsClientId=self._cid)

    # -- lifetime -------------------------------------------------------------------------------
    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self._cid)

    def __enter__(self) -> Robot:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Robot({self._name!r}, n={self._n}, urdf={str(self._urdf_path)!r})"

    # -- helpers --------------------------------------------------------------------------------
    def _vec(self, v: npt.ArrayLike, what: str) -> FloatArray:
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (self._n,):
            raise ValueError(f"{what} must have shape ({self._n},), got {a.shape}")
        return a

    def _full(self, v: Joints, vel: bool = False) -> list[float]:
        """Controlled joint positions -> all movable DOFs, locked ones at their lock position (at
        0 for velocities, ``vel``), as a list: PyBullet gets plain lists (FACTS.md). A list (the
        engine's own state) is taken as it is; anything else is converted, its shape checked."""
        x: list[float] = v if type(v) is list else self._vec(v, "joint vector").tolist()
        if len(x) != self._n:
            raise ValueError(f"expected {self._n} joint values, got {len(x)}")
        if not self._padded:
            return x
        full = (self._zeros_full if vel else self._full_template).copy()
        for i, j in enumerate(self._ctrl_pos):
            full[j] = x[i]
        return full

    def _ctrl(self, tau_full: Any) -> FloatArray:
        a = np.array(tau_full, dtype=np.float64)
        return a[self._ctrl_in_full] if self._padded else a
