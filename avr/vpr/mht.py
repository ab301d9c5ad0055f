"""Multiple-hypothesis tracking and action voting (paper 1, Section II-E), as jittable kernels.

H planners, one per hypothesised initial viewpoint, run in parallel (vmapped over H). Each
chooses its action from the shared alpha vectors at its own viewpoint and its own belief over the
route class; the executed action is the one with most votes. Ties (paper): the lowest-cost action
(cost = i C_l + C_b of Section II-C; a7 costs nothing); at equal cost a forward move (FW) beats a
backward one (BW). Where that still ties (equal costs arise only with C_l = 0), the shorter move
wins, then the lower action index, so the rule is total and deterministic.

Paper actions are indexed 0..6 (a1..a7); the MOMDP's K answer actions a7_c collapse into a7.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from avr.vpr.task import MOVE_STEPS, NUM_MOVES, NUM_PAPER_ACTIONS, TERMINATE

Array = jax.Array

STEP_EIGHTHS = np.concatenate([MOVE_STEPS, [0]]).astype(np.int32)   # [7] move in units of L/8


def paper_action_costs(image_cost, move_cost):
    """[7] action-observation cost of a1..a7: |i| C_l + C_b for moves, 0 for a7 (jnp, vmappable)."""
    steps = jnp.abs(jnp.asarray(STEP_EIGHTHS, jnp.float32))
    moves = steps * move_cost + image_cost
    return jnp.where(jnp.arange(NUM_PAPER_ACTIONS) == TERMINATE, 0.0, moves)


def tie_rank(costs: Array) -> Array:
    """[7] position of each action in the tie-break order (0 = preferred) for costs [7].

    Order: lower cost, then forward before backward, then shorter move, then lower index.
    """
    steps = jnp.asarray(STEP_EIGHTHS)
    backward = (steps < 0).astype(jnp.int32)
    length = jnp.abs(steps)
    idx = jnp.arange(NUM_PAPER_ACTIONS)
    ca, cb = costs[:, None], costs[None, :]
    # before[a, b]: b precedes a.
    before = ((cb < ca)
              | ((cb == ca) & (backward[None] < backward[:, None]))
              | ((cb == ca) & (backward[None] == backward[:, None]) & (length[None] < length[:, None]))
              | ((cb == ca) & (backward[None] == backward[:, None]) & (length[None] == length[:, None])
                 & (idx[None] < idx[:, None])))
    return before.sum(axis=1).astype(jnp.int32)


def vote(choices: Array, weights: Array, costs: Array) -> Array:
    """Aggregate H votes. choices [H] int (paper actions 0..6), weights [H] (0 = abstain) -> [] int32."""
    counts = jnp.zeros(NUM_PAPER_ACTIONS, jnp.float32).at[choices].add(weights)
    rank = tie_rank(costs)
    # Most votes first; among equal counts the smallest rank. Counts are integers (or exact
    # sums of weights), so comparing count * 8 - rank orders them lexicographically.
    key = counts * (NUM_PAPER_ACTIONS + 1) - rank
    return jnp.argmax(key).astype(jnp.int32)


def paper_q(alphas, g: Array, belief: Array, num_actions: int) -> Array:
    """Per-action values at grid viewpoint g from alpha vectors: [7] (-inf where no vector).

    Q(a) = max over vectors n owned by g with action a of alpha_n . b (the SARSOP policy picks the
    argmax over all a); a7 = max over the answer actions a7_c. belief [C]. Padding vectors have
    owner x = -1.
    """
    scores = jnp.where(alphas.x == g, alphas.values @ belief, -jnp.inf)               # [N]
    per_action = jax.ops.segment_max(scores, alphas.action, num_segments=num_actions)  # [A]
    return jnp.concatenate([per_action[:NUM_MOVES], per_action[NUM_MOVES:].max(keepdims=True)])


def legal_paper_actions(position: Array, route_length: int) -> Array:
    """[7] bool: moves that keep the continuous position (frames) inside [0, L - 1]; a7 always."""
    dest = position + jnp.asarray(STEP_EIGHTHS, jnp.float32) * (route_length / 8.0)
    ok = (dest >= 0.0) & (dest <= route_length - 1.0)
    return ok.at[TERMINATE].set(True)


def choose(q: Array, mask: Array) -> Array:
    """argmax of q over allowed actions; a7 if nothing allowed has a finite value. [7] -> []."""
    masked = jnp.where(mask, q, -jnp.inf)
    best = jnp.argmax(masked)
    return jnp.where(jnp.isfinite(masked[best]), best, TERMINATE).astype(jnp.int32)


def grid_index(position: Array, route_length: int, cells: int) -> Array:
    """Nearest grid point (spacing L / G) of continuous positions (frames)."""
    # floor(z + 1/2), not rint: rint rounds halves to even, so rint(z + k) != rint(z) + k for odd
    # k, and a move of k cells must shift the grid index by exactly k.
    return jnp.clip(jnp.floor(position * cells / route_length + 0.5), 0, cells).astype(jnp.int32)


def hypotheses_step(alphas, positions: Array, beliefs: Array, costs: Array, *, route_length: int,
                    cells: int, num_actions: int, moves_made=0, horizon: int = 0):
    """One MHT decision. positions [H] (frames), beliefs [H, C] -> (action [], votes [H], mask [7]).

    moves_made, horizon: with a step-capped MOMDP (task.horizon = T > 0) the alpha vectors are
    owned by x = g + (G + 1) min(t, T), t the moves made so far.

    An action is allowed only if it is legal under every hypothesis (the robot cannot tell which
    hypothesis is right, so it never risks leaving the route).
    """
    mask = jax.vmap(legal_paper_actions, in_axes=(0, None))(positions, route_length).all(0)   # [7]
    g = grid_index(positions, route_length, cells)                                           # [H]
    if horizon > 0:
        g = g + (cells + 1) * jnp.minimum(moves_made, horizon)
    q = jax.vmap(paper_q, in_axes=(None, 0, 0, None))(alphas, g, beliefs, num_actions)       # [H, 7]
    votes = jax.vmap(choose, in_axes=(0, None))(q, mask)                                     # [H]
    return vote(votes, jnp.ones(votes.shape, jnp.float32), costs), votes, mask
