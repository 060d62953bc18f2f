"""CartPole-v1's certification strategy: witnesses by bang-bang LQR and beam search, refutations by interval
enumeration and a pole-grid abstraction in momentum coordinates, the certified invariant ellipsoid for H = inf.

Stages, each on the states still open (``CertifySettings`` sets the budgets):

1. the invariant ellipsoid (:mod:`.ellipsoid`): its states are safe forever;
2. bang-bang LQR policies (:mod:`.lqr`), handing over to the ellipsoid once inside;
3. beam search (width ``beam[0]``) with the LQR cost as heuristic;
4. refutation, run 1: **stage 1**, exhaustive enumeration of interval boxes on Gymnasium's own formula
   (:mod:`hjverify.intervals_jit`), until the frontier exceeds ``frontier`` boxes; then **stage 2**, a pole-grid
   abstraction (below);
5. beam search (width ``beam[1]``);
6. refutation, adaptive: a box stage 2 cannot refute is split by 4 more exact interval steps and each child is
   tried separately (up to ``adaptive_runs`` runs; the children cover every non-failed successor).

**Stage 2.** Read Gymnasium's formula in exact reals with its float constants. Because
``polemass_length = masspole·length`` exactly, the force cancels: ``ẍ = g·tanθ − K·l·θ̈/cosθ`` with
``K = fl(4/3)``. With ``c₁ = K·l``, ``z = x + c₁θ`` and ``w = ẋ + c₁θ̇/cosθ``, the Euler step gives exactly

    z' = z + τw − τc₁θ̇(secθ − 1),      w' = w + τ(g·tanθ + c₁θ̇'θ̇·secξ·tanξ)   (ξ between θ and θ')

so (z, w) is a double integrator driven only by the pole's lean. The pole (θ, θ̇) is cut into cells; per cell and
action, the increments of z and w (intervals independent of z, w) and the cells the pole image meets are
precomputed by interval arithmetic. Per start, every cell holds one (z, w) box, the hull of what reached it; a
step adds the increments, clips z to what ``|x| ≤ 2.4`` allows in the target cell, and hulls into the targets. An
empty abstraction at step k proves that every action sequence fails within k steps. The float64 step deviates from
the exact-real map by at most ~1e−13 per component on the states that can survive (|ẋ| ≤ 250, |θ̇| ≤ 6.5); each
step adds ±1e−9 to the increments, which covers it. A pole image leaving the θ̇ range of the cells abandons the
refutation (sound: no claim is made).
"""

from __future__ import annotations

import math
import warnings
from concurrent.futures import ThreadPoolExecutor
from fractions import Fraction

import numpy as np
from numba import njit

from ..horizon import FOREVER, steps
from .ellipsoid import EllipsoidInvariant, certified_ellipsoid, value_one
from .intervals_jit import dn, iadd, icos, idiv, imul, iscale, isectan, isin, isqr, isub, itan, up
from .lqr import BangBang, bang_one, linearization, lqr_gain, lqr_policies
from .resources import Resources
from .search import _complete_with_invariant
from .strategy import Strategy
from .threads import fast, threaded, workers

E_STEP = 1e-9  # per-step allowance for float64 vs exact-real deviation in (z, w)
POLE_RATE_LIMIT = 6.0  # θ̇ range of the pole cells, rad/s


def constants(p) -> np.ndarray:
    """The float constants of the step, in the order the compiled functions read them."""
    return np.array([p.gravity, p.masspole, p.total_mass, p.length, p.polemass_length, p.force_mag, p.tau,
                     p.x_threshold, p.theta_threshold, 4.0 / 3.0, (4.0 / 3.0) * p.length])


def momentum_identity_holds(p) -> bool:
    """Stage 2 needs ``polemass_length == masspole·length`` and ``c₁ = fl(4/3)·length`` exactly in reals."""
    return (Fraction(p.polemass_length) == Fraction(p.masspole) * Fraction(p.length)
            and Fraction((4.0 / 3.0) * p.length) == Fraction(4.0 / 3.0) * Fraction(p.length))


# ---------------------------------------------------------------------------------------------------------
# Compiled pieces. ``c`` is the constants vector of :func:`constants`.


@njit(cache=True)
def _step(c, x, xd, th, thd, a):
    """One exact float64 step (Gymnasium's operation order) and whether the successor terminated."""
    force = c[5] if a == 1 else -c[5]
    co = math.cos(th)
    si = math.sin(th)
    temp = (force + c[4] * (thd * thd) * si) / c[2]
    tha = (c[0] * si - co * temp) / (c[3] * (c[9] - c[1] * (co * co) / c[2]))
    xa = temp - c[4] * tha * co / c[2]
    x2 = x + c[6] * xd
    xd2 = xd + c[6] * xa
    th2 = th + c[6] * thd
    thd2 = thd + c[6] * tha
    term = (x2 < -c[7]) or (x2 > c[7]) or (th2 < -c[8]) or (th2 > c[8])
    return x2, xd2, th2, thd2, term


@njit(inline="always", cache=True)
def _margin(c, aw, x, th) -> float:
    """``CartPole.margin``: ``min(2.4 − |x|, (θ_max − |θ|)/w)``, the same formula."""
    return min(c[7] - abs(x), (c[8] - abs(th)) / aw)


@njit(cache=True, nogil=True)
def _failed_one(c, aw, x, xd, th, thd) -> bool:
    """:meth:`Strategy.exact_failed` of one state: not finite, or a negative margin."""
    if not (math.isfinite(x) and math.isfinite(xd) and math.isfinite(th) and math.isfinite(thd)):
        return True
    return not (_margin(c, aw, x, th) >= 0)


@njit(cache=True, nogil=True)
def _backup_plan(c, aw, K, T, level, s0, steps, forever, prefix_steps, plan) -> int:
    """:meth:`Strategy.backup_plan` compiled for bang-bang policies (rows of ``K``) and the ellipsoid ``T``,
    ``level``: the plan's length in ``plan`` (−1: none). The same arithmetic as the Python path."""
    if _failed_one(c, aw, s0[0], s0[1], s0[2], s0[3]):
        return -1
    if value_one(T, s0) <= level or (not forever and steps <= 0):
        return 0
    n_steps = prefix_steps if forever else steps
    x = np.empty(4)
    for p in range(K.shape[0]):
        x[:] = s0
        n = 0
        ok = True
        for _ in range(n_steps):
            if value_one(T, x) <= level:
                return n
            a = bang_one(K[p], x)
            x[0], x[1], x[2], x[3], _t = _step(c, x[0], x[1], x[2], x[3], a)
            if _failed_one(c, aw, x[0], x[1], x[2], x[3]):
                ok = False
                break
            plan[n] = a
            n += 1
        if ok and (not forever or value_one(T, x) <= level):
            return n
    return -1


@njit(cache=True, nogil=True)
def _ellipsoid_action(c, T, x) -> int:
    """The ellipsoid's rule: the action whose successor has the smaller ``|T s'|²`` (the first on a tie)."""
    best, arg = np.inf, 0
    y = np.empty(4)
    for a in range(2):
        y[0], y[1], y[2], y[3], _t = _step(c, x[0], x[1], x[2], x[3], a)
        v = value_one(T, y)
        if v < best:
            best, arg = v, a
    return arg


@njit(cache=True, nogil=True)
def _rollout(c, aw, K, T, level, use_set, states, horizon, actions, surv, entered):
    """:func:`.search.rollout` of the bang-bang policy ``K`` (with the ellipsoid's rule once inside it when
    ``use_set``), one state after another; writes ``actions``, ``surv``, ``entered``. A state fails where its
    margin is negative, as in :func:`.replay.failed`."""
    x = np.empty(4)
    for i in range(states.shape[0]):
        x[:] = states[i]
        entered[i] = -1
        if _margin(c, aw, x[0], x[2]) < 0:
            surv[i] = -1
            continue
        surv[i] = horizon
        for t in range(horizon):
            a = bang_one(K, x)
            if use_set and value_one(T, x) <= level:
                if entered[i] < 0:
                    entered[i] = t
                a = _ellipsoid_action(c, T, x)
            actions[i, t] = a
            x[0], x[1], x[2], x[3], _t = _step(c, x[0], x[1], x[2], x[3], a)
            if _margin(c, aw, x[0], x[2]) < 0:
                surv[i] = t
                break
        if use_set and surv[i] == horizon and entered[i] < 0 and value_one(T, x) <= level:
            entered[i] = horizon


@njit(cache=True, nogil=True)
def _plan_survives(c, aw, s0, actions) -> int:
    """:meth:`Strategy.plan_survives` compiled."""
    if _failed_one(c, aw, s0[0], s0[1], s0[2], s0[3]):
        return -1
    x0, x1, x2, x3 = s0[0], s0[1], s0[2], s0[3]
    for t in range(actions.shape[0]):
        x0, x1, x2, x3, _t = _step(c, x0, x1, x2, x3, actions[t])
        if _failed_one(c, aw, x0, x1, x2, x3):
            return t
    return actions.shape[0]


@njit(cache=True)
def _trig(theta):
    out = np.empty((2, theta.shape[0]))
    for i in range(theta.shape[0]):
        out[0, i], out[1, i] = math.cos(theta[i]), math.sin(theta[i])
    return out


def compiled_step_matches(system, n: int = 2048, seed: int = 0, angles: int = 1 << 20) -> bool:
    """Whether the compiled step and failure test give bit for bit what ``system.step_exact`` and ``margin``
    give: on ``n`` random states of the sample box (widened) and both actions, and the compiled ``cos``/``sin``
    equal numpy's on ``angles`` angles spanning the angle range a plan can visit (the step's other operations
    are correctly rounded in both). The condition under which the compiled plans are used (else the Python
    ones); the shield also compares the compiled step with the environment at every step it executes."""
    c, aw = constants(system.params), float(system.params.angle_weight)
    th = np.random.default_rng(seed + 1).uniform(-2 * c[8], 2 * c[8], angles)
    if not np.array_equal(_trig(th), np.stack([np.cos(th), np.sin(th)])):
        return False
    low, high = system.sample_box()
    states = np.random.default_rng(seed).uniform(1.3 * low, 1.3 * high, size=(n, 4))
    for s in states:
        for a in (0, 1):
            want = system.step_exact(s, a)
            got = np.array(_step(c, s[0], s[1], s[2], s[3], a)[:4])
            if not np.array_equal(got, want):
                return False
            if _failed_one(c, aw, *want) != (not bool(system.margin(want) >= 0)):
                return False
    return True


@njit(inline="always", cache=True)
def _ia_pole(c, tlo, thi, dlo, dhi, a):
    """Interval image of the pole part of the step; also θ̈, temp and cos θ."""
    force = c[5] if a == 1 else -c[5]
    clo, chi = icos(tlo, thi)
    slo, shi = isin(tlo, thi)
    q0, q1 = isqr(dlo, dhi)
    q0, q1 = iscale(c[4], q0, q1)
    p0, p1 = imul(q0, q1, slo, shi)
    tm0, tm1 = idiv(dn(force + p0), up(force + p1), c[2], c[2])
    g0, g1 = iscale(c[0], slo, shi)
    ct0, ct1 = imul(clo, chi, tm0, tm1)
    nu0, nu1 = isub(g0, g1, ct0, ct1)
    c20, c21 = isqr(clo, chi)
    m0, m1 = iscale(c[1], c20, c21)
    m0, m1 = idiv(m0, m1, c[2], c[2])
    d0, d1 = isub(c[9], c[9], m0, m1)
    d0, d1 = iscale(c[3], d0, d1)
    ta0, ta1 = idiv(nu0, nu1, d0, d1)
    e0, e1 = iscale(c[6], dlo, dhi)
    th0, th1 = iadd(tlo, thi, e0, e1)
    f0, f1 = iscale(c[6], ta0, ta1)
    td0, td1 = iadd(dlo, dhi, f0, f1)
    return th0, th1, td0, td1, ta0, ta1, tm0, tm1, clo, chi


@njit(inline="always", cache=True)
def _ia_step(c, b, a, out):
    """Interval image of the whole step; ``b``, ``out`` are ``[x_lo, x_hi, ẋ_lo, ẋ_hi, θ_lo, θ_hi, θ̇_lo, θ̇_hi]``."""
    th0, th1, td0, td1, ta0, ta1, tm0, tm1, clo, chi = _ia_pole(c, b[4], b[5], b[6], b[7], a)
    u0, u1 = iscale(c[4], ta0, ta1)
    u0, u1 = imul(u0, u1, clo, chi)
    u0, u1 = idiv(u0, u1, c[2], c[2])
    xa0, xa1 = isub(tm0, tm1, u0, u1)
    e0, e1 = iscale(c[6], b[2], b[3])
    out[0], out[1] = iadd(b[0], b[1], e0, e1)
    e0, e1 = iscale(c[6], xa0, xa1)
    out[2], out[3] = iadd(b[2], b[3], e0, e1)
    out[4], out[5] = th0, th1
    out[6], out[7] = td0, td1


@njit(inline="always", cache=True)
def _clip(c, o):
    """Intersect a box with the non-terminated set ``|x| ≤ 2.4, |θ| ≤ θ_max``; False if nothing is left."""
    if o[0] > c[7] or o[1] < -c[7] or o[4] > c[8] or o[5] < -c[8]:
        return False
    o[0] = max(o[0], -c[7])
    o[1] = min(o[1], c[7])
    o[4] = max(o[4], -c[8])
    o[5] = min(o[5], c[8])
    return True


@njit(cache=True, nogil=True)
def _stage1(c, b0, budget, max_steps, frontier, count):
    """Exhaustive box enumeration from box ``b0`` until the frontier exceeds ``budget`` boxes or is empty.
    Returns the steps taken; ``frontier[:count[0]]`` holds the final frontier (``count[0] == 0``: refuted)."""
    cur = np.empty((2 * budget + 2, 8))
    nxt = np.empty((2 * budget + 2, 8))
    cur[0, :] = b0
    n = 1
    o = np.empty(8)
    k = 0
    while k < max_steps and n <= budget:
        m = 0
        for r in range(n):
            for a in range(2):
                _ia_step(c, cur[r], a, o)
                if _clip(c, o):
                    nxt[m, :] = o
                    m += 1
        k += 1
        cur, nxt = nxt, cur
        n = m
        if n == 0:
            break
    frontier[:n, :] = cur[:n, :]
    count[0] = n
    return k


@njit(cache=True)
def _find_lo(b, v):
    """Smallest i with b[i+1] >= v (cell i = [b[i], b[i+1]] may contain values >= v)."""
    lo, hi = 0, b.shape[0] - 2
    while lo < hi:
        m = (lo + hi) // 2
        if b[m + 1] >= v:
            hi = m
        else:
            lo = m + 1
    return lo


@njit(cache=True)
def _find_hi(b, v):
    """Largest i with b[i] <= v."""
    lo, hi = 0, b.shape[0] - 2
    while lo < hi:
        m = (lo + hi + 1) // 2
        if b[m] <= v:
            lo = m
        else:
            hi = m - 1
    return lo


@njit(cache=True)
def _precompute(c, tb, db):
    """Per pole cell and action: target cell ranges, z and w increments, escape flag."""
    nt, nd = tb.shape[0] - 1, db.shape[0] - 1
    ti0 = np.full((nt, nd, 2), -1, np.int32)
    ti1 = np.full((nt, nd, 2), -2, np.int32)
    tj0 = np.zeros((nt, nd, 2), np.int32)
    tj1 = np.zeros((nt, nd, 2), np.int32)
    dz = np.zeros((nt, nd, 2, 2))
    dw = np.zeros((nt, nd, 2, 2))
    esc = np.zeros((nt, nd, 2), np.bool_)
    W = db[nd]
    c1 = c[10]
    for i in range(nt):
        tlo, thi = tb[i], tb[i + 1]
        for j in range(nd):
            dlo, dhi = db[j], db[j + 1]
            for a in range(2):
                th0, th1, td0, td1, ta0, ta1, tm0, tm1, clo, chi = _ia_pole(c, tlo, thi, dlo, dhi, a)
                th0 -= 1e-10
                th1 += 1e-10
                td0 -= 1e-10
                td1 += 1e-10
                # dz ⊇ −τ c₁ θ̇ (sec θ − 1)
                s0, s1 = idiv(1.0, 1.0, clo, chi)
                s0, s1 = dn(s0 - 1.0), up(s1 - 1.0)
                p0, p1 = imul(dlo, dhi, s0, s1)
                p0, p1 = iscale(-c[6] * c1, p0, p1)
                dz[i, j, a, 0] = p0 - abs(p0) * 1e-15 - E_STEP  # τ·c₁ was rounded: widen relatively too
                dz[i, j, a, 1] = p1 + abs(p1) * 1e-15 + E_STEP
                # dw ⊇ τ (g tan θ + c₁ θ̇' θ̇ sec ξ tan ξ), ξ between θ and θ'
                st0, st1 = isectan(min(tlo, th0), max(thi, th1))
                q0, q1 = imul(td0, td1, dlo, dhi)
                q0, q1 = imul(q0, q1, st0, st1)
                q0, q1 = iscale(c1, q0, q1)
                t0, t1 = itan(tlo, thi)
                t0, t1 = iscale(c[0], t0, t1)
                r0, r1 = iadd(t0, t1, q0, q1)
                r0, r1 = iscale(c[6], r0, r1)
                dw[i, j, a, 0] = r0 - E_STEP
                dw[i, j, a, 1] = r1 + E_STEP
                if td0 < -W or td1 > W:
                    esc[i, j, a] = True
                if th0 > tb[nt] or th1 < tb[0]:
                    continue  # every successor has |θ| > θ_max: terminated
                ti0[i, j, a] = _find_lo(tb, max(th0, tb[0]))
                ti1[i, j, a] = _find_hi(tb, min(th1, tb[nt]))
                tj0[i, j, a] = _find_lo(db, max(td0, db[0]))
                tj1[i, j, a] = _find_hi(db, min(td1, db[nd]))
    return ti0, ti1, tj0, tj1, dz, dw, esc


@njit(cache=True, nogil=True)
def _stage2(c, frontier, n, k0, max_steps, tb, db, ti0, ti1, tj0, tj1, dz, dw, esc, zmin, zmax, grow_stop=True):
    """The pole-grid abstraction from a stage-1 frontier at step ``k0``: the step at which it became empty, or
    −1 (not refuted, or abandoned because the pole image left the θ̇ range, or, with ``grow_stop``, because it
    only grows from then on: the same answer, sooner)."""
    nt, nd = tb.shape[0] - 1, db.shape[0] - 1
    c1 = c[10]
    Z = np.empty((2, nt, nd, 4))
    act = np.zeros((2, nt, nd), np.bool_)
    lst = np.empty((2, nt * nd), np.int64)
    nl = np.zeros(2, np.int64)
    cb = 0
    W = db[nd]
    for r in range(n):
        b = frontier[r]
        if b[6] < -W or b[7] > W:
            return -1
        z0, z1 = iscale(c1, b[4], b[5])
        z0, z1 = iadd(b[0], b[1], z0, z1)
        c0, c1_ = icos(b[4], b[5])
        s0, s1 = idiv(b[6], b[7], c0, c1_)
        s0, s1 = iscale(c1, s0, s1)
        w0, w1 = iadd(b[2], b[3], s0, s1)
        i0, i1 = _find_lo(tb, b[4]), _find_hi(tb, b[5])
        j0, j1 = _find_lo(db, b[6]), _find_hi(db, b[7])
        for p in range(i0, i1 + 1):
            for q in range(j0, j1 + 1):
                if not act[cb, p, q]:
                    act[cb, p, q] = True
                    lst[cb, nl[cb]] = p * nd + q
                    nl[cb] += 1
                    Z[cb, p, q, 0], Z[cb, p, q, 1], Z[cb, p, q, 2], Z[cb, p, q, 3] = z0, z1, w0, w1
                else:
                    Z[cb, p, q, 0] = min(Z[cb, p, q, 0], z0)
                    Z[cb, p, q, 1] = max(Z[cb, p, q, 1], z1)
                    Z[cb, p, q, 2] = min(Z[cb, p, q, 2], w0)
                    Z[cb, p, q, 3] = max(Z[cb, p, q, 3], w1)
    k = k0
    while k < max_steps:
        nb = 1 - cb
        nl[nb] = 0
        for r in range(nl[cb]):
            cell = lst[cb, r]
            i, j = cell // nd, cell % nd
            act[cb, i, j] = False
            zl, zh, wl, wh = Z[cb, i, j, 0], Z[cb, i, j, 1], Z[cb, i, j, 2], Z[cb, i, j, 3]
            tw0, tw1 = iscale(c[6], wl, wh)
            for a in range(2):
                if ti0[i, j, a] > ti1[i, j, a]:
                    continue
                if esc[i, j, a]:
                    return -1
                nz0 = dn(dn(zl + tw0) + dz[i, j, a, 0])
                nz1 = up(up(zh + tw1) + dz[i, j, a, 1])
                nw0 = dn(wl + dw[i, j, a, 0])
                nw1 = up(wh + dw[i, j, a, 1])
                for p in range(ti0[i, j, a], ti1[i, j, a] + 1):
                    a0 = max(nz0, zmin[p])
                    a1 = min(nz1, zmax[p])
                    if a0 > a1:
                        continue
                    for q in range(tj0[i, j, a], tj1[i, j, a] + 1):
                        if not act[nb, p, q]:
                            act[nb, p, q] = True
                            lst[nb, nl[nb]] = p * nd + q
                            nl[nb] += 1
                            Z[nb, p, q, 0], Z[nb, p, q, 1], Z[nb, p, q, 2], Z[nb, p, q, 3] = a0, a1, nw0, nw1
                        else:
                            Z[nb, p, q, 0] = min(Z[nb, p, q, 0], a0)
                            Z[nb, p, q, 1] = max(Z[nb, p, q, 1], a1)
                            Z[nb, p, q, 2] = min(Z[nb, p, q, 2], nw0)
                            Z[nb, p, q, 3] = max(Z[nb, p, q, 3], nw1)
        k += 1
        if nl[nb] == 0:
            return k
        if grow_stop and _contains(Z, act, lst, nl, cb, nb, nd):
            return -1  # the map is monotone and time-invariant: from here the sets only grow, never empty
        cb = nb
    return -1


@njit(inline="always", cache=True)
def _contains(Z, act, lst, nl, cb, nb, nd) -> bool:
    """Every cell of the previous abstraction (``cb``) is in the new one (``nb``) with a box containing its old
    box. The step is monotone under that order and the same at every step, so the abstraction then grows for
    ever and is never empty: the refutation can stop with no claim (the answer it would reach, −1)."""
    for r in range(nl[cb]):
        cell = lst[cb, r]
        i, j = cell // nd, cell % nd
        if not act[nb, i, j]:
            return False
        if (Z[nb, i, j, 0] > Z[cb, i, j, 0] or Z[nb, i, j, 1] < Z[cb, i, j, 1]
                or Z[nb, i, j, 2] > Z[cb, i, j, 2] or Z[nb, i, j, 3] < Z[cb, i, j, 3]):
            return False
    return True


@njit(cache=True)
def _lqr_score(x, xd, th, thd, P):
    v0, v1, v2, v3 = x, xd, th, thd
    return (v0 * (P[0, 0] * v0 + P[0, 1] * v1 + P[0, 2] * v2 + P[0, 3] * v3)
            + v1 * (P[1, 0] * v0 + P[1, 1] * v1 + P[1, 2] * v2 + P[1, 3] * v3)
            + v2 * (P[2, 0] * v0 + P[2, 1] * v1 + P[2, 2] * v2 + P[2, 3] * v3)
            + v3 * (P[3, 0] * v0 + P[3, 1] * v1 + P[3, 2] * v2 + P[3, 3] * v3))


@njit(cache=True, nogil=True)
def _beam(c, s0, width, horizon, P, T, level, out):
    """Beam search from ``s0``: per depth both actions of every beam state, terminated children dropped, the
    ``width`` lowest LQR costs kept. Stops early when a state enters ``{|T s|² ≤ level}`` (level < 0: never).
    Writes the path into ``out`` and returns its length (== horizon: survived; < horizon and entered ≥ 0: entered
    the set at that depth), and the entry depth (−1 if it never entered)."""
    par = np.empty((horizon, 2 * width), np.int32)
    act = np.empty((horizon, 2 * width), np.int8)
    cur = np.empty((width, 4))
    cur[0, 0], cur[0, 1], cur[0, 2], cur[0, 3] = s0[0], s0[1], s0[2], s0[3]
    ncur = 1
    cand = np.empty((2 * width, 4))
    score = np.empty(2 * width)
    keep_par = np.empty((horizon, width), np.int32)
    keep_act = np.empty((horizon, width), np.int8)
    for d in range(horizon):
        nc = 0
        for j in range(ncur):
            for a in range(2):
                x, xd, th, thd, term = _step(c, cur[j, 0], cur[j, 1], cur[j, 2], cur[j, 3], a)
                if term:
                    continue
                cand[nc, 0], cand[nc, 1], cand[nc, 2], cand[nc, 3] = x, xd, th, thd
                par[d, nc] = j
                act[d, nc] = a
                score[nc] = _lqr_score(x, xd, th, thd, P)
                nc += 1
        if nc == 0:
            return d, -1
        order = np.argsort(score[:nc])
        m = min(width, nc)
        newcur = np.empty((m, 4))
        for r in range(m):
            k = order[r]
            newcur[r, :] = cand[k, :]
            keep_par[d, r] = par[d, k]
            keep_act[d, r] = act[d, k]
        cur[:m, :] = newcur
        ncur = m
        if level >= 0:
            for r in range(m):
                v = 0.0
                for i in range(4):
                    zi = 0.0
                    for k in range(4):
                        zi += T[i, k] * cur[r, k]
                    v += zi * zi
                if v <= level:
                    j = r
                    for dd in range(d, -1, -1):
                        out[dd] = keep_act[dd, j]
                        j = keep_par[dd, j]
                    return d + 1, d + 1
    j = 0
    for d in range(horizon - 1, -1, -1):
        out[d] = keep_act[d, j]
        j = keep_par[d, j]
    return horizon, -1


# ---------------------------------------------------------------------------------------------------------
# Python drivers


class PoleGrid:
    """Closed pole cells ``θ ∈ [−θ_max, θ_max]`` × ``θ̇ ∈ [−W, W]`` with their precomputed images."""

    def __init__(self, c: np.ndarray, n_theta: int, n_rate: int, rate_limit: float = POLE_RATE_LIMIT):
        self.c = c
        tmax, c1 = c[8], c[10]
        self.tb = np.linspace(-tmax, tmax, n_theta + 1)
        self.tb[0], self.tb[-1] = -tmax, tmax
        self.db = np.linspace(-rate_limit, rate_limit, n_rate + 1)
        self.tables = _precompute(c, self.tb, self.db)
        # z = x + c₁θ with |x| ≤ 2.4 and θ in the cell's range
        self.zmin = np.array([_dn(-c[7] + _dn(c1 * self.tb[i])) for i in range(n_theta)])
        self.zmax = np.array([_up(c[7] + _up(c1 * self.tb[i + 1])) for i in range(n_theta)])

    def run(self, frontier, n, k0, max_steps, grow_stop: bool | None = None) -> int:
        grow_stop = fast() if grow_stop is None else grow_stop
        return int(_stage2(self.c, frontier, n, k0, max_steps, self.tb, self.db, *self.tables, self.zmin, self.zmax,
                           grow_stop))


def _dn(r: float) -> float:
    return r - abs(r) * 4.5e-16 - 1e-300


def _up(r: float) -> float:
    return r + abs(r) * 4.5e-16 + 1e-300


def refute_box(c, box: np.ndarray, grid: PoleGrid | None, budget: int, max_steps: int) -> int:
    """Steps by which every action sequence from the box has failed (stage 1, then stage 2), or −1."""
    frontier = np.empty((2 * budget + 2, 8))
    count = np.zeros(1, np.int64)
    k = int(_stage1(c, np.asarray(box, np.float64), budget, max_steps, frontier, count))
    n = int(count[0])
    if n == 0:
        return k
    if k >= max_steps or grid is None:
        return -1
    return grid.run(frontier, n, k, max_steps)


def refute_adaptive(c, state: np.ndarray, grid: PoleGrid | None, budget: int, max_steps: int, layer: int = 4,
                    max_runs: int = 400, pool=None) -> int:
    """Branch and bound over action prefixes: a box that :func:`refute_box` cannot refute is replaced by its
    children after ``layer`` exact interval steps (which cover every non-failed successor). Returns the step by
    which every sequence has failed, or −1 (budget spent or not refutable).

    The answer does not depend on the order the boxes are tried in: it is −1 exactly when the tree of boxes has
    more than ``max_runs`` nodes or one at depth ``max_steps``, else the deepest leaf. So with a thread ``pool``
    the boxes on the stack are tried several at a time (the same answer, sooner)."""
    width = 1 if pool is None else 2 * pool._max_workers
    out = np.empty(8)
    stack = [(np.repeat(np.asarray(state, np.float64), 2), 0)]
    runs, worst = 0, 0
    while stack:
        batch = [stack.pop() for _ in range(min(width, len(stack)))]
        runs += len(batch)
        if runs > max_runs:
            return -1
        ks = [refute_box(c, box, grid, budget, max_steps - depth) for box, depth in batch] if pool is None else \
            list(pool.map(lambda bd: refute_box(c, bd[0], grid, budget, max_steps - bd[1]), batch))
        for (box, depth), k in zip(batch, ks):
            if k > 0:
                worst = max(worst, k + depth)
                continue
            front, d = [box], depth
            for _ in range(layer):
                nxt = []
                for b in front:
                    for a in range(2):
                        _ia_step(c, b, a, out)
                        if _clip(c, out):
                            nxt.append(out.copy())
                front, d = nxt, d + 1
                if not front:
                    break
            if not front:
                worst = max(worst, d)
                continue
            if d >= max_steps:
                return -1
            stack.extend((b, d) for b in front)
    return worst


class CartPoleStrategy(Strategy):
    name = "cartpole"
    prefix_steps = 2000  #: H = inf: steps allowed to reach the invariant ellipsoid

    def __init__(self, system, resources: Resources | None = None):
        super().__init__(system, resources)
        self.c = constants(system.params)
        self._invariant = None
        self._grids: dict[int, PoleGrid] = {}
        self._P = None
        self._aw = float(system.params.angle_weight)
        self._backups = None
        self._compiled_args = None

    def invariant_set(self):
        if self._invariant is None:
            self._invariant = certified_ellipsoid(self.system, self.resources)
        return self._invariant

    def backup_policies(self):
        if self._backups is None:
            self._backups = lqr_policies(self.system)
        return self._backups

    def _compiled(self):
        """``(K, T, level)`` for the compiled plans when they give the Python path's plans bit for bit (bang-bang
        backups, the ellipsoid, a compiled step that matches ``step_exact``); else None."""
        if not fast():
            return None
        if self._compiled_args is None:
            E, backups = self.invariant_set(), self.backup_policies()
            ok = (isinstance(E, EllipsoidInvariant) and backups and all(isinstance(b, BangBang) for b in backups)
                  and compiled_step_matches(self.system))
            self._compiled_args = ((np.stack([b.K for b in backups]), E.T, E.level) if ok else False)
        return self._compiled_args or None

    def backup_plan(self, state, steps):
        args = self._compiled()
        if args is None:
            return super().backup_plan(state, steps)
        forever = steps is None
        plan = np.empty(max(self.prefix_steps, 0 if forever else int(steps), 1), np.int64)
        n = _backup_plan(self.c, self._aw, *args, np.asarray(state, np.float64), 0 if forever else int(steps),
                         forever, self.prefix_steps, plan)
        return None if n < 0 else plan[:n].tolist()

    def rollout(self, states, policy, horizon, invariant=None):
        args = self._compiled()
        if args is None or not isinstance(policy, BangBang) or (invariant is not None
                                                                 and invariant is not self.invariant_set()):
            return super().rollout(states, policy, horizon, invariant)
        _, T, level = args
        states = np.ascontiguousarray(states, np.float64)
        n = len(states)
        actions = np.full((n, horizon), -1, np.int16)
        surv, entered = np.empty(n, np.int64), np.empty(n, np.int64)
        def part(sl):
            _rollout(self.c, self._aw, policy.K, T, level, invariant is not None, states[sl], horizon, actions[sl], surv[sl],
                     entered[sl])

        bounds = np.linspace(0, n, 2 * workers() + 1).astype(int)
        threaded(part, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])], lambda: False)
        return actions, surv, entered

    def confirm_step(self, state, action, reached):
        if self._compiled() is None:
            return True
        s = np.asarray(state, np.float64)
        if np.array_equal(np.array(_step(self.c, s[0], s[1], s[2], s[3], int(action))[:4]), reached):
            return True
        warnings.warn("CartPole's compiled step differed from the environment's at a state the shield reached; "
                      "its plans are computed in Python from now on", RuntimeWarning, stacklevel=3)
        self._compiled_args = False
        return False

    def plan_survives(self, state, actions):
        if self._compiled() is None:
            return super().plan_survives(state, actions)
        return int(_plan_survives(self.c, self._aw, np.asarray(state, np.float64), np.asarray(actions, np.int64)))

    def grid(self, n: int) -> PoleGrid | None:
        if not momentum_identity_holds(self.system.params):
            return None
        if n not in self._grids:
            self._grids[n] = PoleGrid(self.c, n, n)
        return self._grids[n]

    def lqr_cost(self) -> np.ndarray:
        if self._P is None:
            from scipy.linalg import solve_discrete_are

            A, B = linearization(self.system.params)
            self._P = solve_discrete_are(A, B[:, None], np.eye(4), np.array([[1.0]]))
        return self._P

    # -- stages -----------------------------------------------------------------------------------------------
    def beam_stage(self, width: int, score=None, invariant=None):
        def beam(ledger):
            horizon = steps(ledger.horizon, self.prefix_steps)
            E = invariant
            T = E.T if E is not None else np.eye(4)
            level = E.level if E is not None else -1.0
            P = self.lqr_cost()
            def one(i):
                path = np.full(horizon, -1, np.int8)
                length, entered = _beam(self.c, ledger.states[i], width, horizon, P, T, level, path)
                return path, length, entered

            found, paths, reached = [], [], []
            # states are independent and the compiled search releases the GIL: one thread per core
            for i, (path, length, entered) in zip(*threaded(one, ledger.open(), ledger.expired)):
                if entered >= 0 or (length == horizon and ledger.horizon is not FOREVER):
                    found.append(i)
                    paths.append(np.where(np.arange(horizon) < length, path, -1).astype(np.int16))
                    reached.append(entered if entered >= 0 else horizon)
            if not found:
                return
            found, paths, reached = np.array(found), np.stack(paths), np.array(reached)
            if ledger.horizon is FOREVER:
                ledger.safe_forever(found, paths, E, f"beam search (width {width}) to the invariant set")
                return
            # prefixes into the ellipsoid completed with its rule, all at once
            _complete_with_invariant(self.system, ledger.states[found], paths, reached, horizon, E)
            ledger.witnessed(found, paths, f"beam search (width {width})")

        beam.__name__ = f"beam_{width}"
        return beam

    def refute_stage(self, grid_cells: int, adaptive_runs: int = 0):
        def refute(ledger):
            horizon = steps(ledger.horizon, self.prefix_steps)
            grid = self.grid(grid_cells)
            budget = ledger.settings.frontier
            def one(i):
                s = ledger.states[i]
                if adaptive_runs:
                    return refute_adaptive(self.c, s, grid, budget, horizon, max_runs=adaptive_runs)
                return refute_box(self.c, np.repeat(s, 2), grid, budget, horizon)

            idx, refuted_by = [], []
            todo = ledger.open()
            # states are independent and the compiled stages release the GIL: one thread per core, over the
            # states, or for a few adaptive ones over each one's boxes (the same answers)
            if adaptive_runs and 1 < workers() and len(todo) < 2 * workers():
                with ThreadPoolExecutor(workers(), thread_name_prefix="hjverify-certify") as pool:
                    done = [(i, refute_adaptive(self.c, ledger.states[i], grid, budget, horizon,
                                                max_runs=adaptive_runs, pool=pool))
                            for i in todo if not ledger.expired()]
            else:
                done = zip(*threaded(one, todo, ledger.expired))
            for i, k in done:
                if k > 0:
                    idx.append(i)
                    refuted_by.append(k)
            name = (f"adaptive refutation ({grid_cells}² pole cells, ≤ {adaptive_runs} runs)" if adaptive_runs
                    else f"interval enumeration + pole-grid abstraction ({grid_cells}² cells)")
            if idx:
                ledger.refuted(np.array(idx), np.array(refuted_by), name)

        refute.__name__ = f"refute_{grid_cells}" + ("_adaptive" if adaptive_runs else "")
        return refute

    def stages(self, ledger):
        s = ledger.settings
        E = self.invariant_set()
        ledger.info["invariant_set"] = E.describe()
        st = [self.invariant_stage(E, "invariant ellipsoid")]
        for policy in self.backup_policies():
            st.append(self.policy_stage(policy, policy.__name__, E))
        beams = s.beam_widths(self.system, steps(ledger.horizon, self.prefix_steps))
        st.append(self.beam_stage(beams[0], invariant=E))
        st.append(self.refute_stage(s.abstraction[0]))
        for width in beams[1:]:
            st.append(self.beam_stage(width, invariant=E))
        st.append(self.refute_stage(s.abstraction[0], adaptive_runs=s.adaptive_runs))
        if s.thorough:
            st.append(self.refute_stage(s.abstraction[-1], adaptive_runs=5 * s.adaptive_runs))
        return st

    def describe(self):
        return {"name": self.name, "witnesses": "invariant ellipsoid, bang-bang LQR, beam search (LQR cost)",
                "refutations": "interval box enumeration, pole-grid abstraction in momentum coordinates, adaptive "
                               "splitting by action prefixes",
                "momentum_abstraction": momentum_identity_holds(self.system.params)}


__all__ = ["CartPoleStrategy", "PoleGrid", "constants", "lqr_gain", "refute_adaptive", "refute_box"]
