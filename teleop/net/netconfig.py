"""The `[network]` table of a scenario: what the middleman does to each direction.

The table holds defaults for both directions; `[network.master_to_slave]` and
`[network.slave_to_master]` override any key for one direction. `NetworkConfig.channel()` resolves
the overrides and the model defaults into a frozen, fully specified `ChannelSpec` and checks the
one rule that matters for the certificate: the delay the middleman adds never exceeds

    cap = delay_max_s - margin_s

where `delay_max_s` is the dbar the certificate is computed for and `margin_s` is what the rest of
the path adds on top of the emulated delay (the sample waits up to one control period before the
receiving site reads it, plus the transport itself in wall mode). The cap depends on the clock and
the control period, so the check lives in `channel()`, not in a field validator.

Example::

    [network]
    delay_max_s = 0.05
    model = "walk"          # constant | uniform | normal | pareto | walk | trace
    min_s = 0.005
    max_s = 0.040
    loss = 0.01
    fifo = true

    [network.slave_to_master]
    model = "constant"
    delay_s = 0.02
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal, cast

from pydantic import BaseModel, ConfigDict, Field

from teleop.errors import ConfigError
from teleop.net.roles import DIRECTIONS, Direction

ModelName = Literal["constant", "uniform", "normal", "pareto", "walk", "trace"]
Clock = Literal["wall", "lockstep"]

# Wall mode: besides the one-period hold, the margin covers the Zenoh hop from the middleman to
# the site (FACTS: p99.9 of one loopback hop is 2-3 ms on this VM; 2 ms is the documented default).
WALL_TRANSPORT_MARGIN_S: Final = 0.002

# The parameters each model reads. A key set for a model that ignores it is a scenario error:
# it is almost always a typo or a forgotten `model = ...` line.
MODEL_PARAMS: Final[dict[str, tuple[str, ...]]] = {
    "constant": ("delay_s",),
    "uniform": ("min_s", "max_s"),
    "normal": ("mean_s", "std_s", "min_s", "max_s"),
    "pareto": ("min_s", "scale_s", "alpha", "max_s"),
    "walk": ("min_s", "max_s", "step_s"),
    "trace": ("path",),
}
_ALL_PARAMS: Final = ("delay_s", "min_s", "max_s", "mean_s", "std_s", "scale_s", "alpha", "step_s")

_Seconds = Field(default=None, ge=0.0, allow_inf_nan=False)
_Probability = Field(default=None, ge=0.0, le=1.0, allow_inf_nan=False)


class BurstConfig(BaseModel):
    """Gilbert-Elliott loss: a two-state Markov chain stepped once per message.

    In state good a message is lost with `loss_good`, in state bad with `loss_bad`. The stationary
    share of bad is `p_good_bad / (p_good_bad + p_bad_good)`; mean burst length `1 / p_bad_good`.
    `p_good_bad = 0` switches bursts off (useful to override a shared table in one direction).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    p_good_bad: float = Field(ge=0.0, le=1.0, allow_inf_nan=False)
    p_bad_good: float = Field(gt=0.0, le=1.0, allow_inf_nan=False)
    loss_good: float = Field(default=0.0, ge=0.0, le=1.0, allow_inf_nan=False)
    loss_bad: float = Field(default=1.0, ge=0.0, le=1.0, allow_inf_nan=False)

    @property
    def stationary_bad(self) -> float:
        return self.p_good_bad / (self.p_good_bad + self.p_bad_good)

    @property
    def mean_loss(self) -> float:
        pb = self.stationary_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad


class _ChannelKeys(BaseModel):
    """Keys that may appear both in `[network]` and in a direction sub-table (None = inherit)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: ModelName | None = None
    delay_s: float | None = _Seconds
    min_s: float | None = _Seconds
    max_s: float | None = _Seconds
    mean_s: float | None = _Seconds
    std_s: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    scale_s: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    alpha: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    step_s: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    path: str | None = Field(default=None, min_length=1)
    loss: float | None = _Probability
    burst: BurstConfig | None = None
    duplicate: float | None = _Probability
    fifo: bool | None = None
    margin_s: float | None = _Seconds


class DirectionConfig(_ChannelKeys):
    """`[network.master_to_slave]` or `[network.slave_to_master]`: overrides for one direction."""

    delay_max_s: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)


@dataclass(frozen=True)
class ChannelSpec:
    """One direction, fully resolved: what `netem.models.Channel` needs and nothing to look up.

    `params` holds exactly the keys of `MODEL_PARAMS[model]` that are numbers (seconds, or the
    Pareto `alpha`); a trace keeps its absolute file path in `trace_path`. Treat `params` as
    read-only.
    """

    direction: Direction
    model: ModelName
    params: dict[str, float]
    cap_s: float
    margin_s: float
    dbar_s: float
    loss: float
    burst: BurstConfig | None
    duplicate: float
    fifo: bool
    clock: Clock
    dt_s: float
    trace_path: str | None = None
    trace_max_s: float | None = field(default=None, compare=False)

    def summary(self) -> dict[str, object]:
        """A plain-data view (for the start message, records and the run summary)."""
        return {
            "direction": self.direction,
            "model": self.model,
            "params": dict(self.params),
            "cap_s": self.cap_s,
            "margin_s": self.margin_s,
            "dbar_s": self.dbar_s,
            "loss": self.loss,
            "burst": None if self.burst is None else self.burst.model_dump(),
            "duplicate": self.duplicate,
            "fifo": self.fifo,
            "clock": self.clock,
            "dt_s": self.dt_s,
            "trace_path": self.trace_path,
        }


class NetworkConfig(_ChannelKeys):
    """The `[network]` table: keys here apply to both directions unless a sub-table overrides."""

    delay_max_s: float = Field(default=0.05, gt=0.0, allow_inf_nan=False)
    master_to_slave: DirectionConfig | None = None
    slave_to_master: DirectionConfig | None = None

    def _override(self, direction: Direction) -> DirectionConfig:
        sub = self.master_to_slave if direction == "master_to_slave" else self.slave_to_master
        return sub if sub is not None else DirectionConfig()

    def _lookup(self, direction: Direction, key: str) -> tuple[object, str]:
        """The value of `key` for `direction` and the dotted name of the table it came from."""
        sub = self._override(direction)
        value = getattr(sub, key)
        if value is not None:
            return value, f"network.{direction}.{key}"
        return getattr(self, key), f"network.{key}"

    def dbar(self, direction: Direction) -> float:
        """The certificate's delay bound dbar for one direction (seconds)."""
        value, _ = self._lookup(direction, "delay_max_s")
        assert isinstance(value, float)
        return value

    def model_for(self, direction: Direction) -> ModelName:
        value, _ = self._lookup(direction, "model")
        if value is None:
            return "constant"
        assert isinstance(value, str)
        return cast(ModelName, value)

    def channel(
        self,
        direction: Direction,
        *,
        clock: str,
        dt_s: float,
        base_dir: Path | str | None = None,
    ) -> ChannelSpec:
        """Resolve one direction into a `ChannelSpec`; raise ConfigError naming the bad key.

        `clock` is "wall" or "lockstep", `dt_s` the control period. `base_dir` resolves a relative
        trace path (pass the scenario file's folder); default: the current directory.

        In lockstep the cap is rounded down to a whole number of control periods: a delay is
        delivered at tick `j + ceil(d / dt)`, so a cap that is not a multiple of dt would let the
        quantized delay exceed `delay_max_s - margin_s` by up to one period.
        """
        if direction not in DIRECTIONS:
            raise ConfigError(f"unknown direction {direction!r}; expected one of {DIRECTIONS}")
        if clock not in ("wall", "lockstep"):
            raise ConfigError(f"clock = {clock!r}: expected 'wall' or 'lockstep'")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError(f"control period dt_s = {dt_s!r} must be a positive number")
        clock_: Clock = "wall" if clock == "wall" else "lockstep"

        dbar_s = self.dbar(direction)
        margin_v, margin_key = self._lookup(direction, "margin_s")
        if margin_v is None:
            margin_s = dt_s + WALL_TRANSPORT_MARGIN_S if clock_ == "wall" else dt_s
            margin_key = f"network.margin_s (default for {clock_})"
        else:
            assert isinstance(margin_v, float)
            margin_s = margin_v
        cap_s = dbar_s - margin_s
        cap_how = "delay_max_s - margin_s"
        if clock_ == "lockstep" and cap_s >= 0.0:
            whole = math.floor(cap_s / dt_s + 1e-9) * dt_s
            if whole < cap_s - 1e-12:
                cap_how += f" rounded down to whole ticks of {dt_s:g} s"
            cap_s = min(cap_s, whole)
        if cap_s < 0.0:
            raise ConfigError(
                f"{margin_key} = {margin_s:g} leaves no room for delay: "
                f"delay_max_s - margin_s = {dbar_s:g} - {margin_s:g} < 0"
            )
        cap_s = max(cap_s, 0.0)
        cap_text = f"the cap {cap_how} = {cap_s:g}"

        model = self.model_for(direction)
        self._check_unused(direction, model)

        def get(key: str, default: float | None) -> tuple[float, str]:
            value, where = self._lookup(direction, key)
            if value is None:
                if default is None:
                    raise ConfigError(
                        f"network model {model!r} ({direction}) needs {key}: "
                        f"set network.{key} or network.{direction}.{key}"
                    )
                return default, f"{where} (default)"
            assert isinstance(value, float)
            return value, where

        def below_cap(key: str, value: float, where: str) -> None:
            if value > cap_s + 1e-12:
                raise ConfigError(f"{where} = {value:g} exceeds {cap_text}")

        params: dict[str, float] = {}
        trace_path: str | None = None
        trace_max: float | None = None
        if model == "constant":
            d, where = get("delay_s", cap_s)
            below_cap("delay_s", d, where)
            params["delay_s"] = d
        elif model == "trace":
            raw, where = self._lookup(direction, "path")
            if raw is None:
                raise ConfigError(f"network model 'trace' ({direction}) needs path")
            assert isinstance(raw, str)
            p = Path(raw)
            if not p.is_absolute():
                p = Path(base_dir or ".") / p
            _, delays = load_trace(p, key=where)
            trace_max = max(delays)
            if trace_max > cap_s + 1e-12:
                raise ConfigError(
                    f"{where} = {raw!r}: its largest delay {trace_max:g} exceeds {cap_text}"
                )
            trace_path = str(p.resolve())
        else:
            lo, lo_where = get("min_s", 0.0)
            hi, hi_where = get("max_s", cap_s)
            below_cap("max_s", hi, hi_where)
            if lo > hi:
                raise ConfigError(f"{lo_where} = {lo:g} is above {hi_where} = {hi:g}")
            params["min_s"], params["max_s"] = lo, hi
            if model == "normal":
                mean, _ = get("mean_s", None)
                std, _ = get("std_s", None)
                # Mass of N(mean, std) inside [min_s, max_s]; inverse-CDF sampling needs some.
                a = (lo - mean) / std
                b = (hi - mean) / std
                mass = 0.5 * (math.erf(b / math.sqrt(2.0)) - math.erf(a / math.sqrt(2.0)))
                if mass < 1e-9:
                    raise ConfigError(
                        f"network model 'normal' ({direction}): [min_s, max_s] = [{lo:g}, {hi:g}] "
                        f"holds almost none of N(mean_s={mean:g}, std_s={std:g})"
                    )
                params["mean_s"], params["std_s"] = mean, std
            elif model == "pareto":
                params["scale_s"], _ = get("scale_s", 0.005)
                params["alpha"], _ = get("alpha", 1.5)
            elif model == "walk":
                params["step_s"], _ = get("step_s", 0.0005)

        loss_v, _ = self._lookup(direction, "loss")
        dup_v, _ = self._lookup(direction, "duplicate")
        fifo_v, _ = self._lookup(direction, "fifo")
        burst_v, _ = self._lookup(direction, "burst")
        assert burst_v is None or isinstance(burst_v, BurstConfig)
        if burst_v is not None and burst_v.p_good_bad == 0.0 and burst_v.loss_good == 0.0:
            burst_v = None  # never leaves the good state and the good state never loses
        return ChannelSpec(
            direction=direction,
            model=model,
            params=params,
            cap_s=cap_s,
            margin_s=margin_s,
            dbar_s=dbar_s,
            loss=float(loss_v) if isinstance(loss_v, float) else 0.0,
            burst=burst_v,
            duplicate=float(dup_v) if isinstance(dup_v, float) else 0.0,
            fifo=bool(fifo_v) if fifo_v is not None else False,
            clock=clock_,
            dt_s=float(dt_s),
            trace_path=trace_path,
            trace_max_s=trace_max,
        )

    def channels(
        self, *, clock: str, dt_s: float, base_dir: Path | str | None = None
    ) -> dict[Direction, ChannelSpec]:
        """Both directions resolved (what the scenario loader calls once at load)."""
        return {d: self.channel(d, clock=clock, dt_s=dt_s, base_dir=base_dir) for d in DIRECTIONS}

    def _check_unused(self, direction: Direction, model: ModelName) -> None:
        """Reject a model parameter that no model it applies to reads."""
        used = set(MODEL_PARAMS[model])
        sub = self._override(direction)
        for key in (*_ALL_PARAMS, "path"):
            if getattr(sub, key) is not None and key not in used:
                raise ConfigError(
                    f"network.{direction}.{key} is set but the {direction} model is {model!r}, "
                    f"which reads only {', '.join(MODEL_PARAMS[model])}"
                )
        used_anywhere = {k for d in DIRECTIONS for k in MODEL_PARAMS[self.model_for(d)]}
        for key in (*_ALL_PARAMS, "path"):
            if getattr(self, key) is not None and key not in used_anywhere:
                models = sorted({self.model_for(d) for d in DIRECTIONS})
                raise ConfigError(
                    f"network.{key} is set but no direction's model reads it "
                    f"(model: {', '.join(models)})"
                )


def load_trace(path: Path | str, *, key: str = "network.path") -> tuple[list[float], list[float]]:
    """Read a delay trace: CSV rows `t_send_s, delay_s` (a header row is allowed).

    Send times must not decrease; delays are finite and >= 0. Raises ConfigError naming `key`.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{key} = {str(path)!r}: cannot read the trace ({exc.strerror})") from exc
    times: list[float] = []
    delays: list[float] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        try:
            t, d = float(cells[0]), float(cells[1])
        except (ValueError, IndexError):
            if not times and lineno == 1:
                continue  # header
            raise ConfigError(
                f"{key} = {str(path)!r} line {lineno}: expected 't_send_s, delay_s', got {row!r}"
            ) from None
        if not (math.isfinite(t) and math.isfinite(d) and d >= 0.0):
            raise ConfigError(f"{key} = {str(path)!r} line {lineno}: bad values {row!r}")
        if times and t < times[-1]:
            raise ConfigError(f"{key} = {str(path)!r} line {lineno}: send time goes backwards")
        times.append(t)
        delays.append(d)
    if not times:
        raise ConfigError(f"{key} = {str(path)!r}: the trace has no rows")
    return times, delays
