"""Host-side pruning of stored vectors and points, and the export of the lower-bound vectors.

Any subset of valid lower-bound vectors (upper-bound points) is still a valid lower (upper)
bound; the vector sets kept are closed under children, so that the greedy policy of the
exported vectors earns at least their value (docs/solver.md, compact policies)."""
from __future__ import annotations

import time
from typing import Optional

import numpy as np

from avr.pomdp.bounds import Prepared
from avr.pomdp.model import AlphaVectors
from avr.pomdp.solver.config import SolverConfig
from avr.pomdp.solver.state import SolverState, host_contents


def export(prepared: Prepared, state: SolverState, config: SolverConfig = SolverConfig(),
           until: Optional[float] = None) -> AlphaVectors:
    """The lower-bound vectors as AlphaVectors over y with their owner x and action (host side).
    With config.compact_export only those best at some stored witness belief are kept (the
    creation beliefs of all stored vectors, the upper-bound points, the start nodes and each
    owner's initial belief): the value at those beliefs is unchanged.

    until: a time.perf_counter() deadline for the compaction (the anytime driver's time limit):
    owners not reached by then keep all their vectors (any superset is as valid and has the same
    values; only the policy file is larger)."""
    lv, _, la, lo, _ = export_vectors(prepared, state, config, until)
    return AlphaVectors(values=lv.astype(np.float32), action=la.astype(np.int32),
                        x=lo.astype(np.int32))


def export_vectors(prepared: Prepared, state: SolverState, config: SolverConfig,
                   until: Optional[float] = None):
    """The host contents (values, beliefs, action, owner, children) that `export` writes."""
    vec, pts = host_contents(state)
    if config.compact_export:
        starts = (np.asarray(state.start_x), np.asarray(state.start_beliefs))
        vec = prune_vectors(vec, pts, starts, np.asarray(prepared.initial_y), until)
        vec = _drop_dominated(vec, until=until)
    return vec


def _time_up(until: Optional[float]) -> bool:
    return until is not None and time.perf_counter() >= until


def _drop_dominated(vec, most: int = 4096, until: Optional[float] = None):
    """Per owner, drop vectors pointwise dominated by another (ties keep the first). A child
    that is dropped is replaced by the vector dominating it (its value is no lower anywhere), so
    a set closed under children stays closed. Owners not reached by `until` keep all."""
    lv, lb, la, lo, lc = vec
    n = len(la)
    to = np.arange(n)
    for x in np.unique(lo):
        if _time_up(until):
            break
        ids = np.nonzero(lo == x)[0]
        if len(ids) < 2 or len(ids) > most:
            continue
        v = lv[ids].astype(np.float64)
        ge = np.all(v[None, :, :] >= v[:, None, :], -1)                         # [i, j]: j >= i
        gt = np.any(v[None, :, :] > v[:, None, :], -1)
        earlier = np.tril(np.ones((len(ids), len(ids)), bool), -1)             # j < i
        np.fill_diagonal(ge, False)
        dom = ge & (gt | earlier)
        gone = np.any(dom, axis=1)
        # dominance is a strict order: some undominated vector dominates each dropped one
        by = np.argmax(dom & ~gone[None, :], axis=1)
        to[ids[gone]] = ids[by[gone]]
    keep = to == np.arange(n)
    lc = np.where(lc >= 0, to[np.maximum(lc, 0)], -1)
    return _keep_closed((lv, lb, la, lo, lc), keep)


def _close_host(keep: np.ndarray, children: np.ndarray) -> np.ndarray:
    """The smallest superset of keep [n] closed under children [n, L] (-1: none)."""
    keep = keep.copy()
    new = keep.copy()
    while new.any():
        kids = children[new]
        kids = np.unique(kids[kids >= 0])
        new = np.zeros_like(keep)
        new[kids[~keep[kids]]] = True
        keep |= new
    return keep


def _keep_closed(vec, keep: np.ndarray):
    """The rows of vec = (values, beliefs, action, owner, children) where keep (closed under
    children), children renumbered to the kept positions."""
    lc = vec[4]
    assert not np.any((lc[keep] >= 0) & ~keep[np.maximum(lc[keep], 0)]), "children not kept"
    new = np.cumsum(keep) - 1
    kids = np.where(lc[keep] >= 0, new[np.maximum(lc[keep], 0)], -1).astype(np.int32)
    return tuple(a[keep] for a in vec[:4]) + (kids,)


def prune_vectors(vec, pts, starts, initial_y: np.ndarray, until: Optional[float] = None):
    """Keep, per owner, the vectors that are best at some witness belief: the beliefs the vectors
    were created at, the owner's upper-bound points, the trial start nodes it owns
    (starts = (x [R], belief [R, Y])) and its initial belief initial_y[x] (for RockSample the
    rock prior at every robot cell: where trials pass before any check). Any subset of valid
    lower-bound vectors is still a valid lower bound; each owner keeps at least one vector.
    The kept set is then closed under children, so that the greedy policy of the vectors earns
    at least their value (docs/solver.md, compact policies). Owners not reached by the
    time.perf_counter() deadline `until` keep all their vectors."""
    lv, lb, la, lo, lc = vec
    pb, _, po = pts
    sx, sb = starts
    keep = np.zeros(len(la), bool)
    for x in np.unique(lo):
        ids = np.nonzero(lo == x)[0]
        if _time_up(until):
            keep[ids] = True
            continue
        wit = np.concatenate([lb[ids], pb[po == x], sb[sx == x], initial_y[x][None]], 0)
        best = np.argmax(wit @ lv[ids].T, axis=1)
        keep[ids[np.unique(best)]] = True
    return _keep_closed(vec, _close_host(keep, lc))


def prune_points(pts, corner: np.ndarray, block: int = 1024):
    """Drop the upper-bound points that cannot lower the sawtooth bound anywhere.

    Point i (belief p_i, value v_i, gain g_i = v_i - p_i . corner) contributes the term
    phi_i(b) g_i, phi_i(b) = min_y b(y) / p_i(y). If another point j has
    c_i + phi_j(p_i) g_j <= v_i (j's term at p_i is already as low as i's), then
    phi_j(b) >= phi_i(b) phi_j(p_i) for every b, so with g_j <= 0 j's term is below i's
    everywhere and i is redundant (lossless). Points with g_i >= 0 never help. Of mutually
    redundant points (equal terms) the earliest is kept. Any subset of points is a valid bound.
    pts = (beliefs [m, Y], values [m], owners [m])."""
    pb, pv, po = pts
    if len(pv) == 0:
        return pts
    keep = np.zeros(len(pv), bool)
    for x in np.unique(po):
        ids = np.nonzero(po == x)[0]
        p = pb[ids].astype(np.float64)                                      # [P, Y]
        gain = pv[ids] - p @ corner[x]                                       # [P]
        useful = gain < 0
        ids, p, gain = ids[useful], p[useful], gain[useful]
        n = len(ids)
        if n == 0:
            continue
        inv = np.where(p > 0, 1.0 / np.where(p > 0, p, 1.0), np.inf)        # [P, Y]
        # phi[i, j] = phi_j(p_i) = min_y p_i(y) / p_j(y) over p_j(y) > 0
        witnessed = np.zeros((n, n), bool)
        block = max(1, min(block, int(4e6 // max(n * p.shape[1], 1))))
        for s0 in range(0, n, block):
            pi = p[s0:s0 + block]                                           # [b, Y]
            phi = np.min(np.where(np.isfinite(inv)[None], pi[:, None, :] * np.where(
                np.isfinite(inv), inv, 0.0)[None], np.inf), axis=-1)          # [b, P]
            witnessed[s0:s0 + block] = phi * gain[None, :] <= gain[s0:s0 + block, None] + \
                1e-7 * np.abs(gain[s0:s0 + block, None])
        np.fill_diagonal(witnessed, False)
        mutual = witnessed & witnessed.T
        later = np.triu(np.ones((n, n), bool), 1)      # [i, j] with j > i
        # i is removed if some j witnesses it, unless j is a mutual witness that comes later.
        removed = np.any(witnessed & ~(mutual & later), axis=1)
        keep[ids[~removed]] = True
    return pb[keep], pv[keep], po[keep]


def newest_points(pts, cap: int, starts=None, corner=None):
    """Keep the newest `cap` points of each owner: the upper bound only falls over time, so old
    points are the likeliest to be superseded (any subset of points is a valid upper bound).

    starts = (x [R], beliefs [R, Y]) with corner [X, Y]: also keep, for every start node, the
    point that sets the sawtooth value there, so that the bounds at b0 never rise. (Without
    it an old point at b0, not superseded because b0 had converged, was dropped: the VPR
    planners' upper bounds at b0 rose from 54.6 to 56.2 as more rounds ran.)"""
    pb, pv, po = pts
    keep = np.zeros(len(pv), bool)
    for x in np.unique(po):
        ids = np.nonzero(po == x)[0]
        keep[ids[-cap:]] = True
    if starts is not None and len(pv):
        for x, b in zip(*starts):
            ids = np.nonzero(po == x)[0]
            if len(ids) == 0:
                continue
            q = pb[ids]
            ratio = np.where(q > 0, b[None, :] / np.where(q > 0, q, 1.0), np.inf).min(-1)
            term = ratio * (pv[ids] - q @ corner[x])
            i = int(np.argmin(term))
            if term[i] < 0:
                keep[ids[i]] = True
    return pb[keep], pv[keep], po[keep]
