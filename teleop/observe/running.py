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
from typing import Any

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
    """The exact sum of floats as non-overlapping partials (Shewchuk; ``math.fsum``'s own
    algorithm): ``value()`` is the correctly rounded total, independent of order."""

    __slots__ = ("partials",)

    def __init__(self) -> None:
        self.partials: list[float] = []

    def add(self, x: float) -> None:
        ps = self.partials
        i = 0
        for y in ps:
            if abs(x) < abs(y):
                x, y = y, x
            hi = x + y
            lo = y - (hi - x)
            if lo:
                ps[i] = lo
                i += 1
            x = hi
        ps[i:] = [x]

    def add_all(self, xs: Iterable[float]) -> None:
        for x in xs:
            self.add(float(x))

    def value(self) -> float:
        return math.fsum(self.partials)


class Running:
    """Count, min, max, exact sum and the log histogram of a stream of floats."""

    def __init__(self) -> None:
        self.n = 0
        self.nan = 0  # NaN values: they make min, max, mean and every quantile NaN (numpy's way)
        self.lo = math.inf
        self.hi = -math.inf
        self.sum = ExactSum()
        # bucket key -> [count, smallest, largest]
        self.buckets: dict[int, list[Any]] = {}

    def __len__(self) -> int:
        return self.n

    def add(self, x: float) -> None:
        x = float(x)
        self.n += 1
        if x != x:
            self.nan += 1
            return
        self.sum.add(x)
        self.lo = min(self.lo, x)
        self.hi = max(self.hi, x)
        k = _key(x) if math.isfinite(x) else (1 << 62 if x > 0 else -(1 << 62))
        b = self.buckets.get(k)
        if b is None:
            self.buckets[k] = [1, x, x]
        else:
            b[0] += 1
            if x < b[1]:
                b[1] = x
            if x > b[2]:
                b[2] = x

    def add_array(self, a: npt.ArrayLike) -> None:
        v = np.asarray(a, dtype=float).ravel()
        if not len(v):
            return
        nan = np.isnan(v)
        if nan.any():
            self.n += int(nan.sum())
            self.nan += int(nan.sum())
            v = v[~nan]
            if not len(v):
                return
        fin = np.isfinite(v)
        if not fin.all():
            for x in v[~fin].tolist():
                self.add(x)
            v = v[fin]
            if not len(v):
                return
        self.n += len(v)
        self.sum.add_all(v.tolist())
        self.lo = min(self.lo, float(v.min()))
        self.hi = max(self.hi, float(v.max()))
        keys = _keys(v)
        order = np.argsort(keys, kind="stable")
        ks, vs = keys[order], v[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        counts = np.diff(np.r_[starts, len(ks)])
        mins = np.minimum.reduceat(vs, starts)
        maxs = np.maximum.reduceat(vs, starts)
        for k, c, lo, hi in zip(ks[starts].tolist(), counts.tolist(), mins.tolist(),
                                maxs.tolist(), strict=True):
            b = self.buckets.get(k)
            if b is None:
                self.buckets[k] = [c, lo, hi]
            else:
                b[0] += c
                b[1] = min(b[1], lo)
                b[2] = max(b[2], hi)

    # a list's two verbs, so that a list of floats can be replaced by a Running
    append = add

    def extend(self, xs: Iterable[float]) -> None:
        for x in xs:
            self.add(x)

    # ---- results -------------------------------------------------------------------------
    def _nan_or(self, x: float) -> float:
        return math.nan if self.nan else x

    @property
    def min(self) -> float:
        return self._nan_or(self.lo)

    @property
    def max(self) -> float:
        return self._nan_or(self.hi)

    @property
    def mean(self) -> float:
        m = self.n - self.nan
        return self._nan_or(self.sum.value() / m if m else math.nan)

    def at_rank(self, r: int) -> float:
        """The value of rank r (0-based) of the sorted stream: exact where its bucket holds one
        distinct value, else within RESOLUTION of it."""
        if self.nan:
            return math.nan
        m = self.n
        if not 0 <= r < m:
            raise IndexError(f"rank {r} of {m}")
        if r == 0:
            return self.lo
        if r == m - 1:
            return self.hi
        seen = 0
        for k in sorted(self.buckets):
            c, lo, hi = self.buckets[k]
            if r < seen + c:
                j = r - seen
                if lo == hi or j == 0:
                    return float(lo)
                if j == c - 1:
                    return float(hi)
                return float(lo + (hi - lo) * (j / (c - 1)))
            seen += c
        return self.hi

    def nearest_rank(self, p: float) -> float:
        """The nearest-rank quantile ``s[ceil(p n) - 1]`` (0 < p <= 1)."""
        n = self.n
        return self.at_rank(min(n - 1, max(0, math.ceil(p * n) - 1)))

    def percentile(self, pct: float) -> float:
        """``numpy.percentile(stream, pct)`` (linear interpolation between ranks)."""
        n = self.n
        q = pct / 100.0
        vi = n * q + (1 + q * (1 - 1 - 1)) - 1  # numpy's virtual index for "linear"
        prev = math.floor(vi)
        g = vi - prev
        i0 = min(max(prev, 0), n - 1)
        i1 = min(max(prev + 1, 0), n - 1)
        a, b = self.at_rank(i0), self.at_rank(i1)
        d = b - a
        return float(b - d * (1 - g)) if g >= 0.5 else float(a + d * g)
