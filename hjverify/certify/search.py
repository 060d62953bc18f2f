"""Generic witness finders and the generic sound refutation, vectorised with numpy.

* :func:`rollout` — a batched policy, run with the exact float64 step; it hands over to a certified invariant
  set as soon as a state enters it.
* :func:`beam_search` — per start, the ``B`` best states by a heuristic score at every depth, all actions
  expanded, failed states dropped; parents are kept so that the surviving path can be read back.
* :func:`refute_by_enumeration` — every action sequence at once, as boxes: the interval images of the frontier
  (:func:`hjverify.intervals.box_image`), intersected with the system's constraint box (states outside it have
  failed), boxes that have failed everywhere dropped, and, when the frontier grows beyond its budget, boxes
  merged into their hulls (an over-approximation, hence still sound). An empty frontier at step ``k`` proves that
  every action sequence fails within ``k`` steps.
"""

from __future__ import annotations

import time

import numpy as np

from ..safeio import check_interrupt
from .intervals import box_image, box_margin
from .replay import failed, step_rows


def rollout(system, states: np.ndarray, policy, horizon: int, invariant=None):
    """Run ``policy`` (``[B, d] -> [B]`` actions) from ``states`` for up to ``horizon`` steps, switching to the
    invariant set's own action once a state is in it.

    Returns ``(actions [N, horizon] int16 with −1 after a failure, survived [N], entered [N])`` where
    ``entered`` is the step at which the state was first in the invariant set (−1: never).
    """
    s = np.array(states, dtype=np.float64)
    n = len(s)
    actions = np.full((n, horizon), -1, np.int16)
    alive = ~failed(system, s)
    surv = np.where(alive, horizon, -1)
    entered = np.full(n, -1, np.int64)
    for t in range(horizon):
        if t % 64 == 0:
            check_interrupt()
        idx = np.flatnonzero(alive)
        if not len(idx):
            break
        a = np.asarray(policy(s[idx]), np.int64)
        if invariant is not None:
            inside = invariant.contains(s[idx])
            first = inside & (entered[idx] < 0)
            entered[idx[first]] = t
            if inside.any():
                a[inside] = invariant.action(s[idx[inside]])
        actions[idx, t] = a
        s[idx] = step_rows(system, s[idx], a)
        bad = idx[failed(system, s[idx])]
        surv[bad] = t
        alive[bad] = False
    if invariant is not None:  # a state that enters the set on the last step
        idx = np.flatnonzero(alive & (entered < 0))
        if len(idx):
            entered[idx[invariant.contains(s[idx])]] = horizon
    return actions, surv, entered


def _expand(system, beam, owner, live, width: int, score):
    """One depth of the beam: every action from the live nodes, failed successors dropped, the ``width`` best per
    start kept. Returns ``(parents, actions, new beam, new owners)``."""
    A = system.n_actions
    cand_parent = np.repeat(live, A)
    cand_act = np.tile(np.arange(A), len(live))
    cand = step_rows(system, beam[cand_parent], cand_act)
    ok = ~failed(system, cand)
    cand_parent, cand_act, cand = cand_parent[ok], cand_act[ok], cand[ok]
    cand_owner = owner[cand_parent]
    if not len(cand):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), cand, cand_owner
    order = np.lexsort((score(cand), cand_owner))
    rank = np.empty(len(order), np.int64)
    sorted_owner = cand_owner[order]
    starts_of = np.searchsorted(sorted_owner, sorted_owner, side="left")
    rank[order] = np.arange(len(order)) - starts_of
    sel = np.flatnonzero(rank < width)
    return cand_parent[sel], cand_act[sel], cand[sel], cand_owner[sel]


def _complete_with_invariant(system, starts, out, done_at, horizon: int, invariant) -> None:
    """Paths that entered the invariant set before the horizon, completed in place with the set's actions."""
    idx = np.flatnonzero((done_at >= 0) & (done_at < horizon))
    if not len(idx):
        return
    s = np.array(starts[idx], dtype=np.float64)
    for t in range(horizon):
        pre = t < done_at[idx]
        a = np.where(pre, out[idx, t], 0).astype(np.int64)
        post = ~pre
        if post.any():
            a[post] = invariant.action(s[post])
        out[idx, t] = a
        s = step_rows(system, s, a)


def beam_search(system, starts: np.ndarray, horizon: int, width: int, score, invariant=None, *,
                deadline: float = float("inf")):
    """Beam search for witnesses from each start (vectorised over starts).

    ``score(states [M, d]) -> [M]`` ranks states (lower is better). A path that enters ``invariant`` is completed
    with the set's actions. Returns ``(actions [N, horizon] int16, reached [N])``: ``reached`` is the step at which
    the path entered the invariant set, ``horizon`` if it survived every step without, −1 if no path was found
    (also for every start whose search was still running at ``deadline``, a ``time.perf_counter`` time).
    """
    n = len(starts)
    out = np.full((n, horizon), -1, np.int16)
    beam = np.array(starts, dtype=np.float64)
    owner = np.arange(n)
    parents, acts = [], []
    done_at = np.full(n, -1)  # depth at which a start's path reached the set (or the horizon)
    hit_node = np.full(n, -1)
    for depth in range(horizon):
        check_interrupt()
        if time.perf_counter() > deadline:
            break
        keep = np.ones(len(beam), bool)
        if invariant is not None and len(beam):
            for j in np.flatnonzero(invariant.contains(beam)):
                if done_at[owner[j]] < 0:
                    done_at[owner[j]], hit_node[owner[j]] = depth, j
            keep = done_at[owner] < 0
        live = np.flatnonzero(keep)
        if not len(live):
            break
        par, act, beam, owner = _expand(system, beam, owner, live, width, score)
        parents.append(par)
        acts.append(act)
        if not len(beam):
            break
    if len(parents) == horizon and len(beam):  # starts whose beam survived every step: their first node
        for j in range(len(beam)):
            if done_at[owner[j]] < 0:
                done_at[owner[j]], hit_node[owner[j]] = horizon, j
    for o in np.flatnonzero(done_at >= 0):  # read the paths back through the parents
        j = int(hit_node[o])
        for k in range(int(done_at[o]) - 1, -1, -1):
            out[o, k] = acts[k][j]
            j = parents[k][j]
    if invariant is not None:
        _complete_with_invariant(system, starts, out, done_at, horizon, invariant)
    return out, done_at


def sorted_groups(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For integer rows ``key`` ``[N, k]``: ``(order, starts)``, the rows' permutation into lexicographic order
    and where each group of equal rows begins in it. The columns are packed into one int64 when their ranges
    allow (one 1-D sort), else sorted as rows (``np.lexsort``)."""
    if not len(key):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    low = key.min(axis=0)
    span = [int(a) - int(b) for a, b in zip(key.max(axis=0).tolist(), low.tolist())]  # Python integers: exact
    width = 1
    for r in span:
        width *= r + 1
    if width < 2**62:
        packed = np.zeros(len(key), np.int64)
        for c, r in enumerate(span):
            packed = packed * (r + 1) + (key[:, c] - low[c])
        order = np.argsort(packed, kind="stable")
        sk = packed[order]
        new = np.ones(len(key), bool)
        new[1:] = sk[1:] != sk[:-1]
    else:
        order = np.lexsort(key.T[::-1])
        sk = key[order]
        new = np.ones(len(key), bool)
        new[1:] = np.any(sk[1:] != sk[:-1], axis=1)
    return order, np.flatnonzero(new)


def _merge(lo, hi, owner, budget: int, scale: np.ndarray, level: int = 0):
    """Merge boxes of the same owner into hulls, on a quantisation grid of cells ``scale * 2**level`` that
    coarsens until every owner has at most ``budget`` boxes (sound: hulls contain what they replace). Returns
    the boxes, their owners and the last level merged at (the caller's next merge starts one level finer: the
    frontier's spread changes slowly, and the levels below it would each cost a sort for no merge)."""
    used = level
    while np.bincount(owner).max(initial=0) > budget:
        q = scale * 2.0**level
        with np.errstate(invalid="ignore", over="ignore"):  # unbounded boxes: any cell, the hull is still sound
            mid = np.nan_to_num((lo + hi) / (2 * q), nan=0.0, posinf=2.0**62, neginf=-(2.0**62))
            key_cells = np.floor(np.clip(mid, -(2.0**62), 2.0**62)).astype(np.int64)
        order, starts = sorted_groups(np.concatenate([owner[:, None], key_cells], axis=1))
        lo = np.minimum.reduceat(lo[order], starts, axis=0)
        hi = np.maximum.reduceat(hi[order], starts, axis=0)
        owner = owner[order][starts]
        used, level = level, level + 1
    return lo, hi, owner, used


#: relative tolerance (of the domain's width) within which a box that maps into itself counts as a fixed box
SELF_MAP_TOLERANCE = 1e-9


def refute_by_enumeration(system, starts: np.ndarray, horizon: int, budget: int, max_boxes: int = 1 << 18, *,
                          deadline: float = float("inf"), on_step=None):
    """For each start, the step by which every action sequence has failed (−1: not proven within ``horizon``, or
    not before ``deadline``, a ``time.perf_counter`` time).

    ``budget`` boxes per start are kept before merging; all starts are propagated together, at most
    ``max_boxes`` boxes in all. A start one of whose boxes (not failed) is mapped into itself by some action is
    given up on: the abstraction keeps that box for ever, so it would run to the horizon for no proof (giving up
    claims nothing, so it is sound). ``on_step(t, refuted)``, if given, is called after each step with how many
    starts are refuted so far.
    """
    low, high, _ = system.default_domain()
    scale = (np.asarray(high) - np.asarray(low)) * 1e-6  # first quantisation: a millionth of the box
    tol = (np.asarray(high) - np.asarray(low)) * SELF_MAP_TOLERANCE
    clo, chi = system.constraint_box()
    n = len(starts)
    result = np.full(n, -1, np.int32)
    lo = np.array(starts, dtype=np.float64)
    hi = lo.copy()
    owner = np.arange(n)
    per_start = max(1, min(int(budget), max_boxes // max(n, 1)))
    gave_up = np.zeros(n, bool)  # owners dropped for a fixed box: never refuted by their absence
    level = 0  # the merge's quantisation level, carried from step to step
    for t in range(1, horizon + 1):
        check_interrupt()
        if time.perf_counter() > deadline:
            break
        A = system.n_actions
        nlo, nhi, fixed = [], [], np.zeros(len(lo), bool)
        for a in range(A):
            ilo, ihi = box_image(system, lo, hi, a)
            fixed |= np.all((ilo >= lo - tol) & (ihi <= hi + tol), axis=1)
            nlo.append(ilo)
            nhi.append(ihi)
        _, ghi0 = box_margin(system, lo, hi)
        gave_up[owner[fixed & (ghi0 >= 0)]] = True
        lo = np.maximum(np.concatenate(nlo), clo)
        hi = np.minimum(np.concatenate(nhi), chi)
        owner = np.tile(owner, A)
        nonempty = np.all(lo <= hi, axis=1)
        _, ghi = box_margin(system, lo, hi)
        keep = nonempty & (ghi >= 0) & ~gave_up[owner]
        alive = np.zeros(n, bool)
        alive[owner[nonempty & (ghi >= 0)]] = True
        lo, hi, owner = lo[keep], hi[keep], owner[keep]
        newly = np.flatnonzero(~alive & (result < 0) & ~gave_up)  # every box of the start has failed: proven
        result[newly] = t
        if on_step is not None:
            on_step(t, int(np.count_nonzero(result >= 0)))
        if not len(owner):
            break
        lo, hi, owner, level = _merge(lo, hi, owner, per_start, scale, max(0, level - 1))
    return result
