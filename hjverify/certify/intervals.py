"""Interval enclosures with outward rounding: the one module on which hjverify's set-valued certificates rest.

An :class:`Interval` holds float64 arrays ``lo <= hi``. :data:`ix` is an array namespace (``cos``, ``sin``,
``abs``, ``minimum``, ``maximum``, ``clip``, ``where``, ``stack``) so that a system's own ``step`` and ``margin``,
written once against ``xp``, evaluate on boxes: ``system.step(Interval(lo, hi), a, xp=ix)`` is an enclosure of
the step over the box. Comparisons give a :class:`Tri` (certainly / possibly true), and ``where`` on an
undecided condition takes the hull of both branches.

Soundness argument. Let ``E`` be an expression evaluated by the float program (the environment's step) with
IEEE-754 double operations in a fixed order, and let the interval program evaluate the same expression tree (it
runs the same Python code, so it does). Claim: every interval contains both the real value and the float value
of its sub-expression for every float input in the input box. By induction over the tree:

* ``+ − × ÷`` and squares: the bounds are computed from the operands' bounds with round-to-nearest, which is
  monotone, so the computed lower bound is ``fl(exact lower bound)``; moving it down by one ulp
  (``np.nextafter``) makes it ≤ the exact lower bound, and, by monotonicity of rounding, ≤ ``fl(x op y)`` for
  every pair of operands in the operand intervals (the same argument upwards for the upper bound). Division by
  an interval that contains 0 gives ``[−inf, inf]``.
* ``cos``, ``sin``: the bounds are the function at the interval's ends, or ±1 where the interval contains an
  extremum (tested with a margin, so a borderline case includes the extremum); they are widened by
  :data:`TRANSCENDENTAL_RELATIVE` (16 ulps, far above the ≤ 4 ulps error of libm and of numpy's vectorised
  kernels) plus one ulp, so they contain the real function and any of those float implementations.
* ``abs``, ``minimum``, ``maximum``, ``clip`` and ``where`` are monotone or exact on bounds.

So the interval image of a box contains the float successor of every float state in the box, whatever the
rounding of the float program; what the certificates conclude about boxes holds for the environment's own
arithmetic. Comparisons of intervals are answered "certainly" only when they hold for every point.
"""

from __future__ import annotations

import numpy as np

#: relative widening of transcendental results (16 ulps), on top of the one-ulp outward step
TRANSCENDENTAL_RELATIVE = 16 * 2.0**-52
_TWO_PI = 2.0 * np.pi


def _down(x):
    return np.nextafter(x, -np.inf)


def _up(x):
    return np.nextafter(x, np.inf)


def _widen(lo, hi, rel: float = 0.0):
    if rel:
        lo = lo - np.abs(lo) * rel
        hi = hi + np.abs(hi) * rel
    return _down(lo), _up(hi)


class Tri:
    """A three-valued comparison result: ``certain`` (true for every point) and ``possible`` (for some)."""

    __slots__ = ("certain", "possible")

    def __init__(self, certain, possible):
        self.certain = np.asarray(certain, bool)
        self.possible = np.asarray(possible, bool)

    @staticmethod
    def of(x) -> Tri:
        if isinstance(x, Tri):
            return x
        b = np.asarray(x, bool)
        return Tri(b, b)

    def __and__(self, other):
        o = Tri.of(other)
        return Tri(self.certain & o.certain, self.possible & o.possible)

    __rand__ = __and__

    def __or__(self, other):
        o = Tri.of(other)
        return Tri(self.certain | o.certain, self.possible | o.possible)

    __ror__ = __or__

    def __invert__(self):
        return Tri(~self.possible, ~self.certain)


def _bounds(x):
    """``(lo, hi)`` of an Interval or a plain number / array."""
    if isinstance(x, Interval):
        return x.lo, x.hi
    a = np.asarray(x, dtype=np.float64)
    return a, a


class Interval:
    """Float64 interval arrays; arithmetic rounds outward (see the module docstring)."""

    __slots__ = ("lo", "hi")
    __array_priority__ = 1000  # numpy scalars defer to our reflected operators

    def __init__(self, lo, hi=None):
        lo = np.asarray(lo, dtype=np.float64)
        hi = lo if hi is None else np.asarray(hi, dtype=np.float64)
        self.lo, self.hi = np.broadcast_arrays(lo, hi)

    # -- shape ----------------------------------------------------------------------------------------------
    @property
    def shape(self):
        return self.lo.shape

    @property
    def ndim(self):
        return self.lo.ndim

    def __getitem__(self, idx):
        return Interval(self.lo[idx], self.hi[idx])

    def __len__(self):
        return len(self.lo)

    @property
    def width(self):
        return self.hi - self.lo

    def __repr__(self):
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    # -- arithmetic -----------------------------------------------------------------------------------------
    def __neg__(self):
        return Interval(-self.hi, -self.lo)

    def __add__(self, other):
        olo, ohi = _bounds(other)
        return Interval(*_widen(self.lo + olo, self.hi + ohi))

    __radd__ = __add__

    def __sub__(self, other):
        olo, ohi = _bounds(other)
        return Interval(*_widen(self.lo - ohi, self.hi - olo))

    def __rsub__(self, other):
        olo, ohi = _bounds(other)
        return Interval(*_widen(olo - self.hi, ohi - self.lo))

    def __mul__(self, other):
        olo, ohi = _bounds(other)
        p = (self.lo * olo, self.lo * ohi, self.hi * olo, self.hi * ohi)
        lo = np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3]))
        hi = np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3]))
        return Interval(*_widen(lo, hi))

    __rmul__ = __mul__

    def _reciprocal_mul(self, lo, hi, dlo, dhi):
        """``[lo, hi] / [dlo, dhi]``; the whole line where the divisor may be 0."""
        zero = (dlo <= 0) & (dhi >= 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = (lo / dlo, lo / dhi, hi / dlo, hi / dhi)
        qlo = np.minimum(np.minimum(q[0], q[1]), np.minimum(q[2], q[3]))
        qhi = np.maximum(np.maximum(q[0], q[1]), np.maximum(q[2], q[3]))
        qlo, qhi = _widen(qlo, qhi)
        return Interval(np.where(zero, -np.inf, qlo), np.where(zero, np.inf, qhi))

    def __truediv__(self, other):
        dlo, dhi = _bounds(other)
        return self._reciprocal_mul(self.lo, self.hi, dlo, dhi)

    def __rtruediv__(self, other):
        nlo, nhi = _bounds(other)
        return self._reciprocal_mul(nlo, nhi, self.lo, self.hi)

    def __pow__(self, k):
        if k != 2:
            raise NotImplementedError("Interval ** k is implemented for k = 2 only")
        a, b = self.lo * self.lo, self.hi * self.hi
        straddle = (self.lo < 0) & (self.hi > 0)
        lo = np.where(straddle, 0.0, np.minimum(a, b))
        hi = np.maximum(a, b)
        lo, hi = _widen(lo, hi)
        return Interval(np.maximum(lo, 0.0), hi)

    # -- comparisons ----------------------------------------------------------------------------------------
    def __ge__(self, other):
        olo, ohi = _bounds(other)
        return Tri(self.lo >= ohi, self.hi >= olo)

    def __gt__(self, other):
        olo, ohi = _bounds(other)
        return Tri(self.lo > ohi, self.hi > olo)

    def __le__(self, other):
        olo, ohi = _bounds(other)
        return Tri(self.hi <= olo, self.lo <= ohi)

    def __lt__(self, other):
        olo, ohi = _bounds(other)
        return Tri(self.hi < olo, self.lo < ohi)


def _contains_point(lo, hi, phase: float):
    """Whether ``[lo, hi]`` may contain ``phase + 2kπ`` for some integer k (borderline cases count as yes)."""
    k_lo = np.floor((lo - phase) / _TWO_PI - 1e-9)
    k_hi = np.floor((hi - phase) / _TWO_PI + 1e-9)
    return (k_hi > k_lo) | (hi - lo >= _TWO_PI)


class _Namespace:
    """The functions a system's ``step`` and ``margin`` call through ``xp``, on intervals."""

    @staticmethod
    def cos(x):
        x = x if isinstance(x, Interval) else Interval(x)
        a, b = np.cos(x.lo), np.cos(x.hi)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        hi = np.where(_contains_point(x.lo, x.hi, 0.0), 1.0, hi)
        lo = np.where(_contains_point(x.lo, x.hi, np.pi), -1.0, lo)
        lo, hi = _widen(lo, hi, TRANSCENDENTAL_RELATIVE)
        return Interval(np.maximum(lo, -1.0), np.minimum(hi, 1.0))

    @staticmethod
    def sin(x):
        x = x if isinstance(x, Interval) else Interval(x)
        a, b = np.sin(x.lo), np.sin(x.hi)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        hi = np.where(_contains_point(x.lo, x.hi, np.pi / 2), 1.0, hi)
        lo = np.where(_contains_point(x.lo, x.hi, -np.pi / 2), -1.0, lo)
        lo, hi = _widen(lo, hi, TRANSCENDENTAL_RELATIVE)
        return Interval(np.maximum(lo, -1.0), np.minimum(hi, 1.0))

    @staticmethod
    def abs(x):
        lo, hi = _bounds(x)
        straddle = (lo < 0) & (hi > 0)
        alo, ahi = np.abs(lo), np.abs(hi)
        return Interval(np.where(straddle, 0.0, np.minimum(alo, ahi)), np.maximum(alo, ahi))

    @staticmethod
    def minimum(x, y):
        xl, xh = _bounds(x)
        yl, yh = _bounds(y)
        return Interval(np.minimum(xl, yl), np.minimum(xh, yh))

    @staticmethod
    def maximum(x, y):
        xl, xh = _bounds(x)
        yl, yh = _bounds(y)
        return Interval(np.maximum(xl, yl), np.maximum(xh, yh))

    @classmethod
    def clip(cls, x, lo, hi):
        return cls.minimum(cls.maximum(x, lo), hi)

    @staticmethod
    def where(cond, a, b):
        c = Tri.of(cond)
        al, ah = _bounds(a)
        bl, bh = _bounds(b)
        lo = np.where(c.certain, al, np.where(c.possible, np.minimum(al, bl), bl))
        hi = np.where(c.certain, ah, np.where(c.possible, np.maximum(ah, bh), bh))
        return Interval(lo, hi)

    @staticmethod
    def stack(parts, axis=0):
        bounds = [_bounds(p) for p in parts]
        return Interval(np.stack([b[0] for b in bounds], axis=axis), np.stack([b[1] for b in bounds], axis=axis))


#: the interval array namespace: pass as ``xp`` to a system's ``step`` or ``margin``
ix = _Namespace()


def box_image(system, lo: np.ndarray, hi: np.ndarray, action: int) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` of an enclosure of ``system.step`` over the boxes ``[lo, hi]`` (shape ``[..., d]``)."""
    out = system.step(Interval(lo, hi), action, xp=ix)
    return out.lo, out.hi


def box_margin(system, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` of the margin ``g`` over the boxes ``[lo, hi]``: failed everywhere iff ``hi < 0``, nowhere iff
    ``lo >= 0``."""
    g = system.margin(Interval(lo, hi), xp=ix)
    return g.lo, g.hi


__all__ = ["Interval", "TRANSCENDENTAL_RELATIVE", "Tri", "box_image", "box_margin", "ix"]
