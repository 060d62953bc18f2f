"""Sound cell kernels and the invariant ellipsoid."""

import numpy as np
import pytest

from hjverify import FOREVER, get_system
from hjverify.certify.ellipsoid import CARTPOLE_ELLIPSOID, EllipsoidInvariant, prove
from hjverify.certify.viability import INVARIANT, NEVER, Cells, viability_kernel
from hjverify.io import load_viability_kernel, save_viability_kernel


def _sample_in_cells(cells, mask, rng, per_cell=4):
    """Points inside (and on the corners of) the cells of ``mask``."""
    idx = np.flatnonzero(mask.reshape(-1))
    lo, hi = cells.boxes(0, cells.size)
    lo, hi = lo[idx], hi[idx]
    pts = [lo, hi] + [lo + rng.uniform(size=lo.shape) * (hi - lo) for _ in range(per_cell)]
    return np.concatenate(pts)


def test_double_integrator_inner_exact_outer_with_the_gap_shrinking(rng):
    di = get_system("double-integrator")
    probe = rng.uniform([-1.2, -2], [1.2, 2], size=(60000, 2))
    exact = di.exact_kernel(probe)
    gaps = []
    for shape in ((48, 80), (96, 160), (192, 320)):
        cells = Cells.for_system(di, shape)
        k = viability_kernel(di, cells)
        assert k.inner_converged and k.outer_converged
        inner = k.inner_level == INVARIANT
        removed = k.outer_removed != NEVER
        assert not np.any(inner & removed)
        # inner ⊆ exact: every point of an invariant cell is in the exact kernel
        assert np.all(di.exact_kernel(_sample_in_cells(cells, inner, rng)))
        # exact ⊆ outer: no point of a removed cell is in the exact kernel
        assert not np.any(di.exact_kernel(_sample_in_cells(cells, removed, rng)))
        gaps.append(np.mean(~k.safe_for(probe, FOREVER) & (k.refuted_within(probe) < 0)))
        assert np.all(exact[k.safe_for(probe, FOREVER)]) and not np.any(exact[k.refuted_within(probe) >= 0])
    assert gaps[0] > gaps[1] > gaps[2]


def test_kart_inner_kernel_is_useful_and_invariant_in_simulation(rng, tmp_path):
    kart = get_system("kart")
    cells = Cells.for_system(kart, (38, 24, 14))
    k = viability_kernel(kart, cells)
    assert k.inner_converged and k.invariant_fraction > 0.1  # 0.47 at the default 76x48x28 cells
    path = save_viability_kernel(k, tmp_path / "k.npz")
    back = load_viability_kernel(path)
    np.testing.assert_array_equal(back.inner_level, k.inner_level)
    # simulate the kernel policy from points of invariant cells: never fails, never leaves the kernel
    s = _sample_in_cells(cells, k.inner_level == INVARIANT, rng, per_cell=1)[:400]
    for _ in range(60):
        a = np.array([k.policy_action(x) for x in s])
        assert np.all(a >= 0)
        s = np.stack([kart.step(x, int(u)) for x, u in zip(s, a)])
        assert np.all(kart.margin(s) >= 0) and np.all(k.safe_for(s, FOREVER))


def test_ellipsoid_proof_and_its_negative_control():
    cp = get_system("cartpole")
    stats = prove(cp)
    assert stats["ok"] and stats["failures"] == 0 and stats["inside_constraints"]
    assert stats["extents"][2] < cp.params.theta_threshold and stats["extents"][0] < 2.4
    # a larger level set is not invariant (there are states in it from which both successors leave it)
    E = EllipsoidInvariant(cp, CARTPOLE_ELLIPSOID["T"], 1.13, 1.13e-6)
    z = np.random.default_rng(0).normal(size=(200000, 4))
    s = (z / np.linalg.norm(z, axis=1, keepdims=True) * np.sqrt(1.13) * (1 - 1e-9)) @ np.linalg.inv(E.T).T
    worst = np.min(np.stack([E.value(cp.step(s, a)) for a in (0, 1)]), axis=0)
    assert np.any(worst > 1.13)
    # the same depth budget fails it (small batches: the search reaches that depth after a few thousand boxes)
    bigger = prove(cp, c=1.13, max_depth=stats["max_depth"] + 1, max_failures=1, batch=1 << 10)
    assert not bigger["ok"] and bigger["failures"] > 0


def test_ellipsoid_rule_keeps_states_inside_for_long(rng):
    cp = get_system("cartpole")
    E = EllipsoidInvariant(cp, **CARTPOLE_ELLIPSOID)
    Ti = np.linalg.inv(E.T)
    z = rng.normal(size=(3000, 4))
    z *= np.sqrt(E.c) * (1 - 1e-9) * rng.uniform(size=(3000, 1)) ** 0.25 / np.linalg.norm(z, axis=1, keepdims=True)
    z[:600] *= np.sqrt(E.level * (1 - 1e-12)) / np.linalg.norm(z[:600], axis=1, keepdims=True)  # on the boundary
    s = z @ Ti.T
    s = s[E.contains(s)]
    for _ in range(1000):
        a = E.action(s)
        s = np.where(a[:, None] == 1, cp.step(s, 1), cp.step(s, 0))
        assert np.all(E.value(s) <= E.c - E.delta / 2) and np.all(cp.margin(s) >= 0)


@pytest.mark.parametrize("bad", [{"T": np.tril(np.ones((4, 4)))}, {"T": -np.eye(4)}])
def test_ellipsoid_refuses_a_malformed_matrix(bad):
    with pytest.raises(ValueError, match="upper-triangular"):
        prove(get_system("cartpole"), **bad)


def test_the_cells_that_cover_a_box_are_found_exactly_at_the_faces(rng):
    """index_range along ordinary axes: cells first..last cover the box (their float edges enclose it) and none
    is spare: a box that ends exactly on a face needs no cell beyond it; beyond the grid stays beyond it."""
    cells = Cells((-1.2, 0.0), (1.2, 3.0), (24, 7))
    e = cells.edges
    faces = [rng.choice(e[k], size=4000) for k in range(2)]
    off = [rng.uniform(-0.3, 0.3, size=4000) * (k + 1) for k in range(2)]
    lo = np.stack([np.where(rng.uniform(size=4000) < 0.5, faces[k], faces[k] + off[k]) for k in range(2)], 1)
    hi = lo + np.where(rng.uniform(size=(4000, 2)) < 0.3, 0.0, rng.uniform(0, 0.5, size=(4000, 2)))
    hi = np.where(rng.uniform(size=(4000, 2)) < 0.3, np.array([rng.choice(e[0]), rng.choice(e[1])]), hi)
    hi = np.maximum(hi, lo)
    first, last = cells.index_range(lo, hi)
    for k in range(2):
        n, ek = cells.shape[k], e[k]
        inside = (lo[:, k] >= ek[0]) & (hi[:, k] <= ek[-1])
        f, la = first[inside, k], last[inside, k]
        assert np.all((0 <= f) & (f <= la) & (la < n))
        assert np.all(ek[f] <= lo[inside, k]) and np.all(hi[inside, k] <= ek[la + 1])  # they cover the box
        assert np.all((f == n - 1) | (lo[inside, k] < ek[f + 1]))  # the first is needed
        assert np.all((la == f) | (hi[inside, k] > ek[la]))  # the last is needed (a point on a face: one cell)
        assert np.all(first[lo[:, k] < ek[0], k] < 0) and np.all(last[hi[:, k] > ek[-1], k] >= n)
    f, la = cells.index_range(np.array([[np.nan, 0.5]]), np.array([[0.1, np.nan]]))
    assert f[0, 0] < 0 and la[0, 1] >= cells.shape[1]  # not a number: the whole axis, beyond both ends


def test_a_coordinate_that_an_action_leaves_unchanged_keeps_its_cells():
    """A boat on a pond: across it, x never changes; it drifts down (y +) or rows up (y −). Every cell on which
    the margin holds can be kept: drift or row maps it into itself and a neighbour above or below. A bound one
    ulp out on x, or an image counted in the cells beyond a face it ends on, would erode the kernel from the
    banks to nothing."""
    from dataclasses import dataclass

    from hjverify.systems import PlotSpec, StateVar, System

    @dataclass(frozen=True)
    class PondParams:
        dt: float = 0.1

    class Pond(System):
        name = "pond-test"
        action_labels = ("drift", "row")
        plot = PlotSpec(axes=(0, 1))
        params = PondParams()
        state_vars = (StateVar("x", "m", -1.2, 1.2, 25), StateVar("y", "m", -1.2, 1.2, 25))
        actions = np.array([[0.0], [1.0]])

        def step(self, state, action, xp=np):
            v = 0.5 if int(action) == 0 else -0.5
            return xp.stack([state[..., 0] + 0.0, state[..., 1] + self.params.dt * v], axis=-1)

        def margin(self, state, xp=np):
            return xp.minimum(1.0 - xp.abs(state[..., 0]), 1.0 - xp.abs(state[..., 1]))

    pond = Pond()
    cells = Cells.for_system(pond, (24, 24))
    k = viability_kernel(pond, cells)
    safe = cells.boxes(0, cells.size)
    certainly = (np.all(np.abs(safe[0]) <= 1.0, axis=1) & np.all(np.abs(safe[1]) <= 1.0, axis=1)).reshape(24, 24)
    assert k.inner_converged and certainly.sum() == 400
    np.testing.assert_array_equal(k.inner_level == INVARIANT, certainly)
