"""Executing an alpha-vector policy: greedy action, value, and one-step lookahead.

A policy is a set of alpha vectors, each owned by one observed value x (SARSOP's `obsValue`).
At (x, b_y) only the vectors owned by x compete:

    V(x, b) = max_{n : x_n = x} alpha_n . b            best_action = action of that argmax

One-step lookahead (as SARSOP's simulator does with its lookahead option) re-chooses the action:

    Q(a) = R(x, b, a) + gamma * sum_{x', o} p(x', o | x, b, a) V(x', b'_{a, x', o})
         = R(x, b, a) + gamma * sum_{x', o} max_{n : x_n = x'} alpha_n . joint_{a, x', o}

where joint is the unnormalised posterior of `avr.pomdp.belief.momdp_predict` times the
observation likelihood (so p(x', o) = joint.sum() and the normalisation cancels in the product).

Every function here accepts either plain `AlphaVectors` (vectors of other x masked out; the
lookahead then tries every x') or a `Policy` made once on the host by `prepare_policy(model,
alphas)`, which adds the model's distinct x' successors of each (a, x) (C of them, so lookahead
costs A * C * O * N * Y, not A * X * O * N * Y) and, where it pays, groups the vectors by owner
x so that a lookup touches only the M vectors of one x. Simulations use the `Policy` form.

Padding rows (x = -1, `avr.pomdp.model.pad_alphas`, so that policies of stacked variants have one
N) are owned by no x and never chosen; `prepare_policy` drops them, `check_alphas` refuses them.

Conventions for gaps: where x owns no vector, `value` is -inf and `best_action` is action 0;
in lookahead such an (x', o) branch contributes 0. `uncovered_x` lists the reachable x values a
policy has no vector for, so callers can warn before simulating.

All kernels are single-instance and jittable; `*_batch` versions are vmapped over beliefs.
"""
from __future__ import annotations

from typing import Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.model import MOMDP, AlphaVectors, as_momdp, drop_padding

Array = jax.Array


class PolicyError(ValueError):
    """Alpha vectors do not fit a model (wrong vector length, owner x out of range).

    `str(err)` is "SOURCE: DETAIL"; `detail` is the message alone and `vector` the index of the
    offending vector (None when the whole set is at fault), so a caller holding the file can
    point at its line.
    """

    def __init__(self, source: str, detail: str, vector: Optional[int] = None):
        self.source, self.detail, self.vector = source, detail, vector
        super().__init__(f"{source}: {detail}" if source else detail)


@struct.dataclass
class Policy:
    """Alpha vectors plus lookup tables for fast execution (built on the host by `prepare_policy`).

    Two lookup modes (static `grouped`):
      grouped: vectors sorted by owner x; rows start[x] .. start[x] + count[x] - 1 belong to x and
               a window of `width` rows is sliced per lookup (cost M * Y, but under vmap the slice
               becomes a gather of [B, M, Y]); `width` rows of padding keep every window in range.
      masked:  one matmul against all N vectors, other owners masked out (cost N * Y, no gather).
    `prepare_policy` groups only where it saves at least GROUP_SAVING times the work.
    """
    values: Array        # [N + M, Y] float32 (sorted by owner x when grouped)
    action: Array        # [N + M] int32
    owner: Array         # [N + M] int32  owner x of each row (padding rows: -1)
    start: Array         # [X] int32  first row owned by x
    count: Array         # [X] int32  number of rows owned by x
    next_x_set: Array    # [A, X, C] int32  distinct x' reachable from (a, x), padded with x
    next_x_valid: Array  # [A, X, C] bool
    width: int = struct.field(pytree_node=False)     # M = max count over x (at least 1)
    grouped: bool = struct.field(pytree_node=False)

    @property
    def num_vectors(self) -> int:
        return int(self.values.shape[0]) - self.width

    @property
    def num_successor_x(self) -> int:
        return int(self.next_x_set.shape[2])


# Group vectors by owner only when the window M is at most 1/GROUP_SAVING of all N vectors:
# below that the gather costs more than the masked matmul saves.
GROUP_SAVING = 4


AlphaLike = Union[AlphaVectors, Policy]


# ----------------------------------------------------------------------------------------------
# Host side: validation and the grouped form.

def check_alphas(model, alphas: AlphaVectors, source: str = "policy") -> None:
    """Raise PolicyError unless the vectors have the model's hidden-state length and valid owners."""
    num_x, num_y = _num_xy(model)
    values = np.asarray(alphas.values)
    owner = np.asarray(alphas.x)
    action = np.asarray(alphas.action)
    if values.ndim != 2 or values.shape[0] == 0:
        raise PolicyError(source, f"expected a non-empty [N, Y] set of alpha vectors, "
                                  f"got shape {values.shape}")
    if values.shape[1] != num_y:
        kind = "hidden states y" if isinstance(model, MOMDP) and num_x > 1 else "states"
        raise PolicyError(source, f"alpha vectors have length {values.shape[1]} but the model has "
                                  f"{num_y} {kind}")
    if owner.shape != (values.shape[0],) or action.shape != (values.shape[0],):
        raise PolicyError(source, f"action {action.shape} and x {owner.shape} must be "
                                  f"[N={values.shape[0]}]")
    bad = (owner < 0) | (owner >= num_x)
    if bad.any():
        i = int(np.argmax(bad))
        raise PolicyError(source, f"vector {i} has obsValue {int(owner[i])}, outside [0, {num_x})",
                          vector=i)
    bad = (action < 0) | (action >= model.num_actions)
    if bad.any():
        i = int(np.argmax(bad))
        raise PolicyError(source, f"vector {i} has action {int(action[i])}, outside "
                                  f"[0, {model.num_actions})", vector=i)
    if not np.isfinite(values).all():
        i = int(np.argwhere(~np.isfinite(values))[0, 0])
        raise PolicyError(source, f"vector {i} has a non-finite entry", vector=i)


def _num_xy(model):
    if isinstance(model, MOMDP):
        return model.num_x, model.num_y
    return 1, model.num_states


def successor_x_sets(model: MOMDP):
    """Distinct x' with p > 0 from each (a, x): (set [A, X, C] int32, valid [A, X, C] bool)."""
    next_x = np.asarray(model.next_x)
    live = np.asarray(model.next_prob) > 0
    num_a, num_x = next_x.shape[:2]
    pairs = []                                            # per action: unique codes x * X + x'
    for a in range(num_a):
        src = np.broadcast_to(np.arange(num_x)[:, None, None], next_x[a].shape)
        pairs.append(np.unique(src[live[a]].astype(np.int64) * num_x + next_x[a][live[a]]))
    width = max(1, max(int(np.bincount(p // num_x, minlength=num_x).max(initial=0)) for p in pairs))
    table = np.broadcast_to(np.arange(num_x, dtype=np.int32)[None, :, None],
                            (num_a, num_x, width)).copy()
    valid = np.zeros((num_a, num_x, width), dtype=bool)
    for a, codes in enumerate(pairs):
        src, dst = codes // num_x, codes % num_x
        # Rank of each code within its source x (codes are sorted, so sources are contiguous).
        first = np.searchsorted(src, src, side="left")
        slot = np.arange(len(codes)) - first
        table[a, src, slot] = dst
        valid[a, src, slot] = True
    return table, valid


def prepare_policy(model, alphas: AlphaVectors, source: str = "policy",
                   grouped: Optional[bool] = None) -> Policy:
    """Validate alpha vectors against a model and build the lookup tables (host side, NumPy).

    Padding rows (x = -1, see `pad_alphas`) are dropped first.
    grouped None: group by owner x only where that saves >= GROUP_SAVING times the work.
    """
    momdp = as_momdp(model)
    alphas = drop_padding(alphas)
    check_alphas(momdp, alphas, source)
    values = np.asarray(alphas.values, dtype=np.float32)
    action = np.asarray(alphas.action, dtype=np.int32)
    owner = np.asarray(alphas.x, dtype=np.int64)
    order = np.argsort(owner, kind="stable")
    count = np.bincount(owner, minlength=momdp.num_x)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    width = max(1, int(count.max()))
    if grouped is None:
        grouped = width * GROUP_SAVING <= len(owner)
    table, valid = successor_x_sets(momdp)
    return Policy(values=np.concatenate([values[order], np.zeros((width, values.shape[1]),
                                                                  np.float32)]),
                  action=np.concatenate([action[order], np.zeros(width, np.int32)]),
                  owner=np.concatenate([owner[order], np.full(width, -1)]).astype(np.int32),
                  start=start.astype(np.int32), count=count.astype(np.int32),
                  next_x_set=table, next_x_valid=valid, width=width, grouped=bool(grouped))


def step_floats(policy: Policy, num_actions: int, num_observations: int, lookahead: bool) -> int:
    """Rough size (in floats) of the temporaries of one policy lookup, for chunking batches."""
    num_y = int(policy.values.shape[1])
    rows = policy.width if policy.grouped else int(policy.values.shape[0])
    gathered = policy.width * num_y if policy.grouped else 0
    if not lookahead:
        return gathered + rows + num_y
    per_branch = gathered + num_observations * (rows + num_y)
    return num_actions * policy.num_successor_x * per_branch


def uncovered_x(model, alphas: AlphaVectors) -> list:
    """Observed values reachable from the initial x support that own no alpha vector."""
    momdp = as_momdp(model)
    owned = np.zeros(momdp.num_x, bool)
    owned[np.asarray(drop_padding(alphas).x)] = True
    table, valid = successor_x_sets(momdp)
    seen = np.asarray(momdp.initial_x) > 0
    frontier = seen.copy()
    while frontier.any():
        nxt = np.zeros_like(seen)
        nxt[table[:, frontier][valid[:, frontier]]] = True
        frontier = nxt & ~seen
        seen |= nxt
    return [int(i) for i in np.flatnonzero(seen & ~owned)]


# ----------------------------------------------------------------------------------------------
# Jittable kernels.

def _owned(alphas: AlphaLike, x: Array):
    """Candidate vectors for observed value x: (values [M, Y], action [M], mask [M])."""
    alphas = jax.tree.map(jnp.asarray, alphas)     # NumPy leaves cannot be indexed by tracers
    if isinstance(alphas, Policy) and alphas.grouped:
        start = alphas.start[x]
        values = jax.lax.dynamic_slice_in_dim(alphas.values, start, alphas.width, axis=0)
        action = jax.lax.dynamic_slice_in_dim(alphas.action, start, alphas.width, axis=0)
        mask = jnp.arange(alphas.width) < alphas.count[x]
        return values, action, mask
    if isinstance(alphas, Policy):
        return alphas.values, alphas.action, alphas.owner == x
    return alphas.values, alphas.action, alphas.x == x


def _best(alphas: AlphaLike, x: Array, belief_y: Array):
    values, action, mask = _owned(alphas, x)
    scores = jnp.where(mask, values @ belief_y, -jnp.inf)              # [M]
    best = jnp.argmax(scores)
    found = mask.any()
    return jnp.where(found, scores[best], -jnp.inf), jnp.where(found, action[best], 0)


def value(alphas: AlphaLike, x: Array, belief_y: Array) -> Array:
    """V(x, b) = max over vectors owned by x of alpha . b. belief_y [Y] -> [] (-inf if x owns none)."""
    return _best(alphas, x, belief_y)[0]


def best_action(alphas: AlphaLike, x: Array, belief_y: Array) -> Array:
    """Action of the vector owned by x maximising alpha . b. belief_y [Y] -> [] int32."""
    return _best(alphas, x, belief_y)[1].astype(jnp.int32)


def lookahead_values(model, alphas: AlphaLike, x: Array, belief_y: Array) -> Array:
    """One-step lookahead Q(a) for every action. belief_y [Y] -> [A]."""
    from avr.pomdp.belief import momdp_predict

    model = as_momdp(model)
    alphas = jax.tree.map(jnp.asarray, alphas)
    num_a, num_x = model.next_prob.shape[:2]
    if isinstance(alphas, Policy):
        candidates = alphas.next_x_set[:, x]                             # [A, C]
        valid = alphas.next_x_valid[:, x]                                # [A, C]
    else:
        candidates = jnp.broadcast_to(jnp.arange(num_x), (num_a, num_x))
        valid = jnp.ones((num_a, num_x), bool)

    def branch(a, x_next):
        """sum_o max_{n owned by x'} alpha_n . joint_{a, x', o}; 0 where p(x', o) = 0."""
        predicted = momdp_predict(model, x, belief_y, a, x_next)             # [Y]
        joint = predicted[None, :] * model.observation[a, x_next].T          # [O, Y]
        values, _, mask = _owned(alphas, x_next)
        scores = jnp.where(mask[None, :], joint @ values.T, -jnp.inf)        # [O, M]
        best = scores.max(axis=1)                                            # [O]
        keep = (joint.sum(axis=1) > 0) & mask.any()
        return jnp.where(keep, best, 0.0).sum()

    def q_of(a, xs, ok):
        future = jax.vmap(branch, in_axes=(None, 0))(a, xs)                  # [C]
        immediate = belief_y @ model.reward[a, x]
        return immediate + model.discount * jnp.where(ok, future, 0.0).sum()

    return jax.vmap(q_of)(jnp.arange(num_a), candidates, valid)              # [A]


def lookahead_action(model, alphas: AlphaLike, x: Array, belief_y: Array) -> Array:
    """argmax_a of `lookahead_values` (first maximiser on ties). belief_y [Y] -> [] int32."""
    return jnp.argmax(lookahead_values(model, alphas, x, belief_y)).astype(jnp.int32)


# Batched over beliefs: x [B] int, belief_y [B, Y].
best_action_batch = jax.jit(jax.vmap(best_action, in_axes=(None, 0, 0)))
value_batch = jax.jit(jax.vmap(value, in_axes=(None, 0, 0)))
lookahead_action_batch = jax.jit(jax.vmap(lookahead_action, in_axes=(None, None, 0, 0)))
lookahead_values_batch = jax.jit(jax.vmap(lookahead_values, in_axes=(None, None, 0, 0)))
