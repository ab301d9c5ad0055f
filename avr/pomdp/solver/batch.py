"""Many same-shape variants solved at once: the solver's `step` under an in-graph driver.

`solve` (avr.pomdp.solver.anytime) is an anytime host loop around one model. Sweeps (a grid of
costs, sensor accuracies, discounts) instead want many variants of one *structure* solved
together. `solve_batch` runs the same algorithm (trials guided by both bounds, backups of both
bounds) as one jitted program: a `lax` loop over `steps` rounds of `vmap(step)` over the
variants; a full buffer is compacted in the graph (`compact`). Optional in-graph caps (off by
default: they can stall a bound) cut each owner's points to the newest `point_cap`
(`cap_points`) and take the vectors best at no witness belief off an owner's scan list once it
exceeds `vector_cap` (`narrow_vectors`):

    res = solve_batch([variant(c) for c in costs], SolverConfig(), jax.random.key(0), steps=64)
    res.lower, res.upper      # [M] bounds at b0 of every variant
    res.alphas[i]             # AlphaVectors (actions and owners) of variant i

Variants may differ in every float leaf: rewards, transition and observation probabilities,
initial beliefs and the discount. Their successor lists (next_x / next_y, or next_state) must be
the same; the index tables (live (x', o) pairs, tiers, static actions) are built once from the
union of the variants' positive entries (`bounds.prepare_batch`). Flat POMDPs whose beliefs stay
inside observed blocks (RockSample) are solved as the block MOMDP, found on that union.

The variant axis can be sharded over devices: `shard=True` lays M over a 1-D mesh of all
devices (`jax.sharding.NamedSharding`); M must then be a multiple of the device count.

Axis glossary (docs/axes.md): M variants, A actions, X observed values, Y hidden values,
N alpha vectors, U upper-bound points.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from avr.pomdp.bounds import Prepared, batch_axes, prepare_batch
from avr.pomdp.solver.config import SolverConfig, resolve, signature
from avr.pomdp.solver.prune import export
from avr.pomdp.solver.reduce import reduce_batch, to_flat_vectors
from avr.pomdp.solver.round import Trials, bounds_at_start, doubled_limit, round_start, trial_step
from avr.pomdp.solver.setup import batched_bounds, program_cache
from avr.pomdp.solver.state import (SolverState, buffer_capacity, compact, init, newest_keep,
                                    pack_upper)

Array = jax.Array


@dataclass(frozen=True)
class BatchResult:
    """Per-variant results of `solve_batch`."""
    alphas: list          # M AlphaVectors, over the given models' states
    lower: np.ndarray     # [M] lower bound at b0
    upper: np.ndarray     # [M] upper bound at b0
    time_s: float         # wall time of the whole call (compilation included)
    steps: int            # the most rounds asked for (max over the variants' budgets)
    prepared: Prepared    # stacked (float leaves [M, ...])
    state: SolverState    # stacked final states ([M, ...])
    rounds: np.ndarray = None  # [M] rounds each variant ran (< steps once its gap closed)
    setup_s: float = 0.0  # of time_s: reduction, index tables, blind / FIB bounds
    compile_s: float = 0.0  # of time_s: tracing and compiling the in-graph loop (0 when reused)
    export_s: float = 0.0   # of time_s: the host export of every variant's vectors (`export`)


# solve_batch's config when none is given: `SolverConfig()` with 32 trials per round (not 8).
# A round's trials run in parallel, and rounds to a gap fall about as 1 / trials (the trials
# needed do not change): on bench_batch's VPR variants gap 0.5 took 74-395 rounds of 8 trials
# and 20-90 of 32, for about the same CPU time (docs/performance.md, "solve_batch's defaults for
# long budgets"; tests/test_batch_precision.py). On an accelerator
# the batch costs about what its rounds cost: the trial steps of all variants run in lock step.
BATCH_CONFIG = SolverConfig(trials=32)


def default_capacity(config: SolverConfig, y_n: int, a_n: int = 0, x_n: int = 0,
                     steps: Optional[int] = None, point_cap: int = 0):
    """(N, U) for a batch. With the round budget `steps` (and A, X): room for every insertion the
    budget can make (A * X blind vectors + steps * trials * depth), so that no buffer can fill
    and the program needs no in-graph compaction, as long as that fits config.max_vectors /
    max_points; else (and without a budget) the buffers `solve` starts with (`buffer_capacity`:
    as large as config.buffer_bytes allow per variant, up to max_vectors / max_points), which a
    full variant compacts in the graph. With a point cap (`drive`) no owner holds more than
    2 * point_cap points, so the points need no more room than `_point_room`.
    (The fallback was room for four rounds, at least 1024 vectors: on 256 VPR variants at 512
    rounds of 4 trials of depth 32 that is (1024, 2048), and compaction then cut every owner to
    its newest 2048 / (2 X) = 56 points, which stalled the upper bound at gap 1.55 on average,
    3.66 at most; docs/performance.md.)"""
    per_round = config.trials * config.depth
    pow2 = lambda n: 1 << max(int(n) - 1, 1).bit_length()
    u_room = _point_room(config, x_n, point_cap) if point_cap and x_n else None
    if steps is not None:
        u_need = steps * per_round if u_room is None else min(steps * per_round, u_room)
        n_cap, u_cap = pow2(a_n * x_n + steps * per_round), pow2(u_need)
        if n_cap <= config.max_vectors and u_cap <= config.max_points:
            return n_cap, u_cap
    n_cap, u_cap = buffer_capacity(config, a_n, x_n, y_n, per_round)
    return n_cap, u_cap if u_room is None else min(u_cap, pow2(u_room))


def _point_room(config: SolverConfig, x_n: int, point_cap: int) -> int:
    """Most points a variant can hold under a point cap: 2 * point_cap per owner (the cap
    fires before a trial step could pass it), one more per owner for the start nodes' points,
    over the fill ratio (full_of), plus one trial step."""
    return int(math.ceil((x_n * (2 * point_cap + 1) + 2 * config.trials) / config.fill_ratio))


def _fits(capacity, config: SolverConfig, a_n: int, x_n: int, steps: int,
          point_cap: int = 0) -> bool:
    """No buffer can fill within `steps` rounds (so compaction is never needed)."""
    per_round = config.trials * config.depth
    u_need = steps * per_round
    if point_cap and x_n:
        u_need = min(u_need, _point_room(config, x_n, point_cap))
    return capacity[0] >= a_n * x_n + steps * per_round and capacity[1] >= u_need


def _active_keep(st: SolverState, window: int, point_window: int) -> Array:
    """In-graph, one variant (X > 1): which of each owner's scanned lower-bound vectors (the
    first `window` slots of its index list) are best, among that owner's scanned vectors, at
    some witness belief: the creation beliefs of those vectors, the owner's newest
    `point_window` upper-bound points and the start nodes it owns. Slots beyond the window are
    kept. -> [X, N] bool over the index table's slots (False beyond each owner's count)."""
    x_n, c_all = st.lower_index.shape
    c = min(window, c_all)
    cnt = st.lower_count                                                       # [X]
    slot = jnp.arange(c_all)[None, :]                                          # [1, N]
    used = slot < cnt[:, None]                                                 # [X, N]
    ids = st.lower_index[:, :c]                                                # [X, C]
    ok_v = used[:, :c]
    vals = st.lower_values[ids]                                                # [X, C, Y]
    # witnesses per owner: the vectors' creation beliefs and the newest points
    cp = min(point_window, st.upper_index.shape[1])
    p_slot = st.upper_count[:, None] - cp + jnp.arange(cp)[None, :]            # [X, CP]
    ok_p = p_slot >= 0
    p_ids = st.upper_index[jnp.arange(x_n)[:, None], jnp.maximum(p_slot, 0)]   # [X, CP]
    wit = jnp.concatenate([st.lower_beliefs[ids], st.upper_beliefs[p_ids]], 1)  # [X, W, Y]
    ok_w = jnp.concatenate([ok_v, ok_p], 1)                                    # [X, W]
    score = jnp.einsum("xwy,xcy->xwc", wit, vals)                              # [X, W, C]
    score = jnp.where(ok_v[:, None, :], score, -jnp.inf)
    best = jnp.argmax(score, -1)                                               # [X, W]
    hit = jnp.zeros((x_n, c), bool).at[
        jnp.where(ok_w, jnp.arange(x_n)[:, None], x_n), best].set(True, mode="drop")
    # the start nodes: their best vector stays scanned, so the bound at b0 is unchanged
    sx = st.start_x
    s_sc = jnp.einsum("ry,rcy->rc", st.start_beliefs, vals[sx])                 # [R, C]
    s_best = jnp.argmax(jnp.where(ok_v[sx], s_sc, -jnp.inf), -1)
    hit = hit.at[jnp.where(jnp.any(ok_v[sx], -1), sx, x_n), s_best].set(True, mode="drop")
    keep = jnp.concatenate([hit & ok_v, used[:, c:]], 1) if c < c_all else hit & ok_v
    return keep


def narrow_vectors(st: SolverState, window: int, point_window: int) -> SolverState:
    """One variant: take the lower-bound vectors that are best at no witness belief
    (`_active_keep`) off the owners' index lists, which is all a backup scans. They stay in
    the buffer (rows < num_lower, with their children): the exported policy is still closed
    under children and `export` prunes as for `solve`. Any subset of lower-bound vectors is a
    valid lower bound; the one setting it at each start node stays. X = 1 (no index lists):
    unchanged. Traceable."""
    if st.lower_index.shape[0] == 1:
        return st
    keep = _active_keep(st, window, point_window)                              # [X, N]
    rank = jnp.cumsum(keep, 1) - 1
    x_n, c_all = keep.shape
    index = jnp.zeros_like(st.lower_index).at[
        jnp.where(keep, jnp.arange(x_n)[:, None], x_n), rank].set(st.lower_index, mode="drop")
    return st.replace(lower_index=index, lower_count=jnp.sum(keep, 1).astype(jnp.int32))


def cap_points(st: SolverState, per_owner: int) -> SolverState:
    """One variant's upper-bound points cut to the newest `per_owner` per owner (and those
    setting the bound at the start nodes), repacked in order. Traceable."""
    x_n = st.corner.shape[0]
    upper = pack_upper(st.upper_beliefs, st.upper_values, st.upper_owner,
                        newest_keep(st, per_owner), st.upper_beliefs.shape[0], x_n, st.corner)
    return st.replace(**upper)


# The batched round. `vmap(step)` vmaps the round's while_loop, whose trip count differs between
# variants: JAX then turns every iteration into select(still running, new carry, old carry) over
# the whole carry, i.e. a copy of every variant's buffers (vectors, points, index tables) per
# trial step, which made the batch cost scale with the capacity instead of the vectors in use.
# Here the while_loop runs OUTSIDE the vmap with an unbatched predicate (some variant still
# running) and its body is vmap(one trial step) in which a finished variant is a no-op (its
# insertions are masked off, its small carry kept): the buffers are only ever written in place.
# Per variant the result is exactly `step` (tests/test_batch.py checks it).


_AXIS = "variants"   # the name of drive's vmapped variant axis


class _Drive(NamedTuple):
    """The carry of `drive`: every variant's round in progress and its round count."""
    trials: Trials     # batched [M, ...]; phase 2: no round in progress
    eps_t: Array        # [M, B]
    rounds: Array       # [M] int32 rounds started
    run: Array          # [M] bool: may start another round (rounds < its steps, gap > its precision)
    lower: Array        # [M] bound at b0 at the start of the latest round
    upper: Array        # [M]
    base: Array         # [M] keys: round r of variant i uses fold_in(base[i], r)


def _restart(pm: Prepared, d_i, steps: Array, precision: Array, cfg: SolverConfig,
             n_trials=None, axis=None):
    """One variant: if its round is done and it may go on (fewer than its `steps` [] rounds, gap
    at b0 above its `precision` []), start the next round (the depth limit doubles after a
    round, as in solver.step); else leave it as it is. n_trials: the active trials of cfg.trials
    slots (`round_start`); axis: the named variant axis of the enclosing vmap (`backup._trips`)."""
    c, eps_t, rounds, run, lower, upper, base = d_i
    st = c.state
    idle = c.phase == 2
    # The round that just finished doubles the limit (as solver.step).
    dl = st.depth_limit
    st = st.replace(depth_limit=jnp.where(idle & (rounds > 0) & run, doubled_limit(dl), dl))
    new, eps_new, lo, up = round_start(pm, st, jax.random.fold_in(base, rounds), True, cfg,
                                       n_trials, axis)
    go = idle & run & (rounds < steps) & (up - lo > precision)
    pick = lambda a, b: jnp.where(go, a, b)
    small = lambda a, b: jax.tree_util.tree_map(pick, a, b)
    c = Trials(*[st if f == "state" else small(getattr(new, f), getattr(c, f))
                  for f in Trials._fields])
    seen = idle & run
    return _Drive(trials=c, eps_t=pick(eps_new, eps_t), rounds=rounds + go.astype(jnp.int32),
                  run=run & ~(seen & ~go), lower=jnp.where(seen, lo, lower),
                  upper=jnp.where(seen, up, upper), base=base)


def drive(pm: Prepared, states: SolverState, base: Array, steps: Array, precision: Array,
          config: SolverConfig, capacity, compaction: bool = True, point_cap: int = 0,
          vector_cap: int = 0, n_trials=None):
    """Up to steps[i] rounds of every variant i, each variant starting its next round as soon as
    its last one ends (no variant waits for the slowest trial of the batch), until it has run
    steps[i] rounds or its gap at b0 is within precision[i] (steps [M] int32, precision [M]
    float32: each variant's own budget; scalars are broadcast). Round r of variant i is
    `solver.step(pm_i, state_i, fold_in(base[i], r), config)` exactly, as long as no buffer
    fills and no owner holds more than 2 * point_cap points; a full buffer is compacted in-graph
    (`compact`) between trial steps.
    compaction=False leaves the compaction out of the program (smaller, faster to compile): only
    for capacities no budget of `steps` rounds can fill (`_fits`); an insertion that finds no
    room is dropped either way (the bounds stay valid).
    point_cap > 0: when some owner of a variant holds more than 2 * point_cap upper-bound points
    they are cut back to the newest point_cap per owner (`cap_points`: those setting the bound
    at the start nodes stay, so the bound at b0 never rises). A backup's sawtooth scans every
    point of its successors' owners, and under vmap each trial step costs the batch's most
    crowded owner: on the VPR task one owner gathered ~1,700 points in 80 rounds while most
    held < 200 (docs/performance.md).
    vector_cap > 0: likewise, when some owner's index list (the vectors a backup scans) holds
    more than vector_cap vectors, those best at no witness belief leave it (`narrow_vectors`;
    they stay in the buffer for the policy's children).
    n_trials ([] int32, traced; None: config.trials): only the first n_trials of the
    config.trials trial slots run (`round_start`), so that one program serves every trial count
    up to config.trials; the rounds equal those of a program of n_trials slots.
    Traceable; config resolved. -> (states, lower [M], upper [M] at b0, rounds [M])."""
    axes = batch_axes(pm)
    m_n = base.shape[0]
    steps = jnp.broadcast_to(jnp.asarray(steps, jnp.int32), (m_n,))              # [M]
    precision = jnp.broadcast_to(jnp.asarray(precision, jnp.float32), (m_n,))    # [M]
    n_cap, u_cap = capacity
    # Insertions per trial step (one per active trial): the room tests below use it.
    trials = config.trials if n_trials is None else n_trials
    idle, eps0, lo0, up0 = jax.vmap(lambda p, s, k: round_start(p, s, k, False, config, n_trials),
                                    in_axes=(axes, 0, 0))(pm, states, base)
    d = _Drive(trials=idle, eps_t=eps0, rounds=jnp.zeros(m_n, jnp.int32),
               run=jnp.ones(m_n, bool), lower=lo0, upper=up0, base=base)
    # The trial loop's vmaps name the variant axis: the backups' chunk loops then run the batch's
    # most chunks with an unbatched index (`backup._trips`), not a per-variant trip count.
    # Each variant's own budget (steps [M], precision [M]) is mapped with it.
    restart_v = jax.vmap(lambda p, di, s, e: _restart(p, di, s, e, config, n_trials, _AXIS),
                         in_axes=(axes, 0, 0, 0), axis_name=_AXIS)
    restart = lambda p, di: restart_v(p, di, steps, precision)
    one = jax.vmap(lambda p, e, cc: trial_step(p, e, cc, config, _AXIS), in_axes=(axes, 0, 0),
                   axis_name=_AXIS)

    def full_of(st):   # no room for one more trial step (B insertions of each kind)
        return (st.num_lower + trials > config.fill_ratio * n_cap) | \
            (st.num_upper + trials > config.fill_ratio * u_cap) | st.overflow

    def crowded(st):   # some owner holds more than 2 * point_cap points
        return jnp.max(st.upper_count, axis=-1) + trials > 2 * point_cap

    def wide(st, lim):  # some owner's index list holds more than lim (>= vector_cap) vectors
        return jnp.max(st.lower_count, axis=-1) + trials > lim

    def fixable(st):   # what pruning may fail to cure (then the variant is "stuck" till later)
        out = jnp.zeros(st.num_lower.shape, bool)
        if compaction:
            out = out | full_of(st)
        if point_cap:
            out = out | crowded(st)
        return out

    def needs(st, lim):
        out = fixable(st)
        if vector_cap:
            out = out | wide(st, lim)
        return out

    def prune(st, lim):
        # One flagged variant at a time, written back in place (dynamic_update_index of a loop
        # carry): inside the loop the branches are real, so only the variants that need it are
        # pruned; compaction's witness scores (a [N + U, N] matrix per variant) need O(cap^2)
        # memory, not O(M cap^2) (34.7 GB for 256 VPR variants at (2048, 4096)); and no pass
        # rewrites every variant's buffers (a lax.map over all M did: ~900 MB per pass for
        # 256 VPR variants, which made the caps cost more than they saved).
        def one_variant(s, l):
            if compaction:
                s = jax.lax.cond(full_of(s), lambda v: compact(v, config), lambda v: v, s)
            if point_cap:
                s = jax.lax.cond(crowded(s), lambda v: cap_points(v, point_cap), lambda v: v, s)
            if vector_cap:
                # Narrowed, the lists get room again before the next narrowing: at least
                # vector_cap, and twice what the witnesses kept, so a variant whose vectors are
                # all still best somewhere is narrowed only after its lists have doubled.
                def narrow(v):
                    v = narrow_vectors(v, 4 * vector_cap, pw)
                    c = jnp.max(v.lower_count)
                    return v, jnp.maximum(jnp.maximum(2 * c, c + 2 * trials),
                                          vector_cap).astype(jnp.int32)
                pw = 2 * point_cap if point_cap else s.upper_index.shape[-1]
                s, l = jax.lax.cond(wide(s, l), narrow, lambda v: (v, l), s)
            return s, l

        flags = needs(st, lim)
        order = jnp.nonzero(flags, size=m_n, fill_value=0)[0]

        def body(j, carry):
            s_all, l_all = carry
            i = order[j]
            s_i = jax.tree_util.tree_map(
                lambda a: jax.lax.dynamic_index_in_dim(a, i, 0, keepdims=False), s_all)
            s_i, l_i = one_variant(s_i, l_all[i])
            s_all = jax.tree_util.tree_map(
                lambda a, b: jax.lax.dynamic_update_index_in_dim(a, b, i, 0), s_all, s_i)
            return s_all, l_all.at[i].set(l_i)
        return jax.lax.fori_loop(0, jnp.sum(flags).astype(jnp.int32), body, (st, lim))

    more = lambda d: jnp.any(d.trials.phase < 2) | jnp.any(
        d.run & (d.rounds < steps) & (d.upper - d.lower > precision))

    def trial_steps(carry):
        d, stuck, lim = carry
        d = restart(pm, d)
        return d._replace(trials=one(pm, d.eps_t, d.trials)), stuck, lim

    def epoch(carry):
        # Buffers are pruned between epochs, not inside the trial loop: a lax.cond there
        # would copy every variant's buffers on each trial step. A variant that compaction
        # (or the point cap) cannot free is "stuck" until the next epoch: it goes on dropping
        # insertions (bounds stay valid).
        d, lim = carry
        st, lim = prune(d.trials.state, lim)
        d = d._replace(trials=d.trials._replace(state=st))
        go_on = lambda c: more(c[0]) & ~jnp.any(needs(c[0].trials.state, c[2]) & ~c[1])
        d = jax.lax.while_loop(go_on, trial_steps, (d, fixable(st), lim))[0]
        return d, lim

    lim0 = jnp.full(m_n, vector_cap, jnp.int32)
    if compaction or point_cap or vector_cap:
        d = jax.lax.while_loop(lambda c: more(c[0]), epoch, (restart(pm, d), lim0))[0]
    else:
        d = jax.lax.while_loop(lambda c: more(c[0]), trial_steps,
                               (restart(pm, d), jnp.zeros(m_n, bool), lim0))[0]
    states = d.trials.state
    # A last round not yet seen by `_restart` doubles the limit too.
    dl = states.depth_limit
    states = states.replace(depth_limit=jnp.where(d.run & (d.rounds > 0), doubled_limit(dl), dl))
    lower, upper = jax.vmap(lambda p, s: bounds_at_start(p, s, config), in_axes=(axes, 0))(pm, states)
    return states, lower, upper, d.rounds


@partial(jax.jit, static_argnames=("config", "capacity", "compaction", "point_cap", "vector_cap"))
def _run(pm: Prepared, blind: Array, corner: Array, key: Array, precision: Array, steps: Array,
         n_trials=None, *, config: SolverConfig, capacity, compaction: bool = True,
         point_cap: int = 0, vector_cap: int = 0):
    """init, then `drive` (precision [M] float32, steps [M] int32: each variant's budget;
    n_trials [] int32: active trials of config.trials slots; None: all);
    -> (states [M, ...], lower [M], upper [M], rounds [M])."""
    axes = batch_axes(pm)
    states = jax.vmap(lambda p, b, c, e: init(p, config, blind=b, corner=c, capacity=capacity,
                                              precision=e),
                      in_axes=(axes, 0, 0, 0))(pm, blind, corner, precision)
    # One key for all variants (round r: fold_in(key, r)): a key split by position would make a
    # variant's bounds depend on where it sits in the batch.
    base = jnp.broadcast_to(key, (blind.shape[0],))
    return drive(pm, states, base, steps, precision, config, capacity, compaction, point_cap,
                 vector_cap, n_trials)


def _shard(tree, axes, mesh):
    """Lay the leading (variant) axis of the batched leaves over the mesh; replicate the rest."""
    from jax.sharding import NamedSharding, PartitionSpec as P
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    ax = treedef.flatten_up_to(axes) if axes is not None else [0] * len(leaves)
    out = [jax.device_put(l, NamedSharding(mesh, P("variants") if a == 0 else P()))
           for l, a in zip(leaves, ax)]
    return jax.tree_util.tree_unflatten(treedef, out)


def variant_budget(precision, steps, m_n: int):
    """Each variant's budget from scalars or [M] sequences: -> (precision [M] float64 >= 0,
    steps [M] int64 >= 0). A scalar is broadcast; a ValueError names the argument and its bad
    value or length."""
    try:
        prec = np.asarray(precision, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"solve_batch: precision must be a float or [M] floats; got "
                         f"{precision!r}") from None
    if prec.ndim > 1 or (prec.ndim == 1 and prec.shape[0] != m_n):
        raise ValueError(f"solve_batch: precision must be a float or one per variant "
                         f"({m_n}); got shape {prec.shape}")
    prec = np.broadcast_to(prec, (m_n,))
    bad = ~(prec >= 0)                       # negative or NaN
    if bad.any():
        raise ValueError(f"solve_batch: precision must be >= 0; got {prec[bad][0]!r} "
                         f"(variant {int(np.argmax(bad))})")
    st = np.asarray(steps)
    if st.ndim > 1 or (st.ndim == 1 and st.shape[0] != m_n):
        raise ValueError(f"solve_batch: steps must be an int or one per variant ({m_n}); got "
                         f"shape {st.shape}")
    if st.dtype.kind not in "iuf":
        raise ValueError(f"solve_batch: steps must be integers; got {steps!r}")
    st = np.broadcast_to(st, (m_n,))
    bad = ~((st == np.round(st)) & (st >= 0) & (st < 2 ** 31))   # non-integer, NaN, negative
    if bad.any():
        raise ValueError(f"solve_batch: steps must be integers in [0, 2**31); got "
                         f"{st[bad][0]!r} (variant {int(np.argmax(bad))})")
    return prec.copy(), st.astype(np.int64)


def solve_batch(models: Sequence, config: Optional[SolverConfig] = None, key=None, *,
                steps=64, precision=1e-3, capacity=None,
                shard: bool = False, point_cap: int = 0, vector_cap: int = 0,
                trial_slots: int = 0) -> BatchResult:
    """Solve M same-structure variants together: `steps` rounds of the solver's `step`, vmapped
    over the variants inside one jitted program. models: a sequence of POMDPs or of MOMDPs (or
    one stacked model). Returns each variant's AlphaVectors (with actions and owners: they feed
    `simulate` and `.policy` export) and its lower / upper bound at b0 (valid bounds whatever
    `steps` is). Root splits (`solve` on TagAvoid-like b0) are not done here.
    config None: `BATCH_CONFIG` (SolverConfig() with 32 trials per round, not `solve`'s 8).
    precision (float or [M] floats >= 0) and steps (int or [M] ints >= 0): each variant's own
    budget; variant i stops once its gap at b0 is within precision[i] or it has run steps[i]
    rounds (`rounds[i]`), and its bounds are those of a one-variant call with that budget. Both
    enter the program as [M] arrays (a scalar is broadcast here), so scalar and per-variant
    budgets of one batch size share one compiled program; buffers are sized for max(steps).
    point_cap / vector_cap (0 or None, the default: off): in-graph caps of `drive` on the
    upper-bound points per owner and on the vectors a backup scans per owner. They are off by
    default because they drop points and vectors that may still set a bound: at 32 / 64 they left 16 scaled
    Tiger variants' upper bounds up to 35% above the exact value after 64 rounds, where uncapped
    every variant met precision 1e-3 in 6-8 rounds (tests/test_batch_precision.py).
    key: every variant draws its round r from fold_in(key, r), the same for all variants, so a
    variant's bounds do not depend on its position in the batch.
    trial_slots (0: config.trials): run the config.trials trials in a program of this many
    trial slots (the others masked off, `round_start`), its buffers sized for that many; calls
    whose configs differ only in trials <= trial_slots then share ONE compiled program (a sweep
    over solver.trials), and the bounds and policies equal those of the unpadded call (the
    depth is resolved for the real trial count; tests/test_batch.py checks it)."""
    t0 = time.perf_counter()
    config = BATCH_CONFIG if config is None else config
    key = jax.random.key(0) if key is None else key
    momdps, reds = reduce_batch(models, config)
    prec_m, steps_m = variant_budget(precision, steps, len(momdps))   # [M], [M]
    max_steps = int(steps_m.max(initial=0))
    with jax.default_matmul_precision("highest"):
        pm = prepare_batch(momdps)
        y_n = pm.reward.shape[-1]
        config = resolve(config, float(np.max(np.asarray(pm.discount))), y_n)
        # The program's config: trial_slots trial rows (partitionable threefry keeps each
        # row's draws independent of their number; without it no padding).
        slots = max(int(trial_slots or 0), config.trials)
        if not jax.config.jax_threefry_partitionable:
            slots = config.trials
        run_cfg = dataclasses.replace(config, trials=slots)
        a_n, x_n = pm.reward.shape[-3:-1]
        point_cap, vector_cap = int(point_cap or 0), int(vector_cap or 0)   # None: off too
        capacity = tuple(default_capacity(run_cfg, y_n, a_n, x_n, max_steps, point_cap)
                         if capacity is None else capacity)
        compaction = not _fits(capacity, run_cfg, a_n, x_n, max_steps, point_cap)
        two = 2 * config.trials * config.depth
        u_min = min(two, _point_room(config, x_n, point_cap)) if point_cap else two
        if capacity[0] < two or capacity[1] < u_min:
            raise ValueError(f"solve_batch: capacity {capacity} must hold two rounds "
                             f"(2 * trials * depth = {two} vectors, {u_min} points)")
        axes = batch_axes(pm)
        m_n = len(momdps)
        if shard:
            from jax.sharding import Mesh
            devices = np.asarray(jax.devices())
            if m_n % len(devices):
                raise ValueError(f"solve_batch: {m_n} variants cannot be split evenly over "
                                 f"{len(devices)} devices")
            mesh = Mesh(devices, ("variants",))
            pm = _shard(pm, axes, mesh)
        blind, corner = jax.block_until_ready(batched_bounds(pm, axes))
        t_setup = time.perf_counter() - t0
        # Compiled ahead of time (its cost reported apart) and kept per signature; the budget
        # ([M] precision and steps) is traced, so one compilation serves every budget.
        args = (pm, blind, corner, key, jnp.asarray(prec_m, jnp.float32),
                jnp.asarray(steps_m, jnp.int32),
                jnp.int32(config.trials))
        if point_cap and point_cap < 2 * config.trials:
            raise ValueError(f"solve_batch: point_cap {point_cap} must be 0 (no cap) or at least "
                             f"2 * trials = {2 * config.trials}")
        if vector_cap and vector_cap < 2 * config.trials:
            raise ValueError(f"solve_batch: vector_cap {vector_cap} must be 0 (no cap) or at least "
                             f"2 * trials = {2 * config.trials}")
        sig = (signature(*args, run_cfg), capacity, compaction, point_cap, vector_cap,
               bool(shard), len(jax.devices()))
        t_c = time.perf_counter()
        # One compile per signature even when threads (a sweep's groups) ask at once: the
        # second waits for the first's program instead of compiling its own copy.
        with _compile_lock(sig):
            exe = _COMPILED.get(sig)
            if exe is None:
                exe = _COMPILED[sig] = _run.lower(*args, config=run_cfg, capacity=capacity,
                                                  compaction=compaction, point_cap=point_cap,
                                                  vector_cap=vector_cap).compile()
        t_compile = time.perf_counter() - t_c
        states, lower, upper, rounds = jax.block_until_ready(exe(*args))
    t_export = time.perf_counter()
    host = jax.device_get(states)
    pm_host = jax.device_get(pm)
    alphas = []
    for i in range(m_n):
        pick = lambda a, ax: a if ax is None else a[i]
        pm_i = jax.tree_util.tree_map(pick, pm_host, axes)
        st_i = jax.tree_util.tree_map(lambda a: a[i], host)
        al = export(pm_i, st_i, config)
        alphas.append(to_flat_vectors(al, reds[i], np.asarray(pm_i.reward),
                                       float(np.asarray(pm_i.discount))))
    return BatchResult(alphas=alphas, lower=np.asarray(lower, np.float64),
                       upper=np.asarray(upper, np.float64), time_s=time.perf_counter() - t0,
                       steps=max_steps, prepared=pm, state=states,
                       rounds=np.asarray(rounds, np.int64),
                       setup_s=t_setup, compile_s=t_compile,
                       export_s=time.perf_counter() - t_export)


# Compiled in-graph loops by (argument shapes, config, capacity, sharding): a second call on a
# same-shape batch compiles nothing.
_COMPILED = program_cache()
_LOCKS_GUARD = threading.Lock()
_LOCKS: dict = {}


def _compile_lock(sig) -> threading.Lock:
    """The lock of one program signature (created on first use)."""
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(sig, threading.Lock())
