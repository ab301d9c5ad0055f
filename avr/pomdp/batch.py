"""Batched point-based value iteration: many problem variants of one shape in one jitted call.

`solve` (avr.pomdp.solver) is anytime and adaptive, with a host loop between jitted rounds, so
it solves one model at a time. Sweeps (a grid of costs, sensor accuracies, seeds) instead want
many variants of the *same shape* solved at once. This module is a fixed-budget PBVI (Pineau,
Gordon, Thrun 2003) over dense flat models, written as one pure function of (model, key) and
vmapped over a stacked batch of models:

    models = stack_models([make_dense(...) for ...])     # leaves [V, ...]
    values, alphas = solve_batch(models, key, num_beliefs=64, iters=200)   # values [V]

Each variant gets its own belief set (random exploration from b0) and its own alpha vectors.
Every vector is the point-based backup of valid lower-bound vectors, starting from the blind
bound R_min / (1 - gamma), so `values` are valid lower bounds at b0 (policy values).

Axis glossary (docs/axes.md): V variants, A actions, S states, O observations, B belief points.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.model import ModelError, POMDP, dense_transition

Array = jax.Array


@struct.dataclass
class DenseModel:
    """A small flat POMDP with dense arrays (for batching; leaves gain a leading V axis)."""
    transition: Array    # [A, S, S'] p(s' | s, a)
    observation: Array   # [A, S', O] p(o | a, s')
    reward: Array        # [A, S]
    initial: Array       # [S]
    discount: Array      # []  (a leaf, so variants may differ in discount too)


def make_dense(model: POMDP) -> DenseModel:
    """Dense copy of a (small) flat POMDP."""
    if not isinstance(model, POMDP):
        raise ModelError(f"make_dense: expected a flat POMDP, got {type(model).__name__}")
    return DenseModel(transition=jnp.asarray(dense_transition(model), jnp.float32),
                      observation=jnp.asarray(model.observation, jnp.float32),
                      reward=jnp.asarray(model.reward, jnp.float32),
                      initial=jnp.asarray(model.initial_belief, jnp.float32),
                      discount=jnp.asarray(model.discount, jnp.float32))


def stack_models(models) -> DenseModel:
    """Stack DenseModels of one shape into a batch (leading axis V). Names the first mismatch."""
    models = list(models)
    if not models:
        raise ModelError("stack_models: no models given")
    shapes = [tuple(np.shape(m.transition)) + tuple(np.shape(m.observation)) for m in models]
    for i, s in enumerate(shapes):
        if s != shapes[0]:
            raise ModelError(f"stack_models: variant {i} has shapes {s}, variant 0 has "
                             f"{shapes[0]} (all variants must share A, S, O)")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *models)


def blind_value(m: DenseModel) -> Array:
    """The blind lower bound's scalar start: min R / (1 - gamma), as a [S] vector."""
    return jnp.full(m.reward.shape[1], jnp.min(m.reward) / (1.0 - m.discount))


def belief_update(m: DenseModel, b: Array, a: Array, o: Array):
    """b [S], a [], o [] -> (posterior [S], p(o | b, a) [])."""
    pred = b @ m.transition[a]                                              # [S']
    post = pred * m.observation[a, :, o]
    evidence = post.sum()
    return jnp.where(evidence > 0, post / jnp.maximum(evidence, 1e-30), pred), evidence


def explore_beliefs(m: DenseModel, key: Array, num_beliefs: int, alphas=None,
                    epsilon: float = 0.3) -> Array:
    """Belief set [B, S]: b0, then a walk from b0 with sampled observations. Actions are uniform
    (alphas None) or epsilon-greedy in the policy of `alphas` [N, S] (PBVI's expansion along
    the current policy, which reaches the beliefs that policy visits)."""
    a_n, s_n, o_n = m.observation.shape

    def step(b, k):
        k_a, k_e, k_o = jax.random.split(k, 3)
        a = jax.random.randint(k_a, (), 0, a_n)
        if alphas is not None:
            # greedy action of the best vector's one-step backup at b
            q = backup_q(m, alphas, b[None])[0]                             # [A, S]
            greedy = jnp.argmax(q @ b)
            a = jnp.where(jax.random.uniform(k_e) < epsilon, a, greedy)
        p_o = (b @ m.transition[a]) @ m.observation[a]                      # [O]
        o = jax.random.categorical(k_o, jnp.log(jnp.maximum(p_o, 1e-30)))
        nb, _ = belief_update(m, b, a, o)
        return nb, nb

    _, walk = jax.lax.scan(step, m.initial, jax.random.split(key, num_beliefs - 1))
    return jnp.concatenate([m.initial[None], walk], axis=0)


def backup_q(m: DenseModel, alphas: Array, beliefs: Array) -> Array:
    """Backed-up Q vectors at every belief. alphas [N, S], beliefs [B, S] -> [B, A, S]."""
    # g[a, o, n, s] = gamma sum_s' T[a, s, s'] O[a, s', o] alpha_n[s']
    g = m.discount * jnp.einsum("ast,ato,nt->aons", m.transition, m.observation, alphas,
                                precision=jax.lax.Precision.HIGHEST)
    scores = jnp.einsum("aons,bs->baon", g, beliefs,
                        precision=jax.lax.Precision.HIGHEST)                # [B, A, O, N]
    best = jnp.argmax(scores, axis=-1)                                      # [B, A, O]
    a_ix = jnp.arange(g.shape[0])[None, :, None]
    o_ix = jnp.arange(g.shape[1])[None, None, :]
    chosen = g[a_ix, o_ix, best]                                            # [B, A, O, S]
    return m.reward[None] + chosen.sum(2)                                   # [B, A, S]


def backup(m: DenseModel, alphas: Array, beliefs: Array) -> Array:
    """One point-based backup at every belief. alphas [N, S], beliefs [B, S] -> new [B, S]."""
    q = backup_q(m, alphas, beliefs)                                        # [B, A, S]
    act = jnp.argmax(jnp.einsum("bas,bs->ba", q, beliefs,
                                precision=jax.lax.Precision.HIGHEST), axis=-1)
    return q[jnp.arange(q.shape[0]), act]                                   # [B, S]


@partial(jax.jit, static_argnames=("num_beliefs", "iters", "expansions"))
def solve_one(m: DenseModel, key: Array, num_beliefs: int = 64, iters: int = 200,
              expansions: int = 3):
    """PBVI on one model: -> (value at b0 [], alphas [B, S]).

    The belief set starts as a uniform-action walk; each of `expansions` rounds runs `iters`
    backups, then replaces the set by an epsilon-greedy walk of the current policy (keeping the
    vectors, which stay valid lower bounds)."""
    keys = jax.random.split(key, expansions + 1)
    beliefs = explore_beliefs(m, keys[0], num_beliefs)
    alphas = jnp.broadcast_to(blind_value(m), beliefs.shape)
    for r in range(expansions + 1):
        if r > 0:
            beliefs = explore_beliefs(m, keys[r], num_beliefs, alphas)
            alphas = backup(m, alphas, beliefs)      # vectors re-anchored at the new beliefs
        alphas = jax.lax.fori_loop(0, iters, lambda _, al: backup(m, al, beliefs), alphas)
    return jnp.max(alphas @ m.initial), alphas


@partial(jax.jit, static_argnames=("num_beliefs", "iters", "expansions"))
def solve_batch(models: DenseModel, key: Array, num_beliefs: int = 64, iters: int = 200,
                expansions: int = 3):
    """PBVI on V stacked variants in one call: -> (values [V], alphas [V, B, S])."""
    keys = jax.random.split(key, models.reward.shape[0])
    return jax.vmap(lambda m, k: solve_one(m, k, num_beliefs, iters, expansions))(models, keys)


def tiger_variant(accuracy: float = 0.85, listen_cost: float = 1.0, penalty: float = 100.0,
                  prize: float = 10.0, discount: float = 0.95) -> DenseModel:
    """The Tiger problem with its parameters exposed (states tiger-left/right; actions listen,
    open-left, open-right; observations obs-left/right)."""
    if not 0.0 <= accuracy <= 1.0:
        raise ModelError(f"tiger_variant: accuracy={accuracy} is not a probability")
    eye, uni = np.eye(2), np.full((2, 2), 0.5)
    obs_listen = np.array([[accuracy, 1 - accuracy], [1 - accuracy, accuracy]])
    return DenseModel(
        transition=jnp.asarray(np.stack([eye, uni, uni]), jnp.float32),
        observation=jnp.asarray(np.stack([obs_listen, uni, uni]), jnp.float32),
        reward=jnp.asarray([[-listen_cost, -listen_cost], [-penalty, prize], [prize, -penalty]],
                           jnp.float32),
        initial=jnp.asarray([0.5, 0.5], jnp.float32),
        discount=jnp.asarray(discount, jnp.float32))
