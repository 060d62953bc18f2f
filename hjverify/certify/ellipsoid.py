"""A certified invariant ellipsoid of CartPole-v1: safe forever, for every real and every float64 state in it.

The set is ``E = {s : |T s|² ≤ c}`` (exact real arithmetic) with the float64 upper-triangular ``T``, ``c`` and
``δ = 1e−6·c`` of :data:`CARTPOLE_ELLIPSOID`. The claim proven by :func:`prove` is: for every ``s ∈ E`` one of the
two actions gives ``|T F(s, a)|² ≤ c − δ``, where ``F`` is the environment's float64 step (Gymnasium's
``CartPoleEnv.step``), and ``E`` lies inside ``|x| ≤ 2.4, |θ| ≤ θ_max``. The run-time rule "take the action whose
float successor has the smaller float ``|T s'|²``" then keeps every trajectory in ``E`` forever: the float value
of ``|T s'|²`` is within ~1e−15·c of the real one, far below δ. ``T`` was designed by sampled optimisation
(that design is not part of the proof).

The proof (:func:`prove`): cover the ball ``|z|² ≤ c`` in whitened coordinates ``z = T s`` by boxes, dropping boxes
whose smallest ``|z|²`` (rounded down) exceeds ``c`` and bisecting boxes that fail, to depth ``max_depth``. For a
box with centre ``z_c`` and the parallelotope ``S = T⁻¹(box)``:

1. ``F(s) = f(s) + e(s)`` with ``|e_i| ≤ η_i`` on the hull of ``E``: ``f`` is the same formula in exact reals
   with the same float constants, ``η`` a running error analysis (:func:`float_error_bound`, each operation
   ``|fl(a∘b) − a∘b| ≤ u|a∘b|``, cos/sin within 1e−14).
2. ``f(s) = A_l s + τ·(0, ẍ(θ, θ̇), 0, θ̈(θ, θ̇))``; ``ẍ`` and ``θ̈`` are expanded around ``s_c = T⁻¹ z_c`` by the
   mean-value theorem, with interval enclosures of their gradients over the (θ, θ̇) hull of ``S`` (outward
   rounded, :mod:`hjverify.intervals`), so ``T f(s) ∈ q + M (z − z_c) + r`` with rigorous midpoint–radius
   bounds on ``q``, ``M`` and ``‖T r‖``.
3. For ``0 ≤ λ ≤ σ_min(M)²`` the function ``|q + M d|² − λ(|z_c + d|² − c)`` is convex in ``d``, so its maximum
   over the box is at one of the 16 vertices; if that maximum is at most ``(√(c − δ) − ‖T r‖)²`` for some λ,
   every ``s ∈ S ∩ E`` has ``|T F(s)| ≤ √(c − δ)``. ``σ_min`` comes from the SVD, reduced by the radius of ``M``
   and by ``1e−11·σ_max`` (the one step not done in interval arithmetic; LAPACK's SVD is backward stable far
   within that margin).

Kept and dropped boxes cover the ball, so every state of ``E`` is in a box proven for some action. Assumptions:
IEEE binary64 with round-to-nearest; cos/sin of numpy within 1e−14 of the real functions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np
from numba import njit

from ..errors import InputError
from ..safeio import check_interrupt
from .intervals import Interval, box_image, ix

#: the shipped set (designed for the default CartPole-v1 parameters)
CARTPOLE_ELLIPSOID = {
    "T": [
        [5.528367978833548, 3.699816222467568, 8.74298255905349, 2.769737245416161],
        [0.0, 1.7181420228258113, 4.637561390777339, 1.39294550257214],
        [0.0, 0.0, 5.281963706948894, 0.2489159880886687],
        [0.0, 0.0, 0.0, 0.5944669345601411],
    ],
    "c": 1.04,
    "delta": 1.04e-06,
}
PROOF_VERSION = 1  #: bump when the proof code changes (cached proofs of another version are not reused)
_U = 2.0**-53
_TRIG_ERR = 1e-14  # bound on |float cos/sin − real cos/sin| at a float argument


def _outward(lo, hi) -> Interval:
    """The interval ``[lo, hi]`` widened by one ulp on each side (bounds that were rounded to nearest)."""
    return Interval(np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf))


@njit(cache=True, nogil=True)
def value_one(T, s) -> float:
    """Float ``|T s|²`` of one state, rows and terms summed left to right (any order is within the margin δ/2:
    the rounding error of ``|T s|²`` is ~1e−15 relative, δ/2 is 5e−7)."""
    v = 0.0
    for i in range(4):
        z = T[i, 0] * s[0] + T[i, 1] * s[1] + T[i, 2] * s[2] + T[i, 3] * s[3]
        v += z * z
    return v


class EllipsoidInvariant:
    """``E`` as an invariant set for the certifier and the shield: membership with the margin ``δ/2`` and the
    run-time action rule. Only valid once :func:`prove` has returned ``ok`` for the same ``T, c, δ``."""

    def __init__(self, system, T, c: float, delta: float, proof: dict | None = None):
        self.system = system
        self.T = np.asarray(T, dtype=np.float64)
        self.c, self.delta = float(c), float(delta)
        self.level = self.c - self.delta / 2  # float membership threshold (E' ⊂ E)
        self.proof = proof or {}

    def value(self, states: np.ndarray) -> np.ndarray:
        """Float ``|T s|²``, each row summed in the fixed order of :func:`value_one` (elementwise, so a row's value
        does not depend on the batch it is in, and the compiled paths compute the same)."""
        s = np.asarray(states, np.float64)
        T = self.T
        v = np.zeros(s.shape[:-1])
        for i in range(4):
            z = T[i, 0] * s[..., 0] + T[i, 1] * s[..., 1] + T[i, 2] * s[..., 2] + T[i, 3] * s[..., 3]
            v = v + z * z
        return v

    def contains(self, states: np.ndarray) -> np.ndarray:
        return self.value(states) <= self.level

    def action(self, states: np.ndarray) -> np.ndarray:
        v = np.stack([self.value(self.system.step(states, a, xp=np)) for a in range(self.system.n_actions)])
        return np.argmin(v, axis=0)

    def contains_one(self, state: np.ndarray) -> bool:
        """Membership of one state, summed in a fixed order (:func:`value_one`, also what compiled plans use)."""
        return value_one(self.T, np.asarray(state, np.float64)) <= self.level

    def action_one(self, state: np.ndarray) -> int:
        """The rule for one state, with the environment's exact step."""
        v = [float(np.sum((self.T @ self.system.step_exact(state, a)) ** 2)) for a in range(self.system.n_actions)]
        return int(np.argmin(v))

    def describe(self) -> dict:
        return {"kind": "certified invariant ellipsoid {s : |T s|^2 <= c}", "T": self.T.tolist(), "c": self.c,
                "delta": self.delta, "membership": "float |T s|^2 <= c - delta/2",
                "action": "argmin over actions of float |T step(s, a)|^2", "proof": self.proof}


# ---------------------------------------------------------------------------------------------------------
# Exact pieces


def _fraction_bounds(q: Fraction) -> tuple[float, float]:
    f = float(q)
    lo = f if Fraction(f) <= q else float(np.nextafter(f, -np.inf))
    hi = f if Fraction(f) >= q else float(np.nextafter(f, np.inf))
    return lo, hi


def _exact_inverse_upper(T: np.ndarray) -> list[list[Fraction]]:
    """The exact rational inverse of the float upper-triangular ``T`` (back substitution in fractions)."""
    n = len(T)
    Tq = [[Fraction(float(T[i, j])) for j in range(n)] for i in range(n)]
    X = [[Fraction(0)] * n for _ in range(n)]
    for j in range(n):
        for i in range(n - 1, -1, -1):
            s = Fraction(int(i == j)) - sum(Tq[i][k] * X[k][j] for k in range(i + 1, n))
            X[i][j] = s / Tq[i][i]
    return X


def _mr_product(Am, Ar, Bm, Br):
    """Midpoint–radius product of (batched) matrices: ``(Cm, Cr)`` with ``|A B − Cm| ≤ Cr`` entrywise for all
    ``|A − Am| ≤ Ar``, ``|B − Bm| ≤ Br``, including the rounding of the products."""
    Cm = Am @ Bm
    aA, aB = np.abs(Am), np.abs(Bm)
    Cr = aA @ Br + Ar @ (aB + Br) + 1e-15 * (aA @ aB)
    return Cm, Cr * (1 + 1e-12) + 1e-300


# ---------------------------------------------------------------------------------------------------------
# The pole accelerations, their gradients, and the float error


def _pole_gradients(th: Interval, om: Interval, force: float, p):
    """Enclosures of ∂ẍ/∂θ, ∂ẍ/∂θ̇, ∂θ̈/∂θ, ∂θ̈/∂θ̇ (real functions) over the boxes ``th × om``."""
    M, pml, mp, L, grav = p.total_mass, p.polemass_length, p.masspole, p.length, p.gravity
    S, C = ix.sin(th), ix.cos(th)
    om2 = om**2
    temp = (force + pml * om2 * S) / M
    D = L * (4.0 / 3.0 - mp * C**2 / M)
    tha = (grav * S - C * temp) / D
    dtemp_th = pml * om2 * C / M
    dtemp_om = 2 * pml * om * S / M
    dD_th = L * (2 * mp * C * S / M)
    dnum_th = grav * C + S * temp - C * dtemp_th
    dnum_om = -(C * dtemp_om)
    dtha_th = (dnum_th - tha * dD_th) / D
    dtha_om = dnum_om / D
    dxa_th = dtemp_th - pml * (dtha_th * C - tha * S) / M
    dxa_om = dtemp_om - pml * (dtha_om * C) / M
    return dxa_th, dxa_om, dtha_th, dtha_om


class _Err:
    """A quantity of the float program: an interval of its real value and a bound on |float − real|."""

    def __init__(self, rng: Interval, err: float):
        self.r, self.e = rng, float(err)

    @property
    def mag(self) -> float:
        return float(max(np.max(np.abs(self.r.lo)), np.max(np.abs(self.r.hi))))

    def _rounded(self, rng: Interval, err: float) -> _Err:
        out = _Err(rng, 0.0)
        out.e = (err + _U * (out.mag + err)) * (1 + 1e-10) + 1e-300
        return out

    def __add__(self, o):
        o = o if isinstance(o, _Err) else _Err(Interval(o), 0.0)
        return self._rounded(self.r + o.r, self.e + o.e)

    __radd__ = __add__

    def __sub__(self, o):
        o = o if isinstance(o, _Err) else _Err(Interval(o), 0.0)
        return self._rounded(self.r - o.r, self.e + o.e)

    def __rsub__(self, k):
        return _Err(Interval(k), 0.0) - self

    def __mul__(self, o):
        o = o if isinstance(o, _Err) else _Err(Interval(o), 0.0)
        return self._rounded(self.r * o.r, (self.mag + self.e) * o.e + o.mag * self.e)

    __rmul__ = __mul__

    def __truediv__(self, o):
        o = o if isinstance(o, _Err) else _Err(Interval(o), 0.0)
        dmin = float(np.min(o.r.lo))
        if not (dmin > 0 and dmin - o.e > 0):
            raise ValueError("float error bound needs a positive divisor")
        # |x̂/ŷ − x/y| ≤ |x̂ − x|/ŷ + |x|·|ŷ − y|/(ŷ y)
        return self._rounded(self.r / o.r, self.e / (dmin - o.e) + self.mag * o.e / ((dmin - o.e) * dmin))

    def __pow__(self, k):
        if k != 2:
            raise NotImplementedError
        return self * self


def float_error_bound(p, lo: np.ndarray, hi: np.ndarray, action: int) -> np.ndarray:
    """``η``: ``|F_i(s) − f_i(s)| ≤ η_i`` for every float state ``s`` in the box ``[lo, hi]``, where ``F`` is the
    float64 step and ``f`` the same formula (same operation order, same float constants) in exact reals."""
    x, xd, th, thd = (_Err(Interval(lo[i], hi[i]), 0.0) for i in range(4))
    force = p.force_mag if action == 1 else -p.force_mag
    c = _Err(ix.cos(th.r), _TRIG_ERR)
    s = _Err(ix.sin(th.r), _TRIG_ERR)
    temp = (force + p.polemass_length * thd**2 * s) / p.total_mass
    tha = (p.gravity * s - c * temp) / (p.length * (4.0 / 3.0 - p.masspole * c**2 / p.total_mass))
    xa = temp - p.polemass_length * tha * c / p.total_mass
    out = [x + p.tau * xd, xd + p.tau * xa, th + p.tau * thd, thd + p.tau * tha]
    return np.array([o.e for o in out]) * 1.01


# ---------------------------------------------------------------------------------------------------------
# The proof


@dataclass
class _Setup:
    """What every box of the proof shares: the set, ``T⁻¹`` in midpoint-radius form, the linear part of the step,
    the float-error bound and whether ``E`` lies inside the constraints."""

    T: np.ndarray
    c: float
    delta: float
    Tim: np.ndarray  #: midpoint of T⁻¹
    Tir: np.ndarray  #: radius of T⁻¹
    safe: bool  #: E inside |x| ≤ 2.4, |θ| ≤ θ_max (exact)
    extents: list  #: max |s_i| over E
    R0: float  #: radius of the ball |z|² ≤ c, rounded up
    eta: dict  #: action -> bound on |F − f| per component
    gam: float  #: √(c − δ), slightly reduced
    Al: np.ndarray  #: the linear part of the Euler step
    signs: np.ndarray = field(default_factory=lambda: np.array(
        [[(k >> i) & 1 for i in range(4)] for k in range(16)], float) * 2 - 1)  #: the 16 vertices' signs


def _setup(system, T, c: float, delta: float) -> _Setup:
    p = system.params
    if T.shape != (4, 4) or np.any(np.tril(T, -1) != 0) or np.any(np.diag(T) <= 0):
        raise ValueError("T must be a 4x4 upper-triangular matrix with a positive diagonal")
    X = _exact_inverse_upper(T)
    bounds = [[_fraction_bounds(X[i][j]) for j in range(4)] for i in range(4)]
    Ti_lo = np.array([[b[0] for b in row] for row in bounds])
    Ti_hi = np.array([[b[1] for b in row] for row in bounds])
    Tim = (Ti_lo + Ti_hi) / 2
    Tir = np.maximum(np.nextafter(Ti_hi - Tim, np.inf), np.nextafter(Tim - Ti_lo, np.inf))
    # E inside the constraints, exactly: max |s_i| over E = sqrt(c · |row_i(T^-1)|²)
    cq = Fraction(c)
    ext2 = [cq * sum(X[i][j] ** 2 for j in range(4)) for i in range(4)]
    safe = ext2[0] <= Fraction(p.x_threshold) ** 2 and ext2[2] <= Fraction(p.theta_threshold) ** 2
    extents = [math.sqrt(float(e)) for e in ext2]
    R0 = float(np.nextafter(math.sqrt(c), np.inf))
    while Fraction(R0) ** 2 < cq:
        R0 = float(np.nextafter(R0, np.inf))
    dom = np.array(extents) * 1.001
    eta = {a: float_error_bound(p, -dom, dom, a) for a in (0, 1)}
    tau = p.tau
    Al = np.array([[1, tau, 0, 0], [0, 1, 0, 0], [0, 0, 1, tau], [0, 0, 0, 1.0]])
    return _Setup(T, c, delta, Tim, Tir, bool(safe), extents, R0, eta, math.sqrt(c - delta) * (1 - 1e-12), Al)


def _initial_cover(R0: float):
    n0 = 4
    g = np.linspace(-R0, R0, n0 + 1)
    g[0], g[-1] = -R0, R0
    idx = np.stack(np.meshgrid(*[np.arange(n0)] * 4, indexing="ij"), -1).reshape(-1, 4)
    return [(g[idx], g[idx + 1], np.zeros(len(idx), np.int16))]


def _hull(su: _Setup, zl, zh):
    """Midpoint, radius and the state-space hull (midpoint-radius and bounds) of the boxes, the expansion point
    and the (θ, θ̇) intervals of the hull, and ``|z|²`` rounded down at the 16 vertices."""
    zc = (zl + zh) / 2
    h = np.maximum(np.nextafter(zh - zc, np.inf), np.nextafter(zc - zl, np.inf))
    # hull of S = T^-1 (zc + [-h, h]) in midpoint-radius form
    sm, sr0 = _mr_product(zc, np.zeros_like(zc), su.Tim.T, su.Tir.T)
    sr = (sr0 + h @ np.abs(su.Tim).T + h @ su.Tir.T) * (1 + 1e-12)
    s_lo, s_hi = np.nextafter(sm - sr, -np.inf), np.nextafter(sm + sr, np.inf)
    s_c = zc @ su.Tim.T  # float expansion point
    th = Interval(np.minimum(s_lo[:, 2], s_c[:, 2]), np.maximum(s_hi[:, 2], s_c[:, 2]))
    om = Interval(np.minimum(s_lo[:, 3], s_c[:, 3]), np.maximum(s_hi[:, 3], s_c[:, 3]))
    Zv = zc[:, None, :] + su.signs[None] * h[:, None, :]
    z2lo = (Zv * Zv).sum(2) * (1 - 1e-14)
    return zc, h, sm, sr0, s_lo, s_hi, s_c, th, om, z2lo


def _linear_part(su: _Setup, gx, gt, tau: float, n: int):
    """``T G T⁻¹`` (midpoint-radius) of the step's Jacobian ``G`` at the gradients' midpoints, and ``T G``."""
    Gm = np.broadcast_to(su.Al, (n, 4, 4)).copy()
    Gr = np.zeros((n, 4, 4))
    Gm[:, 1, 2], Gm[:, 1, 3] = tau * gx[:, 0], tau * gx[:, 1]
    Gm[:, 3, 2] += tau * gt[:, 0]
    Gm[:, 3, 3] = 1 + tau * gt[:, 1]
    Gr[:, 1, 2], Gr[:, 1, 3] = np.abs(Gm[:, 1, 2]) * 2 * _U, np.abs(Gm[:, 1, 3]) * 2 * _U
    Gr[:, 3, 2] = np.abs(Gm[:, 3, 2]) * 2 * _U
    Gr[:, 3, 3] = (np.abs(tau * gt[:, 1]) + 1) * 2 * _U
    TGm, TGr = _mr_product(su.T[None], np.zeros((1, 4, 4)), Gm, Gr)
    Mm, Mr = _mr_product(TGm, TGr, su.Tim[None], su.Tir[None])
    return TGm, TGr, Mm, Mr


def _action_bound(system, su: _Setup, a: int, hull, lambdas: int):
    """For action ``a``: the best S-procedure bound of ``|T F(s)|²`` over each box, the level it must stay under,
    and ``T G T⁻¹`` (whose column norms choose the axis a failed box is split along)."""
    p, tau = system.params, system.params.tau
    zc, h, sm, sr0, s_lo, s_hi, s_c, th, om, z2lo = hull
    n = len(zc)
    force = p.force_mag if a == 1 else -p.force_mag
    dxa_th, dxa_om, dtha_th, dtha_om = _pole_gradients(th, om, force, p)
    gx = np.stack([(dxa_th.lo + dxa_th.hi) / 2, (dxa_om.lo + dxa_om.hi) / 2], 1)
    gt = np.stack([(dtha_th.lo + dtha_th.hi) / 2, (dtha_om.lo + dtha_om.hi) / 2], 1)
    TGm, TGr, Mm, Mr = _linear_part(su, gx, gt, tau, n)
    # q = T f(s_c) + T G (T^-1 zc − s_c)
    Fl, Fh = box_image(system, s_c, s_c, a)  # encloses the real f(s_c) (and the float one)
    fm = (Fl + Fh) / 2
    fr = np.nextafter(np.maximum(Fh - fm, fm - Fl), np.inf)
    q1m, q1r = _mr_product(fm[:, None, :], fr[:, None, :], su.T.T[None], np.zeros((1, 4, 4)))
    dm = sm - s_c
    srz = (sr0 + np.abs(dm) * 2 * _U) * (1 + 1e-12)
    q2m, q2r = _mr_product(TGm, TGr, dm[:, :, None], srz[:, :, None])
    qm = q1m[:, 0, :] + q2m[:, :, 0]
    qr = (q1r[:, 0, :] + q2r[:, :, 0] + np.abs(qm) * 2 * _U) * (1 + 1e-12)
    # remainder of the mean-value form, plus the float error
    d_th = _outward(s_lo[:, 2] - s_c[:, 2], s_hi[:, 2] - s_c[:, 2])
    d_om = _outward(s_lo[:, 3] - s_c[:, 3], s_hi[:, 3] - s_c[:, 3])
    rx = (dxa_th - gx[:, 0]) * d_th + (dxa_om - gx[:, 1]) * d_om
    rt = (dtha_th - gt[:, 0]) * d_th + (dtha_om - gt[:, 1]) * d_om
    rvec = np.zeros((n, 4))
    rvec[:, 1] = np.nextafter(tau * np.maximum(np.abs(rx.lo), np.abs(rx.hi)), np.inf) * (1 + 4 * _U)
    rvec[:, 3] = np.nextafter(tau * np.maximum(np.abs(rt.lo), np.abs(rt.hi)), np.inf) * (1 + 4 * _U)
    rvec = rvec + su.eta[a][None, :]
    Rn = np.sqrt(((rvec @ np.abs(su.T).T) ** 2).sum(1)) * (1 + 1e-12)  # ≥ |T r| for |r_i| ≤ rvec_i
    # upper bounds of |q + M d| at the 16 vertices d_v
    D = su.signs[None] * h[:, None, :]
    wm = np.einsum("nij,nvj->nvi", Mm, D) + qm[:, None, :]
    wr = (np.einsum("nij,nvj->nvi", Mr, np.abs(D)) + qr[:, None, :]
          + np.einsum("nij,nvj->nvi", np.abs(Mm), np.abs(D)) * 1e-15)
    nv = np.sqrt(((np.abs(wm) + wr) ** 2).sum(2)) * (1 + 1e-12)
    sv = np.linalg.svd(Mm, compute_uv=False)
    lmax = np.maximum(sv[:, -1] - np.sqrt((Mr**2).sum((1, 2))) - 1e-11 * sv[:, 0], 0) ** 2 * (1 - 1e-9)
    need = np.maximum(su.gam - Rn, 0) ** 2 * (1 - 1e-12)
    Aq, Bq = nv * nv * (1 + 1e-12), z2lo - su.c
    best = np.full(n, np.inf)
    for frac in np.linspace(0, 1, lambdas):
        best = np.minimum(best, (Aq - (lmax * frac)[:, None] * Bq).max(1))
    return best, need, Mm


def _split(zl, zh, dep, split_weight, h):
    """Bisect every box along the axis of largest ``h · weight``."""
    axis = np.argmax(h * split_weight, 1)
    r = np.arange(len(zl))
    mid = (zl[r, axis] + zh[r, axis]) / 2
    zh1, zl2 = zh.copy(), zl.copy()
    zh1[r, axis], zl2[r, axis] = mid, mid
    return np.concatenate([zl, zl2]), np.concatenate([zh1, zh]), np.concatenate([dep + 1, dep + 1])


def _prove_boxes(system, su: _Setup, zl, zh, lambdas: int, stats: dict):
    """The boxes (inside the ball) proven for some action; returns ``(ok, split weights, h)``."""
    hull = _hull(su, zl, zh)
    n = len(zl)
    ok = np.zeros(n, bool)
    split_weight = np.zeros((n, 4))
    for a in (0, 1):
        best, need, Mm = _action_bound(system, su, a, hull, lambdas)
        good = (best <= need) & ~ok
        stats["by_action"][a] += int(good.sum())
        ok |= good
        if a == 0:
            split_weight = np.sqrt((Mm**2).sum(1))
    return ok, split_weight, hull[1]


def prove(system, T=None, c: float | None = None, delta: float | None = None, *, max_depth: int = 40,
          batch: int = 1 << 16, lambdas: int = 6, max_failures: int = 200) -> dict:
    """Prove that ``E = {|T s|² ≤ c}`` is invariant (with margin ``δ``) and safe for ``system``'s float64 step.

    Returns statistics with ``ok`` (True only if every box of the cover was proven and ``E`` lies inside the
    constraints); defaults are the shipped :data:`CARTPOLE_ELLIPSOID`.
    """
    t0 = time.perf_counter()
    T = np.asarray(CARTPOLE_ELLIPSOID["T"] if T is None else T, dtype=np.float64)
    c = float(CARTPOLE_ELLIPSOID["c"] if c is None else c)
    delta = float(CARTPOLE_ELLIPSOID["delta"] if delta is None else delta)
    su = _setup(system, T, c, delta)
    stack = _initial_cover(su.R0)
    stats = {"processed": 0, "dropped": 0, "proven": 0, "failures": 0, "max_depth": 0, "by_action": [0, 0]}
    while stack:
        check_interrupt()
        zl, zh, dep = stack.pop()
        if len(zl) > batch:
            stack.append((zl[batch:], zh[batch:], dep[batch:]))
            zl, zh, dep = zl[:batch], zh[:batch], dep[:batch]
        stats["processed"] += len(zl)
        dist = np.where(zl > 0, zl, np.where(zh < 0, -zh, 0.0))
        keep = (dist * dist).sum(1) * (1 - 1e-14) <= c
        stats["dropped"] += int((~keep).sum())
        zl, zh, dep = zl[keep], zh[keep], dep[keep]
        if not len(zl):
            continue
        ok, split_weight, h = _prove_boxes(system, su, zl, zh, lambdas, stats)
        stats["proven"] += int(ok.sum())
        bad = ~ok & (dep < max_depth)
        stats["failures"] += int((~ok & (dep >= max_depth)).sum())
        if stats["failures"] > max_failures:
            break
        if bad.any():
            if dep[bad].size:
                stats["max_depth"] = max(stats["max_depth"], int(dep[bad].max()) + 1)
            stack.append(_split(zl[bad], zh[bad], dep[bad], split_weight[bad], h[bad]))
    stats.update(seconds=time.perf_counter() - t0, inside_constraints=su.safe, extents=su.extents,
                 float_error={str(a): su.eta[a].tolist() for a in su.eta}, complete=not stack,
                 volume=math.pi**2 / 2 * c**2 / float(np.prod(np.diag(T))))
    stats["ok"] = bool(su.safe and stats["failures"] == 0 and not stack)
    return stats


def certified_ellipsoid(system, resources) -> EllipsoidInvariant:
    """The shipped ellipsoid for ``system``, with its proof from ``resources`` (a
    :class:`~hjverify.certify.resources.Resources`: proved now, about 10 s, or remembered or read from a cache).

    Raises :class:`~hjverify.errors.InputError` (a ``ValueError``) if the proof does not go through (e.g. for
    other CartPole parameters)."""
    params = dict(CARTPOLE_ELLIPSOID, proof_version=PROOF_VERSION)
    proof = resources.invariant_proof(system, "cartpole-ellipsoid", params,
                                      lambda: prove(system, CARTPOLE_ELLIPSOID["T"], CARTPOLE_ELLIPSOID["c"],
                                                    CARTPOLE_ELLIPSOID["delta"]))
    if not proof.get("ok"):
        raise InputError(f"the shipped invariant ellipsoid is not proven invariant for {system!r}, so this CartPole "
                         "cannot be certified; certify it with the default parameters or a strategy of your own "
                         "(docs/architecture.md)", param="params")
    return EllipsoidInvariant(system, CARTPOLE_ELLIPSOID["T"], CARTPOLE_ELLIPSOID["c"], CARTPOLE_ELLIPSOID["delta"],
                              proof)
