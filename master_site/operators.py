"""Operator models: what the hand on the master does (``[operator] model``).

Every model returns a joint torque ``tau_h`` whose Euclidean norm is clipped to ``tau_max_nm``
(taubar_h of assumption A.2: a bound on the whole vector, not per joint), and is zero from
``release_s`` on (the operator lets go). ``space = "cartesian"`` applies a force at the end
effector as ``J^T F``; ``"joint"`` applies joint torques directly.

- ``impedance``: a hand pulling toward a reference with a spring and a damper. ``reference``:
  ``hold`` (the master's start pose: the operator holds the handle still while the slave is
  pulled over), ``sine``, ``steps``, or ``path`` (CSV ``t, q_1..q_n`` in joint space, or
  ``t, x, y, z`` in Cartesian space; linear interpolation, held after the end).
- ``force``: open-loop profiles ``step``, ``ramp``, ``sine``, ``chirp``, ``pulses`` along
  ``direction``, of size ``magnitude_nm`` (default ``tau_max_nm``).
- ``replay``: a recorded operator torque trace (CSV ``t, tau_1..tau_n``, or a run's ``.rrd``:
  the master's recorded ``tau_ext``), zero-order hold.
- ``gui``: PyBullet debug sliders set a joint reference (needs ``--gui`` and a display).
- ``none``: no operator.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from teleop.errors import ConfigError
from teleop.plan import Plan
from teleop.robot.arm import Robot
from teleop.scenario import OperatorConfig
from teleop.theory.gains import Vec


def clip_norm(tau: Vec, bound: float) -> Vec:
    """Scale ``tau`` down to norm ``bound`` (direction kept)."""
    # sqrt(tau . tau) is what np.linalg.norm computes for a vector, without its ~1.5 us of
    # dispatch per tick
    nrm = math.sqrt(float(tau.dot(tau)))
    if nrm > bound:
        return tau * (bound / nrm)
    return tau


def read_csv_table(path: str | Path, key: str, width: int | None) -> tuple[Vec, np.ndarray]:
    """A numeric CSV (optional header row) -> (t, values); errors name the key and the file."""
    p = Path(path)
    try:
        with p.open(newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except OSError as e:
        raise ConfigError(f"{key}: cannot read {p}: {e.strerror or e}") from None
    try:
        float(rows[0][0])
    except (ValueError, IndexError):
        rows = rows[1:]  # a header
    try:
        data = np.array([[float(x) for x in r] for r in rows], dtype=float)
    except ValueError as e:
        raise ConfigError(f"{key}: {p}: not a numeric table ({e})") from None
    if data.ndim != 2 or len(data) < 1:
        raise ConfigError(f"{key}: {p}: no rows")
    if width is not None and data.shape[1] != width + 1:
        raise ConfigError(f"{key}: {p}: expected {width + 1} columns (t and {width} values), "
                          f"got {data.shape[1]}")
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"{key}: {p}: non-finite values")
    if np.any(np.diff(data[:, 0]) < 0):
        raise ConfigError(f"{key}: {p}: time column must not decrease")
    return data[:, 0], data[:, 1:]


class Operator:
    """Base: bounds, release, joint or Cartesian application."""

    def __init__(self, cfg: OperatorConfig, robot: Robot, q0: Vec) -> None:
        self.cfg = cfg
        self.robot = robot
        self.q0 = q0
        self.n = len(q0)
        self.bound = cfg.tau_max_nm
        self.release = cfg.release_s
        self.zero = np.zeros(self.n)
        self.cart = cfg.space == "cartesian"
        self.x0 = robot.ee_position() if self.cart else np.zeros(3)

    def raw(self, t: float, q: Vec, qd: Vec) -> Vec:
        raise NotImplementedError

    def torque(self, t: float, q: Vec, qd: Vec) -> tuple[Vec, Vec]:
        if self.release is not None and t >= self.release:
            return self.zero, self.zero
        tau = clip_norm(self.raw(t, q, qd), self.bound)
        return tau, tau

    def _jt(self, q: Vec, F: Vec) -> Vec:
        J = self.robot.jacobian(q)[:3]
        return np.asarray(J.T @ F, float)

    def _vec(self, v: list[float] | float, width: int, key: str) -> Vec:
        if isinstance(v, list):
            if len(v) != width:
                raise ConfigError(f"operator.{key}: expected {width} entries, got {len(v)}")
            return np.array(v, float)
        return np.full(width, float(v))


class NoOperator(Operator):
    def raw(self, t: float, q: Vec, qd: Vec) -> Vec:
        return self.zero


class Impedance(Operator):
    def __init__(self, cfg: OperatorConfig, robot: Robot, q0: Vec) -> None:
        super().__init__(cfg, robot, q0)
        w = 3 if self.cart else self.n
        self.K, self.B = cfg.stiffness, cfg.damping  # read once: the config is a model
        self.amp = self._vec(cfg.amplitude_rad, w, "amplitude_rad")
        self.ref: Callable[[float], Vec]
        base = self.x0 if self.cart else q0
        f = cfg.frequency_hz
        if cfg.reference == "hold":
            self.ref = lambda t: base
        elif cfg.reference == "sine":
            self.ref = lambda t: base + self.amp * math.sin(2 * math.pi * f * t)
        elif cfg.reference == "steps":
            per = cfg.step_period_s
            self.ref = lambda t: base + self.amp * (1.0 if int(t // per) % 2 == 0 else -1.0)
        else:
            if cfg.path is None:
                raise ConfigError("operator.path: reference = 'path' needs a CSV path")
            tt, vals = read_csv_table(cfg.path, "operator.path", w)
            self.ref = lambda t: np.array([np.interp(t, tt, vals[:, j]) for j in range(w)])

    def raw(self, t: float, q: Vec, qd: Vec) -> Vec:
        K, B = self.K, self.B
        if self.cart:
            J = self.robot.jacobian(q)[:3]
            x = self.robot.ee_position()
            F = K * (self.ref(t) - x) - B * (J @ qd)
            return np.asarray(J.T @ F, float)
        # array * scalar, not scalar * array: the same products (IEEE multiplication
        # commutes), without float.__mul__ failing first and falling back to the array's
        return (self.ref(t) - q) * K - qd * B


class Force(Operator):
    def __init__(self, cfg: OperatorConfig, robot: Robot, q0: Vec) -> None:
        super().__init__(cfg, robot, q0)
        w = 3 if self.cart else self.n
        d = np.ones(w) if cfg.direction is None else self._vec(cfg.direction, w, "direction")
        nrm = float(np.linalg.norm(d))
        if nrm == 0:
            raise ConfigError("operator.direction: must not be the zero vector")
        self.dir = d / nrm
        self.mag = cfg.tau_max_nm if cfg.magnitude_nm is None else cfg.magnitude_nm
        # a chirp sweeps until the release (or over 10 s without one)
        self.sweep_s = (cfg.release_s or 10.0) - cfg.start_s

    def level(self, t: float) -> float:
        c = self.cfg
        s = t - c.start_s
        if s < 0:
            return 0.0
        if c.profile == "step":
            return 1.0
        if c.profile == "ramp":
            return min(1.0, s / c.ramp_s)
        if c.profile == "sine":
            return math.sin(2 * math.pi * c.frequency_hz * s)
        if c.profile == "chirp":
            f0, f1 = c.frequency_hz, c.chirp_f1_hz
            T = max(self.sweep_s, 1e-9)
            return math.sin(2 * math.pi * (f0 * s + (f1 - f0) * s * s / (2 * T)))
        # pulses
        return 1.0 if (s % c.pulse_period_s) < c.pulse_width_s else 0.0

    def raw(self, t: float, q: Vec, qd: Vec) -> Vec:
        v = self.mag * self.level(t) * self.dir
        return self._jt(q, v) if self.cart else v


class Replay(Operator):
    def __init__(self, cfg: OperatorConfig, robot: Robot, q0: Vec) -> None:
        super().__init__(cfg, robot, q0)
        if cfg.trace is None:
            raise ConfigError("operator.trace: model = 'replay' needs a CSV trace path "
                              "(or a run's .rrd)")
        if str(cfg.trace).endswith(".rrd"):  # the master's tau_ext of a recorded run
            from teleop.recording.stored import operator_trace_of

            try:
                self.t, self.vals = operator_trace_of(cfg.trace)
            except ConfigError as e:
                raise ConfigError(f"operator.trace: {e}") from None
            if self.vals.shape[1] != self.n:
                raise ConfigError(f"operator.trace: {cfg.trace}: the recorded operator torque "
                                  f"has {self.vals.shape[1]} joints, this robot {self.n}")
        else:
            self.t, self.vals = read_csv_table(cfg.trace, "operator.trace", self.n)

    def raw(self, t: float, q: Vec, qd: Vec) -> Vec:
        i = int(np.searchsorted(self.t, t + 1e-12, side="right")) - 1
        if i < 0:
            return self.zero
        return np.asarray(self.vals[i], float)


class Sliders(Impedance):
    """Debug sliders in the PyBullet window set the joint reference of an impedance hand."""

    def __init__(self, cfg: OperatorConfig, robot: Robot, q0: Vec) -> None:
        super().__init__(cfg.model_copy(update={"reference": "hold", "space": "joint"}),
                         robot, q0)
        import pybullet as p

        self.p = p
        lo, hi = robot.joint_lower, robot.joint_upper
        self.ids = [p.addUserDebugParameter(f"q{j + 1}", float(lo[j]), float(hi[j]), float(q0[j]),
                                            physicsClientId=robot.client_id)
                    for j in range(self.n)]
        self.ref = self._read

    def _read(self, t: float) -> Vec:
        cid = self.robot.client_id
        return np.array([self.p.readUserDebugParameter(i, physicsClientId=cid)
                         for i in self.ids])


def make_operator(plan: Plan, robot: Robot, *, gui: bool = False) -> Operator:
    cfg = plan.scenario.s.operator
    q0 = plan.q0["master"]
    if cfg.model == "gui" and not gui:
        raise ConfigError("operator.model = 'gui' needs the master started with --gui")
    cls: type[Operator] = {"none": NoOperator, "impedance": Impedance, "force": Force,
                           "replay": Replay, "gui": Sliders}[cfg.model]
    return cls(cfg, robot, q0)
