"""Bayes filter for flat POMDPs and MOMDPs (paper 2, eq. 10), as pure jittable functions.

b'(s') = O(o | a, s') sum_s T(s' | s, a) b(s) / p(o | b, a).

A zero-probability observation (p(o | b, a) = 0, impossible under the model) is handled
explicitly: the evidence is 0, so callers can detect it (`evidence == 0`) instead of dividing by
zero, and the posterior is still a distribution: the predicted belief (the prior pushed through
the transition, for a MOMDP restricted to the observed x'), normalised; where even that has no
mass (x' unreachable from x under a), the prior itself.

The functions are single-instance (one model, one belief); vmap them at the edge. The model may
be one variant of a `stack`ed batch: `jax.vmap(belief_update, in_axes=(0, 0, None, None))` runs
M variants at once. The `*_batch` versions at the bottom batch over beliefs / hypotheses.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from avr.pomdp.model import MOMDP, POMDP

Array = jax.Array


def predict(model: POMDP, belief: Array, action: Array) -> Array:
    """Push a belief through the transition. belief [S] -> predicted [S]."""
    weights = belief[:, None] * model.next_prob[action]                       # [S, K]
    return jnp.zeros_like(belief).at[model.next_state[action]].add(weights)   # [S]


def _safe_divide(v: Array, total: Array) -> Array:
    return v / jnp.where(total > 0, total, 1.0)


def _normalise(prior: Array, predicted: Array, joint: Array):
    """(posterior, evidence): joint / evidence, else predicted normalised, else the prior."""
    evidence = joint.sum()
    mass = predicted.sum()
    fallback = jnp.where(mass > 0, _safe_divide(predicted, mass), prior)
    posterior = jnp.where(evidence > 0, _safe_divide(joint, evidence), fallback)
    return posterior, evidence


def belief_update(model: POMDP, belief: Array, action: Array, obs: Array):
    """One filter step. belief [S], action [], obs [] -> (posterior [S], evidence p(o|b,a) [])."""
    predicted = predict(model, belief, action)
    joint = predicted * model.observation[action, :, obs]
    return _normalise(belief, predicted, joint)


def momdp_predict(model: MOMDP, x: Array, belief_y: Array, action: Array, x_next: Array) -> Array:
    """Unnormalised p(x', y' | x, b_y, a) for one observed x'. belief_y [Y] -> [Y]."""
    weights = belief_y[:, None] * model.next_prob[action, x]                  # [Y, K]
    weights = jnp.where(model.next_x[action, x] == x_next, weights, 0.0)
    return jnp.zeros_like(belief_y).at[model.next_y[action, x]].add(weights)  # [Y]


def momdp_belief_update(model: MOMDP, x: Array, belief_y: Array, action: Array,
                        x_next: Array, obs: Array):
    """One filter step with x observed: (x, b_y [Y], a, x', o) -> (b_y' [Y], p(x', o | x, b_y, a) [])."""
    predicted = momdp_predict(model, x, belief_y, action, x_next)
    joint = predicted * model.observation[action, x_next, :, obs]
    return _normalise(belief_y, predicted, joint)


# Batched over beliefs (e.g. H hypotheses or B belief points) with shared action and observation.
belief_update_batch = jax.jit(jax.vmap(belief_update, in_axes=(None, 0, None, None)))   # [B, S]
momdp_belief_update_batch = jax.jit(
    jax.vmap(momdp_belief_update, in_axes=(None, 0, 0, None, None, None)))              # x [B], b [B, Y]
