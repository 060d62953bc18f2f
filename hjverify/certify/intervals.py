"""Interval enclosures with outward rounding: the one module on which hjverify's set-valued certificates rest.

An :class:`Interval` holds float64 arrays ``lo <= hi``. :data:`ix` is an array namespace (``sin``, ``sqrt``,
``arctan2``, ``mod``, ``clip``, ``where``, ``stack``, ... — ``dir(ix)`` lists them) so that a system's own
``step`` and ``margin``, written once against ``xp``, evaluate on boxes: ``system.step(Interval(lo, hi), a,
xp=ix)`` is an enclosure of the step over the box. Comparisons give a :class:`Tri` (certainly / possibly true),
and ``where`` on an undecided condition takes the hull of both branches.

Soundness claim. Let ``E`` be an expression evaluated by the float program (the environment's step: the same
Python code run with ``xp=np``) with IEEE-754 double operations in a fixed order, and let the interval program
evaluate the same expression tree (it runs the same Python code, so it does). Claim: every interval contains the
real value and the float value of its sub-expression for every float input in the input box, and is the whole
line ``[-inf, inf]`` wherever the float value may be NaN. By induction over the tree, one rule per operation:

* **The whole line means "anything may happen".** Where the float program may produce NaN for part of the box
  (``sqrt``/``log`` of a negative number, ``arcsin`` outside [-1, 1], a real power of a negative base, ``mod``
  by zero, ``sin(inf)``, ``inf - inf``, ``0 * inf``, ...) the result is ``[-inf, inf]``; every consumer treats it
  as "no information" (no comparison on it is decided). So that a possible NaN is never lost later, every
  operation whose float version propagates NaN returns the whole line when an operand is the whole line (or has a
  NaN bound) — ``minimum``, ``abs``, ``x ** 2``, ``cos`` and ``sin`` included, where the bounds alone would say
  otherwise; the exceptions are exactly the float operations that map NaN to a number: ``x ** 0 == 1``,
  ``fmin``/``fmax`` of one NaN, comparisons (always false on NaN: the :class:`Tri` of a whole line is undecided,
  which covers "false"), and ``where`` (which picks a branch). Where part of the box maps to ±inf, ±inf is in
  the bounds.
* ``+ − × ÷``, squares: the bounds are computed from the operands' bounds with round-to-nearest, which is
  monotone, so the computed lower bound is ``fl(exact lower bound)``; moving it down by one ulp
  (``np.nextafter``) makes it ≤ the exact lower bound, and, by monotonicity of rounding, ≤ ``fl(x op y)`` for
  every pair of operands in the operand intervals (the same argument upwards for the upper bound). A sum's bound
  is not moved where TwoSum shows its rounding error to be 0 or on the safe side (the exact sum is then beyond
  the float one, which is ≤ ``fl(x + y)`` by monotonicity). Division by an
  interval that contains 0 gives the whole line. ``sqrt`` is correctly rounded and monotone: the same argument.
* **The float program's dtype.** An Interval stands for a float64 value. With an Interval operand numpy computes
  in float64 (a ``longdouble`` or complex constant, which it would not, is refused). Where no operand is an
  Interval, numpy's own result dtype (found on one-element stand-ins: a Tri is a boolean array) decides: float64
  is interval arithmetic on the values; plain values get numpy's own answer (the float program's, exactly);
  booleans with a Tri stay a Tri (``where`` with boolean branches, ``stack``, ``concatenate``, ``minimum`` /
  ``maximum`` as "and" / "or", ``==`` / ``!=``), since numpy computes ``True + True`` as ``True``; any other
  dtype with a Tri (integers, which wrap; float32 and float16, which round otherwise) is refused, and ``&``,
  ``|``, ``^`` of a condition with an integer (bitwise in numpy) are refused. A comparison with a value that
  may be NaN (the whole line) is never certain: NaN compares false.
* ``floor``, ``ceil``, ``trunc``, ``rint``, ``sign``, ``abs``, ``minimum``, ``maximum``, ``fmin``, ``fmax``,
  ``clip``, ``where``: exact and monotone (or exact on bounds), so the bounds are the function at the ends, with
  no rounding (``abs`` and ``square`` add their minimum 0 when the box straddles 0).
* Monotone transcendental functions (``exp``, ``expm1``, ``exp2``, ``log``, ``log1p``, ``log2``, ``log10``,
  ``arctan``, ``tanh``, ``sinh``, ``arcsinh``, ``arctanh``, ``arccosh``, ``arcsin``, ``arccos``, ``cbrt``,
  ``deg2rad``, ``rad2deg``, real powers, ``hypot``): numpy's function at the box's ends, widened by
  :data:`TRANSCENDENTAL_RELATIVE` (16 ulps of the result) and one more ulp (an infinite value at the inner side
  is first replaced by ±max float, a subnormal one gets 16 subnormal ulps). If ``F`` is any implementation
  within ``k`` ulps of the monotone real ``f`` (libm and numpy's vectorised kernels are within 4), then for
  ``x ≥ lo``: ``F(x) ≥ f(x)(1 ∓ k u) ≥ f(lo)(1 ∓ k u) ≥ F(lo)(1 ∓ 2k u)``, and ``2k ≤ 16`` — so the widened
  bound holds for the real function and for every such float implementation, whichever numpy ran (scalar or
  SIMD). Out of the domain (where numpy returns NaN) the result is the whole line. The functions' ranges are
  trusted as for ``sin``/``cos`` (``|tanh| ≤ 1``).
* Non-monotone functions add the extrema the box contains: ``cos``/``sin`` (±1 where the box contains an
  extremum), ``cosh`` (1 at 0), ``square`` and even powers (0), ``tan`` (the whole line when the box may contain
  a pole π/2 + kπ, is as wide as π, or the end values are out of order). Whether a box contains such a point is
  decided on ``t = (x - phase) / period`` with a margin ``1e-9 + 4e-15 |t|`` above the float error of ``t``, so a
  borderline case counts as containing it (for ``|x|`` beyond ~1e14 every box does).
* Integer powers ``x ** n``: monotone on a box that does not straddle 0 (both signs of n), so the bounds are the
  ends' values; even positive n adds 0 on a straddling box; negative n on a box that may contain 0 (either signed
  zero) is the whole line; ``x ** 0 == 1``; ``x ** 2`` is the square above (``x * x``, the fast path numpy takes
  for it). A non-integer real exponent needs ``lo >= 0`` (else the whole line). An interval exponent: ``x ** y``
  with ``x >= 0`` is monotone in each argument separately, so its extremes are at the 4 corners (the whole line
  where ``x`` may be negative, or may be ±0 with a negative ``y``: ``(-0.0) ** -3 == -inf``).
* ``arctan2(y, x)``: the angles of a convex set that neither contains the origin nor touches the cut (x ≤ 0, y =
  ±0 — float signed zeros put ``arctan2(+0.0, -1) = π`` and ``arctan2(-0.0, -1) = -π`` on its two sides) form an
  interval attained at the set's vertices, so the bounds are the 4 corners' values, widened; a box that may
  contain the origin or touch the cut (``y`` contains 0 and ``x.lo <= 0``) gets ``[-π, π]``, widened.
* ``mod(x, m)`` (``%``, numpy's sign-of-the-divisor remainder) with a constant ``m``: ``np.mod`` computes
  ``fmod`` (exact) and then possibly adds ``m`` (one rounding), so its value is ``fl(x - k m)`` with ``k =
  floor(x / m)`` (real). When the box provably lies in one cell — ``k`` is guessed as ``floor(lo / m)``, then
  ``k m <= lo`` and ``hi < (k + 1) m`` are checked with the outward-rounded products — the result is
  ``[lo - k m, hi - k m]`` outward, intersected with ``[0, m]`` (``[m, 0]`` for ``m < 0``); otherwise ``[0, m]``
  closed, since ``np.mod`` may round to ``m`` itself (``np.mod(-1e-20, 2π) == 2π``). ``m = 0``, ``m = ±inf`` or an
  infinite ``x``: the whole line. ``fmod`` alike (its value ``x - trunc(x / m) m`` is exact). ``x // m``: numpy's
  ``floor_divide`` is ``floor`` of the real quotient (exactly, below 2^50), so the floors of the outward real
  quotient's ends, widened relatively beyond 2^50; an infinite dividend or divisor gives the whole line.

So the interval image of a box contains the float successor of every float state in the box, whatever the
rounding of the float program; what the certificates conclude about boxes holds for the environment's own
arithmetic. Comparisons of intervals are answered "certainly" only when they hold for every point.

**What cannot be enclosed raises, naming the operation, instead of returning a box.** ``ix.<unknown>`` is an
``AttributeError`` listing what is supported. A numpy ufunc applied to an Interval (``np.sin(x)``,
``np.float64(2) * x``) dispatches to the interval version when there is one and raises
:class:`NotEnclosableError` (a ``TypeError``) naming the ufunc otherwise; ``np.clip``, ``np.where``,
``np.stack``, ``np.concatenate`` and ``np.*_like`` dispatch too, other numpy functions raise. Nothing turns an
Interval into an array (``np.asarray(x)``, ``float(x)``, ``int(x)``, ``bool(x)`` raise). ``%`` by an interval
divisor raises. A :class:`Tri` in a Python ``if``/``and``/``or``/``min``/``max`` is True when the comparison is
certain for every element, False when impossible for every element — sound, since a decided comparison takes the
same branch for every state of the box — and raises :class:`~hjverify.errors.InputError` when undecided (use
``xp.where``). In arithmetic with a number or an Interval a :class:`Tri` is numpy's bool-as-number: ``[1, 1]``
where certain, ``[0, 0]`` where impossible, ``[0, 1]`` where undecided (``(x > 0) * 1.0``); with a boolean (where
numpy's ``+``/``*`` are logical) it raises.

Not enclosed (they raise): ``%``/``fmod`` by an interval divisor, reductions (``np.sum``, ``np.add.reduce``),
``np.isnan``-like predicates, ``matmul``, in-place numpy calls with ``out=``, and every function not listed by
``dir(ix)``.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

#: relative widening of transcendental results (16 ulps), on top of the one-ulp outward step
TRANSCENDENTAL_RELATIVE = 16 * 2.0**-52
_TWO_PI = 2.0 * np.pi
_INF = np.inf
_MAX = np.finfo(np.float64).max
_TINY = 16 * 2.0**-1074  #: 16 subnormal ulps: the absolute floor of the transcendental widening
_BIG_QUOTIENT = 2.0**50  #: below this, numpy's floor_divide is exactly the floor of the real quotient


class NotEnclosableError(InputError, TypeError):
    """An operation the interval namespace cannot enclose (raised instead of returning a box that may be wrong)."""


def _down(x):
    return np.nextafter(x, -np.inf)


def _up(x):
    return np.nextafter(x, np.inf)


def _widen(lo, hi, rel: float = 0.0):
    if rel:
        lo = lo - np.abs(lo) * rel
        hi = hi + np.abs(hi) * rel
    return _down(lo), _up(hi)


def _sum_bounds(a_lo, b_lo, a_hi, b_hi):
    """Outward bounds of the real sums ``a_lo + b_lo`` (a lower bound) and ``a_hi + b_hi`` (an upper bound): the
    float sum itself where it is exact or errs on the safe side, else one ulp out. The rounding error of a float
    sum is itself a float, found exactly by Knuth's TwoSum (round to nearest, no overflow); a holding action's
    ``x + 0.0`` then stays ``x``, so its box does not creep into the neighbouring cells."""
    lo, hi = a_lo + b_lo, a_hi + b_hi
    return (np.where(_two_sum_error(a_lo, b_lo, lo) >= 0, lo, _down(lo)),
            np.where(_two_sum_error(a_hi, b_hi, hi) <= 0, hi, _up(hi)))


def _two_sum_error(a, b, s):
    """``(a + b) − s`` exactly, for ``s = fl(a + b)`` finite; NaN where ``s`` is not finite (``s − bb`` is then
    ``inf − inf`` or NaN), so both tests above fail and the bound is widened."""
    bb = s - a
    return (a - (s - bb)) + (b - bb)


def _widen_rel(lo, hi, rel: float = TRANSCENDENTAL_RELATIVE):
    """Outward bounds of a transcendental function's end values: ``rel`` of the value (at least 16 subnormal ulps)
    and one ulp; an infinite value on the inner side (``lo = +inf``, ``hi = -inf``) counts as ±max float first."""
    with np.errstate(all="ignore"):
        lo = np.where(lo == _INF, _MAX, lo)
        hi = np.where(hi == -_INF, -_MAX, hi)
        lo = np.where(np.isfinite(lo), lo - np.maximum(np.abs(lo) * rel, _TINY), lo)
        hi = np.where(np.isfinite(hi), hi + np.maximum(np.abs(hi) * rel, _TINY), hi)
        return _down(lo), _up(hi)


def _nan_like(lo, hi):
    """Where an interval is the whole line: its float value may be NaN. (A NaN bound cannot occur in an Interval,
    the constructor stores it as the whole line; a NaN constant propagates through the numpy call on the bounds
    and so reaches the constructor.)"""
    return (lo == -_INF) & (hi == _INF)


def _finish(lo, hi, bad=None) -> Interval:
    """``Interval(lo, hi)``, the whole line where ``bad`` (and, by the constructor, where a bound is NaN)."""
    if bad is not None and np.any(bad):
        lo = np.where(bad, -_INF, lo)
        hi = np.where(bad, _INF, hi)
    return Interval(lo, hi)


class Tri:
    """A three-valued comparison result: ``certain`` (true for every point) and ``possible`` (for some).

    In a Python ``if`` (``and``, ``or``, ``min``, ``max``) it is True when certain for every element, False when
    impossible for every element, and raises :class:`~hjverify.errors.InputError` when undecided."""

    __slots__ = ("certain", "possible")

    def __init__(self, certain, possible):
        self.certain = np.asarray(certain, bool)
        self.possible = np.asarray(possible, bool)

    @staticmethod
    def of(x) -> Tri:
        if isinstance(x, Tri):
            return x
        if isinstance(x, Interval):
            raise NotEnclosableError("an Interval used as a condition: compare it (x > 0, ...) to get a condition")
        if not _bool_like(x):  # numpy's & | ^ on an integer are bitwise on the integer, not on a condition
            raise NotEnclosableError(f"a condition combined with {x!r}, which is not a boolean: numpy would compute "
                                     "bitwise on integers; compare first (x > 0), or use True / False")
        b = np.asarray(x, bool)
        return Tri(b, b)

    __hash__ = object.__hash__

    def __eq__(self, other):
        """``==`` of two conditions: numpy's bool == bool ("not xor")."""
        return ~(self ^ other)

    def __ne__(self, other):
        return self ^ other

    @property
    def shape(self):
        return np.broadcast_shapes(self.certain.shape, self.possible.shape)

    def __getitem__(self, idx):
        shape = self.shape
        return Tri(np.broadcast_to(self.certain, shape)[idx], np.broadcast_to(self.possible, shape)[idx])

    def __len__(self):
        if not self.shape:
            raise TypeError("len() of a 0-d Tri")
        return self.shape[0]

    def __iter__(self):
        if not self.shape:
            raise TypeError("iteration over a 0-d Tri")
        return (self[i] for i in range(self.shape[0]))

    def __repr__(self):
        return f"Tri(certain={self.certain!r}, possible={self.possible!r})"

    def __and__(self, other):
        o = Tri.of(other)
        return Tri(self.certain & o.certain, self.possible & o.possible)

    __rand__ = __and__

    def __or__(self, other):
        o = Tri.of(other)
        return Tri(self.certain | o.certain, self.possible | o.possible)

    __ror__ = __or__

    def __xor__(self, other):
        o = Tri.of(other)
        return Tri((self.certain & ~o.possible) | (~self.possible & o.certain),
                   (self.possible & ~o.certain) | (~self.certain & o.possible))

    __rxor__ = __xor__

    def __invert__(self):
        return Tri(~self.possible, ~self.certain)

    def __bool__(self):
        if np.all(self.certain):
            return True
        if not np.any(self.possible):
            return False
        n = int(np.sum(self.possible & ~self.certain))
        raise InputError(
            f"an interval comparison is undecided over the box ({n} element(s) true for some states and false for "
            "others), so a Python if/and/or/min/max cannot branch on it soundly; write the branch with "
            "xp.where(cond, a, b) (and xp.minimum/xp.maximum instead of min/max)")

    def __array__(self, *args, **kwargs):
        raise NotEnclosableError("a Tri (interval comparison) cannot become a numpy array: use xp.where(cond, a, b), "
                                 "or its .certain / .possible arrays")

    # -- arithmetic with numbers: numpy's bool-to-number promotion (0 or 1), e.g. ``(x > 0) * 1.0`` --------------
    def _number(self, other, op: str):
        """The condition as 0/1 for ``self op other``, where numpy computes that in float64 (a Tri times 1.0, or
        plus an Interval); a boolean, integer or low-precision result is refused (numpy's bool + bool is "or",
        an integer wraps)."""
        if _bool_like(other):
            raise NotEnclosableError(f"a Tri {op} a boolean: numpy's bool {op} bool is a logical operation, not "
                                     "arithmetic; use &, |, ~ on comparisons, or multiply by a float")
        if not isinstance(other, Interval):
            kind = _program_dtype(_OPERATORS[op], self, other)
            if kind != np.float64:
                raise _not_float64(f"a condition {op} {type(other).__name__}", kind)
        return Interval(*_bounds(self))

    def __mul__(self, other):
        return self._number(other, "*") * other

    def __rmul__(self, other):
        return other * self._number(other, "*") if isinstance(other, Interval) else self._number(other, "*") * other

    def __add__(self, other):
        return self._number(other, "+") + other

    __radd__ = __add__

    def __sub__(self, other):
        return self._number(other, "-") - other

    def __rsub__(self, other):
        return self._number(other, "-").__rsub__(other)

    def __truediv__(self, other):
        return self._number(other, "/") / other

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if ufunc.__name__ in ("add", "subtract", "multiply", "divide") and method == "__call__" and not kwargs:
            a, b = (i._number(inputs[1 - k], ufunc.__name__) if isinstance(i, Tri) else i
                    for k, i in enumerate(inputs))
            return getattr(ix, ufunc.__name__)(a, b)
        fn = _TRI_UFUNCS.get(ufunc.__name__)
        if fn is None or method != "__call__" or kwargs:
            raise NotEnclosableError(f"numpy ufunc np.{ufunc.__name__}"
                                     f"{'' if method == '__call__' else '.' + method} is not supported on a Tri "
                                     "(interval comparison); supported: " + ", ".join(sorted(_TRI_UFUNCS)))
        return fn(*inputs)

    def __array_function__(self, func, types, args, kwargs):
        return _array_function(func, args, kwargs)


_TRI_UFUNCS = {
    "logical_and": lambda a, b: Tri.of(a) & b,
    "bitwise_and": lambda a, b: Tri.of(a) & b,
    "logical_or": lambda a, b: Tri.of(a) | b,
    "bitwise_or": lambda a, b: Tri.of(a) | b,
    "logical_xor": lambda a, b: Tri.of(a) ^ b,
    "bitwise_xor": lambda a, b: Tri.of(a) ^ b,
    "logical_not": lambda a: ~Tri.of(a),
    "invert": lambda a: ~Tri.of(a),
}


def _proxy(x):
    """What the float program holds in place of ``x``, for numpy's type promotion: an Interval is a float64 array,
    a Tri a boolean array, a Python scalar stays one (numpy promotes it weakly), anything else a one-element array
    of its dtype."""
    if isinstance(x, Interval):
        return np.zeros(1)
    if isinstance(x, Tri):
        return np.zeros(1, bool)
    if x is None or isinstance(x, bool | int | float | complex):
        return x
    return np.zeros(1, np.asarray(x).dtype)


def _program_dtype(fn, *args):
    """The dtype of ``fn`` (a numpy function) on the float program's values, or None if numpy refuses them."""
    with np.errstate(all="ignore"):
        try:
            return np.asarray(fn(*[_proxy(a) for a in args])).dtype
        except (TypeError, ValueError):
            return None


def _not_float64(what: str, kind) -> NotEnclosableError:
    got = "refuses it" if kind is None else f"computes it in {kind}"
    return NotEnclosableError(
        f"{what}: numpy {got}, not in float64, and the intervals enclose float64 arithmetic (an integer or boolean "
        "can wrap or act logically, a float32 rounds otherwise); make it float64: a condition times 1.0, float "
        "constants (1.0, not 1 or np.float32(1))")


def _float64(x) -> np.ndarray:
    """A constant as float64, as numpy converts it beside a float64 operand: booleans, integers and floats up to
    64 bits; another dtype (longdouble, complex, object, strings, times) numpy would compute in otherwise, and it
    is refused."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64:
        return x
    a = np.asarray(x)
    if a.dtype.kind not in "biuf" or a.dtype.itemsize > 8:
        raise NotEnclosableError(f"a {a.dtype} constant met an Interval: the intervals enclose float64 programs, "
                                 "and numpy would compute this one otherwise; use float64 constants")
    return a.astype(np.float64)


def _bounds(x):
    """``(lo, hi)`` of an Interval, a Tri (as 0/1: numpy's bool-to-float) or a plain number / array."""
    if isinstance(x, Interval):
        return x.lo, x.hi
    if isinstance(x, Tri):
        return x.certain.astype(np.float64), x.possible.astype(np.float64)
    a = _float64(x)
    return a, a


def _iv(x) -> Interval:
    return x if isinstance(x, Interval) else Interval(x)


class Interval:
    """Float64 interval arrays; arithmetic rounds outward (see the module docstring). A NaN bound is stored as
    the whole line."""

    __slots__ = ("lo", "hi")
    __array_priority__ = 1000  # numpy scalars defer to our reflected operators
    __hash__ = object.__hash__  # identity, as before ``==`` returned a Tri

    def __init__(self, lo, hi=None):
        lo = _float64(lo)
        hi = lo if hi is None else _float64(hi)
        if np.isnan(lo).any() or np.isnan(hi).any():  # a NaN bound: the value may be anything (the whole line)
            nan = np.isnan(lo) | np.isnan(hi)
            lo, hi = np.where(nan, -_INF, lo), np.where(nan, _INF, hi)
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

    def __iter__(self):  # as numpy: rows of the first axis; a 0-d one is not iterable
        if self.ndim == 0:
            raise TypeError("iteration over a 0-d Interval")
        return (self[i] for i in range(len(self)))

    @property
    def width(self):
        return self.hi - self.lo

    def __repr__(self):
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    # -- no silent conversions --------------------------------------------------------------------------------
    def __array__(self, *args, **kwargs):
        raise NotEnclosableError(
            "an Interval cannot be converted to a numpy array (np.asarray, np.array, or a numpy function without an "
            "interval version): write the dynamics against xp (xp.sin, xp.where, ...), or use its .lo / .hi arrays")

    def _no_scalar(self, what):
        raise NotEnclosableError(f"{what}() of an Interval: an interval has no single value (use .lo / .hi, or "
                                 "compare it to branch)")

    def __float__(self):
        self._no_scalar("float")

    def __int__(self):
        self._no_scalar("int")

    def __index__(self):
        self._no_scalar("index")

    def __complex__(self):
        self._no_scalar("complex")

    def __bool__(self):
        raise NotEnclosableError("the truth value of an Interval is not defined: compare it (x > 0, ...) to branch")

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        name = ufunc.__name__
        target = _UFUNCS.get(name)
        if target is None or method != "__call__" or kwargs:
            what = f"np.{name}" + ("" if method == "__call__" else f".{method}")
            why = ("has no interval enclosure in hjverify" if target is None
                   else "is supported only as a plain call, without out=, where=, dtype= or other keywords")
            raise NotEnclosableError(
                f"numpy ufunc {what} was applied to an Interval and {why}; write the dynamics against xp "
                f"(xp.<function>). Supported ufuncs: {', '.join(sorted(_UFUNCS))}")
        return getattr(ix, target)(*inputs)

    def __array_function__(self, func, types, args, kwargs):
        return _array_function(func, args, kwargs)

    # -- arithmetic -----------------------------------------------------------------------------------------
    def __neg__(self):
        return Interval(-self.hi, -self.lo)

    def __pos__(self):
        return Interval(self.lo, self.hi)

    def __abs__(self):
        return ix.abs(self)

    def __add__(self, other):
        olo, ohi = _bounds(other)
        with np.errstate(invalid="ignore", over="ignore"):
            return _finish(*_sum_bounds(self.lo, olo, self.hi, ohi))

    __radd__ = __add__

    def __sub__(self, other):
        olo, ohi = _bounds(other)
        with np.errstate(invalid="ignore", over="ignore"):
            return _finish(*_sum_bounds(self.lo, -ohi, self.hi, -olo))

    def __rsub__(self, other):
        olo, ohi = _bounds(other)
        with np.errstate(invalid="ignore", over="ignore"):
            return _finish(*_sum_bounds(olo, -self.hi, ohi, -self.lo))

    def __mul__(self, other):
        if other is self:  # x * x is one variable squared: never below 0 (the product of two boxes would be)
            return _square(self)
        olo, ohi = _bounds(other)
        with np.errstate(invalid="ignore", over="ignore"):
            p = (self.lo * olo, self.lo * ohi, self.hi * olo, self.hi * ohi)
        lo = np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3]))
        hi = np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3]))
        return _finish(*_widen(lo, hi))

    __rmul__ = __mul__

    def _reciprocal_mul(self, lo, hi, dlo, dhi):
        """``[lo, hi] / [dlo, dhi]``; the whole line where the divisor may be 0."""
        zero = (dlo <= 0) & (dhi >= 0)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            q = (lo / dlo, lo / dhi, hi / dlo, hi / dhi)
        qlo = np.minimum(np.minimum(q[0], q[1]), np.minimum(q[2], q[3]))
        qhi = np.maximum(np.maximum(q[0], q[1]), np.maximum(q[2], q[3]))
        qlo, qhi = _widen(qlo, qhi)
        return _finish(np.where(zero, -np.inf, qlo), np.where(zero, np.inf, qhi))

    def __truediv__(self, other):
        dlo, dhi = _bounds(other)
        return self._reciprocal_mul(self.lo, self.hi, dlo, dhi)

    def __rtruediv__(self, other):
        nlo, nhi = _bounds(other)
        return self._reciprocal_mul(nlo, nhi, self.lo, self.hi)

    def __pow__(self, k):
        return ix.power(self, k)

    def __rpow__(self, base):
        return ix.power(base, self)

    def __mod__(self, m):
        return ix.mod(self, m)

    def __rmod__(self, other):
        return ix.mod(other, self)  # raises: the divisor is an interval

    def __floordiv__(self, m):
        return ix.floor_divide(self, m)

    def __rfloordiv__(self, other):
        return ix.floor_divide(other, self)

    def __divmod__(self, m):
        return ix.floor_divide(self, m), ix.mod(self, m)

    def __rdivmod__(self, other):
        return ix.mod(other, self)  # raises: the divisor is an interval

    # -- comparisons ----------------------------------------------------------------------------------------
    # a value that may be NaN (the whole line) compares false there, so no comparison with it is certain
    def _compare(self, other, certain, possible) -> Tri:
        olo, ohi = _bounds(other)
        nan = _nan_like(self.lo, self.hi) | _nan_like(olo, ohi)
        return Tri(certain(olo, ohi) & ~nan, possible(olo, ohi))

    def __ge__(self, other):
        return self._compare(other, lambda olo, ohi: self.lo >= ohi, lambda olo, ohi: self.hi >= olo)

    def __gt__(self, other):
        return self._compare(other, lambda olo, ohi: self.lo > ohi, lambda olo, ohi: self.hi > olo)

    def __le__(self, other):
        return self._compare(other, lambda olo, ohi: self.hi <= olo, lambda olo, ohi: self.lo <= ohi)

    def __lt__(self, other):
        return self._compare(other, lambda olo, ohi: self.hi < olo, lambda olo, ohi: self.lo < ohi)

    def __eq__(self, other):
        return self._compare(other, lambda olo, ohi: (self.lo == self.hi) & (olo == ohi) & (self.lo == olo),
                             lambda olo, ohi: (self.lo <= ohi) & (olo <= self.hi))

    def __ne__(self, other):
        return ~(self == other)


def _contains_point(lo, hi, phase: float, period: float = _TWO_PI):
    """Whether ``[lo, hi]`` may contain ``phase + k·period`` for some integer k (borderline cases count as yes).

    ``t = (x - phase) / period`` is computed in float, with an error below ``1e-15 (|t| + 1)``; the margin
    ``1e-9 + 4e-15 |t|`` is above it."""
    with np.errstate(invalid="ignore"):
        t_lo = (lo - phase) / period
        t_hi = (hi - phase) / period
        k_lo = np.floor(t_lo - (1e-9 + 4e-15 * np.abs(t_lo)))
        k_hi = np.floor(t_hi + (1e-9 + 4e-15 * np.abs(t_hi)))
        return (k_hi > k_lo) | (hi - lo >= period)


def _monotone(f, x, increasing: bool = True, domain=None, rel: float = TRANSCENDENTAL_RELATIVE) -> Interval:
    """A monotone function's enclosure: ``f`` at the ends, widened; the whole line outside ``domain(lo, hi)``."""
    x = _iv(x)
    with np.errstate(all="ignore"):
        a, b = f(x.lo), f(x.hi)
    if not increasing:
        a, b = b, a
    lo, hi = _widen_rel(a, b, rel) if rel else (a, b)
    bad = _nan_like(x.lo, x.hi)
    if domain is not None:
        bad = bad | ~domain(x.lo, x.hi)
    return _finish(lo, hi, bad)


def _exact_monotone(f, x) -> Interval:
    """An exact monotone function (floor, ceil, trunc, rint, sign): ``f`` at the ends."""
    x = _iv(x)
    with np.errstate(all="ignore"):
        return _finish(f(x.lo), f(x.hi), _nan_like(x.lo, x.hi))


def _square(x: Interval) -> Interval:
    """``x * x``, the original ``Interval ** 2``: exact products, one ulp outward, 0 on a straddling box."""
    with np.errstate(over="ignore"):
        a, b = x.lo * x.lo, x.hi * x.hi
    straddle = (x.lo < 0) & (x.hi > 0)
    lo = np.where(straddle, 0.0, np.minimum(a, b))
    hi = np.maximum(a, b)
    lo, hi = _widen(lo, hi)
    return _finish(np.maximum(lo, 0.0), hi, _nan_like(x.lo, x.hi))


def _power_const(x: Interval, p) -> Interval:
    """``x ** p`` for a constant exponent (scalar or array)."""
    p = _float64(p)
    lo, hi = x.lo, x.hi
    with np.errstate(all="ignore"):
        a, b = np.power(lo, p), np.power(hi, p)
        finite_p = np.isfinite(p)
        is_int = finite_p & (np.floor(p) == p)
        even = is_int & (np.mod(p, 2.0) == 0)
    straddle = (lo < 0) & (hi > 0)
    contains0 = (lo <= 0) & (hi >= 0)
    vlo, vhi = np.minimum(a, b), np.maximum(a, b)
    vlo = np.where(even & (p > 0) & straddle, 0.0, vlo)
    rlo, rhi = _widen_rel(vlo, vhi)
    rlo = np.where(even, np.maximum(rlo, 0.0), rlo)
    if np.any(p == 2):
        sq = _square(x)
        rlo, rhi = np.where(p == 2, sq.lo, rlo), np.where(p == 2, sq.hi, rhi)
    rlo, rhi = np.where(p == 1, lo, rlo), np.where(p == 1, hi, rhi)  # x ** 1 is x, exactly
    bad = (~finite_p | (~is_int & (lo < 0)) | (is_int & (p < 0) & contains0) | _nan_like(lo, hi)) & (p != 0)
    rlo, rhi = np.where(p == 0, 1.0, rlo), np.where(p == 0, 1.0, rhi)
    return _finish(rlo, rhi, bad)


def _power_corners(x: Interval, y: Interval) -> Interval:
    """``x ** y`` for an interval exponent: the 4 corners (monotone in each argument for ``x >= 0``)."""
    with np.errstate(all="ignore"):
        c = [np.power(xe, ye) for xe in (x.lo, x.hi) for ye in (y.lo, y.hi)]
    lo = np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3]))
    hi = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
    lo, hi = _widen_rel(lo, hi)
    bad = _nan_like(x.lo, x.hi) | _nan_like(y.lo, y.hi) | (x.lo < 0) | ((x.lo <= 0) & (y.lo < 0))
    return _finish(lo, hi, bad)


def _const_divisor(m, op: str):
    if isinstance(m, Interval):
        raise NotEnclosableError(
            f"{op} by an interval divisor is not supported by the interval namespace (only a constant divisor: a "
            "number or a numpy array); rewrite it with a constant, e.g. x % (2 * np.pi)")
    return _float64(m)


def _array_function(func, args, kwargs):
    """``np.clip``/``np.where``/``np.stack``/``np.concatenate``/``np.*_like`` on intervals; others raise."""
    name = getattr(func, "__name__", str(func))
    if name in ("shape", "ndim") and len(args) == 1 and not kwargs and isinstance(args[0], Interval | Tri):
        return getattr(args[0], name) if name == "shape" else len(args[0].shape)
    if name in _ARRAY_FUNCTIONS and "out" not in kwargs:
        if name == "where" and len(args) + len(kwargs) != 3:
            raise NotEnclosableError("np.where(cond) with one argument is not supported on intervals")
        if name == "clip":
            kwargs = {k: v for k, v in kwargs.items() if v is not np._NoValue}
            kwargs = {{"a_min": "lo", "min": "lo", "a_max": "hi", "max": "hi", "a": "x"}.get(k, k): v
                      for k, v in kwargs.items()}
        return getattr(ix, name)(*args, **kwargs)
    raise NotEnclosableError(
        f"numpy function np.{name} was applied to an Interval (or a Tri) and has no interval version in hjverify; "
        f"write the dynamics against xp. Supported numpy functions: {', '.join(sorted(_ARRAY_FUNCTIONS))}, and "
        f"the ufuncs {', '.join(sorted(_UFUNCS))}")


_ARRAY_FUNCTIONS = ("clip", "where", "stack", "concatenate", "zeros_like", "ones_like", "full_like", "shape", "ndim")


class _Namespace:
    """The functions a system's ``step`` and ``margin`` call through ``xp``, on intervals (``dir(ix)`` lists
    them; an unknown name raises an ``AttributeError`` listing them)."""

    pi = np.pi
    e = np.e
    inf = np.inf
    nan = np.nan
    newaxis = None
    float64 = np.float64

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        raise AttributeError(
            f"ix.{name} is not supported by the interval namespace hjverify.certify.intervals.ix (so there is no "
            f"sound enclosure of it); supported: {', '.join(_SUPPORTED)}")

    # -- conversion and construction --------------------------------------------------------------------------
    @staticmethod
    def asarray(x, dtype=None):
        """An Interval or Tri as it is; anything else as numpy's own array (of its dtype, or ``dtype``)."""
        if isinstance(x, Interval | Tri):
            if dtype is not None and np.dtype(dtype) != (np.float64 if isinstance(x, Interval) else bool):
                raise _not_float64(f"asarray of an {type(x).__name__} as {np.dtype(dtype)}", np.dtype(dtype))
            return x
        return np.asarray(x, dtype=dtype)

    @staticmethod
    def zeros_like(x, dtype=None):
        return _like(x, 0.0, dtype)

    @staticmethod
    def ones_like(x, dtype=None):
        return _like(x, 1.0, dtype)

    @staticmethod
    def full_like(x, fill_value, dtype=None):
        return _like(x, fill_value, dtype)

    @staticmethod
    def stack(parts, axis=0):
        parts = list(parts)
        if not any(isinstance(p, Interval) for p in parts):
            return _join_as_the_float_program(np.stack, parts, axis)
        bounds = [_bounds(p) for p in parts]
        return Interval(np.stack([b[0] for b in bounds], axis=axis), np.stack([b[1] for b in bounds], axis=axis))

    @staticmethod
    def concatenate(parts, axis=0):
        parts = list(parts)
        if not any(isinstance(p, Interval) for p in parts):
            return _join_as_the_float_program(np.concatenate, parts, axis)
        bounds = [_bounds(p) for p in parts]
        return Interval(np.concatenate([b[0] for b in bounds], axis=axis),
                        np.concatenate([b[1] for b in bounds], axis=axis))

    # -- arithmetic (also what numpy's ufuncs dispatch to) --------------------------------------------------
    @staticmethod
    def add(x, y):
        return x + y if isinstance(x, Interval) else _iv(y).__radd__(x)

    @staticmethod
    def subtract(x, y):
        return x - y if isinstance(x, Interval) else _iv(y).__rsub__(x)

    @staticmethod
    def multiply(x, y):
        return x * y if isinstance(x, Interval) else _iv(y).__rmul__(x)

    @staticmethod
    def divide(x, y):
        return x / y if isinstance(x, Interval) else _iv(y).__rtruediv__(x)

    true_divide = divide

    @staticmethod
    def reciprocal(x):
        return _iv(x).__rtruediv__(1.0)

    @staticmethod
    def negative(x):
        return -_iv(x)

    @staticmethod
    def positive(x):
        return +_iv(x)

    @staticmethod
    def square(x):
        return _square(_iv(x))

    @staticmethod
    def power(x, p):
        """``x ** p``: integer exponents of either sign, real exponents (base ≥ 0), interval exponents."""
        p = Interval(*_bounds(p)) if isinstance(p, Tri) else p if isinstance(p, Interval) else _float64(p)
        if not isinstance(p, Interval):
            if np.ndim(p) == 0 and p == 2:
                return _square(_iv(x))  # the original Interval ** 2, exactly
            return _power_const(_iv(x), p)
        x = _iv(x)
        point = p.lo == p.hi
        if np.all(point):
            return _power_const(x, p.lo)
        const = _power_const(x, np.where(point, p.lo, 0.0))
        corners = _power_corners(x, p)
        return Interval(np.where(point, const.lo, corners.lo), np.where(point, const.hi, corners.hi))

    # -- comparisons ------------------------------------------------------------------------------------------
    @staticmethod
    def greater(x, y):
        return x > y if isinstance(x, Interval) else _iv(y) < x

    @staticmethod
    def greater_equal(x, y):
        return x >= y if isinstance(x, Interval) else _iv(y) <= x

    @staticmethod
    def less(x, y):
        return x < y if isinstance(x, Interval) else _iv(y) > x

    @staticmethod
    def less_equal(x, y):
        return x <= y if isinstance(x, Interval) else _iv(y) >= x

    @staticmethod
    def equal(x, y):
        return _iv(x) == y

    @staticmethod
    def not_equal(x, y):
        return _iv(x) != y

    @staticmethod
    def logical_and(a, b):
        return Tri.of(a) & b

    @staticmethod
    def logical_or(a, b):
        return Tri.of(a) | b

    @staticmethod
    def logical_not(a):
        return ~Tri.of(a)

    @staticmethod
    def logical_xor(a, b):
        return Tri.of(a) ^ b

    # -- trigonometric --------------------------------------------------------------------------------------
    @staticmethod
    def cos(x):
        x = _iv(x)
        with np.errstate(invalid="ignore"):
            a, b = np.cos(x.lo), np.cos(x.hi)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        hi = np.where(_contains_point(x.lo, x.hi, 0.0), 1.0, hi)
        lo = np.where(_contains_point(x.lo, x.hi, np.pi), -1.0, lo)
        lo, hi = _widen_rel(lo, hi)
        bad = ~(np.isfinite(x.lo) & np.isfinite(x.hi))  # cos(±inf) is NaN
        return _finish(np.maximum(lo, -1.0), np.minimum(hi, 1.0), bad)

    @staticmethod
    def sin(x):
        x = _iv(x)
        with np.errstate(invalid="ignore"):
            a, b = np.sin(x.lo), np.sin(x.hi)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        hi = np.where(_contains_point(x.lo, x.hi, np.pi / 2), 1.0, hi)
        lo = np.where(_contains_point(x.lo, x.hi, -np.pi / 2), -1.0, lo)
        lo, hi = _widen_rel(lo, hi)
        bad = ~(np.isfinite(x.lo) & np.isfinite(x.hi))  # sin(±inf) is NaN
        return _finish(np.maximum(lo, -1.0), np.minimum(hi, 1.0), bad)

    @staticmethod
    def tan(x):
        x = _iv(x)
        with np.errstate(invalid="ignore"):
            a, b = np.tan(x.lo), np.tan(x.hi)
        pole = (_contains_point(x.lo, x.hi, np.pi / 2, np.pi) | ~(np.isfinite(x.lo) & np.isfinite(x.hi))
                | ~(a <= b))
        return _finish(*_widen_rel(a, b), pole)

    @staticmethod
    def arcsin(x):
        return _monotone(np.arcsin, x, domain=lambda lo, hi: (lo >= -1) & (hi <= 1))

    @staticmethod
    def arccos(x):
        return _monotone(np.arccos, x, increasing=False, domain=lambda lo, hi: (lo >= -1) & (hi <= 1))

    @staticmethod
    def arctan(x):
        return _monotone(np.arctan, x)

    @staticmethod
    def arctan2(y, x):
        """The angle of ``(x, y)``: corners, or ``[-π, π]`` where the box may contain the origin or touch the
        cut (x ≤ 0, y = ±0)."""
        y, x = _iv(y), _iv(x)
        with np.errstate(all="ignore"):
            c = [np.arctan2(ye, xe) for ye in (y.lo, y.hi) for xe in (x.lo, x.hi)]
        lo = np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3]))
        hi = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
        full = (y.lo <= 0) & (y.hi >= 0) & (x.lo <= 0)
        lo, hi = np.where(full, -np.pi, lo), np.where(full, np.pi, hi)
        lo, hi = _widen_rel(lo, hi)
        return _finish(lo, hi, _nan_like(y.lo, y.hi) | _nan_like(x.lo, x.hi))

    @staticmethod
    def hypot(x, y):
        ax, ay = ix.abs(x), ix.abs(y)
        with np.errstate(all="ignore"):
            lo, hi = np.hypot(ax.lo, ay.lo), np.hypot(ax.hi, ay.hi)
        lo, hi = _widen_rel(lo, hi)
        return _finish(np.maximum(lo, 0.0), hi, _nan_like(ax.lo, ax.hi) | _nan_like(ay.lo, ay.hi))

    @staticmethod
    def deg2rad(x):
        return _monotone(np.deg2rad, x)

    radians = deg2rad

    @staticmethod
    def rad2deg(x):
        return _monotone(np.rad2deg, x)

    degrees = rad2deg

    # -- hyperbolic -----------------------------------------------------------------------------------------
    @staticmethod
    def tanh(x):
        r = _monotone(np.tanh, x)
        whole = _nan_like(r.lo, r.hi)
        return Interval(np.where(whole, r.lo, np.maximum(r.lo, -1.0)), np.where(whole, r.hi, np.minimum(r.hi, 1.0)))

    @staticmethod
    def sinh(x):
        return _monotone(np.sinh, x)

    @staticmethod
    def cosh(x):
        x = _iv(x)
        ax = ix.abs(x)
        with np.errstate(all="ignore"):
            lo, hi = np.cosh(ax.lo), np.cosh(ax.hi)
        lo = np.where((x.lo <= 0) & (x.hi >= 0), 1.0, lo)
        return _finish(*_widen_rel(lo, hi), _nan_like(x.lo, x.hi))

    @staticmethod
    def arcsinh(x):
        return _monotone(np.arcsinh, x)

    @staticmethod
    def arccosh(x):
        return _monotone(np.arccosh, x, domain=lambda lo, hi: lo >= 1)

    @staticmethod
    def arctanh(x):
        return _monotone(np.arctanh, x, domain=lambda lo, hi: (lo >= -1) & (hi <= 1))

    # -- exponential, logarithm, roots ----------------------------------------------------------------------
    @staticmethod
    def exp(x):
        r = _monotone(np.exp, x)
        whole = _nan_like(r.lo, r.hi)
        return Interval(np.where(whole, r.lo, np.maximum(r.lo, 0.0)), r.hi)

    @staticmethod
    def exp2(x):
        r = _monotone(np.exp2, x)
        whole = _nan_like(r.lo, r.hi)
        return Interval(np.where(whole, r.lo, np.maximum(r.lo, 0.0)), r.hi)

    @staticmethod
    def expm1(x):
        return _monotone(np.expm1, x)

    @staticmethod
    def log(x):
        return _monotone(np.log, x, domain=lambda lo, hi: lo >= 0)

    @staticmethod
    def log2(x):
        return _monotone(np.log2, x, domain=lambda lo, hi: lo >= 0)

    @staticmethod
    def log10(x):
        return _monotone(np.log10, x, domain=lambda lo, hi: lo >= 0)

    @staticmethod
    def log1p(x):
        return _monotone(np.log1p, x, domain=lambda lo, hi: lo >= -1)

    @staticmethod
    def sqrt(x):
        """Correctly rounded and monotone: the ends' square roots, one ulp outward; the whole line below 0."""
        x = _iv(x)
        with np.errstate(invalid="ignore"):
            lo, hi = _widen(np.sqrt(x.lo), np.sqrt(x.hi))
        return _finish(np.maximum(lo, 0.0), hi, (x.lo < 0) | _nan_like(x.lo, x.hi))

    @staticmethod
    def cbrt(x):
        return _monotone(np.cbrt, x)

    # -- rounding, sign, absolute value ---------------------------------------------------------------------
    @staticmethod
    def floor(x):
        return _exact_monotone(np.floor, x)

    @staticmethod
    def ceil(x):
        return _exact_monotone(np.ceil, x)

    @staticmethod
    def trunc(x):
        return _exact_monotone(np.trunc, x)

    @staticmethod
    def rint(x):
        return _exact_monotone(np.rint, x)

    @staticmethod
    def sign(x):
        return _exact_monotone(np.sign, x)

    @staticmethod
    def abs(x):
        lo, hi = _bounds(x)
        straddle = (lo < 0) & (hi > 0)
        alo, ahi = np.abs(lo), np.abs(hi)
        return _finish(np.where(straddle, 0.0, np.minimum(alo, ahi)), np.maximum(alo, ahi), _nan_like(lo, hi))

    absolute = abs
    fabs = abs

    # -- remainders -----------------------------------------------------------------------------------------
    @staticmethod
    def mod(x, m):
        """``np.mod(x, m)`` (the sign of the divisor) for a constant divisor ``m``: ``x - k m`` where the box lies
        in one cell ``[k m, (k + 1) m)``, else ``[0, m]``; an interval divisor raises."""
        m = _const_divisor(m, "mod (%, np.mod, np.remainder)")
        x = _iv(x)
        lo, hi = x.lo, x.hi
        with np.errstate(all="ignore"):
            pos, neg = m > 0, m < 0
            k = np.floor(np.where(pos, lo, hi) / m)  # a guess, checked below
            k = np.where(np.isfinite(k), k, 0.0)
            km, k1m = k * m, (k + 1.0) * m
            km_lo, km_hi, k1m_lo, k1m_hi = _down(km), _up(km), _down(k1m), _up(k1m)
            one_cell = np.where(pos, (km_hi <= lo) & (hi < k1m_lo), (k1m_hi < lo) & (hi <= km_lo))
            r_lo, r_hi = _down(lo - km_hi), _up(hi - km_lo)
            c_lo, c_hi = np.where(pos, 0.0, m), np.where(pos, m, 0.0)  # the closed range of np.mod
        rlo = np.where(one_cell, np.maximum(r_lo, c_lo), c_lo)
        rhi = np.where(one_cell, np.minimum(r_hi, c_hi), c_hi)
        bad = ~(pos | neg) | ~np.isfinite(m) | ~(np.isfinite(lo) & np.isfinite(hi))
        return _finish(rlo, rhi, bad)

    remainder = mod

    @staticmethod
    def fmod(x, m):
        """``np.fmod(x, m)`` (the sign of the dividend, exact) for a constant divisor ``m``."""
        a = np.abs(_const_divisor(m, "fmod (np.fmod)"))
        x = _iv(x)
        lo, hi = x.lo, x.hi
        with np.errstate(all="ignore"):
            # one cell on the non-negative side: [k a, (k + 1) a); the non-positive side by symmetry
            def cell(l, h):
                k = np.floor(l / a)
                k = np.where(np.isfinite(k), k, 0.0)
                km, k1m = k * a, (k + 1.0) * a
                ok = (l >= 0) & (_up(km) <= l) & (h < _down(k1m))
                return ok, np.maximum(_down(l - _up(km)), 0.0), np.minimum(_up(h - _down(km)), a)

            ok_p, p_lo, p_hi = cell(lo, hi)
            ok_n, n_lo, n_hi = cell(-hi, -lo)
            # any box: |fmod(x, a)| <= min(|x|, a), with the sign of x
            g_lo = np.where(lo < 0, np.maximum(lo, -a), 0.0)
            g_hi = np.where(hi > 0, np.minimum(hi, a), 0.0)
        rlo = np.where(ok_p, p_lo, np.where(ok_n, -n_hi, g_lo))
        rhi = np.where(ok_p, p_hi, np.where(ok_n, -n_lo, g_hi))
        bad = ~(a > 0) | ~np.isfinite(a) | ~(np.isfinite(lo) & np.isfinite(hi))
        return _finish(rlo, rhi, bad)

    @staticmethod
    def floor_divide(x, m):
        """``x // m``: the floors of the real quotient's outward bounds (numpy's float floor division is exactly
        the floor of the real quotient below 2^50; beyond, the bounds are widened by 16 ulps)."""
        x, m = _iv(x), _iv(m)
        q = x / m
        lo, hi = np.floor(q.lo), np.floor(q.hi)
        big = np.maximum(np.abs(q.lo), np.abs(q.hi)) >= _BIG_QUOTIENT
        wlo, whi = _widen_rel(lo, hi)
        # an infinite dividend gives NaN (inf // 2), an infinite divisor the limit (-5 // inf == -1)
        bad = ~(np.isfinite(x.lo) & np.isfinite(x.hi) & np.isfinite(m.lo) & np.isfinite(m.hi))
        return _finish(np.where(big, wlo, lo), np.where(big, whi, hi), bad)

    # -- minimum, maximum, clip, where ----------------------------------------------------------------------
    @staticmethod
    def minimum(x, y):
        xl, xh = _bounds(x)
        yl, yh = _bounds(y)
        return _finish(np.minimum(xl, yl), np.minimum(xh, yh), _nan_like(xl, xh) | _nan_like(yl, yh))

    @staticmethod
    def maximum(x, y):
        xl, xh = _bounds(x)
        yl, yh = _bounds(y)
        return _finish(np.maximum(xl, yl), np.maximum(xh, yh), _nan_like(xl, xh) | _nan_like(yl, yh))

    @staticmethod
    def fmin(x, y):
        """``np.fmin``: a NaN operand is ignored, so only two possibly-NaN operands give the whole line."""
        xl, xh = _bounds(x)
        yl, yh = _bounds(y)
        nx, ny = _nan_like(xl, xh), _nan_like(yl, yh)
        lo = np.where(nx, -_INF, np.where(ny, -_INF, np.minimum(xl, yl)))
        hi = np.where(nx, np.where(ny, _INF, yh), np.where(ny, xh, np.minimum(xh, yh)))
        return _finish(lo, hi, nx & ny)

    @staticmethod
    def fmax(x, y):
        nx = ix.fmin(-_iv(x), -_iv(y))
        return -nx

    @classmethod
    def clip(cls, x, lo, hi):
        """``np.clip``: ``minimum(maximum(x, lo), hi)``; ``None`` leaves that side open. (Reached where the float
        program's result is float64: ``x`` is then a float64 value, as numpy makes it.)"""
        x = x if isinstance(x, Interval) else Interval(*_bounds(x))
        out = x if lo is None else cls.maximum(x, lo)
        return out if hi is None else cls.minimum(out, hi)

    @staticmethod
    def where(cond, a, b):
        c = Tri.of(cond)
        al, ah = _bounds(a)
        bl, bh = _bounds(b)
        lo = np.where(c.certain, al, np.where(c.possible, np.minimum(al, bl), bl))
        hi = np.where(c.certain, ah, np.where(c.possible, np.maximum(ah, bh), bh))
        return Interval(lo, hi)


def _bool_like(x) -> bool:
    """A boolean value of the float program: a Tri, a bool, a boolean array (or a list of booleans)."""
    if isinstance(x, Tri | bool | np.bool_):
        return True
    if isinstance(x, list | tuple):
        return len(x) > 0 and all(_bool_like(v) for v in x)
    return isinstance(x, np.ndarray) and x.dtype == bool


#: on booleans, numpy's minimum and maximum are "and" and "or"
_BOOLEAN_AS = {"minimum": Tri.__and__, "fmin": Tri.__and__, "maximum": Tri.__or__, "fmax": Tri.__or__}

#: Python operators and the numpy functions they are (for the dtype of a Tri's arithmetic)
_OPERATORS = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide, "add": np.add,
              "subtract": np.subtract, "multiply": np.multiply, "divide": np.divide}


_CLIP_NAMES = (("x", "a"), ("lo", "a_min", "min"), ("hi", "a_max", "max"))


def _positional(name: str, args, kwargs) -> tuple:
    """``clip``'s keywords (numpy's ``a_min``/``min``, ``a_max``/``max``, or ``lo``/``hi``) in their places; any
    other function's keywords (``out=``, ``dtype=``, ``where=``) are refused."""
    if name != "clip":
        raise NotEnclosableError(f"np.{name} with keywords ({', '.join(kwargs)}) is not supported on intervals; "
                                 "call it with its operands only")
    out = list(args) + [None] * (3 - len(args))
    for k, v in kwargs.items():
        place = [i for i, names in enumerate(_CLIP_NAMES) if k in names]
        if not place:
            raise NotEnclosableError(f"clip has no keyword {k!r} on intervals (it takes a_min/min and a_max/max)")
        out[place[0]] = v
    return tuple(out)


def _in_program_dtype(kind, values, numeric, plain, boolean, what: str):
    """The answer of an operation none of whose ``values`` is an Interval, by numpy's result dtype ``kind``:
    ``numeric()`` (interval arithmetic) for float64; ``plain()`` (numpy's own, the float program's exactly) where no
    value is a Tri; ``boolean()`` (a Tri; None: there is none) for booleans; refused otherwise."""
    if kind == np.float64:
        return numeric()
    if not any(isinstance(v, Tri) for v in values):
        return plain()
    if kind == np.dtype(bool) and boolean is not None:
        return boolean()
    raise _not_float64(what, kind)


def _as_the_float_program(name: str, fn):
    """``fn`` of the interval namespace, made to answer in the float program's dtype where no operand is an
    Interval (with one, numpy computes in float64, or :func:`_bounds` refuses the constant). numpy computes
    booleans in booleans (``True + True`` is ``True``, ``maximum`` is "or"), integers in integers (which wrap),
    float32 in float32: an Interval of the float64 values would stand for a value the float program does not
    compute. So: a float64 result is ``fn``'s; plain values (no Tri) get numpy's own answer, the float program's
    exactly; with a Tri, minimum/maximum of booleans are the Tri's "and"/"or", and anything else is refused."""
    np_fn = np.clip if name == "clip" else getattr(np, name)

    def call(*args, **kwargs):
        args = _positional(name, args, kwargs) if kwargs else args
        if any(isinstance(a, Interval) for a in args):
            return fn(*args)
        boolean = ((lambda: _BOOLEAN_AS[name](Tri.of(args[0]), args[1]))
                   if name in _BOOLEAN_AS and len(args) == 2 else None)
        return _in_program_dtype(_program_dtype(np_fn, *args), args, lambda: fn(*args), lambda: np_fn(*args),
                                 boolean, f"np.{name} of a condition")

    call.__name__, call.__doc__ = fn.__name__, fn.__doc__
    return call


def _like(x, fill, dtype):
    """``np.full_like(x, fill, dtype)`` as the float program has it: an Interval where that is float64 (an
    Interval prototype, or float64 asked for), else numpy's own array (a boolean prototype gives booleans, an
    integer one integers); an interval fill value in another dtype is refused."""
    shape = np.shape(x.lo) if isinstance(x, Interval) else x.shape if isinstance(x, Tri) else np.shape(x)
    kind = np.dtype(dtype) if dtype is not None else (
        np.dtype(np.float64) if isinstance(x, Interval) else np.dtype(bool) if isinstance(x, Tri)
        else np.asarray(x).dtype)
    if kind == np.float64:
        f = _iv(fill)
        return Interval(np.broadcast_to(f.lo, shape), np.broadcast_to(f.hi, shape))
    if isinstance(fill, Interval | Tri):
        raise _not_float64(f"a fill value cast to {kind}", kind)
    return np.full(shape, fill, kind)


def _join_as_the_float_program(join, parts, axis):
    """``np.stack``/``np.concatenate`` of parts none of which is an Interval, in the float program's dtype: float64
    parts as an Interval, plain parts as numpy's own, booleans with a Tri as a Tri; anything else is refused."""
    def numeric():
        bounds = [_bounds(p) for p in parts]
        return Interval(join([b[0] for b in bounds], axis=axis), join([b[1] for b in bounds], axis=axis))

    def boolean():
        tris = [Tri.of(p) for p in parts]
        return Tri(join([np.broadcast_to(t.certain, t.shape) for t in tris], axis=axis),
                   join([np.broadcast_to(t.possible, t.shape) for t in tris], axis=axis))

    kind = _program_dtype(lambda *p: np.concatenate([np.ravel(q) for q in p]), *parts)
    return _in_program_dtype(kind, parts, numeric, lambda: join(parts, axis=axis), boolean,
                             "stacking a condition with values that are not float64")


def _where_booleans(cond, a, b):
    """``where`` with two boolean branches and a Tri among its operands: a Tri."""
    c, ta, tb = Tri.of(cond), Tri.of(a), Tri.of(b)
    certain = np.where(c.certain, ta.certain, np.where(c.possible, ta.certain & tb.certain, tb.certain))
    possible = np.where(c.certain, ta.possible, np.where(c.possible, ta.possible | tb.possible, tb.possible))
    return Tri(certain, possible)


def _where_as_the_float_program(where):
    def call(cond, a, b):
        if isinstance(a, Interval) or isinstance(b, Interval):
            return where(cond, a, b)
        return _in_program_dtype(_program_dtype(np.where, cond, a, b), (cond, a, b), lambda: where(cond, a, b),
                                 lambda: np.where(cond, a, b), lambda: _where_booleans(cond, a, b),
                                 "where with branches that are not float64")

    call.__doc__ = where.__doc__
    return call


def _install_dtype_rules(ns) -> None:
    """Every numpy-ufunc function of the namespace (and clip, where), but comparisons and logical operations
    (exact on booleans), answers in the float program's dtype (:func:`_as_the_float_program`)."""
    skip = {"greater", "greater_equal", "less", "less_equal", "equal", "not_equal", "logical_and", "logical_or",
            "logical_not", "logical_xor"}
    for name in dir(ns):
        if name.startswith("_") or name in skip:
            continue
        if name == "clip" or isinstance(getattr(np, name, None), np.ufunc):
            setattr(ns, name, staticmethod(_as_the_float_program(name, getattr(ns, name))))
    ns.where = staticmethod(_where_as_the_float_program(ns.where))


_SUPPORTED = sorted(n for n in dir(_Namespace) if not n.startswith("_"))

#: numpy ufunc name -> the ``ix`` function an Interval operand dispatches to (``Interval.__array_ufunc__``)
_UFUNCS = {n: n for n in (
    "add", "subtract", "multiply", "divide", "reciprocal", "negative", "positive", "square", "power",
    "greater", "greater_equal", "less", "less_equal", "equal", "not_equal", "logical_and", "logical_or",
    "logical_not", "logical_xor", "cos", "sin", "tan", "arcsin", "arccos", "arctan", "arctan2", "hypot", "deg2rad",
    "rad2deg", "tanh", "sinh", "cosh", "arcsinh", "arccosh", "arctanh", "exp", "exp2", "expm1", "log", "log2",
    "log10", "log1p", "sqrt", "cbrt", "floor", "ceil", "trunc", "rint", "sign", "absolute", "fabs", "remainder",
    "fmod", "floor_divide", "minimum", "maximum", "fmin", "fmax")}
_UFUNCS.update(true_divide="divide", radians="deg2rad", degrees="rad2deg", float_power="power")


_install_dtype_rules(_Namespace)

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


__all__ = ["Interval", "NotEnclosableError", "TRANSCENDENTAL_RELATIVE", "Tri", "box_image", "box_margin", "ix"]
