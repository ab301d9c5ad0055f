"""Reductions of the model that is given to the model that is solved, and back: a flat POMDP
whose reachable beliefs always live inside one block of states (RockSample: the robot position
is never uncertain; Tag: likewise) is solved as the MOMDP of its observed blocks
(`observed_blocks`, `blocks_to_momdp`), possibly after a root split of b0; the alpha vectors are
mapped back to full-length flat vectors (`to_flat_vectors`). One model (`reduce_model`) or a
list / stack of same-structure variants (`reduce_batch`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import jax
import numpy as np

from avr.pomdp.bounds import Prepared
from avr.pomdp.model import AlphaVectors, MOMDP, POMDP, ModelError, as_momdp
from avr.pomdp.solver.config import SolverConfig
from avr.pomdp.solver.state import Starts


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


@dataclass(frozen=True)
class Reduction:
    """How a flat POMDP was turned into the MOMDP that is solved (None fields: not at all)."""
    flat: Optional[POMDP] = None
    flat_map: Optional[tuple] = None     # (block [S], index [S], S) for block MOMDPs
    root: Optional[tuple] = None         # (successors of b0, R(b0, a)) for a root split


def blocks_pay(sizes, s_n: int, gain: int) -> bool:
    """Blocks are worth it only where the padded blocks are much smaller than the flat state
    space (Hallway's blocks are 56 states + 4 goal singletons: no gain, and it loses the dense
    path)."""
    return len(sizes) > 1 and gain * int(np.max(sizes)) <= s_n and \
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


def reduce_model(model, config: SolverConfig = SolverConfig()):
    """The MOMDP that `solve` solves for a model, and how to map its vectors back. -> (MOMDP,
    Reduction). A flat POMDP becomes the MOMDP of its observed blocks where that pays, possibly
    after a root split; otherwise X = 1."""
    if isinstance(model, MOMDP):
        return model, Reduction()
    if not isinstance(model, POMDP):
        raise TypeError(f"solve: expected a POMDP or MOMDP, got {type(model).__name__}")
    flat = model
    block, index, sizes = observed_blocks(model)
    root = None
    if not blocks_pay(sizes, model.num_states, config.block_gain):
        # b0 itself may span blocks that every later belief stays inside (TagAvoid.pomdp: the
        # robot's start cell is unknown, and observed from the first step on). Then the first
        # step is backed up on the flat b0 and the rest is solved as a MOMDP.
        succ, r0 = root_successors(model)
        b2, i2, z2 = observed_blocks(model, seeds=[np.nonzero(t > 0)[0] for *_, t in succ])
        if blocks_pay(z2, model.num_states, config.block_gain):
            block, index, sizes = b2, i2, z2
            mix = sum(pr * t for _, _, pr, t in succ) / model.num_actions
            root = (succ, r0)
            model = model.replace(initial_belief=np.asarray(mix, np.float32))
    if blocks_pay(sizes, model.num_states, config.block_gain):
        return (blocks_to_momdp(model, block, index, sizes),
                Reduction(flat=flat, flat_map=(block, index, model.num_states), root=root))
    return as_momdp(model), Reduction(flat=flat)


def root_starts(prepared: Prepared, red: Reduction) -> Starts:
    """Start nodes of the solved MOMDP: the x that b0 holds, or the successors of the flat b0."""
    initial_x = np.asarray(prepared.initial_x)
    initial_y = np.asarray(prepared.initial_y)
    a_n, x_n, y_n = prepared.reward.shape
    if red.root is None:
        roots = np.nonzero(initial_x > 0)[0].astype(np.int32)
        return Starts(x=roots, beliefs=initial_y[roots].astype(np.float32),
                      weight=initial_x[roots].astype(np.float32),
                      action=np.full(len(roots), -1, np.int32), root_reward=np.zeros(a_n, np.float32))
    succ, r0 = red.root
    block, index = red.flat_map[0], red.flat_map[1]
    s_b = np.zeros((len(succ), y_n), np.float32)
    for i, (*_, t) in enumerate(succ):
        s_b[i, index[t > 0]] = t[t > 0]
    return Starts(x=np.asarray([block[np.argmax(t)] for *_, t in succ], np.int32), beliefs=s_b,
                  weight=np.asarray([pr for _, _, pr, _ in succ], np.float32),
                  action=np.asarray([a for a, *_ in succ], np.int32),
                  root_reward=np.asarray(r0, np.float32))


def to_flat_vectors(alphas: AlphaVectors, red: Reduction, reward, discount: float) -> AlphaVectors:
    """Vectors of the solved MOMDP as vectors of the model given to `solve`."""
    if red.flat is None:
        return alphas
    if red.flat_map is not None:
        block, index, s_n = red.flat_map
        lv, la, lo = np.asarray(alphas.values), np.asarray(alphas.action), np.asarray(alphas.x)
        # Entries outside a vector's block get R_min / (1 - gamma), which the vector's
        # conditional plan earns at least from any state: the vectors stay valid lower bounds on
        # every belief. (A corner value such as min_s max_a blind(a, s) would not be: V* at a
        # mixed belief can lie far below every corner's value.)
        floor = float(np.min(reward)) / (1.0 - discount)
        full = np.full((len(la), s_n), floor, np.float32)
        for x in np.unique(lo):         # one block at a time (not one vector: 18,000 of them)
            rows = np.nonzero(lo == x)[0]
            states = np.nonzero(block == x)[0]
            full[np.ix_(rows, states)] = lv[np.ix_(rows, index[states])]
        alphas = AlphaVectors(values=full, action=la.astype(np.int32),
                              x=np.zeros(len(la), np.int32))
    if red.root is not None:
        alphas = _with_root_vector(alphas, red.flat, *red.root)
    return alphas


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
    gamma = float(np.asarray(flat.discount))
    floor = float(np.min(np.asarray(flat.reward))) / (1.0 - gamma)
    best = {}
    for (a, o, pr, t) in succ:
        q = vals @ t
        best.setdefault(a, []).append((o, pr, int(np.argmax(q)), float(q.max())))
    q_low = np.array([r0[a] + gamma * sum(pr * v for _, pr, _, v in best.get(a, []))
                      for a in range(a_n)])
    a = int(np.argmax(q_low))
    table = np.full((o_n, s_n), floor)                                     # alpha_{a,o} [O, S]
    for o, _, i, _ in best[a]:
        table[o] = vals[i]
    nxt = np.einsum("sko,sko->sk", obs[a][ns[a]], table.T[ns[a]])           # [S, K]
    root_vec = np.asarray(flat.reward, np.float64)[a] + gamma * np.sum(p[a] * nxt, -1)
    return AlphaVectors(values=np.concatenate([alphas.values, root_vec[None].astype(np.float32)]),
                        action=np.concatenate([alphas.action, [a]]).astype(np.int32),
                        x=np.concatenate([alphas.x, [0]]).astype(np.int32))


def unstack_models(models):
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
    models = unstack_models(models)
    if not models:
        raise ModelError("solve_batch: no models given")
    kinds = {type(m) for m in models}
    if len(kinds) != 1 or not kinds <= {MOMDP, POMDP}:
        raise ModelError(f"solve_batch: variants must all be POMDPs or all MOMDPs, got "
                         f"{sorted(k.__name__ for k in kinds)}")
    if isinstance(models[0], MOMDP):
        return models, [Reduction() for _ in models]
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
    if blocks_pay(sizes, s_n, config.block_gain):
        flat_map = (block, index, s_n)
        return ([blocks_to_momdp(m, block, index, sizes) for m in models],
                [Reduction(flat=m, flat_map=flat_map) for m in models])
    return [as_momdp(m) for m in models], [Reduction(flat=m) for m in models]
