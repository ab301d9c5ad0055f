"""Many same-shape variants solved at once: the solver's `step` under an in-graph driver.

`solve` (avr.pomdp.solver) is an anytime host loop around one model. Sweeps (a grid of costs,
sensor accuracies, discounts) instead want many variants of one *structure* solved together.
`solve_batch` runs the same algorithm (trials guided by both bounds, backups of both bounds)
as one jitted program: a `lax.fori_loop` over `steps` rounds of `vmap(step)` over the variants,
with in-graph pruning at fixed capacity (`solver.compact`) when a buffer fills:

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
import time
from dataclasses import dataclass
from functools import partial
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from avr.pomdp.bounds import (BOUND_MAX_ITERS, Prepared, batch_axes, bound_iterations, bound_start,
                              prepare_batch)
from avr.pomdp.model import AlphaVectors, MOMDP, POMDP, ModelError, as_momdp
from avr.pomdp.solver import (SolverConfig, SolverState, _Reduction, _Trials, _backup_point,
                              _blocks_pay, _dedupe, _insert_points, _insert_vectors, _resolve,
                              _root_values, _start_probs, _start_values, _to_flat_vectors,
                              blocks_to_momdp, bounds_at_start, compact, export, init,
                              observed_blocks, step, trial_depth)

Array = jax.Array


@dataclass(frozen=True)
class BatchResult:
    """Per-variant results of `solve_batch`."""
    alphas: list          # M AlphaVectors, over the given models' states
    lower: np.ndarray     # [M] lower bound at b0
    upper: np.ndarray     # [M] upper bound at b0
    time_s: float         # wall time of the whole call (compilation included)
    steps: int            # the most rounds asked for
    prepared: Prepared    # stacked (float leaves [M, ...])
    state: SolverState    # stacked final states ([M, ...])
    rounds: int = 0       # rounds run (fewer than steps when every variant's gap closed first)


def _unstack(models):
    """A sequence of models, or one stacked model (leading axis M on every array leaf)."""
    if isinstance(models, (MOMDP, POMDP)):
        lead = np.shape(models.next_prob)[0]
        rank = 5 if isinstance(models, MOMDP) else 4
        if np.ndim(models.next_prob) != rank:
            raise ModelError("solve_batch: a single model is not a stacked batch (give a list)")
        return [jax.tree_util.tree_map(lambda a: a[i], models) for i in range(lead)]
    return list(models)


def reduce_batch(models, config: SolverConfig):
    """The variants as MOMDPs of one structure, and the shared reduction (blocks) of flat ones.
    -> (MOMDPs, reductions per variant)."""
    models = _unstack(models)
    if not models:
        raise ModelError("solve_batch: no models given")
    kinds = {type(m) for m in models}
    if len(kinds) != 1 or not kinds <= {MOMDP, POMDP}:
        raise ModelError(f"solve_batch: variants must all be POMDPs or all MOMDPs, got "
                         f"{sorted(k.__name__ for k in kinds)}")
    if isinstance(models[0], MOMDP):
        return models, [_Reduction() for _ in models]
    shapes = {(np.shape(m.next_prob), np.shape(m.observation)) for m in models}
    if len(shapes) != 1:
        raise ModelError(f"solve_batch: variants differ in shape: {sorted(shapes)}")
    # Blocks from the union of the variants' positive entries: one partition serves all.
    union = models[0].replace(
        next_prob=np.mean([np.asarray(m.next_prob, np.float64) for m in models], 0),
        observation=np.mean([np.asarray(m.observation, np.float64) for m in models], 0),
        initial_belief=np.mean([np.asarray(m.initial_belief, np.float64) for m in models], 0))
    block, index, sizes = observed_blocks(union)
    s_n = models[0].num_states
    if _blocks_pay(sizes, s_n, config.block_gain):
        flat_map = (block, index, s_n)
        return ([blocks_to_momdp(m, block, index, sizes) for m in models],
                [_Reduction(flat=m, flat_map=flat_map) for m in models])
    return [as_momdp(m) for m in models], [_Reduction(flat=m) for m in models]


def default_capacity(config: SolverConfig, y_n: int):
    """(N, U) for a batch: room for four rounds of insertions (at least 1024 vectors)."""
    per_round = config.trials * config.depth
    n_cap = 1 << max(int(max(4 * per_round, 1024)) - 1, 1).bit_length()
    return n_cap, 2 * n_cap


def _batched_bounds(pm: Prepared, axes: Prepared):
    """Blind lower [M, A, X, Y] and corner upper [M, X, Y] bounds of every variant, converged
    (or BOUND_MAX_ITERS / 20 / (1 - discount) steps, whichever is more)."""
    gamma = float(np.max(np.asarray(pm.discount)))
    iters = int(max(BOUND_MAX_ITERS, 20.0 / (1.0 - gamma)))
    run = lambda kind, q: jax.vmap(lambda p, qq: bound_iterations(p, qq, iters, kind=kind)[0],
                                   in_axes=(axes, 0))(pm, q)
    start = lambda kind: jax.vmap(lambda p: bound_start(p, kind), in_axes=(axes,))(pm)
    blind = run("blind", start("blind"))
    q = run("qmdp", start("qmdp"))
    if not pm.singleton_groups:
        q = run("fib", q)
    return blind, q.max(1)


# ----------------------------------------------------------------------------------------------
# The batched round. `vmap(step)` vmaps the round's while_loop, whose trip count differs between
# variants: JAX then turns every iteration into select(still running, new carry, old carry) over
# the whole carry, i.e. a copy of every variant's buffers (vectors, points, index tables) per
# trial step, which made the batch cost scale with the capacity instead of the vectors in use.
# Here the while_loop runs OUTSIDE the vmap with an unbatched predicate (some variant still
# running) and its body is vmap(one trial step) in which a finished variant is a no-op (its
# insertions are masked off, its small carry kept): the buffers are only ever written in place.
# Per variant the result is exactly `solver.step` (tests/test_batch.py checks it).

def _round_start(pm: Prepared, st: SolverState, key: Array, run: Array, cfg: SolverConfig):
    """One variant's start of a round: the bounds at b0, the trials' start nodes and targets
    (as in solver.step / solver._round) -> (carry, eps_t [B], lower [], upper [])."""
    lo_r, up_r = _start_values(pm, st, cfg)
    lower, upper, q_lo, q_up = _root_values(pm, st, lo_r, up_r)
    start_p = _start_probs(pm, st, cfg, lo_r, up_r, q_lo, q_up)
    eps = jnp.maximum(cfg.kappa * (upper - lower), 0.5 * st.target_gap).astype(jnp.float32)
    trials, depth, y_n = cfg.trials, cfg.depth, pm.shape[2]
    key, k_root, k_eps = jax.random.split(key, 3)
    i0 = jax.random.categorical(k_root, jnp.log(start_p), shape=(trials,))
    x0, b0 = st.start_x[i0].astype(jnp.int32), st.start_beliefs[i0]
    eps_t = eps * jax.random.uniform(k_eps, (trials,), minval=cfg.kappa_spread, maxval=1.0)
    c = _Trials(phase=jnp.where(run, 0, 2).astype(jnp.int32), t=jnp.int32(0),
                t_end=jnp.int32(0), x=x0, belief=b0, active=jnp.ones(trials, bool),
                path_x=jnp.zeros((depth, trials), jnp.int32),
                path_beliefs=jnp.zeros((depth, trials, y_n), b0.dtype),
                path_active=jnp.zeros((depth, trials), bool), key=key, state=st)
    return c, eps_t, lower, upper


def _trial_step(pm: Prepared, eps_t: Array, c: _Trials, cfg: SolverConfig) -> _Trials:
    """One iteration of solver._round's loop for one variant (forward step of the B trials, or
    backup of one path depth), a no-op once the variant's round is done (phase 2)."""
    single_x = pm.succ.shape[0] == 1
    trials, depth = cfg.trials, cfg.depth
    gamma = pm.discount
    running = c.phase < 2
    fwd = c.phase == 0
    t = jnp.where(fwd, c.t, c.t - 1)
    t_safe = jnp.clip(t, 0, depth - 1)
    xin = jnp.where(fwd, c.x, c.path_x[t_safe])
    bin_ = jnp.where(fwd, c.belief, c.path_beliefs[t_safe])
    vin = jnp.where(fwd, c.active, c.path_active[t_safe])
    st = c.state
    tol = st.improve_tol
    rows = jnp.arange(trials)
    out = jax.vmap(lambda xx, bb: _backup_point(pm, st, xx, bb, single_x, cfg))(xin, bin_)

    ok = _dedupe(xin, bin_, vin & ~fwd & running)
    st = _insert_vectors(st, out.new_vector, bin_, out.new_action, xin,
                         ok & (out.new_lower > out.lower_here + tol), out.new_children)
    st = _insert_points(st, bin_, out.new_upper, xin, ok & (out.new_upper < out.upper_here - tol))

    key, k_a, k_o = jax.random.split(c.key, 3)
    thresh = eps_t * gamma ** (-t_safe.astype(bin_.dtype))
    gap = out.upper_here - out.lower_here
    q_up = out.q_upper + 1e-6 * tol * jax.random.uniform(k_a, out.q_upper.shape)
    act = jnp.argmax(q_up, axis=-1)
    if cfg.explore > 0:
        k_x, k_r = jax.random.split(jax.random.fold_in(k_a, 1))
        plausible = out.q_upper >= jnp.max(out.q_lower, axis=-1, keepdims=True)
        other = jax.random.categorical(k_r, jnp.where(plausible, 0.0, -jnp.inf), axis=-1)
        explore = (rows > 0) & (jax.random.uniform(k_x, (trials,)) < cfg.explore) & \
            jnp.any(plausible, axis=-1)
        act = jnp.where(explore, other, act)
    sel = lambda arr: jnp.take_along_axis(arr, act[:, None, None], axis=1)[:, 0]
    excess = jnp.maximum(sel(out.succ_upper) - sel(out.succ_lower)
                         - sel(out.succ_prob) * (thresh / gamma)[:, None], 0.0)
    has = jnp.any(excess > 0, axis=-1)
    pick = jax.random.categorical(k_o, jnp.log(jnp.where(has[:, None], excess, 1.0)), axis=-1)
    nb = out.successors[rows, act, pick]
    nb = nb / jnp.maximum(nb.sum(-1, keepdims=True), 1e-30)
    nx = pm.live_x[xin, act, pick]
    active = c.active & (gap > thresh) & has
    path_x = c.path_x.at[t_safe].set(jnp.where(fwd, xin, c.path_x[t_safe]))
    path_b = c.path_beliefs.at[t_safe].set(jnp.where(fwd, bin_, c.path_beliefs[t_safe]))
    path_v = c.path_active.at[t_safe].set(jnp.where(fwd, c.active, c.path_active[t_safe]))
    t_new = jnp.where(fwd, t + 1, t)
    go_back = fwd & ((t_new >= depth) | ~jnp.any(active))
    phase = jnp.where(go_back, 1, jnp.where(~fwd & (t <= 0), 2, c.phase))
    return _Trials(phase=jnp.where(running, phase, c.phase).astype(jnp.int32),
                   t=jnp.where(running, t_new, c.t),
                   t_end=jnp.where(go_back, t_new, c.t_end), x=jnp.where(fwd, nx, c.x),
                   belief=jnp.where(fwd, nb, c.belief), active=jnp.where(fwd, active, c.active),
                   path_x=path_x, path_beliefs=path_b, path_active=path_v, key=key, state=st)


def batched_step(pm: Prepared, states: SolverState, keys: Array, run: Array,
                 config: SolverConfig):
    """One round of every variant whose `run` [M] is set (the others are left unchanged), with
    the round's loop outside the vmap. Per variant the same as `solver.step(pm_i, state_i,
    keys[i], config)`. Traceable; config must be resolved (config.depth set).
    -> (states, lower [M], upper [M] at b0 before the round, depth [M])."""
    axes = batch_axes(pm)
    c, eps_t, lower, upper = jax.vmap(lambda p, s, k, r: _round_start(p, s, k, r, config),
                                      in_axes=(axes, 0, 0, 0))(pm, states, keys, run)
    one = jax.vmap(lambda p, e, cc: _trial_step(p, e, cc, config), in_axes=(axes, 0, 0))
    c = jax.lax.while_loop(lambda cc: jnp.any(cc.phase < 2), lambda cc: one(pm, eps_t, cc), c)
    return c.state, lower, upper, c.t_end


@partial(jax.jit, static_argnames=("config", "steps", "capacity"))
def _run(pm: Prepared, blind: Array, corner: Array, key: Array, precision: Array, *,
         config: SolverConfig, steps: int, capacity):
    """init, then up to `steps` rounds of `batched_step` (stopping early once every variant's
    gap at b0 is within precision; converged variants skip their rounds), with in-graph
    compaction of full buffers; -> (states [M, ...], lower [M], upper [M], rounds [])."""
    axes = batch_axes(pm)
    states = jax.vmap(lambda p, b, c: init(p, config, blind=b, corner=c, capacity=capacity,
                                           precision=precision), in_axes=(axes, 0, 0))(pm, blind, corner)
    n_cap, u_cap = capacity
    per_round = config.trials * config.depth
    m_n = blind.shape[0]
    bounds = jax.vmap(lambda p, s: bounds_at_start(p, s, config), in_axes=(axes, 0))

    def body(carry):
        i, states, key, run = carry
        key, sub = jax.random.split(key)
        full = (states.num_lower + per_round > config.fill_ratio * n_cap) | \
            (states.num_upper + per_round > config.fill_ratio * u_cap) | states.overflow

        def prune(s):
            pruned = jax.vmap(lambda st: compact(st, config))(s)
            pick = lambda a, b: jnp.where(full.reshape((m_n,) + (1,) * (a.ndim - 1)), a, b)
            return jax.tree_util.tree_map(pick, pruned, s)

        # The predicate is over all variants (unbatched), so the pruning runs only when needed.
        states = jax.lax.cond(jnp.any(full), prune, lambda s: s, states)
        states, lower, upper, _ = batched_step(pm, states, jax.random.split(sub, m_n), run,
                                               config)
        # `run` is the gap before this round: a variant that converged during it runs one more
        # round at most (one round of information is cheaper than a second bounds evaluation).
        return i + 1, states, key, run & (upper - lower > precision)

    cond = lambda carry: (carry[0] < steps) & jnp.any(carry[3])
    rounds, states, _, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), states, key,
                                                           jnp.ones(m_n, bool)))
    lower, upper = bounds(pm, states)
    return states, lower, upper, rounds


def _shard(tree, axes, mesh):
    """Lay the leading (variant) axis of the batched leaves over the mesh; replicate the rest."""
    from jax.sharding import NamedSharding, PartitionSpec as P
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    ax = treedef.flatten_up_to(axes) if axes is not None else [0] * len(leaves)
    out = [jax.device_put(l, NamedSharding(mesh, P("variants") if a == 0 else P()))
           for l, a in zip(leaves, ax)]
    return jax.tree_util.tree_unflatten(treedef, out)


def solve_batch(models: Sequence, config: Optional[SolverConfig] = None, key=None, *,
                steps: int = 64, precision: float = 1e-3, capacity=None,
                shard: bool = False) -> BatchResult:
    """Solve M same-structure variants together: `steps` rounds of the solver's `step`, vmapped
    over the variants inside one jitted program. models: a sequence of POMDPs or of MOMDPs (or
    one stacked model). Returns each variant's AlphaVectors (with actions and owners: they feed
    `simulate` and `.policy` export) and its lower / upper bound at b0 (valid bounds whatever
    `steps` is). Root splits (`solve` on TagAvoid-like b0) are not done here."""
    t0 = time.perf_counter()
    config = SolverConfig() if config is None else config
    key = jax.random.key(0) if key is None else key
    momdps, reds = reduce_batch(models, config)
    with jax.default_matmul_precision("highest"):
        pm = prepare_batch(momdps)
        y_n = pm.reward.shape[-1]
        config = _resolve(config, float(np.max(np.asarray(pm.discount))), y_n)
        capacity = tuple(default_capacity(config, y_n) if capacity is None else capacity)
        if capacity[0] < 2 * config.trials * config.depth or capacity[1] < 2 * config.trials * config.depth:
            raise ValueError(f"solve_batch: capacity {capacity} must hold two rounds "
                             f"(2 * trials * depth = {2 * config.trials * config.depth})")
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
        blind, corner = _batched_bounds(pm, axes)
        states, lower, upper, rounds = _run(pm, blind, corner, key, jnp.float32(precision),
                                            config=config, steps=int(steps), capacity=capacity)
        states = jax.block_until_ready(states)
    host = jax.device_get(states)
    pm_host = jax.device_get(pm)
    alphas = []
    for i in range(m_n):
        pick = lambda a, ax: a if ax is None else a[i]
        pm_i = jax.tree_util.tree_map(pick, pm_host, axes)
        st_i = jax.tree_util.tree_map(lambda a: a[i], host)
        al = export(pm_i, st_i, config)
        alphas.append(_to_flat_vectors(al, reds[i], np.asarray(pm_i.reward),
                                       float(np.asarray(pm_i.discount))))
    return BatchResult(alphas=alphas, lower=np.asarray(lower, np.float64),
                       upper=np.asarray(upper, np.float64), time_s=time.perf_counter() - t0,
                       steps=int(steps), prepared=pm, state=states, rounds=int(rounds))
