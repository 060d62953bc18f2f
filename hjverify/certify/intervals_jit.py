"""Scalar interval rules for compiled (numba) loops: the counterpart of :mod:`hjverify.intervals`.

Intervals are pairs ``(lo, hi)`` of float64. Rounding rule: every arithmetic result ``r`` (computed with
round-to-nearest) is widened to ``dn(r) = r − |r|·4.5e−16 − 1e−300`` and ``up(r) = r + |r|·4.5e−16 + 1e−300``.
Round-to-nearest errs by at most ``2⁻⁵³|exact|`` (1.1e−16 relative) for normal results and ``2⁻¹⁰⁷⁵`` absolute for
subnormal ones; the widening (≥ 3.3e−16 relative after its own rounding, plus 1e−300) exceeds that, so
``[dn(lo), up(hi)]`` contains the exact real result for all operands in the operand intervals, and — rounding
being monotone — the float64 result the environment computes from any float operands in them. By induction over
the operations of the environment's formula (evaluated in the same tree), an interval image contains the
environment's float successor. ``sin``, ``cos``, ``tan`` (and ``sec·tan``) results are widened by 1e−14 relative
plus 1e−15 absolute: tens of ulps, far above the < 1 ulp of glibc and the ≤ 4 ulp of vectorised numpy kernels.
The trigonometric rules hold for any angle: between its critical points (the extrema of ``sin`` and ``cos``, the
poles of ``tan`` and ``sec·tan``) each function is monotone, so its range over ``[lo, hi]`` is spanned by the ends
unless a critical point lies inside; that test (:func:`_hits`) is made with a slack of 1e−9 relative, so rounding
in locating ``phase + 2kπ`` can only add a critical point, never miss one (an extremum adds ±1 to the range, a
pole makes it the whole line). A non-finite end gives the whole line.
"""

from __future__ import annotations

import math

from numba import njit

REL = 4.5e-16
TINY = 1e-300
LIBM_REL = 1e-14
LIBM_ABS = 1e-15


@njit(inline="always", cache=True)
def dn(r):
    return r - abs(r) * REL - TINY


@njit(inline="always", cache=True)
def up(r):
    return r + abs(r) * REL + TINY


@njit(inline="always", cache=True)
def ldn(r):
    return r - abs(r) * LIBM_REL - LIBM_ABS


@njit(inline="always", cache=True)
def lup(r):
    return r + abs(r) * LIBM_REL + LIBM_ABS


@njit(inline="always", cache=True)
def iadd(alo, ahi, blo, bhi):
    return dn(alo + blo), up(ahi + bhi)


@njit(inline="always", cache=True)
def isub(alo, ahi, blo, bhi):
    return dn(alo - bhi), up(ahi - blo)


@njit(inline="always", cache=True)
def imul(alo, ahi, blo, bhi):
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return dn(min(min(p1, p2), min(p3, p4))), up(max(max(p1, p2), max(p3, p4)))


@njit(inline="always", cache=True)
def iscale(c, alo, ahi):
    """``c·[alo, ahi]`` for a float constant ``c``."""
    if c >= 0:
        return dn(c * alo), up(c * ahi)
    return dn(c * ahi), up(c * alo)


@njit(inline="always", cache=True)
def idiv(alo, ahi, blo, bhi):
    """``[a] / [b]`` for ``0 ∉ [b]`` (callers guarantee it)."""
    q1, q2, q3, q4 = alo / blo, alo / bhi, ahi / blo, ahi / bhi
    return dn(min(min(q1, q2), min(q3, q4))), up(max(max(q1, q2), max(q3, q4)))


@njit(inline="always", cache=True)
def isqr(alo, ahi):
    if alo >= 0:
        return dn(alo * alo), up(ahi * ahi)
    if ahi <= 0:
        return dn(ahi * ahi), up(alo * alo)
    return 0.0, up(max(alo * alo, ahi * ahi))


TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
SLACK = 1e-9


@njit(inline="always", cache=True)
def _hits(lo, hi, phase, period):
    """Whether ``[lo, hi]``, widened by :data:`SLACK` relative, may hold ``phase + k·period`` for an integer k."""
    s = SLACK * (1.0 + max(abs(lo), abs(hi)))
    k = float(math.ceil((lo - s - phase) / period))
    for j in range(-1, 2):
        c = phase + (k + j) * period
        if lo - s <= c <= hi + s:
            return True
    return False


@njit(inline="always", cache=True)
def _periodic(lo, hi, is_sin):
    """The range of ``sin`` (``is_sin``) or ``cos`` over ``[lo, hi]``: maxima at π/2 + 2kπ (cos: 2kπ), minima at
    −π/2 + 2kπ (cos: π + 2kπ)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return -math.inf, math.inf
    if hi - lo >= TWO_PI:
        return -1.0, 1.0
    top, bottom = (HALF_PI, -HALF_PI) if is_sin else (0.0, math.pi)
    a, b = (math.sin(lo), math.sin(hi)) if is_sin else (math.cos(lo), math.cos(hi))
    low = -1.0 if _hits(lo, hi, bottom, TWO_PI) else max(-1.0, ldn(min(a, b)))
    high = 1.0 if _hits(lo, hi, top, TWO_PI) else min(1.0, lup(max(a, b)))
    return low, high


@njit(inline="always", cache=True)
def isin(lo, hi):
    return _periodic(lo, hi, True)


@njit(inline="always", cache=True)
def icos(lo, hi):
    return _periodic(lo, hi, False)


@njit(inline="always", cache=True)
def itan(lo, hi):
    """``tan``: increasing between its poles at π/2 + kπ; a pole inside gives the whole line."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo >= math.pi or _hits(lo, hi, HALF_PI, math.pi):
        return -math.inf, math.inf
    return ldn(math.tan(lo)), lup(math.tan(hi))


@njit(inline="always", cache=True)
def isectan(lo, hi):
    """``sec t · tan t``: monotone between its poles at π/2 + kπ (its derivative ``(1 + sin²)/cos³`` never
    vanishes); each end evaluated as tan/cos and widened; a pole inside gives the whole line."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo >= math.pi or _hits(lo, hi, HALF_PI, math.pi):
        return -math.inf, math.inf
    a = math.tan(lo) / math.cos(lo)
    b = math.tan(hi) / math.cos(hi)
    return ldn(min(a, b)) - 1e-15, lup(max(a, b)) + 1e-15
