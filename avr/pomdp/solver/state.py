"""Solver state: the per-owner buffers of both bounds, their construction (`init`, host
`host_init` / `with_contents`), sizing (`capacities`) and in-graph compaction (`compact`).

Lower bound: alpha vectors, each owned by one observed value x (length Y). Upper bound:
fast-informed-bound corner values plus a sawtooth point set, also per x. Each owner has an
index table of its rows, so a backup gathers only its successors' owners' rows.

Axis glossary (docs/axes.md): A actions, X observed values, Y hidden values, L live pairs
(x', o), N alpha vectors, U upper-bound points, R start nodes.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.bounds import BOUND_MAX_ITERS, Prepared, bound_iterations, bound_start
from avr.pomdp.model import is_concrete, put
from avr.pomdp.solver.config import SolverConfig, trial_depth

Array = jax.Array


@struct.dataclass
class SolverState:
    """Solver state: the lower-bound alpha vectors, the upper-bound point set (both per owner
    x), the start nodes of the trials and the scalars a round needs."""
    lower_values: Array     # [N, Y] alpha vector values
    lower_beliefs: Array    # [N, Y] belief each vector was created at (its pruning witness)
    lower_action: Array     # [N] int32 action
    lower_owner: Array      # [N] int32 owner x
    lower_children: Array   # [N, L] int32 the vector each successor row l of the vector's action
                            # was backed up from (-1: none needed: a blind vector, a dead row)
    num_lower: Array        # [] int32 used vectors
    lower_index: Array      # [X, N] int32 positions of the vectors owned by x ([1, 1] if X = 1)
    lower_count: Array      # [X] int32 vectors owned by x
    upper_beliefs: Array    # [U, Y] normalised belief of each upper-bound point
    upper_values: Array     # [U] upper bound there
    upper_corner: Array     # [U] upper_beliefs . corner[owner]
    upper_inverse: Array    # [U, Y] 1 / belief where belief > 0, else 0   (sawtooth ratio without
    upper_infinite: Array   # [U, Y] 0 where belief > 0, else +inf       a select: min b q + z)
    upper_owner: Array      # [U] int32
    num_upper: Array        # [] int32
    upper_index: Array      # [X, U] int32 ([1, 1] if X = 1)
    upper_count: Array      # [X] int32
    corner: Array           # [X, Y] upper bound at the corner beliefs (FIB)
    overflow: Array         # [] bool: some insertion was dropped for lack of room
    start_x: Array          # [R] int32 start nodes of the trials: x ...
    start_beliefs: Array    # [R, Y] ... and belief
    start_weight: Array     # [R] p(x) of b0, or p(a, o | b0) of a root successor
    start_action: Array     # [R] int32 root action leading to the node (root split), else -1
    root_reward: Array      # [A] R(b0, a) of the flat b0 (root split), else 0
    target_gap: Array       # [] the requested precision (trials aim no finer than half of it)
    depth_limit: Array      # [] int32 trials of the next round stop at this depth (<= depth)
    improve_tol: Array      # [] a backup is stored if it improves its bound by more than this

    @property
    def root_split(self) -> bool:
        return bool(np.asarray(self.start_action)[0] >= 0)


class Starts(NamedTuple):
    """Trial start nodes: (x, belief) with weights, and for a root-split flat problem the root
    action leading to each node and R(b0, a)."""
    x: Array            # [R] int32
    beliefs: Array      # [R, Y]
    weight: Array       # [R]
    action: Array       # [R] int32 (-1: no root split)
    root_reward: Array  # [A]


def default_starts(prepared: Prepared) -> Starts:
    """One start node per x: (x, initial_y[x]) with weight initial_x[x] (traceable)."""
    a_n, x_n = prepared.reward.shape[:2]
    return Starts(x=jnp.arange(x_n, dtype=jnp.int32), beliefs=prepared.initial_y,
                  weight=prepared.initial_x, action=jnp.full(x_n, -1, jnp.int32),
                  root_reward=jnp.zeros(a_n, prepared.reward.dtype))


def reachable_rows(pm: Prepared, x, xp=jnp) -> Array:
    """[A, L] bool (x a scalar; [A, X, L] for x = slice(None)): successor rows (a, l) of x with
    a positive probability from some y. xp = np: on the host (no per-op compilation)."""
    if pm.dense:
        reach = xp.any(xp.asarray(pm.dense_o) > 0, axis=1)                  # [A, L]
        return reach[:, None] if isinstance(x, slice) else reach
    parts = []
    if pm.static_a:
        parts.append(xp.any(xp.asarray(pm.pl_rows)[:, x] > 0, axis=-1))     # [A_s, (X,) L]
    if pm.other_a:
        oa = np.asarray(pm.other_a)
        pl = xp.asarray(pm.prob_live)[oa] if isinstance(x, slice) else pm.prob_live[oa, x]
        parts.append(xp.any(pl > 0, axis=(-3, -2)))                         # [A_o, (X,) L]
    if len(parts) == 1:
        return parts[0]
    return xp.concatenate(parts, 0)[np.argsort(np.asarray(pm.static_a + pm.other_a))]


def blind_children(pm: Prepared, blind, keep, xp=jnp):
    """Children of the blind vectors, row x * A + a: the blind vector alpha_a(x) is the value of
    repeating a, alpha_a(x) = R + gamma sum_l T O alpha_a(x'_l), so row l's child is the blind
    vector (a, x'_l), or where that one was dropped (keep [A, X] False) the first kept one that
    dominates it pointwise. -> [X * A, L] int32 (-1: unreachable row). Traceable."""
    a_n, x_n, _ = blind.shape
    ge = xp.all(blind[None] >= blind[:, None], -1)                           # [A, A', X]: a' >= a
    dom = xp.argmax(ge & keep[None], axis=1)                                 # [A, X]
    dom = xp.where(keep, xp.arange(a_n)[:, None], dom)
    nx = xp.asarray(pm.live_x)                                               # [X, A, L]
    reach = xp.swapaxes(reachable_rows(pm, slice(None), xp), 0, 1)          # [X, A, L]
    target = nx * a_n + dom[xp.arange(a_n)[None, :, None], nx]               # [X, A, L]
    return xp.where(reach, target, -1).reshape(x_n * a_n, -1).astype(xp.int32)


def _pad_rows(a: Array, cap: int) -> Array:
    n = a.shape[0]
    if n >= cap:
        return a[:cap]
    return jnp.concatenate([a, jnp.zeros((cap - n,) + a.shape[1:], a.dtype)], 0)


def _pack(owner: Array, keep: Array, cap: int, x_n: int):
    """Kept rows first (in their order), truncated / padded to cap. owner, keep [n] ->
    (order [cap] row of each slot, count [], index [X, cap] positions per owner, counts [X])."""
    order = jnp.argsort(~keep, stable=True)
    order = _pad_rows(order, cap)
    count = jnp.minimum(jnp.sum(keep), cap).astype(jnp.int32)
    valid = jnp.arange(cap) < count
    own = jnp.where(valid, owner[order] if owner.shape[0] else 0, x_n)
    if x_n == 1:   # X = 1 reads the flat buffers: no index table
        return order, valid, count, jnp.zeros((1, 1), jnp.int32), count[None]
    hot = (own[:, None] == jnp.arange(x_n)[None, :])                         # [cap, X]
    rank = jnp.take_along_axis(jnp.cumsum(hot, 0) - 1, jnp.minimum(own, x_n - 1)[:, None], 1)[:, 0]
    index = jnp.zeros((x_n, cap), jnp.int32).at[own, rank].set(
        jnp.arange(cap, dtype=jnp.int32), mode="drop")
    return order, valid, count, index, jnp.sum(hot, 0).astype(jnp.int32)


def _take(a: Array, order: Array, valid: Array, cap: int) -> Array:
    """Rows a[order] where valid, zeros elsewhere -> [cap, ...]."""
    if a.shape[0] == 0:
        return jnp.zeros((cap,) + a.shape[1:], a.dtype)
    mask = valid.reshape((cap,) + (1,) * (a.ndim - 1))
    return jnp.where(mask, a[order], jnp.zeros((), a.dtype))


def _close(keep: Array, children: Array) -> Array:
    """In-graph: the smallest superset of keep [N] closed under children [N, L] (-1: none)."""
    n = keep.shape[0]

    def grow(c):
        k = c[0]
        g = k.at[jnp.where(k[:, None] & (children >= 0), children, n)].set(True, mode="drop")
        return g, jnp.any(g != k)

    return jax.lax.while_loop(lambda c: c[1], grow, (keep, jnp.asarray(True)))[0]


def _remap_children(children: Array, keep: Array) -> Array:
    """Children of a closed kept set renumbered to the packed positions (cumsum(keep) - 1)."""
    new = jnp.cumsum(keep).astype(jnp.int32) - 1
    return jnp.where(children >= 0, new[jnp.maximum(children, 0)], -1).astype(jnp.int32)


def pack_lower(values, beliefs, action, owner, keep, cap: int, x_n: int, children) -> dict:
    """keep must be closed under children (`_close`), or children would dangle."""
    order, valid, count, index, counts = _pack(owner, keep, cap, x_n)
    t = lambda a: _take(a, order, valid, cap)
    kids = jnp.where(valid[:, None], _remap_children(children, keep)[order], -1)
    return dict(lower_values=t(values), lower_beliefs=t(beliefs),
                lower_action=t(action).astype(jnp.int32), lower_owner=t(owner).astype(jnp.int32),
                lower_children=kids.astype(jnp.int32),
                num_lower=count, lower_index=index, lower_count=counts)


def inverse_part(p):
    return jnp.where(p > 0, 1.0 / jnp.where(p > 0, p, 1.0), 0.0)


def infinite_part(p):
    return jnp.where(p > 0, 0.0, jnp.inf).astype(p.dtype)


def pack_upper(beliefs, values, owner, keep, cap: int, x_n: int, corner: Array) -> dict:
    order, valid, count, index, counts = _pack(owner, keep, cap, x_n)
    t = lambda a: _take(a, order, valid, cap)
    b, own = t(beliefs), t(owner).astype(jnp.int32)
    return dict(upper_beliefs=b, upper_values=t(values),
                upper_corner=jnp.where(valid, jnp.sum(b * corner[own], -1), 0.0),
                upper_inverse=inverse_part(b), upper_infinite=infinite_part(b), upper_owner=own,
                num_upper=count, upper_index=index, upper_count=counts)


def _initial_keep(blind: Array) -> Array:
    """Blind vectors [A, X, Y] not pointwise dominated by another action's at the same x (ties
    keep the lowest action) -> [A, X] bool (all True when A > 64)."""
    a_n = blind.shape[0]
    if a_n > 64:
        return jnp.ones(blind.shape[:2], bool)
    ge = jnp.all(blind[None] >= blind[:, None], -1)                          # [A, A', X]: a' >= a
    gt = jnp.any(blind[None] > blind[:, None], -1)
    lower_id = (jnp.arange(a_n)[None, :] < jnp.arange(a_n)[:, None])[..., None]
    other = ~jnp.eye(a_n, dtype=bool)[..., None]
    return ~jnp.any(other & ge & (gt | lower_id), axis=1)


def capacities(config: SolverConfig, prepared: Prepared):
    """Initial buffer capacities (N, U) for a model: as large as config.buffer_bytes allow,
    within [init_*, max_*], with room for two rounds."""
    a_n, x_n, y_n = prepared.reward.shape[-3:]
    per_round = config.trials * trial_depth(config, float(np.max(np.asarray(prepared.discount))), y_n)
    return buffer_capacity(config, a_n, x_n, y_n, per_round)


def buffer_capacity(config: SolverConfig, a_n: int, x_n: int, y_n: int, per_round: int):
    """`capacities` from the shapes and the most insertions of one round (trials x depth)."""
    budget = lambda per_row, most: min(most, 1 << max(int(config.buffer_bytes // per_row).bit_length() - 1, 0))
    # (the init_* floors give way to the byte budget only for very long beliefs, Y > 2048)
    n_cap = pow2(max(min(config.init_vectors, budget(1, config.max_vectors),
                          max(budget(32 * y_n, config.max_vectors), 256)),
                      budget(8 * y_n, config.max_vectors), a_n * x_n + 2 * per_round))
    u_cap = pow2(max(min(config.init_points, budget(1, config.max_points),
                          max(budget(48 * y_n, config.max_points), 256)),
                      budget(12 * y_n, config.max_points), 2 * per_round))
    return n_cap, u_cap


def pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 1).bit_length()


def improve_tol(config: SolverConfig, prepared: Prepared) -> Array:
    """improve_rtol times (R_max - R_min) * min(1 / (1 - discount), tol_horizon): at discount
    0.999 the full scale 1000 (R_max - R_min) made every backup along a long path look like no
    improvement, and the lower bound stalled."""
    r = prepared.reward
    if is_concrete(r) and is_concrete(prepared.discount):
        # the same float32 arithmetic in NumPy: nothing to compile on the host path
        r, gamma = np.asarray(r, np.float32), np.float32(np.asarray(prepared.discount))
        horizon = np.minimum(np.float32(1.0) / (np.float32(1.0) - gamma),
                             np.float32(config.tol_horizon))
        return put(np.float32(config.improve_rtol) * (r.max() - r.min() + np.float32(1e-6))
                   * horizon, np.float32)
    horizon = jnp.minimum(1.0 / (1.0 - prepared.discount), config.tol_horizon)
    return (config.improve_rtol * (jnp.max(r) - jnp.min(r) + 1e-6) * horizon).astype(jnp.float32)


NO_DEPTH_LIMIT = 1 << 30


def first_depth(config: SolverConfig) -> Array:
    return put(config.first_depth or NO_DEPTH_LIMIT, np.int32)


def init(prepared: Prepared, config: SolverConfig = SolverConfig(), *, blind=None, corner=None,
         starts: Optional[Starts] = None, capacity=None, precision=1e-3) -> SolverState:
    """A fresh solver state: the blind-policy vectors (not pointwise dominated) per owner and an
    empty point set over the corner values. blind [A, X, Y] and corner [X, Y] default to the
    converged blind and FIB bounds; starts default to `default_starts`; capacity (N, U) to
    `capacities`. Traceable when blind, corner and capacity are given (vmap over variants)."""
    a_n, x_n, y_n = prepared.reward.shape
    if blind is None:
        blind = bound_iterations(prepared, bound_start(prepared, "blind"), BOUND_MAX_ITERS,
                                 kind="blind")[0]
    if corner is None:
        q = bound_iterations(prepared, bound_start(prepared, "qmdp"), BOUND_MAX_ITERS, kind="qmdp")[0]
        corner = bound_iterations(prepared, q, BOUND_MAX_ITERS, kind="fib")[0].max(0)
    starts = default_starts(prepared) if starts is None else starts
    n_cap, u_cap = capacities(config, prepared) if capacity is None else capacity
    keep = _initial_keep(blind)                                                # [A, X]
    values = jnp.transpose(blind, (1, 0, 2)).reshape(x_n * a_n, y_n)           # row x * A + a
    owner = jnp.repeat(jnp.arange(x_n, dtype=jnp.int32), a_n)
    action = jnp.tile(jnp.arange(a_n, dtype=jnp.int32), x_n)
    kids = blind_children(prepared, blind, keep)
    lower = pack_lower(values, prepared.initial_y[owner], action, owner, keep.T.reshape(-1),
                        n_cap, x_n, kids)
    empty = jnp.zeros((0, y_n), jnp.float32)
    upper = pack_upper(empty, jnp.zeros(0), jnp.zeros(0, jnp.int32), jnp.zeros(0, bool), u_cap,
                        x_n, corner)
    return SolverState(**lower, **upper, corner=jnp.asarray(corner, jnp.float32),
                       overflow=jnp.asarray(False), start_x=jnp.asarray(starts.x, jnp.int32),
                       start_beliefs=jnp.asarray(starts.beliefs, jnp.float32),
                       start_weight=jnp.asarray(starts.weight, jnp.float32),
                       start_action=jnp.asarray(starts.action, jnp.int32),
                       root_reward=jnp.asarray(starts.root_reward, jnp.float32),
                       target_gap=jnp.asarray(precision, jnp.float32),
                       depth_limit=first_depth(config),
                       improve_tol=improve_tol(config, prepared))


def dominance_filter(values: np.ndarray) -> np.ndarray:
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


def host_init(pm: Prepared, config: SolverConfig, blind: np.ndarray, corner: np.ndarray,
               starts: Starts, capacity, precision: float) -> SolverState:
    """`init` on the host (NumPy, nothing to compile): the same vectors and layout."""
    a_n, x_n, y_n = blind.shape
    vals, acts, owners = [], [], []
    kept = np.zeros((a_n, x_n), bool)
    for x in range(x_n):
        keep = dominance_filter(blind[:, x]) if a_n <= 64 else np.ones(a_n, bool)
        kept[:, x] = keep
        for a in np.nonzero(keep)[0]:
            vals.append(blind[a, x]); acts.append(a); owners.append(x)
    owners = np.asarray(owners, np.int32)
    rows = kept.T.reshape(-1)                                      # row x * A + a kept
    kids = blind_children(pm, blind, kept, np)[rows]
    pos = np.cumsum(rows) - 1
    kids = np.where(kids >= 0, pos[np.maximum(kids, 0)], -1).astype(np.int32)
    vec = (np.asarray(vals, np.float32), np.asarray(pm.initial_y)[owners].astype(np.float32),
           np.asarray(acts, np.int32), owners, kids)
    pts = (np.zeros((0, y_n), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32))
    j = put
    template = SolverState(
        **{f.name: None for f in dataclasses.fields(SolverState)}).replace(
        corner=j(corner.astype(np.float32)), start_x=j(np.asarray(starts.x, np.int32)),
        lower_children=j(np.zeros((0, pm.live_n), np.int32)),
        start_beliefs=j(np.asarray(starts.beliefs, np.float32)),
        start_weight=j(np.asarray(starts.weight, np.float32)),
        start_action=j(np.asarray(starts.action, np.int32)),
        root_reward=j(np.asarray(starts.root_reward, np.float32)),
        target_gap=j(np.float32(precision)), depth_limit=first_depth(config),
        improve_tol=improve_tol(config, pm))
    return with_contents(template, vec, pts, capacity)


def with_contents(state: SolverState, vectors, points, capacity) -> SolverState:
    """The state with these buffer contents (host arrays), packed at capacity (N, U) in the
    layout of `_pack` (NumPy: counts change every call, so jnp would recompile each time).
    vectors = (values [n, Y], beliefs [n, Y], action [n], owner [n][, children [n, L]], children
    -1 if left out); points = (beliefs [m, Y],
    values [m], owner [m])."""
    corner = np.asarray(state.corner)
    x_n, y_n = corner.shape
    n_cap, m_cap = capacity
    c_cap, p_cap = (1, 1) if x_n == 1 else (n_cap, m_cap)

    def table(owner, cap_owner):
        idx = np.zeros((x_n, cap_owner), np.int32)
        cnt = np.bincount(owner, minlength=x_n).astype(np.int32)
        if x_n > 1:
            order = np.argsort(owner, kind="stable")
            first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
            for x in np.nonzero(cnt)[0]:
                idx[x, :cnt[x]] = order[first[x]:first[x] + cnt[x]]
        return idx, cnt

    def rows(a, cap, dtype):
        a = np.asarray(a, dtype)
        out = np.zeros((cap,) + a.shape[1:], dtype)
        out[:len(a)] = a
        return out

    lv, lb, la, lo = vectors[:4]
    lo = np.asarray(lo, np.int32)
    l_n = state.lower_children.shape[1]
    lc = vectors[4] if len(vectors) > 4 else np.full((len(lo), l_n), -1, np.int32)
    lc_full = np.full((n_cap, l_n), -1, np.int32)
    lc_full[:len(lo)] = lc
    lidx, lcnt = table(lo, c_cap)
    pb, pv, po = points
    po = np.asarray(po, np.int32)
    pb = np.asarray(pb, np.float32).reshape(-1, y_n)
    pidx, pcnt = table(po, p_cap)
    pb_full = rows(pb, m_cap, np.float32)
    pc = rows(np.sum(pb * corner[po], -1), m_cap, np.float32)
    j = put
    return state.replace(
        lower_values=j(rows(lv, n_cap, np.float32)), lower_beliefs=j(rows(lb, n_cap, np.float32)),
        lower_action=j(rows(la, n_cap, np.int32)), lower_owner=j(rows(lo, n_cap, np.int32)),
        lower_children=j(lc_full), num_lower=j(np.int32(len(lo))), lower_index=j(lidx), lower_count=j(lcnt),
        upper_beliefs=j(pb_full), upper_values=j(rows(pv, m_cap, np.float32)), upper_corner=j(pc),
        upper_inverse=j(np.where(pb_full > 0, 1.0 / np.where(pb_full > 0, pb_full, 1.0),
                                 0.0).astype(np.float32)),
        upper_infinite=j(np.where(pb_full > 0, 0.0, np.inf).astype(np.float32)),
        upper_owner=j(rows(po, m_cap, np.int32)), num_upper=j(np.int32(len(po))),
        upper_index=j(pidx), upper_count=j(pcnt), overflow=j(False))


def host_contents(st: SolverState):
    """The used rows of the buffers as NumPy arrays (whole buffers are copied and sliced on the
    host: slicing on the device would compile a new program for every count)."""
    n, m = int(st.num_lower), int(st.num_upper)
    h = lambda a, k: np.asarray(a)[:k]
    vec = (h(st.lower_values, n), h(st.lower_beliefs, n), h(st.lower_action, n),
           h(st.lower_owner, n), h(st.lower_children, n))
    pts = (h(st.upper_beliefs, m), h(st.upper_values, m), h(st.upper_owner, m))
    return vec, pts


# Witness scores computed per block of witnesses: at most this many [W, N] entries at once. The
# whole [W, N] matrix at the largest buffers (W = N + U = 98,304 witnesses, N = 32,768 vectors)
# is 12.9 GB, which the compiled program would reserve even when compaction never runs.
WITNESS_BLOCK_ENTRIES = 1 << 24


def _witness_keep(st: SolverState) -> Array:
    """In-graph: the vectors that are best (for their owner) at some witness belief: the stored
    vectors' creation beliefs, the upper-bound points and the start nodes. -> [N] bool.
    Any subset of valid lower-bound vectors is a valid lower bound. The scores are taken a
    block of witnesses at a time (`WITNESS_BLOCK_ENTRIES`): memory O(block N), not O(W N)."""
    n_cap = st.lower_values.shape[0]
    used_v = jnp.arange(n_cap) < st.num_lower
    used_p = jnp.arange(st.upper_beliefs.shape[0]) < st.num_upper
    wit = jnp.concatenate([st.lower_beliefs, st.upper_beliefs, st.start_beliefs], 0)  # [W, Y]
    wit_own = jnp.concatenate([st.lower_owner, st.upper_owner, st.start_x], 0)
    wit_ok = jnp.concatenate([used_v, used_p, jnp.ones(st.start_x.shape, bool)], 0)
    w_n = wit.shape[0]
    rows = max(1, min(w_n, WITNESS_BLOCK_ENTRIES // max(n_cap, 1)))
    blocks = -(-w_n // rows)
    pad = blocks * rows - w_n
    if pad:
        wit = jnp.concatenate([wit, jnp.zeros((pad, wit.shape[1]), wit.dtype)], 0)
        wit_own = jnp.concatenate([wit_own, jnp.zeros(pad, wit_own.dtype)], 0)
        wit_ok = jnp.concatenate([wit_ok, jnp.zeros(pad, bool)], 0)

    def block(i, keep):
        sl = lambda a: jax.lax.dynamic_slice_in_dim(a, i * rows, rows, axis=0)
        score = sl(wit) @ st.lower_values.T                                   # [rows, N]
        mine = (sl(wit_own)[:, None] == st.lower_owner[None, :]) & used_v[None, :]
        best = jnp.argmax(jnp.where(mine, score, -jnp.inf), axis=1)            # [rows]
        ok = sl(wit_ok) & jnp.any(mine, axis=1)
        return keep.at[jnp.where(ok, best, n_cap)].set(True, mode="drop")

    keep = jnp.zeros(n_cap, bool)
    if blocks == 1:
        return block(0, keep)
    return jax.lax.fori_loop(0, blocks, block, keep)


def newest_keep(st: SolverState, per_owner: int) -> Array:
    """In-graph, one variant: the newest `per_owner` upper-bound points of each owner, plus at
    every start node the point that sets the sawtooth there (so the bound at b0 never rises:
    the rule of `newest_points` on the host). Any subset of points is a valid upper bound. Cost
    O(X U + R U Y): the owner index tables give each point's age within its owner (no U x U
    matrix). Shared by `compact` and `solve_batch`'s point cap. -> [U] bool."""
    u_cap = st.upper_beliefs.shape[0]
    used = jnp.arange(u_cap) < st.num_upper
    if st.upper_index.shape[0] == 1:          # X = 1: the flat buffer is the owner's list
        keep = used & (jnp.arange(u_cap) >= st.num_upper - per_owner)
    else:   # slot s of owner x holds its s-th point (insertion and packing keep the order)
        cnt = st.upper_count[:, None]                                          # [X, 1]
        slot = jnp.arange(st.upper_index.shape[1])[None, :]                    # [1, U]
        ok = (slot < cnt) & (slot >= cnt - per_owner)                          # [X, U]
        keep = jnp.zeros(u_cap, bool).at[jnp.where(ok, st.upper_index, u_cap)].set(
            True, mode="drop")
    ratio = jnp.min(st.start_beliefs[:, None, :] * st.upper_inverse[None]
                    + st.upper_infinite[None], -1)                             # [R, U]
    own = st.upper_owner
    term = jnp.where(used[None] & (own[None] == st.start_x[:, None]) & jnp.isfinite(ratio),
                     ratio * (st.upper_values - st.upper_corner)[None], jnp.inf)
    i = jnp.argmin(term, axis=1)
    hit = jnp.take_along_axis(term, i[:, None], 1)[:, 0] < 0
    return keep.at[jnp.where(hit, i, u_cap)].set(True, mode="drop")


def compact(state: SolverState, config: SolverConfig = SolverConfig()) -> SolverState:
    """In-graph pruning at fixed capacity (traceable, vmappable): keep the vectors best at some
    witness belief (`_witness_keep`) and, per owner, the newest points (`newest_keep`)."""
    n_cap, y_n = state.lower_values.shape
    u_cap = state.upper_beliefs.shape[0]
    x_n = state.corner.shape[0]
    per_owner = max(config.owner_point_cap(y_n) or u_cap, 1)
    per_owner = min(per_owner, max(u_cap // (2 * max(x_n, 1)), 4))
    keep = _close(_witness_keep(state), state.lower_children)
    lower = pack_lower(state.lower_values, state.lower_beliefs, state.lower_action,
                        state.lower_owner, keep, n_cap, x_n, state.lower_children)
    upper = pack_upper(state.upper_beliefs, state.upper_values, state.upper_owner,
                        newest_keep(state, per_owner), u_cap, x_n, state.corner)
    return state.replace(**lower, **upper, overflow=jnp.asarray(False))
