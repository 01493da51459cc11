"""Robot constants of a URDF (lambda_1, lambda_2, c, c_A, c_M), computed once and cached on disk.

The cache is one JSON file per (URDF content, parameters, method version) under
`$TELEOP_CACHE_DIR/constants/`, default `~/.cache/teleop/constants/`. The key hashes the URDF
file's bytes (not its path), so an edited URDF is recomputed and a copy elsewhere is a hit.
Meshes do not enter the key: with `URDF_USE_INERTIA_FROM_FILE` the inertias come from the URDF.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import pathlib
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

import numpy as np

from teleop.lifecycle import leave_if_stopping
from teleop.robot.arm import Robot, resolve_urdf
from teleop.theory.constants import N_ITERS, N_STARTS, RobotConstants, estimate_constants

# Bump when the estimation method changes, so stale cached numbers are not reused.
# 2: c_A and c_M (the inertia schedule's constants) added; lambda_1, lambda_2, c unchanged.
METHOD_VERSION = 2
CACHE_ENV = "TELEOP_CACHE_DIR"
#: how long a process waits for another one computing the same constants before it computes them
#: itself (the iiwa takes ~10 s on one core of the 2-core VM; a run's processes plan at once):
#: well inside the launcher's 60 s for a child to be ready, so a stuck holder costs a waiter this
#: much and not its run
LOCK_WAIT_S = 30.0

T = TypeVar("T")


def cache_dir() -> pathlib.Path:
    """Where cached constants live: `$TELEOP_CACHE_DIR/constants` or `~/.cache/teleop/constants`."""
    root = os.environ.get(CACHE_ENV)
    base = pathlib.Path(root).expanduser() if root else pathlib.Path.home() / ".cache" / "teleop"
    return base / "constants"


def cache_key(
    urdf_path: pathlib.Path, *, n_samples: int, seed: int, margin: float, refine: int
) -> str:
    """sha256 of the URDF bytes and every parameter that changes the result."""
    h = hashlib.sha256()
    h.update(urdf_path.read_bytes())
    params = {
        "method_version": METHOD_VERSION,
        "n_samples": n_samples,
        "seed": seed,
        "margin": margin,
        "refine": refine,
        "n_starts": N_STARTS,
        "n_iters": N_ITERS,
    }
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def constants_for(
    urdf_spec: str,
    *,
    n_samples: int = 2000,
    seed: int = 0,
    margin: float = 0.10,
    refine: int = 8,
    use_cache: bool = True,
) -> RobotConstants:
    """Constants of the robot `urdf_spec` (see `teleop.robot.arm.resolve_urdf`) over its joint box.

    A cache hit returns in milliseconds; a miss builds a Robot (no gravity: it does not enter M)
    and runs `estimate_constants` (about 2 s for the iiwa or the panda at 2000 samples).
    """
    path = resolve_urdf(urdf_spec)
    key = cache_key(path, n_samples=n_samples, seed=seed, margin=margin, refine=refine)
    file = cache_dir() / f"{key}.json"
    if not use_cache:
        return _estimate(path, n_samples=n_samples, seed=seed, margin=margin, refine=refine)[0]

    def compute() -> RobotConstants:
        rc, name = _estimate(path, n_samples=n_samples, seed=seed, margin=margin, refine=refine)
        store_json(file, {"urdf": str(path), "robot": name, "constants": rc.to_dict()})
        return rc

    return compute_once(file, lambda: _load(file), compute)


def compute_once(file: pathlib.Path, load: Callable[[], T | None], compute: Callable[[], T]) -> T:
    """A cached value: ``load()`` (None: a miss), else ``compute()``, which stores it in
    ``file``. The processes of one run plan at once, so a miss is computed under
    ``computing(file)``: one computes, the others wait and then ``load`` its file."""
    got = load()
    if got is not None:
        return got
    with computing(file):
        got = load()
        return got if got is not None else compute()


def _estimate(path: pathlib.Path, *, n_samples: int, seed: int, margin: float,
              refine: int) -> tuple[RobotConstants, str]:
    with Robot(str(path), gravity=False) as robot:
        rc = estimate_constants(
            lambda q: np.array(robot.mass_matrix(q)),
            robot.joint_lower,
            robot.joint_upper,
            n_samples=n_samples,
            seed=seed,
            margin=margin,
            refine=refine,
        )
        return rc, robot.name


@contextlib.contextmanager
def computing(file: pathlib.Path, wait_s: float = LOCK_WAIT_S) -> Iterator[bool]:
    """Held while this process computes what goes into ``file``: an advisory lock on
    ``file``'s ``.lock`` beside it, so that processes computing the same value at once take
    turns (the first computes, the next finds its file). Yields whether the lock is held: a
    cache that cannot be locked (read-only, no flock) or a holder slower than ``wait_s`` (a
    stopped process) is waited out, then the value is computed anyway. The kernel drops the
    lock of a process that dies."""
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        # read-only is enough for flock (and opens another user's lock file in a shared cache)
        fd = os.open(file.with_suffix(".lock"), os.O_RDONLY | os.O_CREAT, 0o644)
    except OSError:
        yield False
        return
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                held = True
                break
            except BlockingIOError:
                leave_if_stopping(f"waiting for {file.name}")
                if time.monotonic() >= deadline:
                    held = False
                    break
                time.sleep(0.05)
            except OSError:
                held = False
                break
        yield held
    finally:
        os.close(fd)  # releases the lock


def _load(file: pathlib.Path) -> RobotConstants | None:
    """The cached constants, or None when absent or unreadable (then they are recomputed)."""
    try:
        data = json.loads(file.read_text())
        return RobotConstants.from_dict(data["constants"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def store_json(file: pathlib.Path, data: dict[str, object]) -> None:
    """Atomic write (temp file + rename), so concurrent runs never read half a file; a cache
    that cannot be written is no error (the value is only recomputed next time)."""
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, prefix=".tmp-", suffix=".json")
    except OSError:
        return  # a read-only cache must not break certify: the constants are returned uncached
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
        os.replace(tmp, file)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
