import numpy as np
import pytest

from hjverify.solving.grid import Grid
from hjverify.solving.interpolation import interpolate, stencil


@pytest.mark.parametrize("shape", [(5,), (4, 7), (3, 4, 5), (3, 3, 4, 2)])
def test_exact_at_nodes(shape, rng):
    d = len(shape)
    grid = Grid(tuple(-1.0 - k for k in range(d)), tuple(2.0 + k for k in range(d)), shape)
    values = rng.normal(size=shape)
    out = interpolate(values, grid, grid.states())
    np.testing.assert_allclose(out, values, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(6,), (4, 7), (3, 4, 5), (3, 3, 4, 3)])
def test_exact_for_multilinear_functions(shape, rng):
    d = len(shape)
    grid = Grid((-1.0,) * d, tuple(1.5 + k for k in range(d)), shape)
    # f(x) = sum over subsets S of c_S * prod_{k in S} x_k  (multilinear)
    coeffs = {s: rng.normal() for s in np.ndindex(*(2,) * d)}

    def f(x):
        total = np.zeros(x.shape[:-1])
        for s, c in coeffs.items():
            term = np.full(x.shape[:-1], c)
            for k, bit in enumerate(s):
                if bit:
                    term = term * x[..., k]
            total += term
        return total

    pts = rng.uniform(np.array(grid.low), np.array(grid.high), size=(500, d))
    out = interpolate(f(grid.states()), grid, pts)
    np.testing.assert_allclose(out, f(pts), rtol=0, atol=1e-10)


def test_outside_is_nan_and_upper_bound_is_inside():
    grid = Grid((0.0, 0.0), (1.0, 2.0), (3, 5))
    v = np.arange(15.0).reshape(3, 5)
    pts = np.array([[1.0, 2.0], [-1e-9, 0.5], [0.5, 2.0 + 1e-9], [0.0, 0.0]])
    out = interpolate(v, grid, pts)
    assert out[0] == v[-1, -1] and out[3] == v[0, 0]
    assert np.isnan(out[1]) and np.isnan(out[2])
    lower, frac, inside = stencil(grid, pts)
    assert inside.tolist() == [True, False, False, True]
    assert np.all((frac >= 0) & (frac <= 1))


def test_grid_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 2"):
        Grid((0.0,), (1.0,), (1,))
    with pytest.raises(ValueError, match="low < high"):
        Grid((1.0,), (1.0,), (3,))
