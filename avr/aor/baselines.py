"""Baseline view-selection rules, as pure JAX "choose" kernels with the planner's action ids.

Every kernel has the signature choose(params, x, belief, key, step) -> action, where action < V
moves to viewpoint `action` and action >= V decides (the episode loop then answers the Bayes
guess; see avr.aor.planner.bayes_guess). Used by avr.aor.evaluate.

  * greedy: myopic information gain. Score(v) = H(b) - E_o[H(b'_{v,o})] - beta * move(x, v);
    go to the best v while its score is positive, else stop. beta converts cost units to nats.
  * random: a uniformly random other reachable viewpoint; stop once the top class marginal reaches
    `stop_belief` or after `max_steps` scans (the initial one included).
  * static: stop at once (the single initial view).
NVP is not here: it is the planner of avr.aor.planner with lambda1 = lambda2 = 0 (distance-only
move cost).

Axis glossary: V viewpoints, H hypotheses, O observations, K classes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from avr.aor.planner import class_marginal

Array = jax.Array


def entropy(p: Array, axis=-1) -> Array:
    """Shannon entropy in nats along `axis` (0 log 0 = 0)."""
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=axis)


def expected_information_gain(obs_prob: Array, belief: Array) -> Array:
    """H(b) - sum_o p(o | b, v) H(b'_{v,o}) for every viewpoint. obs_prob [V, H, O], belief [H] -> [V]."""
    joint = belief[None, :, None] * obs_prob                          # [V, H, O]
    evidence = joint.sum(1)                                           # [V, O]
    post = joint / jnp.maximum(evidence[:, None, :], 1e-30)           # [V, H, O]
    return entropy(belief) - jnp.sum(evidence * entropy(post, axis=1), axis=1)


@struct.dataclass
class GreedyParams:
    obs_prob: Array     # [V, H, O]
    move_cost: Array    # [V, V]
    beta: float         # nats per unit of move cost


def greedy_choose(params: GreedyParams, x, belief, key, step):
    v = params.obs_prob.shape[0]
    score = expected_information_gain(params.obs_prob, belief) - params.beta * params.move_cost[x]
    best = jnp.argmax(score)
    return jnp.where(score[best] > 0, best, v)


@struct.dataclass
class RandomParams:
    hyp_class: Array    # [H] int
    num_views: int = struct.field(pytree_node=False)
    num_classes: int = struct.field(pytree_node=False)
    stop_belief: float = 0.9
    max_steps: int = 5


def random_choose(params: RandomParams, x, belief, key, step):
    # A uniform draw over the other V - 1 viewpoints: shift by 1..V-1 from x.
    shift = jax.random.randint(key, (), 1, jnp.maximum(params.num_views, 2))
    target = (x + shift) % params.num_views
    top = jnp.max(class_marginal(params.hyp_class, belief, params.num_classes))
    # `step` counts scans taken so far (the initial one is step 1).
    stop = (top >= params.stop_belief) | (step >= params.max_steps) | (params.num_views < 2)
    return jnp.where(stop, params.num_views, target)


@struct.dataclass
class StaticParams:
    num_views: int = struct.field(pytree_node=False)


def static_choose(params: StaticParams, x, belief, key, step):
    return jnp.asarray(params.num_views)
