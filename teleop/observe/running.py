"""Running statistics of a stream of floats, in memory bounded by the configuration, not by the
stream's length (issue 14: an hour of teleoperation must not keep every value).

``Running`` keeps the count, the exact minimum and maximum, the exact sum (Shewchuk's partials,
so that the mean is ``math.fsum``'s whatever the batching or the order) and a histogram on a fixed
log scale: a finite value ``x = m 2^e`` (``0.5 <= |m| < 1``) lands in the bucket of its sign, its
exponent and one of ``2**BITS`` equal slices of its mantissa, so a bucket is at most
``RESOLUTION = 2**-BITS`` (relative, about 0.1 %) wide. Only the buckets a stream touches are
stored, each with its count and its smallest and largest value. A quantile is the value at its
rank in the sorted stream: exact where the bucket at that rank holds one distinct value (the whole
ticks of lockstep delays), otherwise interpolated inside the bucket, within ``RESOLUTION`` of the
exact one. Counts, min, max and sums are exact.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from fractions import Fraction

import numpy as np
import numpy.typing as npt

#: mantissa slices per octave
BITS = 10
SUB = 1 << BITS
#: the widest relative width of a bucket: a quantile's relative error bound
RESOLUTION = 2.0 ** -BITS
_EXP_OFFSET = 1100  # frexp exponents of finite doubles lie in -1073 .. 1024


def _key(x: float) -> int:
    """The bucket of a finite x; keys sort as the values do (0 is the bucket of zero)."""
    if x == 0.0:
        return 0
    m, e = math.frexp(x)
    k = (e + _EXP_OFFSET) * SUB + min(SUB - 1, int((abs(m) - 0.5) * 2 * SUB)) + 1
    return k if x > 0 else -k


def _keys(a: npt.NDArray[np.float64]) -> npt.NDArray[np.int64]:
    m, e = np.frexp(a)
    sub = np.minimum(SUB - 1, ((np.abs(m) - 0.5) * (2 * SUB)).astype(np.int64))
    k = (e.astype(np.int64) + _EXP_OFFSET) * SUB + sub + 1
    return np.where(a > 0, k, np.where(a < 0, -k, 0))


class ExactSum:
    """The exact sum of finite floats: every double is an integer mantissa times a power of two,
    so the sum is kept as one Python integer in units of 2**-_OFF. ``value()`` is the correctly
    rounded total (``math.fsum``'s value), independent of order and batching; ``add_all`` sums
    a batch's mantissas per exponent in int64 (exact), a few big-integer additions per batch."""

    __slots__ = ("big", "inf")
    _OFF = 1200  # 2**-1200 is below the smallest subnormal's 2**-1074 times 2**-53
    _CHUNK = 1024  # |mantissa| < 2**53: 1024 of them sum exactly in int64

    def __init__(self) -> None:
        self.big = 0
        self.inf = 0.0  # the sum of the infinite values (inf, -inf or NaN: numpy's sum)

    def add_inf(self, xs: npt.NDArray[np.float64]) -> None:
        with np.errstate(invalid="ignore"):  # inf - inf is NaN, as numpy's sum says
            self.inf = float(self.inf + np.sum(xs))

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            self.add_inf(np.array([x]))
            return
        m, e = math.frexp(x)
        self.big += int(m * 9007199254740992.0) << (e - 53 + self._OFF)  # m 2**53: an integer

    def add_all(self, xs: Iterable[float] | npt.NDArray[np.float64]) -> None:
        a = np.asarray(xs if isinstance(xs, np.ndarray) else list(xs), dtype=np.float64).ravel()
        fin = np.isfinite(a)
        if not bool(fin.all()):  # a diverged state: the sum is numpy's non-finite one
            self.add_inf(a[~fin])
            a = a[fin]
        for i in range(0, len(a), self._CHUNK):
            m, e = np.frexp(a[i:i + self._CHUNK])
            mi = (m * 9007199254740992.0).astype(np.int64)
            ue, inv = np.unique(e, return_inverse=True)
            sums = np.zeros(len(ue), np.int64)
            np.add.at(sums, inv, mi)
            for s, ex in zip(sums.tolist(), ue.tolist(), strict=True):
                self.big += s << (ex - 53 + self._OFF)

    def fraction(self) -> Fraction:
        """The exact sum of the finite values added (``inf`` holds the others')."""
        return Fraction(self.big, 1 << self._OFF)

    def value(self) -> float:
        if self.inf:
            return self.inf
        try:
            return self.big / (1 << self._OFF)  # int / int: correctly rounded
        except OverflowError:  # a finite sum past the largest float: numpy's inf
            return math.inf if self.big > 0 else -math.inf


class Running:
    """Count, min, max, exact sum and the log histogram of a stream of floats.

    The histogram is four sorted arrays (bucket key, count, smallest, largest value); single
    values wait in a short list and are merged a block at a time, so a value costs a fraction
    of a microsecond either way."""

    _PENDING = 256

    def __init__(self) -> None:
        self._n = 0  # merged values
        self.nan = 0  # NaN values: they make min, max, mean and every quantile NaN (numpy's way)
        self.lo = math.inf
        self.hi = -math.inf
        self.sum = ExactSum()
        self._k = np.zeros(0, np.int64)
        self._c = np.zeros(0, np.int64)
        self._lo = np.zeros(0)
        self._hi = np.zeros(0)
        self._pending: list[float] = []

    def __len__(self) -> int:
        return self._n + len(self._pending)

    @property
    def n(self) -> int:
        return self._n + len(self._pending)

    @property
    def buckets(self) -> dict[int, tuple[int, float, float]]:
        """key -> (count, smallest, largest), for inspection."""
        self._merge()
        return {int(k): (int(c), float(a), float(b))
                for k, c, a, b in zip(self._k, self._c, self._lo, self._hi, strict=True)}

    def add(self, x: float) -> None:
        self._pending.append(float(x))
        if len(self._pending) >= self._PENDING:
            self._merge()

    # a list's two verbs, so that a list of floats can be replaced by a Running
    append = add

    def extend(self, xs: Iterable[float]) -> None:
        # the same as `add` of each (a merge is exact whatever the blocks: ExactSum, counts)
        self._pending.extend(map(float, xs))
        if len(self._pending) >= self._PENDING:
            self._merge()

    def _merge(self) -> None:
        if self._pending:
            p, self._pending = self._pending, []
            self.add_array(np.array(p, dtype=float))

    def add_array(self, a: npt.ArrayLike) -> None:
        v = np.asarray(a, dtype=float).ravel()
        if not len(v):
            return
        if self._pending:
            self._merge()
        self._n += len(v)
        nan = np.isnan(v)
        if nan.any():
            self.nan += int(nan.sum())
            v = v[~nan]
            if not len(v):
                return
        self.lo = min(self.lo, float(v.min()))
        self.hi = max(self.hi, float(v.max()))
        fin = np.isfinite(v)
        keys = np.where(fin, _keys(np.where(fin, v, 1.0)), np.where(v > 0, 1 << 62, -(1 << 62)))
        self.sum.add_all(v[fin])
        if not fin.all():
            self.sum.add_inf(v[~fin])
        order = np.argsort(keys, kind="stable")
        ks, vs = keys[order], v[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        uk = ks[starts]
        counts = np.diff(np.r_[starts, len(ks)])
        mins = np.minimum.reduceat(vs, starts)
        maxs = np.maximum.reduceat(vs, starts)
        idx = np.searchsorted(self._k, uk)
        found = idx < len(self._k)
        found[found] = self._k[idx[found]] == uk[found]
        fi = idx[found]
        self._c[fi] += counts[found]
        self._lo[fi] = np.minimum(self._lo[fi], mins[found])
        self._hi[fi] = np.maximum(self._hi[fi], maxs[found])
        new = ~found
        if new.any():
            at = idx[new]
            self._k = np.insert(self._k, at, uk[new])
            self._c = np.insert(self._c, at, counts[new])
            self._lo = np.insert(self._lo, at, mins[new])
            self._hi = np.insert(self._hi, at, maxs[new])

    # ---- results -------------------------------------------------------------------------
    def _nan_or(self, x: float) -> float:
        self._merge()
        return math.nan if self.nan else x

    @property
    def min(self) -> float:
        self._merge()
        return self._nan_or(self.lo)

    @property
    def max(self) -> float:
        self._merge()
        return self._nan_or(self.hi)

    @property
    def mean(self) -> float:
        self._merge()
        m = self._n - self.nan
        return self._nan_or(self.sum.value() / m if m else math.nan)

    def at_rank(self, r: int) -> float:
        """The value of rank r (0-based) of the sorted stream: exact where its bucket holds one
        distinct value, else within RESOLUTION of it."""
        self._merge()
        if self.nan:
            return math.nan
        m = self._n
        if not 0 <= r < m:
            raise IndexError(f"rank {r} of {m}")
        if r == 0:
            return self.lo
        if r == m - 1:
            return self.hi
        cum = np.cumsum(self._c)
        b = int(np.searchsorted(cum, r, side="right"))
        c = int(self._c[b])
        lo, hi = float(self._lo[b]), float(self._hi[b])
        j = r - (int(cum[b]) - c)
        if lo == hi or j == 0:
            return lo
        if j == c - 1:
            return hi
        return float(lo + (hi - lo) * (j / (c - 1)))

    def nearest_rank(self, p: float) -> float:
        """The nearest-rank quantile ``s[ceil(p n) - 1]`` (0 < p <= 1)."""
        n = len(self)
        return self.at_rank(min(n - 1, max(0, math.ceil(p * n) - 1)))

    def percentile(self, pct: float) -> float:
        """``numpy.percentile(stream, pct)`` (linear interpolation between ranks)."""
        n = len(self)
        q = pct / 100.0
        vi = n * q + (1 + q * (1 - 1 - 1)) - 1  # numpy's virtual index for "linear"
        prev = math.floor(vi)
        g = vi - prev
        i0 = min(max(prev, 0), n - 1)
        i1 = min(max(prev + 1, 0), n - 1)
        a, b = self.at_rank(i0), self.at_rank(i1)
        d = b - a
        return float(b - d * (1 - g)) if g >= 0.5 else float(a + d * g)
