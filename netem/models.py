"""Seeded per-direction channel: which copies of a message arrive, and after how long.

Pure (numpy and the standard library); the only I/O is reading a trace CSV at construction.

`Channel(spec, seed).decide(seq, t_send_s)` returns the added delays (seconds after the send
time) of the copies to deliver: `[]` lost, `[d]` delivered once, `[d1, d2]` duplicated (sorted).
Every delay is in `[0, spec.cap_s]`.

Determinism: the same spec, seed and sequence of `decide` calls give the same decisions. Delay,
i.i.d. loss, burst loss and duplication each draw from their own stream (spawned from one
`SeedSequence(seed)`), one draw each per message whatever the outcome, so for example raising
`loss` changes which messages are lost but not the delays of the others (a probability of 0
draws nothing: such a draw could never come out below it, and its stream serves nothing else).

Order of decisions per message: draw the delay, then loss (i.i.d. or Gilbert-Elliott; a lost
message has no copies), then duplication of a surviving message, then FIFO.

FIFO (`spec.fifo`): a message is never released before the previous delivered message, so a
delay is raised to `last_release - t_send` when needed. With send times that never go backwards
this floor is itself <= cap (the previous release was <= its own send time + cap), so the cap is
never threatened; if send times did go backwards the cap dominates: the delay stays at the cap,
the message may overtake, and `cap_dominated` counts it. Note (FACTS): FIFO over i.i.d. jitter
skews delays upward and bunches releases; the `walk` model is the honest jitter for FIFO.

Duplicates: for the i.i.d. models (uniform, normal, pareto) the second copy draws its own delay
from the duplication stream; for constant, walk and trace it has the same delay as the first
(the receiver's sequence check discards it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from statistics import NormalDist
from typing import TYPE_CHECKING, Final

import numpy as np

from teleop.net.netconfig import ChannelSpec, load_trace
from teleop.net.roles import DIRECTIONS, Direction

if TYPE_CHECKING:
    from netem.stats import DirectionStats

# (seq, t_send, delays, release ticks) of one admitted row
Decision = tuple[int, float, list[float], list[int]]

_TICK_EPS: Final = 1e-9


def ticks(delay_s: float, dt_s: float) -> int:
    """Lockstep quantization: the sample of tick j is released at tick `j + ticks(d, dt)`.

    At least one tick: a sample sent at tick j is never used in tick j itself.
    """
    return max(1, math.ceil(delay_s / dt_s - _TICK_EPS))


def decide_lockstep(channel: Channel, stats: DirectionStats, seq: int, dt_s: float) -> Decision:
    """The lockstep decision on one row: its copies' delays and release ticks `seq + ticks(d)`
    (sent at `seq * dt_s`), counted in `stats`. The one implementation: the middleman's
    lockstep way (`netem.direction.LockstepOut`) and the in-process engine
    (`teleop.lab.inproc`) both call it, so their decisions are the same."""
    t_send = seq * dt_s
    ds = channel.decide(seq, t_send)
    rs = [seq + ticks(x, dt_s) for x in ds]
    stats.decided(rs)
    stats.delays_s.extend(ds)
    return (seq, t_send, ds, rs)


def direction_seed(run_seed: int, direction: Direction) -> int:
    """The channel seed of one direction, derived from the run seed (`2 * seed + index`)."""
    return 2 * int(run_seed) + DIRECTIONS.index(direction)


Sampler = Callable[[np.random.Generator], float]


class Channel:
    """One direction of the emulated network (see the module docstring)."""

    def __init__(self, spec: ChannelSpec, seed: int) -> None:
        self.spec = spec
        self.seed = int(seed)
        s_delay, s_loss, s_burst, s_dup = np.random.SeedSequence(self.seed).spawn(4)
        self._rng_delay = np.random.default_rng(s_delay)
        self._rng_loss = np.random.default_rng(s_loss)
        self._rng_burst = np.random.default_rng(s_burst)
        self._rng_dup = np.random.default_rng(s_dup)

        self._cap = spec.cap_s
        self._last_release = -math.inf
        self.fifo_raised = 0  # delays raised to keep order
        self.cap_dominated = 0  # FIFO would have needed more than the cap (see docstring)

        self._trace_t: np.ndarray | None = None
        self._trace_d: np.ndarray | None = None
        self._walk_x = 0.0
        self._iid = spec.model in ("uniform", "normal", "pareto")
        # a draw compared with a probability of 0 is never below it (random() is in [0, 1)),
        # and its stream serves nothing else: such draws are skipped, the decisions the same
        self._draw_loss = spec.loss > 0.0
        self._draw_dup = spec.duplicate > 0.0
        self._sampler = self._make_sampler()
        self.min_delay_s = min(max(self._min_delay(), 0.0), self._cap)

        burst = spec.burst
        self._bad = False
        if burst is not None:
            self._bad = bool(self._rng_burst.random() < burst.stationary_bad)

    # -- delay models -------------------------------------------------------------------------

    def _make_sampler(self) -> Sampler:
        spec = self.spec
        p = spec.params
        model = spec.model
        if model == "constant":
            d = p["delay_s"]
            return lambda _rng: d
        if model == "trace":
            assert spec.trace_path is not None
            times, delays = load_trace(spec.trace_path)
            self._trace_t = np.asarray(times, dtype=np.float64)
            self._trace_d = np.asarray(delays, dtype=np.float64)
            return lambda _rng: 0.0  # looked up by send time in decide()
        lo, hi = p["min_s"], p["max_s"]
        if model == "uniform":
            return lambda rng: float(rng.uniform(lo, hi))
        if model == "normal":
            return _truncated_normal(p["mean_s"], p["std_s"], lo, hi)
        if model == "pareto":
            return _truncated_lomax(lo, hi, p["scale_s"], p["alpha"])
        if model == "walk":
            step = p["step_s"]
            self._walk_x = float(self._rng_delay.uniform(lo, hi))

            def walk(rng: np.random.Generator) -> float:
                x = self._walk_x + float(rng.uniform(-step, step))
                # Reflect at the bounds: keeps |x_new - x_old| <= step and x in [lo, hi].
                if x > hi:
                    x = 2.0 * hi - x
                if x < lo:
                    x = 2.0 * lo - x
                x = min(max(x, lo), hi)
                self._walk_x = x
                return x

            return walk
        raise ValueError(f"unknown delay model {model!r}")

    def _min_delay(self) -> float:
        spec = self.spec
        if spec.model == "constant":
            return spec.params["delay_s"]
        if spec.model == "trace":
            assert self._trace_d is not None
            return float(self._trace_d.min())
        return spec.params["min_s"]

    def _trace_delay(self, t_send_s: float) -> float:
        # Zero-order hold: the delay of the last trace row sent at or before t_send_s; before the
        # first row the first delay, after the last row the last delay.
        assert self._trace_t is not None and self._trace_d is not None
        i = int(np.searchsorted(self._trace_t, t_send_s, side="right")) - 1
        return float(self._trace_d[min(max(i, 0), len(self._trace_d) - 1)])

    @property
    def min_ticks(self) -> int:
        """The fewest ticks any delivered copy can take (>= 1): the lockstep lookahead."""
        return ticks(self.min_delay_s, self.spec.dt_s)

    # -- decisions ----------------------------------------------------------------------------

    def _lost(self) -> bool:
        spec = self.spec
        lost = self._draw_loss and bool(self._rng_loss.random() < spec.loss)
        burst = spec.burst
        if burst is not None:
            u_loss, u_step = self._rng_burst.random(2)
            if u_loss < (burst.loss_bad if self._bad else burst.loss_good):
                lost = True
            if self._bad:
                self._bad = not (u_step < burst.p_bad_good)
            else:
                self._bad = bool(u_step < burst.p_good_bad)
        return lost

    def decide(self, seq: int, t_send_s: float) -> list[float]:
        """The added delays of the copies of message `seq` sent at `t_send_s` (see module doc)."""
        del seq  # decisions depend on the call order, not on the number; kept for the interface
        spec = self.spec
        cap = self._cap
        if spec.model == "trace":
            d1 = self._trace_delay(t_send_s)
        else:
            d1 = self._sampler(self._rng_delay)
        lost = self._lost()
        dup = self._draw_dup and bool(self._rng_dup.random() < spec.duplicate)
        if lost:
            return []
        copies = [d1]
        if dup:
            copies.append(self._sampler(self._rng_dup) if self._iid else d1)
        copies = [min(max(d, 0.0), cap) for d in copies]
        if spec.fifo:
            floor = self._last_release - t_send_s
            if floor > cap:
                self.cap_dominated += 1
                floor = cap
            raised = [max(d, floor) for d in copies]
            if raised != copies:
                self.fifo_raised += 1
            copies = raised
            self._last_release = max(self._last_release, t_send_s + max(copies))
        copies.sort()
        return copies


def _truncated_normal(mean: float, std: float, lo: float, hi: float) -> Sampler:
    """N(mean, std) conditioned on [lo, hi], by inverse CDF (one uniform draw per sample).

    The CDF is precise near 0 and not near 1, so an interval above the mean is sampled as its
    mirror image below the mean.
    """
    mirror = (lo - mean) > (mean - hi)
    if mirror:
        lo, hi = 2.0 * mean - hi, 2.0 * mean - lo
    nd = NormalDist(mean, std)
    f_lo, f_hi = nd.cdf(lo), nd.cdf(hi)
    tiny = 1e-300

    def sample(rng: np.random.Generator) -> float:
        u = float(rng.uniform(f_lo, f_hi))
        x = nd.inv_cdf(min(max(u, tiny), 1.0 - 1e-16))
        x = min(max(x, lo), hi)
        return 2.0 * mean - x if mirror else x

    return sample


def _truncated_lomax(lo: float, hi: float, scale: float, alpha: float) -> Sampler:
    """`lo` + Pareto type II (Lomax, `scale`, `alpha`) conditioned on `lo + x <= hi`.

    CDF `F(x) = 1 - (1 + x / scale)^-alpha`, sampled by inverse CDF on `[0, F(hi - lo)]`.
    """
    f_hi = 1.0 - (1.0 + (hi - lo) / scale) ** (-alpha)

    def sample(rng: np.random.Generator) -> float:
        u = float(rng.uniform(0.0, f_hi))
        x = scale * (math.pow(1.0 - u, -1.0 / alpha) - 1.0)
        return min(lo + x, hi)

    return sample
