"""The interval namespace ``ix`` encloses the float program: for boxes drawn around every special point of every
operation (0, the poles of tan, the cut of arctan2, the multiples of a modulus, ±1, infinite ends), the plain numpy
function at float points inside the box (both ends, their float neighbours, the special points and their
neighbours, random points) lies in the interval; NaN only where the interval is the whole line. What cannot be
enclosed raises, naming the operation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hjverify.certify.intervals import Interval, NotEnclosableError, Tri, ix
from hjverify.errors import InputError

N_BOXES = 6
N_RANDOM = 12
INF = np.inf
PI = np.pi

# --------------------------------------------------------------------------------------------------------------
# boxes and the float points inside them


def _neighbours(points, k: int = 2):
    """The points and their float neighbours up to ``k`` ulps either side."""
    out = []
    for p in points:
        out.append(p)
        lo = hi = p
        for _ in range(k):
            lo, hi = np.nextafter(lo, -INF), np.nextafter(hi, INF)
            out += [lo, hi]
    return out


_WIDTHS = st.one_of(
    st.sampled_from([0.0, 5e-324, 1e-300, 1e-16, 1e-12, 1e-9, 1e-6, 1e-3, 0.1, 1.0, 3.0, 10.0]),
    st.floats(0.0, 5.0),
)


@st.composite
def boxes(draw, specials=(0.0,), allow_inf=True, scale=10.0, n=N_BOXES):
    """``n`` boxes ``(lo, hi)``: around a special point (by widths or by a few ulps), free, or with infinite ends."""
    kinds = ["special", "special", "ulps", "free"] + (["inf"] if allow_inf else [])
    los, his = [], []
    for _ in range(n):
        kind = draw(st.sampled_from(kinds))
        if kind == "special":
            c = draw(st.sampled_from(specials))
            lo, hi = c - draw(_WIDTHS), c + draw(_WIDTHS)
        elif kind == "ulps":
            c = draw(st.sampled_from(specials))
            lo, hi = c, c
            for _ in range(draw(st.integers(0, 3))):
                lo = np.nextafter(lo, -INF)
            for _ in range(draw(st.integers(0, 3))):
                hi = np.nextafter(hi, INF)
        elif kind == "free":
            a, b = draw(st.floats(-scale, scale)), draw(st.floats(-scale, scale))
            lo, hi = min(a, b), max(a, b)
        else:
            a = draw(st.one_of(st.floats(-scale, scale), st.sampled_from(specials)))
            lo, hi = draw(st.sampled_from([(-INF, a), (a, INF), (-INF, INF), (INF, INF), (-INF, -INF)]))
        los.append(float(lo))
        his.append(float(hi))
    return np.array(los), np.array(his)


def points(lo, hi, specials=(), seed=0):
    """Float points inside every box ``[lo_i, hi_i]``: shape ``[n, S]``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    rng = np.random.default_rng(seed)
    cols = [lo, hi, np.nextafter(lo, hi), np.nextafter(hi, lo)]
    with np.errstate(all="ignore"):
        u = rng.random((len(lo), N_RANDOM))
        r = lo[:, None] + (hi - lo)[:, None] * u
        r = np.where(np.isfinite(r), r, lo[:, None])
        r = np.clip(r, lo[:, None], hi[:, None])
    candidates = _neighbours([0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300, 1e3, -1e3, 1e300, -1e300, *specials])
    cand = np.array(candidates, float)
    clipped = np.clip(cand[None, :], lo[:, None], hi[:, None])  # a candidate in the box, or an end
    return np.concatenate([np.stack(cols, 1), r, clipped], axis=1)


def assert_encloses(out: Interval, values, what=""):
    """Every float value is in ``[lo, hi]`` (broadcast over the trailing sample axes); NaN only on the whole line."""
    lo, hi = np.asarray(out.lo), np.asarray(out.hi)
    assert not np.isnan(lo).any() and not np.isnan(hi).any(), f"{what}: NaN bound"
    assert (lo <= hi).all(), f"{what}: empty interval"
    values = np.asarray(values, float)
    extra = values.ndim - lo.ndim
    lo, hi = lo.reshape(lo.shape + (1,) * extra), hi.reshape(hi.shape + (1,) * extra)
    whole = (lo == -INF) & (hi == INF)
    nan = np.isnan(values)
    bad_nan = nan & ~whole
    assert not bad_nan.any(), f"{what}: NaN outside a whole-line enclosure at {np.argwhere(bad_nan)[:3]}"
    inside = nan | ((lo <= values) & (values <= hi))
    if not inside.all():
        i = tuple(np.argwhere(~inside)[0])
        box = i[: lo.ndim]
        raise AssertionError(f"{what}: value {values[i]!r} outside [{lo[box + (0,) * extra]!r}, "
                             f"{hi[box + (0,) * extra]!r}]")


def _np(f, *args):
    with np.errstate(all="ignore"):
        return f(*args)


# --------------------------------------------------------------------------------------------------------------
# unary functions

_POLES = [math.pi / 2 + k * math.pi for k in range(-3, 4)]
_TRIG = [k * math.pi / 2 for k in range(-6, 7)] + [1e6, 1e15]
_ZERO = [0.0, -0.0, 1.0, -1.0, 0.5, -0.5, 1.5, -1.5, 2.0, -2.0, 1e300]
_EXP = [0.0, 1.0, -1.0, 20.0, -20.0, 709.78, 710.0, -745.0, -708.0, 1e-300]

UNARY = {
    "sqrt": (np.sqrt, _ZERO),
    "exp": (np.exp, _EXP),
    "exp2": (np.exp2, _EXP + [1024.0, -1075.0]),
    "expm1": (np.expm1, _EXP),
    "log": (np.log, _ZERO),
    "log2": (np.log2, _ZERO),
    "log10": (np.log10, _ZERO),
    "log1p": (np.log1p, [-1.0, 0.0, 1.0, -0.5]),
    "cos": (np.cos, _TRIG),
    "sin": (np.sin, _TRIG),
    "tan": (np.tan, _POLES + [0.0, math.pi, 1e8]),
    "arctan": (np.arctan, [0.0, 1.0, -1.0, 1e300]),
    "tanh": (np.tanh, [0.0, 20.0, -20.0, 1e-300]),
    "sinh": (np.sinh, _EXP),
    "cosh": (np.cosh, _EXP),
    "arcsin": (np.arcsin, [1.0, -1.0, 0.0]),
    "arccos": (np.arccos, [1.0, -1.0, 0.0]),
    "arcsinh": (np.arcsinh, [0.0, 1e300]),
    "arccosh": (np.arccosh, [1.0, 2.0]),
    "arctanh": (np.arctanh, [1.0, -1.0, 0.0]),
    "floor": (np.floor, _ZERO),
    "ceil": (np.ceil, _ZERO),
    "trunc": (np.trunc, _ZERO),
    "rint": (np.rint, _ZERO),
    "sign": (np.sign, _ZERO),
    "abs": (np.abs, _ZERO),
    "square": (np.square, _ZERO),
    "cbrt": (np.cbrt, _ZERO),
    "deg2rad": (np.deg2rad, [0.0, 180.0]),
    "rad2deg": (np.rad2deg, [0.0, PI]),
    "negative": (np.negative, _ZERO),
    "reciprocal": (lambda x: 1.0 / x, _ZERO),
}


@pytest.mark.parametrize("name", sorted(UNARY))
@given(data=st.data())
def test_unary_encloses_numpy(name, data):
    f, specials = UNARY[name]
    lo, hi = data.draw(boxes(specials=specials, scale=4.0 if name in ("tan", "cos", "sin") else 10.0))
    out = getattr(ix, name)(Interval(lo, hi))
    assert out.shape == lo.shape
    pts = points(lo, hi, specials)
    assert_encloses(out, _np(f, pts), name)


@pytest.mark.parametrize("name", sorted(UNARY))
def test_a_possible_nan_stays_the_whole_line(name):
    """The whole line may be NaN: every NaN-propagating function keeps it the whole line."""
    f, _ = UNARY[name]
    assert np.isnan(_np(f, np.nan))
    out = getattr(ix, name)(Interval(-INF, INF))
    assert out.lo == -INF and out.hi == INF
    assert_encloses(getattr(ix, name)(Interval(np.nan, np.nan)), _np(f, np.array([np.nan])), name)


def test_the_whole_line_survives_minimum_clip_and_zero_products():
    w = ix.sqrt(Interval(-1.0, 1.0))
    assert (w.lo, w.hi) == (-INF, INF)
    for out in (ix.minimum(w, 0.0), ix.maximum(w, 0.0), ix.clip(w, -1, 1), 0.0 * w, w * w, w ** 2, abs(w),
                ix.cos(w), w - w, ix.arctan2(w, 1.0), w % 3.0):
        assert (out.lo, out.hi) == (-INF, INF)
    assert (w ** 0).lo == 1 == (w ** 0).hi  # NaN ** 0 == 1
    f = ix.fmin(w, 3.0)  # np.fmin ignores one NaN
    assert f.lo == -INF and f.hi == 3.0


# --------------------------------------------------------------------------------------------------------------
# arithmetic, minimum, maximum


BINARY = {
    "add": (np.add, lambda x, y: x + y),
    "subtract": (np.subtract, lambda x, y: x - y),
    "multiply": (np.multiply, lambda x, y: x * y),
    "divide": (np.divide, lambda x, y: x / y),
    "minimum": (np.minimum, ix.minimum),
    "maximum": (np.maximum, ix.maximum),
    "fmin": (np.fmin, ix.fmin),
    "fmax": (np.fmax, ix.fmax),
    "hypot": (np.hypot, ix.hypot),
    "arctan2": (np.arctan2, ix.arctan2),
    "floor_divide": (np.floor_divide, lambda x, y: x // y),
}


@pytest.mark.parametrize("name", sorted(BINARY))
@given(data=st.data())
def test_binary_encloses_numpy(name, data):
    f, g = BINARY[name]
    specials = [0.0, -0.0, 1.0, -1.0, 1e-300, 2.0]
    xl, xh = data.draw(boxes(specials=specials))
    yl, yh = data.draw(boxes(specials=specials))
    out = g(Interval(xl, xh), Interval(yl, yh))
    px, py = points(xl, xh, specials, seed=1), points(yl, yh, specials, seed=2)
    assert_encloses(out, _np(f, px[:, :, None], py[:, None, :]), name)


@given(data=st.data())
def test_arctan2_around_the_origin_and_the_cut(data):
    """Boxes touching or crossing the negative x-axis (both signed zeros of y) and the origin, and infinite ones."""
    yl, yh = data.draw(boxes(specials=[0.0, -0.0, 1e-300, -1e-300, 1.0, -1.0]))
    xl, xh = data.draw(boxes(specials=[0.0, -0.0, -1.0, -1e-300, 1.0, -1e300]))
    out = ix.arctan2(Interval(yl, yh), Interval(xl, xh))
    py = points(yl, yh, [0.0, -0.0], seed=3)
    px = points(xl, xh, [0.0, -0.0, -1.0], seed=4)
    assert_encloses(out, _np(np.arctan2, py[:, :, None], px[:, None, :]), "arctan2")
    finite = np.isfinite(out.lo) & np.isfinite(out.hi)
    assert (out.lo[finite] >= -3.15).all() and (out.hi[finite] <= 3.15).all()


def test_arctan2_signed_zero_on_the_cut():
    for y in (Interval(0.0, 0.0), Interval(-0.0, -0.0), Interval(-0.0, 0.0), Interval(0.0, 1.0)):
        out = ix.arctan2(y, Interval(-1.0, -1.0))
        assert out.lo <= -PI and out.hi >= PI
    tight = ix.arctan2(Interval(1.0, 2.0), Interval(1.0, 2.0))
    assert tight.lo > 0.4 and tight.hi < 1.2


def test_square_is_the_original_exact_rule():
    rng = np.random.default_rng(0)
    lo = rng.uniform(-3, 3, 500)
    hi = lo + rng.uniform(0, 3, 500)
    a, b = lo * lo, hi * hi
    exp_lo = np.maximum(np.nextafter(np.where((lo < 0) & (hi > 0), 0.0, np.minimum(a, b)), -INF), 0.0)
    exp_hi = np.nextafter(np.maximum(a, b), INF)
    for out in (Interval(lo, hi) ** 2, Interval(lo, hi) ** 2.0, ix.square(Interval(lo, hi)), np.square(Interval(lo, hi))):
        np.testing.assert_array_equal(out.lo, exp_lo)
        np.testing.assert_array_equal(out.hi, exp_hi)


@given(st.floats(-1e6, 1e6), st.floats(0.0, 1e6))
def test_a_box_times_itself_is_its_square(lo, width):
    """``x * x`` of one variable is its square (never below 0, however the box straddles 0): tighter than the
    product of two independent boxes, and still containing every x²."""
    x = Interval(lo, lo + width)
    sq = x * x
    assert sq.lo == (x ** 2).lo and sq.hi == (x ** 2).hi and sq.lo >= 0.0
    pts = np.linspace(x.lo, x.hi, 33)
    assert np.all(sq.lo <= pts * pts) and np.all(pts * pts <= sq.hi)
    other = Interval(lo, lo + width) * Interval(lo, lo + width)  # two boxes: their product may be negative
    assert other.lo <= sq.lo and other.hi >= sq.hi


# --------------------------------------------------------------------------------------------------------------
# powers

_EXPONENTS = [0, 1, 2, 3, 4, 5, 7, -1, -2, -3, -4, 0.5, -0.5, 1 / 3, 2.5, -2.5, 1e-3, 100, -100, 31.0]


@given(data=st.data(), p=st.sampled_from(_EXPONENTS))
def test_constant_power_encloses_numpy(data, p):
    specials = [0.0, -0.0, 1.0, -1.0, 2.0, -2.0, 1e-300]
    lo, hi = data.draw(boxes(specials=specials))
    out = Interval(lo, hi) ** p
    assert_encloses(out, _np(np.power, points(lo, hi, specials), p), f"x ** {p}")
    assert_encloses(ix.power(Interval(lo, hi), p), _np(np.power, points(lo, hi, specials), p), f"power {p}")


@given(data=st.data())
def test_power_with_an_exponent_per_box(data):
    lo, hi = data.draw(boxes(specials=[0.0, -1.0, 1.0]))
    p = np.array(data.draw(st.lists(st.sampled_from(_EXPONENTS), min_size=N_BOXES, max_size=N_BOXES)), float)
    out = ix.power(Interval(lo, hi), p)
    assert_encloses(out, _np(np.power, points(lo, hi, [0.0]), p[:, None]), "power per box")


@given(data=st.data())
def test_interval_power_interval_and_constant_base(data):
    xl, xh = data.draw(boxes(specials=[0.0, -0.0, 1.0, -1.0], scale=4.0))
    yl, yh = data.draw(boxes(specials=[0.0, -3.0, 2.0, 0.5, -1.0], scale=4.0))
    out = Interval(xl, xh) ** Interval(yl, yh)
    px, py = points(xl, xh, [0.0, -0.0], seed=5), points(yl, yh, [-3.0, 2.0, 0.5], seed=6)
    assert_encloses(out, _np(np.power, px[:, :, None], py[:, None, :]), "x ** y")
    base = data.draw(st.sampled_from([0.0, 0.5, 1.0, 2.0, math.e, 10.0, 1e-3]))
    assert_encloses(base ** Interval(yl, yh), _np(np.power, base, py), f"{base} ** y")
    assert_encloses(np.power(base, Interval(yl, yh)), _np(np.power, base, py), f"np.power({base}, y)")


def test_power_special_cases():
    assert (Interval(-2.0, 3.0) ** 0).lo == 1.0
    assert (Interval(-2.0, 3.0) ** 1).lo == -2.0 and (Interval(-2.0, 3.0) ** 1).hi == 3.0
    neg = Interval(-1.0, 2.0) ** -1
    assert (neg.lo, neg.hi) == (-INF, INF)
    real = Interval(-1.0, 2.0) ** 0.5
    assert (real.lo, real.hi) == (-INF, INF)
    even = Interval(-2.0, 3.0) ** 4
    assert even.lo == 0.0 and 81 <= even.hi < 81.001
    odd = Interval(-2.0, 3.0) ** 3
    assert -8.001 < odd.lo <= -8 and 27 <= odd.hi < 27.001
    big = Interval(10.0, 400.0) ** 300
    assert big.hi == INF


# --------------------------------------------------------------------------------------------------------------
# remainders

_MODULI = [2 * np.pi, 1.0, -1.0, 0.3, -2 * np.pi, 1e-3, 7.0, 2.0**-20]


@given(data=st.data(), m=st.sampled_from(_MODULI))
def test_mod_encloses_numpy(data, m):
    specials = [k * m for k in (-3, -2, -1, 0, 1, 2, 3, 1000000)] + [-1e-20, 1e-20, -0.0]
    lo, hi = data.draw(boxes(specials=specials, scale=30.0))
    pts = points(lo, hi, specials)
    for out, f in ((Interval(lo, hi) % m, np.mod), (ix.mod(Interval(lo, hi), m), np.mod),
                   (ix.remainder(Interval(lo, hi), m), np.remainder), (np.mod(Interval(lo, hi), m), np.mod),
                   (ix.fmod(Interval(lo, hi), m), np.fmod), (Interval(lo, hi) // m, np.floor_divide)):
        assert_encloses(out, _np(f, pts, m), f"{f.__name__} {m}")
        finite = np.isfinite(out.lo) & np.isfinite(out.hi)
        if f is np.mod:  # the closed period cell [0, m] (or [m, 0])
            assert (np.minimum(out.lo, out.hi)[finite] >= min(0.0, m)).all()
            assert (out.hi[finite] <= max(0.0, m)).all()


def test_mod_rounds_to_the_divisor_and_is_tight_in_one_cell():
    assert np.mod(-1e-20, 2 * np.pi) == 2 * np.pi
    out = Interval(-1e-20, -1e-20) % (2 * np.pi)
    assert out.lo <= 2 * np.pi <= out.hi
    tight = Interval(7.0, 8.0) % (2 * np.pi)
    assert 7.0 - 2 * np.pi - 1e-14 < tight.lo <= 7.0 - 2 * np.pi and 8.0 - 2 * np.pi <= tight.hi < 8.0 - 2 * np.pi + 1e-14
    edge = Interval(6.0, 2 * np.pi) % (2 * np.pi)  # reaches the next cell: the whole period
    assert edge.lo == 0.0 and edge.hi == 2 * np.pi
    for bad in (Interval(1.0, 2.0) % 0.0, Interval(1.0, INF) % 2.0, Interval(1.0, 2.0) % INF):
        assert (bad.lo, bad.hi) == (-INF, INF)
    q, r = divmod(Interval(7.0, 8.0), 2.0)
    assert q.lo == 3.0 and q.hi == 4.0 and r.lo <= 1.0 and r.hi >= 0.0


def angle_normalize(x):
    """Gymnasium's pendulum ``angle_normalize``, exactly as users write it."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


@given(boxes(specials=[np.pi, -np.pi, 0.0, 3 * np.pi, -3 * np.pi, 1e-20], scale=20.0, allow_inf=False))
def test_user_style_angle_normalize(box):
    lo, hi = box
    out = angle_normalize(Interval(lo, hi))
    pts = points(lo, hi, [np.pi, -np.pi, 3 * np.pi])
    assert_encloses(out, _np(angle_normalize, pts), "angle_normalize")
    assert (out.lo >= -np.pi - 1e-12).all() and (out.hi <= np.pi + 1e-12).all()
    small = angle_normalize(Interval(-0.1, 0.2))
    assert -0.1 - 1e-12 < small.lo <= -0.1 and 0.2 <= small.hi < 0.2 + 1e-12


# --------------------------------------------------------------------------------------------------------------
# clip, where, comparisons, helpers


@given(data=st.data())
def test_clip_and_where_enclose_numpy(data):
    xl, xh = data.draw(boxes(specials=[0.0, 1.0, -1.0]))
    x, px = Interval(xl, xh), points(xl, xh, [0.0, 1.0, -1.0])
    assert_encloses(ix.clip(x, -1.0, 1.0), _np(np.clip, px, -1.0, 1.0), "clip")
    assert_encloses(np.clip(x, -1.0, 1.0), _np(np.clip, px, -1.0, 1.0), "np.clip")
    assert_encloses(ix.where(x > 0, x, -x), _np(lambda p: np.where(p > 0, p, -p), px), "where")
    assert_encloses(np.where(x > 0, 2.0 * x, 1.0), _np(lambda p: np.where(p > 0, 2.0 * p, 1.0), px), "np.where")
    c = (x >= 0) & ~(x > 1)
    assert_encloses(ix.where(c, 1.0, 0.0), _np(lambda p: np.where((p >= 0) & ~(p > 1), 1.0, 0.0), px), "Tri")


def test_comparisons_are_three_valued():
    x = Interval(np.array([0.0, 2.0, -1.0]), np.array([1.0, 3.0, 5.0]))
    t = x > 1.0
    assert t.certain.tolist() == [False, True, False] and t.possible.tolist() == [False, True, True]
    e = x == 2.0
    assert e.certain.tolist() == [False, False, False] and e.possible.tolist() == [False, True, True]
    assert (Interval(2.0) == 2.0).certain
    r = np.array([0.5, 0.5, 0.5]) < x  # numpy dispatches to the interval comparison
    assert isinstance(r, Tri) and r.possible.tolist() == [True, True, True]
    b = np.array([True, False, True]) & (x > -2)
    assert isinstance(b, Tri) and b.certain.tolist() == [True, False, True]
    assert isinstance(np.logical_not(x > 0), Tri)


def test_helpers_and_constants():
    x = Interval(np.array([1.0, 2.0]), np.array([3.0, 4.0]))
    assert ix.pi == np.pi and ix.e == np.e and ix.inf == np.inf
    assert ix.asarray(x) is x
    a = ix.asarray([1, 2])
    assert isinstance(a, np.ndarray) and a.dtype == np.asarray([1, 2]).dtype  # the float program's own array
    for f, v in ((ix.zeros_like, 0.0), (ix.ones_like, 1.0), (lambda y: ix.full_like(y, 7.5), 7.5)):
        z = f(x)
        assert isinstance(z, Interval) and z.shape == (2,) and (z.lo == v).all() and (z.hi == v).all()
    assert isinstance(np.zeros_like(x), Interval)
    c = ix.concatenate([x, np.array([5.0])])
    assert c.lo.tolist() == [1.0, 2.0, 5.0] and c.hi.tolist() == [3.0, 4.0, 5.0]
    s = np.stack([x, x], axis=-1)
    assert isinstance(s, Interval) and s.shape == (2, 2) and np.shape(x) == (2,)
    assert (+x).lo.tolist() == [1.0, 2.0] and abs(-x).lo.tolist() == [1.0, 2.0]


def test_numpy_ufuncs_dispatch_to_the_interval_versions():
    x = Interval(np.array([-0.3, 1.0]), np.array([0.2, 2.5]))
    for f in (np.sin, np.cos, np.exp, np.tanh, np.abs, np.floor, np.sign):
        out = f(x)
        ref = getattr(ix, f.__name__)(x)
        assert isinstance(out, Interval)
        np.testing.assert_array_equal(out.lo, ref.lo)
        np.testing.assert_array_equal(out.hi, ref.hi)
    for out, ref in ((np.float64(2.0) * x, 2.0 * x), (np.ones(2) + x, x + 1.0), (np.float64(1.0) - x, 1.0 - x),
                     (np.array([2.0, 2.0]) / x, 2.0 / x), (np.maximum(x, 0.0), ix.maximum(x, 0.0)),
                     (np.arctan2(x, 1.0), ix.arctan2(x, 1.0)), (np.float64(2.0) ** x, 2.0 ** x)):
        assert isinstance(out, Interval)
        np.testing.assert_array_equal(out.lo, ref.lo)
        np.testing.assert_array_equal(out.hi, ref.hi)


# --------------------------------------------------------------------------------------------------------------
# what cannot be enclosed raises, naming the operation


def test_unknown_namespace_function_names_itself_and_the_supported_ones():
    with pytest.raises(AttributeError, match=r"ix\.foo.*supported:.*sqrt"):
        ix.foo  # noqa: B018
    assert not hasattr(ix, "nanmean")
    assert hasattr(ix, "arctan2") and hasattr(ix, "remainder")


@pytest.mark.parametrize("f", [np.isnan, np.isfinite, np.logaddexp, np.spacing, np.matmul, np.bitwise_and])
def test_unsupported_ufunc_raises_naming_it(f):
    x = Interval(np.array([0.0, 1.0]), np.array([1.0, 2.0]))
    args = (x,) if f.nin == 1 else (x, x)
    with pytest.raises(TypeError, match=f"np.{f.__name__}"):
        f(*args)


def test_no_silent_conversion_to_an_array_or_a_number():
    x = Interval(0.0, 1.0)
    for conv in (np.asarray, np.array, float, int, bool, lambda v: np.array([v, v]), np.sum, np.mean,
                 lambda v: np.add.reduce(v), lambda v: np.add(v, 1.0, out=np.zeros(()))):
        with pytest.raises(TypeError):
            conv(x)
    with pytest.raises(TypeError, match="np.sum") as err:
        np.sum(x)
    assert all(f in str(err.value) for f in ("clip", "where", "sin", "exp", "arctan2"))  # what does work
    with pytest.raises(TypeError):
        np.asarray(x > 0)


def test_mod_by_an_interval_raises():
    x = Interval(1.0, 2.0)
    for op in (lambda: x % Interval(2.0, 3.0), lambda: 3.0 % x, lambda: np.mod(np.array([3.0]), x),
               lambda: ix.mod(3.0, x), lambda: ix.fmod(x, x), lambda: divmod(3.0, x)):
        with pytest.raises(TypeError, match="interval divisor") as err:
            op()
        assert isinstance(err.value, NotEnclosableError) and isinstance(err.value, InputError)


def test_undecided_if_raises_and_decided_ifs_work():
    x = Interval(np.array([0.0, 1.0]), np.array([1.0, 2.0]))
    with pytest.raises(InputError, match="undecided.*xp.where"):
        if x > 0.5:
            pass
    with pytest.raises(InputError):
        bool((x > -1) and (x > 1.5))
    assert bool(x > -1) and not bool(x > 3)
    if x >= 0:
        branch = "yes"
    else:
        branch = "no"
    assert branch == "yes"
    assert (x > -1) and not (x < -1)
    assert min(Interval(0.0, 1.0), Interval(2.0, 3.0)).lo == 0.0  # decided: the smaller box
    assert max(Interval(0.0, 1.0), Interval(2.0, 3.0)).lo == 2.0
    with pytest.raises(InputError):
        min(Interval(0.0, 2.0), Interval(1.0, 3.0))


# --------------------------------------------------------------------------------------------------------------
# small dynamics written once against xp


def dubins_step(state, action, xp=np):
    dt, v = 0.1, 1.0
    w = (-1.0, 0.0, 1.0)[action]
    x, y, th = state[..., 0], state[..., 1], state[..., 2]
    return xp.stack([x + dt * v * xp.cos(th), y + dt * v * xp.sin(th), th + dt * w], axis=-1)


def pendulum_step(state, action, xp=np):
    """Gymnasium's ``PendulumEnv.step`` (and its cost), written against ``xp``."""
    g, m, l, dt, max_speed = 10.0, 1.0, 1.0, 0.05, 8.0
    th, thdot = state[..., 0], state[..., 1]
    u = xp.clip((-2.0, 0.0, 2.0)[action], -2.0, 2.0)
    cost = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * (u**2)
    newthdot = thdot + (3 * g / (2 * l) * xp.sin(th) + 3.0 / (m * l**2) * u) * dt
    newthdot = xp.clip(newthdot, -max_speed, max_speed)
    newth = th + newthdot * dt
    return xp.stack([angle_normalize(newth), newthdot, cost], axis=-1)


def _box_points(lo, hi, seed):
    """``[n, S, d]`` float states in the boxes: the corners, then independent random coordinates."""
    rng = np.random.default_rng(seed)
    n, d = lo.shape
    corners = np.array([[(k >> i) & 1 for i in range(d)] for k in range(2**d)], float)
    u = np.concatenate([corners, rng.random((40, d))])
    return np.clip(lo[:, None, :] + (hi - lo)[:, None, :] * u[None], lo[:, None, :], hi[:, None, :])


@pytest.mark.parametrize("step, scale", [(dubins_step, (5.0, 5.0, 7.0)), (pendulum_step, (7.0, 9.0))])
@given(data=st.data())
def test_small_dynamics_enclose_their_numpy_steps(step, scale, data):
    d = len(scale)
    lo = np.array([[data.draw(st.floats(-s, s)) for s in scale] for _ in range(N_BOXES)])
    w = np.array([[data.draw(st.sampled_from([0.0, 1e-9, 1e-3, 0.1, 1.0, 4.0])) for _ in range(d)]
                  for _ in range(N_BOXES)])
    hi = lo + w
    pts = _box_points(lo, hi, seed=7)
    for a in range(3):
        out = step(Interval(lo, hi), a, xp=ix)
        assert_encloses(out, _np(lambda s, a=a: step(s, a, xp=np), pts).transpose(0, 2, 1), step.__name__)


def test_a_comparison_as_a_number_is_numpy_bool_to_float():
    x = Interval(np.array([-1.0, 1.0, -3.0]), np.array([2.0, 3.0, -2.0]))
    px = points(x.lo, x.hi)
    for out, f in (((x > 0) * 1.0, lambda p: (p > 0) * 1.0), (1.0 - (x > 0), lambda p: 1.0 - (p > 0)),
                   (x * (x > 0), lambda p: p * (p > 0)), (np.float64(2.0) * (x >= 0), lambda p: 2.0 * (p >= 0))):
        assert_encloses(out, _np(f, px), "Tri as a number")
    with pytest.raises(TypeError, match="logical"):
        (x > 0) * (x < 1)
    with pytest.raises(TypeError, match="logical"):
        (x > 0) + True


def test_clip_with_an_open_side():
    x = Interval(np.array([-2.0, 0.5]), np.array([3.0, 0.7]))
    assert ix.clip(x, None, 1.0).lo.tolist() == [-2.0, 0.5] and ix.clip(x, None, 1.0).hi.tolist() == [1.0, 0.7]
    assert np.clip(x, 0.0, None).lo.tolist() == [0.0, 0.5] and np.clip(x, 0.0, None).hi.tolist() == [3.0, 0.7]


@given(a=st.floats(allow_nan=False, allow_infinity=False), b=st.floats(allow_nan=False, allow_infinity=False),
       sign=st.sampled_from([1.0, -1.0]))
def test_a_sum_is_kept_exact_where_it_is_and_bounds_the_real_sum(a, b, sign):
    """The bounds of [a, a] ± [b, b] against the exact rational sum: below and above it always, equal to the float
    sum where that is exact (TwoSum), one ulp out at most otherwise; x + 0.0 is x."""
    from fractions import Fraction

    with np.errstate(over="ignore"):
        s = np.float64(a) + np.float64(sign * b)
        box = Interval(a, a) + b if sign > 0 else Interval(a, a) - b
    lo, hi = float(box.lo), float(box.hi)
    if not np.isfinite(s):  # an overflow: the bounds reach past the largest float on its side
        assert (lo >= np.finfo(float).max and hi == np.inf) or (lo == -np.inf and hi <= -np.finfo(float).max)
        return
    exact = Fraction(a) + Fraction(sign * b)
    assert Fraction(lo) <= exact <= Fraction(hi)
    assert lo <= s <= hi and np.nextafter(s, -np.inf) <= lo and hi <= np.nextafter(s, np.inf)
    if Fraction(float(s)) == exact:
        assert lo == hi == s
    assert float((Interval(a, a) + 0.0).lo) == a == float((Interval(a, a) - 0.0).hi)


def test_booleans_stay_booleans_as_numpy_keeps_them():
    """numpy computes bool op bool in booleans (True + True is True, maximum is "or"): a condition must not turn
    into an Interval of 0/1 on the way (a where with boolean branches, a stack, a maximum), or a later "+ True"
    would count 2 where the float program has True."""
    x = Interval(np.array([0.25, -1.0]), np.array([0.75, 1.0]))
    c = x > 0.0  # certain in the first element, undecided in the second
    m = ix.where(c, True, False)
    assert isinstance(m, Tri) and m.certain.tolist() == [True, False] and m.possible.tolist() == [True, True]
    for make in (lambda: (m + True) * 1.0 + x, lambda: ix.add(c, True), lambda: ix.stack([c])[0] + True,
                 lambda: ix.maximum(c, False) + True, lambda: ix.exp(c), lambda: ix.square(c)):
        with pytest.raises(NotEnclosableError):
            make()
    both = ix.maximum(c, x < -2.0)  # "or" of the two conditions
    assert isinstance(both, Tri) and both.certain.tolist() == [True, False] and both.possible.tolist() == [True, True]
    assert ix.maximum(np.array([True, False]), False).dtype == bool  # plain booleans: numpy's own answer
    assert isinstance(ix.stack([c, c]), Tri) and ix.zeros_like(c).dtype == bool
    r = ix.divide(c, True)  # numpy's bool / bool is float64 division: arithmetic, kept
    assert np.all(r.lo <= [1.0, 0.0]) and np.all(r.hi >= [1.0, 1.0]) and np.allclose(r.lo, [1, 0], atol=1e-15)
    w = ix.where(c, 1.0, 0.0) + True  # a number branch: numeric, as in numpy
    assert w.lo.tolist() == [2.0, 1.0] and w.hi.tolist() == [2.0, 2.0]
    with pytest.raises(NotEnclosableError, match="float64"):
        x + (np.longdouble(1) + np.longdouble(2) ** -60)  # numpy would add in extended precision


def _agrees_with_numpy(f, lo, hi):
    """``f(ix, box)`` against ``f(np, point)`` at points of the box: an Interval contains numpy's value, a Tri
    allows numpy's boolean, a plain value equals numpy's (value and dtype); refusing is an answer too."""
    try:
        out = f(ix, Interval(np.array([lo]), np.array([hi])))
    except NotEnclosableError:
        return True
    for p in np.linspace(lo, hi, 9):
        with np.errstate(all="ignore"):
            v = np.asarray(f(np, np.array([p])))
        if isinstance(out, Interval):
            ok = v.dtype == np.float64 and np.all((out.lo <= v) & (v <= out.hi))
        elif isinstance(out, Tri):
            ok = v.dtype == bool and np.all(np.where(v, out.possible, ~out.certain))
        else:
            ok = np.asarray(out).dtype == v.dtype and np.array_equal(np.asarray(out), v)
        if not ok:
            return False
    return True


DTYPE_TRAPS = {  # an independent review's counterexamples: numpy computes these in booleans, integers or float32
    "condition == condition": lambda xp, x: xp.where((x > 0) == (x > 0), 1.0, 0.0),
    "condition != condition": lambda xp, x: xp.where((x > 0) != (x > 1), 1.0, 0.0),
    "condition & 2": lambda xp, x: ((x > 0) & 2) * 1.0 + x,
    "~False ^ condition": lambda xp, x: ((~False) ^ (x > 0)) * 1.0,
    "abs of a condition": lambda xp, x: (xp.abs(x > 0) + True) * 1.0 + x,
    "ones_like as bool": lambda xp, x: (xp.ones_like(x, dtype=bool) + True) * 1.0 + x,
    "asarray(True)": lambda xp, x: (xp.asarray(True) + True) * 1.0 + x,
    "where with list branches": lambda xp, x: (xp.where(x > 0, [True], [False]) + True) * 1.0 + x,
    "radians of True": lambda xp, x: xp.radians(True) + x,
    "condition times uint8": lambda xp, x: (x > 0) * np.uint8(1) - 2,
    "where int8 branches": lambda xp, x: xp.where(x > 0, np.int8(100), np.int8(0)) + np.int8(100),
    "condition times big ints": lambda xp, x: (x > 0) * 2**62 * 3,
    "power of an int condition": lambda xp, x: ((x > 0) * 3) ** 40,
    "zeros_like as uint8": lambda xp, x: xp.zeros_like(x, dtype=np.uint8) - 1,
    "asarray of int8": lambda xp, x: xp.asarray(np.array([100], np.int8)) * 2 + x,
    "condition plus 2**53 + 3": lambda xp, x: (x > 0) + (2**53 + 3),
    "condition times float32": lambda xp, x: (x > 0) * np.float32(1) + np.float32(1e-8),
    "condition plus float16": lambda xp, x: (x > 0) + np.float16(0.001),
    "power by a longdouble": lambda xp, x: (x ** (np.longdouble(1) + np.longdouble(2) ** -60)) > 3.0,
    "mod by a longdouble": lambda xp, x: x % (np.longdouble(1) / 3),
    "fmax with a longdouble": lambda xp, x: xp.fmax(x, np.longdouble(2) + np.longdouble(2) ** -62),
    "power by a complex": lambda xp, x: x ** np.complex128(2),
    "NaN compared with -inf": lambda xp, x: xp.where(xp.sqrt(x) >= -np.inf, 1.0, 0.0),
    "NaN compared with inf": lambda xp, x: xp.where(xp.log(x) <= np.inf, 1.0, 0.0),
    "clip of a float by float32": lambda xp, x: xp.clip(0.1, np.float32(0), x),
    "clip by keywords": lambda xp, x: xp.clip(np.int64(5), max=3, min=1) + x,
    "an object constant": lambda xp, x: x + np.array([np.float32(0.1)], dtype=object),
    "a string branch": lambda xp, x: xp.where(x > 0, x, "3"),
    "condition times a float": lambda xp, x: (x > 0) * 1.0 + x,  # float64 arithmetic: kept, and right
    "where float branches": lambda xp, x: xp.where(x > 1.5, 2.0, -1.0) * x,
}


@pytest.mark.parametrize("trap", sorted(DTYPE_TRAPS))
def test_what_numpy_computes_in_another_dtype_is_refused_or_right(trap):
    for lo, hi in ((1.0, 2.0), (-2.0, -1.0), (-1.0, 1.0)):
        assert _agrees_with_numpy(DTYPE_TRAPS[trap], lo, hi), (trap, lo, hi)


def test_a_0d_interval_or_condition_is_not_iterable_as_numpy_s_is_not():
    x = Interval(np.array([1.0, 2.0]), np.array([1.5, 2.5]))
    with pytest.raises(TypeError):
        sum(x[0])  # numpy: iteration over a 0-d array
    with pytest.raises(TypeError):
        list((x > 0)[0])
    assert [float(v.lo) for v in x] == [1.0, 2.0] and len(x > 1.2) == 2
