"""Point-based POMDP / MOMDP solver in JAX, in the manner of SARSOP (Kurniawati, Hsu, Lee 2008).

Lower bound: alpha vectors, each owned by one observed value x (vector length Y, not X * Y).
Upper bound: fast-informed-bound corner values plus a sawtooth point set, also per x.
Sampling: batches of B forward trials from b0, guided by the bounds (action by upper bound,
(x', o) by weighted excess gap), then point-based backups of both bounds back along the trial
paths. One forward + backward round over B trials is one jitted call; the host loop between
rounds checks time and the gap at b0, reports progress, prunes and grows the buffers.

Axis glossary: A actions, X observed values, Y hidden values, K successor slots, O observations,
J distinct successor x' of one x, N alpha-vector capacity, C per-owner vector capacity,
M point capacity, P per-owner point capacity, B trials / belief points, T depth.

Flat POMDPs whose reachable beliefs always live inside one block of states (RockSample: the robot
position is never uncertain; Tag: likewise) are solved as the equivalent MOMDP found by
`observed_blocks`; the alpha vectors are mapped back to full-length flat vectors at the end.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.bounds import Prepared, blind_lower, fib_upper, merge_actions, prepare
from avr.pomdp.model import AlphaVectors, MOMDP, POMDP, ModelError, as_momdp

Array = jax.Array

# Trials per jitted round and their depth limit (static shapes; a round must stay well under a
# second on a CPU so that the timeout is honoured).
DEFAULT_TRIALS = 8
DEFAULT_DEPTH = 64
# Target gap of a trial = KAPPA * (current gap at b0), times a random factor in [KAPPA_SPREAD, 1]
# per trial so that concurrent trials stop at different depths (SARSOP/HSVI: eps gamma^-t).
KAPPA = 0.02
# Probability per step that a trial other than the first takes a random plausible action.
EXPLORE = 0.2
KAPPA_SPREAD = 0.2
# A backup is stored only if it moves the bound at its point by more than this times the value
# scale (R_max - R_min) / (1 - discount) (a few f32 ulps of the largest values).
IMPROVE_RTOL = 1e-8
# Initial capacities (grown by doubling) and the fill ratio that triggers pruning / growth.
INIT_VECTORS = 2048
INIT_POINTS = 4096
# Buffers start as large as this many bytes allow (up to MAX_*): a round costs what is stored,
# not what is allocated, while growing a buffer recompiles the round (seconds on a CPU).
BUFFER_BYTES = 1 << 28
MAX_VECTORS = 1 << 15
MAX_POINTS = 1 << 16
# Rows per step of the chunked loops over stored vectors / points (capacities are multiples).
CHUNK = 32
FILL_RATIO = 0.75
# Upper-bound points are capped (OWNER_POINTS per owner) whenever the number of vectors or
# points has grown PRUNE_GROWTH-fold since the last time (and exceeds PRUNE_MIN): a backup's
# cost is linear in the number of stored points. Vectors are pruned only when their buffer fills.
PRUNE_GROWTH = 1.5
PRUNE_MIN = 64
# A backup evaluates the sawtooth upper bound at its SAW_ROWS most probable successors (x', o)
# only, and the cheaper corner interpolation at the others (Hallway: 32 of 105 rows).
SAW_ROWS = 32
# ... unless the rows grouped by owner (`bounds._owner_tiers`) number at most TIER_SAW_ROWS:
# then the sawtooth runs at every row, reading each owner's points once (RockSample: 24 + 5).
TIER_SAW_ROWS = 64
# Upper-bound points kept per owner when pruning (0: no limit): OWNER_POINTS, but no more than
# OWNER_POINT_ENTRIES / Y (at least OWNER_POINTS_MIN), since a sawtooth row costs points x Y.
# RockSample_7_8.pomdpx (Y = 256): 256 points a owner gave 10 rounds in 60 s and 20.36-20.82;
# 64 gave 15 rounds and 21.04.
OWNER_POINTS = 256
OWNER_POINT_ENTRIES = 1 << 14
OWNER_POINTS_MIN = 32


def _owner_points(y_n: int) -> int:
    if not OWNER_POINTS:
        return 0
    return int(min(OWNER_POINTS, max(OWNER_POINTS_MIN, OWNER_POINT_ENTRIES // max(y_n, 1))))
# A flat POMDP is solved as the MOMDP of its observed blocks when the largest block is at least
# this many times smaller than the state space.
BLOCK_GAIN = 4


@struct.dataclass
class Bounds:
    """Solver state: the lower-bound alpha vectors and the upper-bound point set, per owner x."""
    lv: Array        # [N, Y] alpha vector values
    lb: Array        # [N, Y] belief each vector was created at (its pruning witness)
    la: Array        # [N] int32 action
    lown: Array      # [N] int32 owner x
    ln: Array        # [] int32 used vectors
    lidx: Array      # [X, C] int32 positions in lv of the vectors owned by x
    lcnt: Array      # [X] int32
    pb: Array        # [M, Y] normalised belief of each upper-bound point
    pv: Array        # [M] upper bound there
    pc: Array        # [M] pb . corner[owner]
    pq: Array        # [M, Y] 1 / pb where pb > 0, else 0   (sawtooth ratio without a select:
    pz: Array        # [M, Y] 0 where pb > 0, else +inf      min_y b(y) pq(y) + pz(y))
    pown: Array      # [M] int32
    pn: Array        # [] int32
    pidx: Array      # [X, P] int32
    pcnt: Array      # [X] int32
    corner: Array    # [X, Y] upper bound at the corner beliefs (FIB)
    overflow: Array  # [] bool: some insertion was dropped for lack of room


@dataclass(frozen=True)
class SolveResult:
    alphas: AlphaVectors
    lower: float
    upper: float
    time_s: float
    num_alpha: int
    history: list = field(default_factory=list)


# ----------------------------------------------------------------------------------------------
# Bound evaluation over the used part of the buffers, in chunks of CHUNK rows: the cost follows
# the number of stored vectors / points, not the buffer capacity, so buffers can be allocated
# generously (no recompilation while they fill).

def _owner_rows(idx_table: Array, cnt: Array, owners: Array, total: Array, single_x: bool):
    """(index table, owners) for `_chunk_ids`, and the item count of each owner [J] int32."""
    if single_x:
        return None, jnp.broadcast_to(total, owners.shape)
    return (idx_table, owners), cnt[owners]


def _chunk_ids(idx, start, size=CHUNK):
    """Buffer rows start .. start + size - 1 of each owner -> [J, size] (or [size] flat).
    Only the chunk is gathered, so per-owner capacities cost nothing until they are used."""
    if idx is None:
        return start + jnp.arange(size)
    table, owners = idx
    return table[owners[:, None], start + jnp.arange(size)[None, :]]


def _point_chunk(y_n: int) -> int:
    """Points per sawtooth chunk: fewer for long beliefs, whose chunk is a [R, CH, Y] array and
    whose owners often hold only a few points (RockSample_11_11, Y = 2048: 4)."""
    ch = CHUNK
    while ch > 4 and ch * y_n > 8192:
        ch //= 2
    return ch


def _lower_best(st: Bounds, owners: Array, rows: Array, row_owner: Array, single_x: bool):
    """Best lower-bound vector of each row's owner. owners [J] (x values), rows [R, Y]
    (unnormalised), row_owner [R] in [0, J) -> value [R] (-inf if the owner has no vector),
    index [R] into st.lv.

    Each chunk gathers CHUNK vectors per owner (not per row: many rows share an owner) and
    scores all rows against all of them in one matrix product, then keeps each row's owner."""
    idx, cnt = _owner_rows(st.lidx, st.lcnt, owners, st.ln, single_x)
    n_chunks = (jnp.max(cnt) + CHUNK - 1) // CHUNK
    r_n = rows.shape[0]
    cnt_r = cnt[row_owner]                                                     # [R]

    def body(i, carry):
        best, arg = carry
        start = i * CHUNK
        pos = jnp.arange(CHUNK) + start
        if single_x:
            vals = jax.lax.dynamic_slice_in_dim(st.lv, start, CHUNK, axis=0)     # [CH, Y]
            s = rows @ vals.T                                                  # [R, CH]
            ids = jnp.broadcast_to(pos, (r_n, CHUNK))
        else:
            ids_j = _chunk_ids(idx, start, CHUNK)                              # [J, CH]
            s_all = jnp.einsum("ry,jcy->rjc", rows, st.lv[ids_j])              # [R, J, CH]
            s = jnp.take_along_axis(s_all, row_owner[:, None, None], axis=1)[:, 0]
            ids = ids_j[row_owner]                                             # [R, CH]
        s = jnp.where(pos[None] < cnt_r[:, None], s, -jnp.inf)
        k = jnp.argmax(s, axis=-1)                                             # [R]
        m = jnp.take_along_axis(s, k[:, None], -1)[:, 0]
        upd = m > best
        return jnp.where(upd, m, best), jnp.where(upd, jnp.take_along_axis(ids, k[:, None], -1)[:, 0], arg)

    init = (jnp.full((r_n,), -jnp.inf, rows.dtype), jnp.zeros((r_n,), jnp.int32))
    return jax.lax.fori_loop(0, n_chunks, body, init)


def _lower_tiers(st: Bounds, owners: Array, rows: Array, tiers):
    """`_lower_best` with the rows grouped by owner (`bounds._owner_tiers`): each chunk of an
    owner's vectors is read once and scored against that owner's rows only, not all rows.

    owners [J'] (x values), rows [R', Y] (the last row is the zero pad row), tiers: per tier
    size G, (owner positions [n], row indices [n, G]) -> value [R'], index [R'] into st.lv."""
    idx, cnt = _owner_rows(st.lidx, st.lcnt, owners, st.ln, False)
    n_chunks = (jnp.max(cnt) + CHUNK - 1) // CHUNK
    parts = [(rows[r_ix], o_ix, cnt[o_ix]) for o_ix, r_ix in tiers]            # [n, G, Y], [n], [n]

    def body(i, carry):
        start = i * CHUNK
        pos = jnp.arange(CHUNK) + start
        ids_j = _chunk_ids(idx, start, CHUNK)                                  # [J', CH]
        out = []
        for (tr, o_ix, c_ix), (best, arg) in zip(parts, carry):
            ids = ids_j[o_ix]                                                  # [n, CH]
            s = jnp.einsum("ngy,ncy->ngc", tr, st.lv[ids])                     # [n, G, CH]
            s = jnp.where((pos[None] < c_ix[:, None])[:, None, :], s, -jnp.inf)
            k = jnp.argmax(s, axis=-1)                                         # [n, G]
            m = jnp.take_along_axis(s, k[..., None], -1)[..., 0]
            upd = m > best
            out.append((jnp.where(upd, m, best), jnp.where(upd, jnp.take_along_axis(ids, k, -1), arg)))
        return out

    init = [(jnp.full(r_ix.shape, -jnp.inf, rows.dtype), jnp.zeros(r_ix.shape, jnp.int32))
            for _, r_ix in tiers]
    res = jax.lax.fori_loop(0, n_chunks, body, init)
    r_n = rows.shape[0]
    return (_untier(tiers, [b for b, _ in res], r_n, -jnp.inf, rows.dtype),
            _untier(tiers, [a for _, a in res], r_n, 0, jnp.int32))


def _upper_saw_tiers(st: Bounds, owners: Array, rows: Array, tiers):
    """`_upper_saw` with the rows grouped by owner: owners [J'], rows [R', Y] -> [R']."""
    idx, cnt = _owner_rows(st.pidx, st.pcnt, owners, st.pn, False)
    ch = _point_chunk(rows.shape[-1])
    n_chunks = (jnp.max(cnt) + ch - 1) // ch
    parts = [(rows[r_ix], o_ix, cnt[o_ix]) for o_ix, r_ix in tiers]

    def body(i, carry):
        start = i * ch
        pos = jnp.arange(ch) + start
        ids_j = _chunk_ids(idx, start, ch)                                     # [J', CH]
        out = []
        for (tr, o_ix, c_ix), low in zip(parts, carry):
            ids = ids_j[o_ix]                                                  # [n, CH]
            ratio = jnp.min(tr[:, :, None, :] * st.pq[ids][:, None] + st.pz[ids][:, None],
                            axis=-1)                                           # [n, G, CH]
            gain = (st.pv[ids] - st.pc[ids])[:, None, :]                       # [n, 1, CH]
            ok = (pos[None] < c_ix[:, None])[:, None, :]
            term = jnp.where(ok & jnp.isfinite(ratio), ratio * gain, 0.0)
            out.append(jnp.minimum(low, jnp.min(term, axis=-1)))
        return out

    init = [jnp.zeros(r_ix.shape, rows.dtype) for _, r_ix in tiers]
    low = jax.lax.fori_loop(0, n_chunks, body, init)
    return _untier(tiers, low, rows.shape[0], 0.0, rows.dtype)


def _untier(tiers, per_tier, size: int, fill, dtype):
    """Per-tier results ([n, G] each) back in row order -> [size]; rows in no tier get `fill`
    (the pad row, written by every padding slot, is never read)."""
    r_all = jnp.concatenate([r_ix.reshape(-1) for _, r_ix in tiers])
    return jnp.full((size,), fill, dtype).at[r_all].set(
        jnp.concatenate([v.reshape(-1) for v in per_tier]))


def _upper_saw(st: Bounds, owners: Array, rows: Array, row_owner: Array, single_x: bool):
    """Sawtooth upper bound (Hauskrecht 2000) of each row's owner at the unnormalised row.

    owners [J], rows [R, Y], row_owner [R] in [0, J) -> [R]. Homogeneous of degree 1 in the row:
    UB(b) = b . corner + min(0, min_i phi_i (v_i - p_i . corner)), phi_i = min_{p_i(y) > 0} b(y) / p_i(y).
    """
    idx, cnt = _owner_rows(st.pidx, st.pcnt, owners, st.pn, single_x)
    ch = _point_chunk(rows.shape[-1])
    n_chunks = (jnp.max(cnt) + ch - 1) // ch
    cnt_r = cnt[row_owner]
    base = jnp.sum(rows * st.corner[owners][row_owner], -1)                    # [R]

    def body(i, low):
        start = i * ch
        pos = jnp.arange(ch) + start
        if single_x:
            sl = lambda a: jax.lax.dynamic_slice_in_dim(a, start, ch, axis=0)
            pq, pz, gain = sl(st.pq)[None], sl(st.pz)[None], (sl(st.pv) - sl(st.pc))[None]
        else:   # gather per owner, then pick each row's owner from the small chunk
            ids_j = _chunk_ids(idx, start, ch)                                 # [J, CH]
            pq, pz = st.pq[ids_j][row_owner], st.pz[ids_j][row_owner]          # [R, CH, Y]
            gain = (st.pv[ids_j] - st.pc[ids_j])[row_owner]                    # [R, CH]
        ratio = jnp.min(rows[:, None, :] * pq + pz, axis=-1)                   # [R, CH]
        ok = pos[None] < cnt_r[:, None]
        # Dropping a point only loosens the bound, so non-finite terms are skipped, not kept.
        term = jnp.where(ok & jnp.isfinite(ratio), ratio * gain, 0.0)
        return jnp.minimum(low, jnp.min(term, axis=-1))

    low = jax.lax.fori_loop(0, n_chunks, body, jnp.zeros(base.shape, rows.dtype))
    return base + low


# ----------------------------------------------------------------------------------------------
# The backup kernel at one belief point.

def _backup_point(pm: Prepared, st: Bounds, x: Array, belief: Array, single_x: bool):
    """Bellman backup of both bounds at (x, belief [Y]); also the successor data for sampling.

    Successors are the L live (x', o) pairs of each action (`Prepared.live_x`), so a backup
    scores A * L rows, not A * J * O: row (a, l) is the unnormalised belief
    tau[a, l, y'] = p(x'_l, o_l, y' | x, b, a), owned by x'_l.
    """
    a_n, _, y_n, k_n, o_n, _ = pm.shape
    l_n = pm.live_n
    gamma = pm.discount
    l_ix = jnp.arange(l_n)[None, None, None, :]
    if pm.dense:   # X = 1, L = O: tau[a, o, y'] = sum_y b(y) T[a, y, y'] O[a, y', o]
        pred = jnp.einsum("y,ayz->az", belief, pm.dense_t)                  # [A, Y']
        tau = (pred[:, :, None] * pm.dense_o).transpose(0, 2, 1)             # [A, L, Y']
    else:          # static-y actions: elementwise; the others: a scatter over their slots
        parts = []
        if pm.static_a:
            parts.append(belief[None, None, :] * pm.pl_rows[:, x])            # [S, L, Y]
        if pm.other_a:
            oa = np.asarray(pm.other_a)
            n_a = len(oa)
            pl = pm.prob_live[oa, x]                                        # [N, Y, K, L]
            ny = pm.next_y[oa, x]                                           # [N, Y, K]
            w = belief[None, :, None, None] * pl                            # [N, Y, K, L]
            flat = (jnp.arange(n_a)[:, None, None, None] * l_n + l_ix) * y_n + ny[..., None]
            t_n = jnp.zeros(n_a * l_n * y_n, belief.dtype).at[flat.reshape(-1)].add(w.reshape(-1))
            parts.append(t_n.reshape(n_a, l_n, y_n))
        tau = merge_actions(pm, parts)   # [A, L, Y]
    psucc = tau.sum(-1)                                                     # [A, L]
    live = psucc > 0
    r_n = a_n * l_n
    rows = tau.reshape(r_n, y_n)
    # The node's own belief rides along as one more row (one chunk loop per bound, not two).
    rows_all = jnp.concatenate([rows, belief[None]], axis=0)                 # [R+1, Y]
    if single_x:   # one owner
        own_all, row_own = jnp.zeros(1, jnp.int32), jnp.zeros(r_n + 1, jnp.int32)
    else:          # the J successors of x, then x itself for the node's row
        own_all = jnp.concatenate([pm.succ[x], x[None]])                     # [J+1]
        row_own = jnp.concatenate([pm.live_j[x].reshape(-1),
                                   jnp.asarray([pm.succ.shape[1]], jnp.int32)])   # [R+1]

    tiered = not single_x and len(pm.tier_rows) > 0
    if tiered:
        tiers = [(o[x], r[x]) for o, r in zip(pm.tier_owner, pm.tier_rows)]
        rows_pad = jnp.concatenate([rows_all, jnp.zeros((1, y_n), rows.dtype)], axis=0)  # [R+2, Y]
        t_rows = sum(int(r.shape[-1]) * int(r.shape[-2]) for _, r in tiers)

    # Lower bound: best vector of owner x'_l for each successor.
    if tiered:
        lo_all, idx_all = _lower_tiers(st, own_all, rows_pad, tiers)
        lo_val, lb_here, lo_idx = lo_all[:r_n], lo_all[r_n], idx_all[:r_n]
    else:
        lo_all, idx_all = _lower_best(st, own_all, rows_all, row_own, single_x)
        lo_val, lb_here = lo_all[:r_n], lo_all[r_n]
        lo_idx = idx_all[:r_n]
    lo_succ = jnp.where(live, lo_val.reshape(a_n, l_n), 0.0)
    lo_idx = lo_idx.reshape(a_n, l_n)
    chosen = st.lv[lo_idx]                                                  # [A, L, Y]
    reward = pm.reward[:, x]                                                # [A, Y]
    if pm.dense:   # g[a, y] = R + gamma sum_y' T[a, y, y'] sum_o O[a, y', o] chosen[a, o, y']
        back = jnp.einsum("azo,aoz->az", pm.dense_o, chosen)                # [A, Y']
        g = reward + gamma * jnp.einsum("ayz,az->ay", pm.dense_t, back)     # [A, Y]
    else:
        parts = []
        if pm.static_a:    # sum_l p(x'_l, o_l | x, y, a) chosen[a, l, y]
            w = pm.pl_rows[:, x] * (chosen[np.asarray(pm.static_a)] if pm.other_a else chosen)
            parts.append(jax.lax.fori_loop(1, l_n, lambda l, acc: acc + w[:, l], w[:, 0]))
        if pm.other_a:
            n_ix = jnp.arange(len(pm.other_a))[:, None, None, None]
            nxt = chosen[oa][n_ix, l_ix, ny[..., None]]                      # [N, Y, K, L]
            parts.append(jnp.sum(pl * nxt, axis=(-2, -1)))                  # [N, Y]
        back = merge_actions(pm, parts)  # [A, Y]
        g = reward + gamma * back
    rb = reward @ belief                                                    # [A]
    q_low = rb + gamma * lo_succ.sum(axis=-1)
    a_low = jnp.argmax(q_low)

    # Upper bound: sawtooth at the SAW_ROWS heaviest successors (and the node itself), the
    # corner interpolation b . corner (itself a valid upper bound, the sawtooth only lowers it)
    # at the others, so that a backup's sawtooth cost does not scale with A * L.
    corner_val = jnp.sum(rows * st.corner[own_all][row_own[:r_n]], -1)      # [R]
    if tiered and t_rows <= TIER_SAW_ROWS:
        saw = _upper_saw_tiers(st, own_all, rows_pad, tiers)                 # [R+2]
        ub_val = corner_val + saw[:r_n]
        ub_here = belief @ st.corner[x] + saw[r_n]
    elif SAW_ROWS < r_n:
        _, top = jax.lax.top_k(psucc.reshape(-1), SAW_ROWS)                 # [S]
        sel = jnp.concatenate([top, jnp.asarray([r_n], top.dtype)])         # [S+1] (+ node)
        saw = _upper_saw(st, own_all, rows_all[sel], row_own[sel], single_x)
        ub_val = corner_val.at[top].set(saw[:-1])
        ub_here = saw[-1]
    else:
        saw = _upper_saw(st, own_all, rows_all, row_own, single_x)
        ub_val, ub_here = saw[:r_n], saw[r_n]
    ub_succ = jnp.where(live, ub_val.reshape(a_n, l_n), 0.0)
    q_up = rb + gamma * ub_succ.sum(axis=-1)
    return dict(tau=tau, psucc=psucc, lo_succ=lo_succ, ub_succ=ub_succ, q_low=q_low, q_up=q_up,
                new_vec=g[a_low], new_act=a_low.astype(jnp.int32), new_low=q_low[a_low],
                new_up=jnp.max(q_up), lb_here=lb_here, ub_here=ub_here)


# ----------------------------------------------------------------------------------------------
# Insertion into the per-owner buffers (functional, fixed shapes, drops on overflow).

def _append_slots(count_total, cap_total, cnt, cap_owner, owner, ok):
    """Positions for a batch of new items. owner, ok [B] -> pos [B], slot [B], written [B]."""
    bsz = owner.shape[0]
    earlier = jnp.tril(jnp.ones((bsz, bsz), bool), -1)
    rank = jnp.sum(earlier & (owner[None, :] == owner[:, None]) & ok[None, :], axis=1)
    slot = cnt[owner] + rank
    ok_slot = ok & (slot < cap_owner)
    pos = count_total + jnp.cumsum(ok_slot) - 1
    written = ok_slot & (pos < cap_total)
    return pos, slot, written


def _dedupe(x, beliefs, ok):
    """Drop points that repeat an earlier point of the batch (all trials share the root)."""
    bsz = x.shape[0]
    same = (x[:, None] == x[None, :]) & (
        jnp.max(jnp.abs(beliefs[:, None, :] - beliefs[None, :, :]), -1) < 1e-7)
    earlier = jnp.tril(jnp.ones((bsz, bsz), bool), -1)
    return ok & ~jnp.any(same & earlier & ok[None, :], axis=1)


def _insert_vectors(st: Bounds, vec, belief, act, owner, ok):
    n_cap, c_cap = st.lv.shape[0], st.lidx.shape[1]
    if st.lidx.shape[0] == 1:   # X = 1: the flat buffer is the owner's list (lidx unused)
        c_cap = n_cap
    # Never store a non-finite vector or one made at an empty belief (it would poison the bound).
    ok = ok & jnp.all(jnp.isfinite(vec), -1) & (belief.sum(-1) > 1e-20)
    pos, slot, written = _append_slots(st.ln, n_cap, st.lcnt, c_cap, owner, ok)
    tgt = jnp.where(written, pos, n_cap)                                   # out of range: dropped
    lv = st.lv.at[tgt].set(vec, mode="drop")
    lb = st.lb.at[tgt].set(belief, mode="drop")
    la = st.la.at[tgt].set(act, mode="drop")
    lown = st.lown.at[tgt].set(owner, mode="drop")
    lidx = st.lidx.at[jnp.where(written, owner, st.lidx.shape[0]), slot].set(pos, mode="drop")
    lcnt = st.lcnt.at[owner].add(written.astype(jnp.int32))
    return st.replace(lv=lv, lb=lb, la=la, lown=lown, lidx=lidx, lcnt=lcnt,
                      ln=st.ln + jnp.sum(written).astype(jnp.int32),
                      overflow=st.overflow | jnp.any(ok & ~written))


def _inv_part(p):
    return jnp.where(p > 0, 1.0 / jnp.where(p > 0, p, 1.0), 0.0)


def _inf_part(p):
    return jnp.where(p > 0, 0.0, jnp.inf).astype(p.dtype)


def _insert_points(st: Bounds, belief, value, owner, ok):
    m_cap, p_cap = st.pb.shape[0], st.pidx.shape[1]
    if st.pidx.shape[0] == 1:
        p_cap = m_cap
    # A point needs positive mass and a finite value: an empty point's sawtooth ratio is inf.
    ok = ok & jnp.isfinite(value) & (belief.sum(-1) > 1e-20)
    pos, slot, written = _append_slots(st.pn, m_cap, st.pcnt, p_cap, owner, ok)
    tgt = jnp.where(written, pos, m_cap)
    norm = belief / jnp.maximum(belief.sum(-1, keepdims=True), 1e-30)
    pc = jnp.sum(norm * st.corner[owner], -1)
    return st.replace(
        pb=st.pb.at[tgt].set(norm, mode="drop"), pv=st.pv.at[tgt].set(value, mode="drop"),
        pq=st.pq.at[tgt].set(_inv_part(norm), mode="drop"),
        pz=st.pz.at[tgt].set(_inf_part(norm), mode="drop"),
        pc=st.pc.at[tgt].set(pc, mode="drop"), pown=st.pown.at[tgt].set(owner, mode="drop"),
        pidx=st.pidx.at[jnp.where(written, owner, st.pidx.shape[0]), slot].set(pos, mode="drop"),
        pcnt=st.pcnt.at[owner].add(written.astype(jnp.int32)),
        pn=st.pn + jnp.sum(written).astype(jnp.int32),
        overflow=st.overflow | jnp.any(ok & ~written))


def _backup_batch(pm: Prepared, st: Bounds, x, beliefs, valid, tol, single_x):
    """Back up B points and store the improvements. x [B], beliefs [B, Y], valid [B]."""
    out = jax.vmap(lambda xx, bb: _backup_point(pm, st, xx, bb, single_x))(x, beliefs)
    valid = _dedupe(x, beliefs, valid)
    ok_low = valid & (out["new_low"] > out["lb_here"] + tol)
    ok_up = valid & (out["new_up"] < out["ub_here"] - tol)
    st = _insert_vectors(st, out["new_vec"], beliefs, out["new_act"], x, ok_low)
    st = _insert_points(st, beliefs, out["new_up"], x, ok_up)
    return st, out


# ----------------------------------------------------------------------------------------------
# One round: B forward trials from the roots, then backups along the paths in reverse.

@partial(jax.jit, static_argnames=("trials", "depth", "single_x"), donate_argnames=("st",))
def _round(pm: Prepared, st: Bounds, key: Array, start_p: Array, start_x: Array,
           start_b: Array, eps: Array, tol: Array, *, trials: int, depth: int, single_x: bool):
    """B forward trials, then backups along their paths deepest first.

    Trial roots are drawn from R start nodes (start_x [R], start_b [R, Y]) with probabilities
    proportional to start_p [R]: the (x, initial_y[x]) of b0, or for a root-split flat problem
    the successors (x', tau) of b0.

    One while_loop runs both phases so that the backup kernel is traced (and compiled) once:
    steps 0..t_end-1 walk forward, the following t_end steps back up path[t_end-1 .. 0].
    """
    a_n, x_n, y_n, k_n, o_n, j_n = pm.shape
    gamma = pm.discount
    key, k_root, k_eps = jax.random.split(key, 3)
    i0 = jax.random.categorical(k_root, jnp.log(start_p), shape=(trials,))
    x0, b0 = start_x[i0].astype(jnp.int32), start_b[i0]
    eps_t = eps * jax.random.uniform(k_eps, (trials,), minval=KAPPA_SPREAD, maxval=1.0)
    rows = jnp.arange(trials)

    def cond(c):
        return c["phase"] < 2

    def body(c):
        fwd = c["phase"] == 0
        t = jnp.where(fwd, c["t"], c["t"] - 1)
        t_safe = jnp.clip(t, 0, depth - 1)
        xin = jnp.where(fwd, c["x"], c["px"][t_safe])
        bin_ = jnp.where(fwd, c["b"], c["pb"][t_safe])
        vin = jnp.where(fwd, c["active"], c["pv"][t_safe])
        st = c["st"]
        out = jax.vmap(lambda xx, bb: _backup_point(pm, st, xx, bb, single_x))(xin, bin_)

        # Backward phase: store the improved bounds (nothing is stored on the way down).
        ok = _dedupe(xin, bin_, vin & ~fwd)
        st = _insert_vectors(st, out["new_vec"], bin_, out["new_act"], xin,
                             ok & (out["new_low"] > out["lb_here"] + tol))
        st = _insert_points(st, bin_, out["new_up"], xin, ok & (out["new_up"] < out["ub_here"] - tol))

        # Forward phase: record the node and choose the successor.
        key, k_a, k_o = jax.random.split(c["key"], 3)
        thresh = eps_t * gamma ** (-t_safe.astype(bin_.dtype))               # [B]
        gap = out["ub_here"] - out["lb_here"]
        q_up = out["q_up"] + 1e-6 * tol * jax.random.uniform(k_a, out["q_up"].shape)
        act = jnp.argmax(q_up, axis=-1)                                     # [B]
        if EXPLORE > 0:
            # Parallel trials from one root would retrace one path: trials 1.. sometimes take
            # another action that may still be optimal (upper Q >= best lower Q). Trial 0 stays
            # upper-bound greedy; the bounds are valid whatever the sampling.
            k_x, k_r = jax.random.split(jax.random.fold_in(k_a, 1))
            plausible = out["q_up"] >= jnp.max(out["q_low"], axis=-1, keepdims=True)
            other = jax.random.categorical(k_r, jnp.where(plausible, 0.0, -jnp.inf), axis=-1)
            explore = (rows > 0) & (jax.random.uniform(k_x, (trials,)) < EXPLORE) & \
                jnp.any(plausible, axis=-1)
            act = jnp.where(explore, other, act)
        sel = lambda arr: jnp.take_along_axis(arr, act[:, None, None], axis=1)[:, 0]   # [B, L]
        excess = (sel(out["ub_succ"]) - sel(out["lo_succ"])
                  - sel(out["psucc"]) * (thresh / gamma)[:, None])                # [B, L]
        excess = jnp.maximum(excess, 0.0)
        has = jnp.any(excess > 0, axis=-1)
        pick = jax.random.categorical(k_o, jnp.log(jnp.where(has[:, None], excess, 1.0)), axis=-1)
        nb = out["tau"][rows, act, pick]                                    # [B, Y]
        nb = nb / jnp.maximum(nb.sum(-1, keepdims=True), 1e-30)
        nx = pm.live_x[xin, act, pick]
        active = c["active"] & (gap > thresh) & has
        px = jnp.where(fwd, c["px"].at[t_safe].set(xin), c["px"])
        pb = jnp.where(fwd, c["pb"].at[t_safe].set(bin_), c["pb"])
        pv = jnp.where(fwd, c["pv"].at[t_safe].set(c["active"]), c["pv"])
        t_new = jnp.where(fwd, t + 1, t)
        # Switch to the backward phase when every trial has stopped or the depth limit is hit;
        # finish when the backward phase has backed up depth 0.
        go_back = fwd & ((t_new >= depth) | ~jnp.any(active))
        phase = jnp.where(go_back, 1, jnp.where(~fwd & (t <= 0), 2, c["phase"]))
        t_end = jnp.where(go_back, t_new, c["t_end"])
        return dict(phase=phase, t=t_new, t_end=t_end, x=jnp.where(fwd, nx, c["x"]),
                    b=jnp.where(fwd, nb, c["b"]), active=jnp.where(fwd, active, c["active"]),
                    px=px, pb=pb, pv=pv, key=key, st=st)

    init = dict(phase=jnp.asarray(0), t=jnp.asarray(0), t_end=jnp.asarray(0), x=x0, b=b0,
                active=jnp.ones(trials, bool), px=jnp.zeros((depth, trials), jnp.int32),
                pb=jnp.zeros((depth, trials, y_n), b0.dtype), pv=jnp.zeros((depth, trials), bool),
                key=key, st=st)
    c = jax.lax.while_loop(cond, body, init)
    return c["st"], c["t_end"]


@partial(jax.jit, static_argnames=("single_x",))
def _start_bounds(pm: Prepared, st: Bounds, xs: Array, beliefs: Array, *, single_x: bool):
    """Bounds at the nodes (xs [R], beliefs [R, Y]) -> lower [R], upper [R]."""
    def one(x, b):
        here, zero = b[None, :], jnp.zeros(1, jnp.int32)
        return (_lower_best(st, x[None], here, zero, single_x)[0][0],
                _upper_saw(st, x[None], here, zero, single_x)[0])
    return jax.vmap(one)(xs, beliefs)


# ----------------------------------------------------------------------------------------------
# Host side: buffers, pruning, growth.

def _pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 1).bit_length()


def _build_state(pm: Prepared, vectors, points, corner: np.ndarray, n_cap, c_cap, m_cap, p_cap):
    """Fresh Bounds from host lists. vectors = (values [n, Y], beliefs [n, Y], action, owner);
    points = (beliefs [m, Y], value [m], owner [m])."""
    x_n, y_n = corner.shape
    lv_h, lb_h, la_h, lo_h = vectors
    n = len(la_h)
    lv = np.zeros((n_cap, y_n), np.float32); lv[:n] = lv_h
    lb = np.zeros((n_cap, y_n), np.float32); lb[:n] = lb_h
    la = np.zeros(n_cap, np.int32); la[:n] = la_h
    lown = np.zeros(n_cap, np.int32); lown[:n] = lo_h
    lidx = np.zeros((x_n, c_cap), np.int32)
    lcnt = np.bincount(lo_h, minlength=x_n).astype(np.int32)
    order = np.argsort(lo_h, kind="stable")
    starts = np.concatenate([[0], np.cumsum(lcnt)[:-1]])
    for x in (np.nonzero(lcnt)[0] if x_n > 1 else ()):   # X = 1 reads the flat buffer
        lidx[x, :lcnt[x]] = order[starts[x]:starts[x] + lcnt[x]]
    pb_h, pv_h, po_h = points
    m = len(pv_h)
    pb = np.zeros((m_cap, y_n), np.float32); pb[:m] = pb_h
    pv = np.zeros(m_cap, np.float32); pv[:m] = pv_h
    pown = np.zeros(m_cap, np.int32); pown[:m] = po_h
    pc = np.zeros(m_cap, np.float32); pc[:m] = np.sum(pb_h * corner[po_h], -1)
    pidx = np.zeros((x_n, p_cap), np.int32)
    pcnt = np.bincount(po_h, minlength=x_n).astype(np.int32)
    order = np.argsort(po_h, kind="stable")
    starts = np.concatenate([[0], np.cumsum(pcnt)[:-1]])
    for x in (np.nonzero(pcnt)[0] if x_n > 1 else ()):
        pidx[x, :pcnt[x]] = order[starts[x]:starts[x] + pcnt[x]]
    j = jnp.asarray
    return Bounds(lv=j(lv), lb=j(lb), la=j(la), lown=j(lown), ln=j(np.int32(n)), lidx=j(lidx),
                  lcnt=j(lcnt), pb=j(pb), pv=j(pv), pc=j(pc), pq=_inv_part(j(pb)), pz=_inf_part(j(pb)),
                  pown=j(pown), pn=j(np.int32(m)),
                  pidx=j(pidx), pcnt=j(pcnt), corner=j(corner.astype(np.float32)),
                  overflow=j(False))


def _host_contents(st: Bounds):
    """The used rows of the buffers as NumPy arrays (whole buffers are copied and sliced on the
    host: slicing on the device would compile a new program for every count)."""
    n, m = int(st.ln), int(st.pn)
    h = lambda a, k: np.asarray(a)[:k]
    vec = (h(st.lv, n), h(st.lb, n), h(st.la, n), h(st.lown, n))
    pts = (h(st.pb, m), h(st.pv, m), h(st.pown, m))
    return vec, pts


def _prune_vectors(vec, pts, starts, initial_y: np.ndarray):
    """Keep, per owner, the vectors that are best at some witness belief: the beliefs the vectors
    were created at, the owner's upper-bound points, the trial start nodes it owns
    (starts = (x [R], belief [R, Y])) and its initial belief initial_y[x] (for RockSample the
    rock prior at every robot cell: where trials pass before any check). Any subset of valid
    lower-bound vectors is still a valid lower bound; each owner keeps at least one vector."""
    lv, lb, la, lo = vec
    pb, _, po = pts
    sx, sb = starts
    keep = np.zeros(len(la), bool)
    for x in np.unique(lo):
        ids = np.nonzero(lo == x)[0]
        wit = np.concatenate([lb[ids], pb[po == x], sb[sx == x], initial_y[x][None]], 0)
        best = np.argmax(wit @ lv[ids].T, axis=1)
        keep[ids[np.unique(best)]] = True
    return tuple(arr[keep] for arr in vec)


def _prune_points(pts, corner: np.ndarray, block: int = 1024):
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


def _newest_points(pts, cap: int, starts=None, corner=None):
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


def _dominance_filter(values: np.ndarray) -> np.ndarray:
    """Mask of vectors not pointwise dominated by another (ties keep the first). [n, Y] -> [n]."""
    n = len(values)
    keep = np.ones(n, bool)
    for i in range(n):
        for j in range(n):
            if i != j and keep[j] and np.all(values[j] >= values[i]) and (
                    np.any(values[j] > values[i]) or j < i):
                keep[i] = False
                break
    return keep


# ----------------------------------------------------------------------------------------------
# Flat POMDPs with hidden determinism: find blocks that always contain the belief's support.

def observed_blocks(model: POMDP, seeds=None):
    """Finest partition of the states such that the support of every reachable belief lies in
    one block: each seed (default: b0's support) is inside one block, and for each block,
    action and observation all successors with positive probability lie in one block. Returns
    block [S] int32, index [S] int32 (position inside the block) and the block sizes."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ns = np.asarray(model.next_state)
    p = np.asarray(model.next_prob)
    obs = np.asarray(model.observation)
    a_n, s_n, k_n = p.shape
    o_n = obs.shape[-1]
    a_ix = np.broadcast_to(np.arange(a_n)[:, None, None, None], (a_n, s_n, k_n, o_n))
    s_ix = np.broadcast_to(np.arange(s_n)[None, :, None, None], a_ix.shape)
    o_ix = np.broadcast_to(np.arange(o_n)[None, None, None, :], a_ix.shape)
    succ = np.broadcast_to(ns[..., None], a_ix.shape)
    live = (p[..., None] > 0) & (obs[a_ix, succ, o_ix] > 0)
    a_l, s_l, o_l, n_l = a_ix[live], s_ix[live], o_ix[live], succ[live]
    if seeds is None:
        seeds = [np.nonzero(np.asarray(model.initial_belief) > 0)[0]]
    label = np.arange(s_n)
    for seed in seeds:           # union the seeds (they may overlap) before the closure
        seed = np.asarray(seed)
        if len(seed):
            label[np.isin(label, label[seed])] = label[seed].min()
    n_comp = None
    while True:
        # Group successors by (block of s, a, o); join each successor to its group's first.
        key = (label[s_l] * a_n + a_l) * o_n + o_l
        order = np.lexsort((n_l, key))
        k_sorted, n_sorted = key[order], n_l[order]
        start = np.r_[True, k_sorted[1:] != k_sorted[:-1]]
        head = n_sorted[np.maximum.accumulate(np.where(start, np.arange(len(start)), 0))]
        # Edges: each state to its block's representative (the current partition), and each
        # successor to the first successor of its (block, a, o) group. Nodes are states only.
        _, rep_idx, inv = np.unique(label, return_index=True, return_inverse=True)
        rows = np.concatenate([np.arange(s_n), n_sorted])
        cols = np.concatenate([rep_idx[inv.reshape(-1)], head])
        g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(s_n, s_n))
        count, comp = connected_components(g, directed=False)
        label = comp
        if count == n_comp:
            break
        n_comp = count
    sizes = np.bincount(label)
    index = np.zeros(s_n, np.int64)
    order = np.argsort(label, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    index[order] = np.arange(s_n) - np.repeat(starts, sizes)
    return label.astype(np.int32), index.astype(np.int32), sizes


def blocks_to_momdp(model: POMDP, block: np.ndarray, index: np.ndarray, sizes) -> MOMDP:
    """The flat POMDP as a MOMDP with x = block, y = position inside the block. Blocks smaller
    than the largest are padded with unreachable self-looping states (reward 0, zero belief)."""
    ns = np.asarray(model.next_state)
    p = np.asarray(model.next_prob, np.float32)
    obs = np.asarray(model.observation, np.float32)
    rew = np.asarray(model.reward, np.float32)
    a_n, s_n, k_n = p.shape
    o_n = obs.shape[-1]
    x_n, y_n = len(sizes), int(np.max(sizes))
    nx = np.broadcast_to(np.arange(x_n)[None, :, None, None], (a_n, x_n, y_n, k_n)).copy()
    ny = np.broadcast_to(np.arange(y_n)[None, None, :, None], (a_n, x_n, y_n, k_n)).copy()
    npb = np.zeros((a_n, x_n, y_n, k_n), np.float32)
    npb[..., 0] = 1.0
    ob = np.zeros((a_n, x_n, y_n, o_n), np.float32)
    ob[..., 0] = 1.0
    rw = np.zeros((a_n, x_n, y_n), np.float32)
    nx[:, block, index] = block[ns]
    ny[:, block, index] = index[ns]
    npb[:, block, index] = p
    ob[:, block, index] = obs
    rw[:, block, index] = rew
    b0 = np.asarray(model.initial_belief, np.float32)
    init_x = np.bincount(block, weights=b0, minlength=x_n).astype(np.float32)
    init_y = np.zeros((x_n, y_n), np.float32)
    init_y[block, index] = b0
    init_y = init_y / np.maximum(init_y.sum(1, keepdims=True), 1e-30)
    return MOMDP(next_x=nx.astype(np.int32), next_y=ny.astype(np.int32), next_prob=npb,
                 observation=ob, reward=rw, initial_x=init_x / init_x.sum(), initial_y=init_y,
                 discount=model.discount, action_names=model.action_names,
                 observation_names=model.observation_names)


# ----------------------------------------------------------------------------------------------
# The solver.

def _initial_vectors(pm: Prepared, blind: np.ndarray, initial_y: np.ndarray):
    """Blind-policy vectors per owner x, without the pointwise-dominated ones."""
    a_n, x_n, y_n = blind.shape
    vals, acts, owners = [], [], []
    for x in range(x_n):
        keep = _dominance_filter(blind[:, x]) if a_n <= 64 else np.ones(a_n, bool)
        for a in np.nonzero(keep)[0]:
            vals.append(blind[a, x]); acts.append(a); owners.append(x)
    vals = np.asarray(vals, np.float32)
    owners = np.asarray(owners, np.int32)
    return vals, initial_y[owners].astype(np.float32), np.asarray(acts, np.int32), owners


def solve(model, *, timeout: float = 60.0, precision: float = 1e-3,
          progress: Optional[Callable[[dict], None]] = None, seed: int = 0,
          trials: int = DEFAULT_TRIALS, depth: int = DEFAULT_DEPTH) -> SolveResult:
    """Anytime point-based solve. Stops when upper - lower at b0 <= precision or after timeout s.

    model: POMDP or MOMDP. Returns alpha vectors (lower bound / policy; flat vectors with x = 0 for
    a POMDP) and the bounds at b0 (for a MOMDP: sum_x p(x) V(x, b_y0(x))).
    progress(record) is called after every round with the history record
    (time_s, lower, upper, num_alpha, num_points, capacity).
    """
    # Full f32 matrix products: GPUs default to TF32 (10-bit mantissa), which is far too coarse
    # for bound comparisons at 1e-8 of the value scale.
    with jax.default_matmul_precision("highest"):
        return _solve(model, timeout, precision, progress, seed, trials, depth)


def _blocks_pay(sizes, s_n: int) -> bool:
    """Blocks are worth it only where the padded blocks are much smaller than the flat state
    space (Hallway's blocks are 56 states + 4 goal singletons: no gain, and it loses the dense
    path)."""
    return len(sizes) > 1 and BLOCK_GAIN * int(np.max(sizes)) <= s_n and \
        len(sizes) * int(np.max(sizes)) <= 2 * s_n


def root_successors(model: POMDP):
    """The successors of b0 in a flat POMDP: for every action a and observation o with
    p(o | b0, a) > 0, (a, o, p(o | b0, a), tau(b0, a, o) [S]); and R(b0, a) [A]."""
    ns = np.asarray(model.next_state)
    p = np.asarray(model.next_prob, np.float64)
    obs = np.asarray(model.observation, np.float64)
    b0 = np.asarray(model.initial_belief, np.float64)
    a_n, s_n, _ = p.shape
    out = []
    for a in range(a_n):
        pred = np.bincount(ns[a].ravel(), weights=(b0[:, None] * p[a]).ravel(), minlength=s_n)
        joint = pred[:, None] * obs[a]                                     # [S', O]
        po = joint.sum(0)
        for o in np.nonzero(po > 1e-12)[0]:
            out.append((a, int(o), float(po[o]), joint[:, o] / po[o]))
    return out, np.asarray(model.reward, np.float64) @ b0


def _solve(model, timeout, precision, progress, seed, trials, depth) -> SolveResult:
    start = time.perf_counter()
    flat_map = root = None
    if isinstance(model, POMDP):
        flat = model
        block, index, sizes = observed_blocks(model)
        if not _blocks_pay(sizes, model.num_states):
            # b0 itself may span blocks that every later belief stays inside (TagAvoid.pomdp:
            # the robot's start cell is unknown, and observed from the first step on). Then the
            # first step is backed up on the flat b0 and the rest is solved as a MOMDP.
            succ, r0 = root_successors(model)
            b2, i2, z2 = observed_blocks(model, seeds=[np.nonzero(t > 0)[0] for *_, t in succ])
            if _blocks_pay(z2, model.num_states):
                block, index, sizes = b2, i2, z2
                mix = sum(pr * t for _, _, pr, t in succ) / model.num_actions
                root = (succ, r0)
                model = model.replace(initial_belief=mix.astype(np.float32))
        if _blocks_pay(sizes, model.num_states):
            flat_map = (block, index, model.num_states)
            model = blocks_to_momdp(model, block, index, sizes)
        else:
            model = as_momdp(model)
    elif not isinstance(model, MOMDP):
        raise TypeError(f"solve: expected a POMDP or MOMDP, got {type(model).__name__}")
    pm = prepare(model)
    a_n, x_n, y_n, k_n, o_n, j_n = pm.shape
    single_x = x_n == 1
    initial_x = np.asarray(pm.initial_x)
    initial_y = np.asarray(pm.initial_y)
    if root is None:           # trials start at (x, initial_y[x]) for the x that b0 holds
        roots = np.nonzero(initial_x > 0)[0].astype(np.int32)
        root_w = initial_x[roots].astype(np.float64)
        starts = (roots, initial_y[roots].astype(np.float32))
    else:                      # ... or at the successors of the flat b0
        succ, r0 = root
        block, index = flat_map[0], flat_map[1]
        s_act = np.asarray([a for a, *_ in succ], np.int32)
        s_prob = np.asarray([pr for _, _, pr, _ in succ], np.float64)
        s_x = np.asarray([block[np.argmax(t)] for *_, t in succ], np.int32)
        s_b = np.zeros((len(succ), y_n), np.float32)
        for i, (*_, t) in enumerate(succ):
            s_b[i, index[t > 0]] = t[t > 0]
        starts = (s_x, s_b)

    blind = np.asarray(blind_lower(pm))                                    # [A, X, Y]
    corner = np.asarray(fib_upper(pm)).max(0)                              # [X, Y]
    scale = float((np.max(pm.reward) - np.min(pm.reward) + 1e-6) / (1 - pm.discount))
    tol = jnp.asarray(IMPROVE_RTOL * scale, jnp.float32)
    vec = _initial_vectors(pm, blind, initial_y)
    pts = (np.zeros((0, y_n), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32))
    per_round = trials * depth
    budget = lambda per_row, most: min(most, 1 << max(int(BUFFER_BYTES // per_row).bit_length() - 1, 0))
    n_cap = _pow2(max(min(INIT_VECTORS, budget(1, MAX_VECTORS)), budget(8 * y_n, MAX_VECTORS),
                      len(vec[2]) + 2 * per_round))
    m_cap = _pow2(max(min(INIT_POINTS, budget(1, MAX_POINTS)), budget(12 * y_n, MAX_POINTS),
                      2 * per_round))
    # Per-owner index tables as long as the totals (only the used chunks are ever gathered);
    # unused for X = 1, whose kernels read the flat buffers.
    c_cap, p_cap = (1, 1) if single_x else (n_cap, m_cap)
    st = _build_state(pm, vec, pts, corner, n_cap, c_cap, m_cap, p_cap)
    key = jax.random.PRNGKey(seed)
    history = []
    starts_j = tuple(jnp.asarray(v) for v in starts)

    def root_q(v):             # [R] values at the successors -> Q(b0, a) [A]
        return r0 + pm.discount * np.bincount(s_act, weights=s_prob * v, minlength=a_n)

    def bounds_now():
        lo, up = _start_bounds(pm, st, *starts_j, single_x=single_x)
        lo, up = np.asarray(lo, np.float64), np.asarray(up, np.float64)
        if root is None:
            return lo, up, float(root_w @ lo), float(root_w @ up)
        return lo, up, float(root_q(lo).max()), float(root_q(up).max())

    lo_r, up_r, lower, upper = bounds_now()
    pruned_at = pruned_pts = PRUNE_MIN
    round_times, compile_times, compiled = [], [], {}
    while True:
        now = time.perf_counter() - start
        rec = dict(time_s=now, lower=lower, upper=upper, num_alpha=int(st.ln),
                   num_points=int(st.pn), capacity=(int(st.lv.shape[0]), int(st.pb.shape[0])))
        history.append(rec)
        if progress is not None:
            progress(rec)
        if upper - lower <= precision or now >= timeout:
            break
        prune = int(st.ln) > PRUNE_GROWTH * pruned_at or int(st.pn) > PRUNE_GROWTH * pruned_pts
        st = _ensure_room(pm, st, starts, initial_y, per_round, single_x, prune=prune)
        if prune:
            pruned_at, pruned_pts = max(int(st.ln), PRUNE_MIN), max(int(st.pn), PRUNE_MIN)
        # A round cannot be interrupted: skip it if it would end past the timeout (estimated by
        # the last round's run time, plus the last compilation when the buffers grew).
        shapes = (st.lv.shape, st.pb.shape, st.lidx.shape, st.pidx.shape)
        if round_times and now + round_times[-1] + \
                (compile_times[-1] if shapes not in compiled else 0.0) > timeout:
            break
        gap_r = np.maximum(up_r - lo_r, 1e-12)
        if root is None:       # x0 in proportion to p(x) times the gap at x
            start_p = root_w * gap_r
        else:                  # the upper-bound greedy root action, sometimes a plausible other
            q_lo, q_up = root_q(lo_r), root_q(up_r)
            w = np.where(q_up >= q_lo.max(), EXPLORE, 0.0)
            w[np.argmax(q_up)] = 1.0
            start_p = w[s_act] * s_prob * gap_r
        start_p = (start_p / start_p.sum()).astype(np.float32)
        eps = max(KAPPA * (upper - lower), 0.5 * precision)
        key, sub = jax.random.split(key)
        args = (pm, st, sub, jnp.asarray(start_p), *starts_j, jnp.asarray(eps, jnp.float32), tol)
        if shapes not in compiled:     # compiled ahead of time, so that its time is known apart
            t_compile = time.perf_counter()
            compiled[shapes] = _round.lower(*args, trials=trials, depth=depth,
                                            single_x=single_x).compile()
            compile_times.append(time.perf_counter() - t_compile)
        t_round = time.perf_counter()
        st, _ = compiled[shapes](*args)
        lo_r, up_r, lower, upper = bounds_now()
        round_times.append(time.perf_counter() - t_round)

    if os.environ.get("AVR_SOLVER_DEBUG"):
        print(f"solver: compile {[round(t, 2) for t in compile_times]} s, rounds "
              f"{[round(t, 2) for t in round_times]} s", file=sys.stderr)
    alphas = _export_alphas(st, flat_map, np.asarray(pm.reward), pm.discount)
    if root is not None:
        alphas = _with_root_vector(alphas, flat, succ, r0)
        lower = float(alphas.values[-1] @ np.asarray(flat.initial_belief, np.float64))
    return SolveResult(alphas=alphas, lower=lower, upper=upper,
                       time_s=time.perf_counter() - start, num_alpha=alphas.num_vectors,
                       history=history)


def _ensure_room(pm: Prepared, st: Bounds, starts, initial_y, per_round: int, single_x: bool,
                 prune: bool = False) -> Bounds:
    """Prune and/or grow the buffers so that a round has room (recompiles only on growth).

    prune: cap the points per owner now even if there is room (keeps the per-backup cost
    down); vectors are pruned only when their buffer is full or an insertion overflowed.
    Per-owner index tables are as long as the total buffers, so only the totals ever grow."""
    n_cap, m_cap = st.lv.shape[0], st.pb.shape[0]
    ln, pn = int(st.ln), int(st.pn)
    overflow = bool(st.overflow)
    need_l = ln + per_round > n_cap
    need_p = pn + per_round > m_cap
    if not (need_l or need_p or overflow or prune):
        return st
    vec, pts = _host_contents(st)
    corner = np.asarray(st.corner)
    if need_p:   # O(points^2): only to avoid growing the buffer (and recompiling)
        pts = _prune_points(pts, corner)
    if (need_p or prune) and OWNER_POINTS:
        pts = _newest_points(pts, _owner_points(corner.shape[1]), starts, corner)
    if need_l or overflow:
        # Vectors are pruned only when their buffer is full: the greedy policy needs vectors at
        # beliefs that are no witness (pruning every 1.5x growth made TagAvoid.pomdp's policy
        # simulate to -15 against a lower bound of -6; without it, -5.9 against -5.8).
        vec = _prune_vectors(vec, pts, starts, initial_y)
    while len(vec[2]) + per_round > FILL_RATIO * n_cap:
        n_cap *= 2
    while len(pts[1]) + per_round > FILL_RATIO * m_cap:
        m_cap *= 2
    c_cap, p_cap = (1, 1) if single_x else (n_cap, m_cap)
    return _build_state(pm, vec, pts, corner, n_cap, c_cap, m_cap, p_cap)


def _export_alphas(st: Bounds, flat_map, reward, discount: float) -> AlphaVectors:
    vec, _ = _host_contents(st)
    lv, _, la, lo = vec
    if flat_map is None:
        return AlphaVectors(values=lv.astype(np.float32), action=la.astype(np.int32),
                            x=lo.astype(np.int32))
    block, index, s_n = flat_map
    # Entries outside a vector's block get R_min / (1 - gamma), which the vector's conditional
    # plan earns at least from any state: the vectors stay valid lower bounds on every belief.
    # (A corner value such as min_s max_a blind(a, s) would not be: V* at a mixed belief can lie
    # far below every corner's value.)
    floor = float(np.min(reward)) / (1.0 - discount)
    full = np.full((len(la), s_n), floor, np.float32)
    for i in range(len(la)):
        states = np.nonzero(block == lo[i])[0]
        full[i, states] = lv[i, index[states]]
    return AlphaVectors(values=full, action=la.astype(np.int32), x=np.zeros(len(la), np.int32))


def _with_root_vector(alphas: AlphaVectors, flat: POMDP, succ, r0) -> AlphaVectors:
    """Append the flat backup at b0 of the exported flat vectors (root-split problems): for the
    action with the best lower Q, alpha(s) = R(s, a) + gamma sum_{s', o} T(s, a, s') O(a, s', o)
    alpha_{a,o}(s'), alpha_{a,o} the best vector at tau(b0, a, o) (the constant R_min / (1 - gamma)
    for an o that b0 cannot produce). A backup of valid lower-bound vectors is one, and its value
    at b0 is the root-split lower bound."""
    vals = alphas.values.astype(np.float64)                                 # [N, S]
    ns = np.asarray(flat.next_state)
    p = np.asarray(flat.next_prob, np.float64)
    obs = np.asarray(flat.observation, np.float64)
    a_n, s_n, _ = p.shape
    o_n = obs.shape[-1]
    floor = float(np.min(flat.reward)) / (1.0 - flat.discount)
    best = {}
    for (a, o, pr, t) in succ:
        q = vals @ t
        best.setdefault(a, []).append((o, pr, int(np.argmax(q)), float(q.max())))
    q_low = np.array([r0[a] + flat.discount * sum(pr * v for _, pr, _, v in best.get(a, []))
                      for a in range(a_n)])
    a = int(np.argmax(q_low))
    table = np.full((o_n, s_n), floor)                                     # alpha_{a,o} [O, S]
    for o, _, i, _ in best[a]:
        table[o] = vals[i]
    nxt = np.einsum("sko,sko->sk", obs[a][ns[a]], table.T[ns[a]])           # [S, K]
    root_vec = np.asarray(flat.reward, np.float64)[a] + flat.discount * np.sum(p[a] * nxt, -1)
    return AlphaVectors(values=np.concatenate([alphas.values, root_vec[None].astype(np.float32)]),
                        action=np.concatenate([alphas.action, [a]]).astype(np.int32),
                        x=np.concatenate([alphas.x, [0]]).astype(np.int32))
