"""Active VPR episodes (single / random / proposed) on test-domain PDVs, vmapped over tests.

A test is (route c, start frame f0). The robot takes an image at f0, then repeatedly chooses an
action until a7; the answer is argmax of the PDV product over every image taken (the paper's
scoring function, for all methods). Viewpoint positions are continuous (frames); an image at
position p is the test-domain frame floor(p) of route c.

* single:         one image at f0, answer at once.
* random:         the paper's baseline: uniform over a1..a7 at every step; a move that would take
                  the robot outside [0, L - 1] ends the episode (the paper's -inf) with the answer
                  from the images so far (counted in `illegal_end`; no image, no travel).
* random_legal:   uniform among the actions a1..a7 allowed (see below) until a7.
* random_matched: matched to proposed's images AND travel on the same test: until the episode
                  holds `target` images (proposed's count), a uniform pick among the allowed moves
                  a1..a6 after which proposed's travel (`target_travel`, frames) can still be
                  met exactly with the images left (`travel_reach`: sums of |step| in L/8
                  units), then a7. Where no allowed move keeps the travel reachable (the route's
                  ends), uniform among the allowed moves (images still matched). A negative
                  target_travel matches images only.
* proposed: H planners (avr.vpr.mht), one per hypothesised start, vote; each hypothesis keeps its
            own belief over c, updated with the shared real observation through the MOMDP's
            observation model at its own viewpoint (avr.pomdp.belief.momdp_belief_update).

Allowed actions: those that keep every hypothesis inside [0, L - 1]. If the true position would
still leave the route (the truth lies outside the hypotheses' range), the route follower stops at
the route end: the image is taken at the clamped position (counted in `clamped`).
After `max_steps` moves a7 is forced.

Everything per test is one jitted `lax.scan` over T = max_steps + 1 decisions; `run_tests` vmaps
over tests, and `run_sweep` additionally over policies (padded to one N) and costs.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.belief import momdp_belief_update
from avr.pomdp.model import AlphaVectors
from avr.vpr import mht
from avr.vpr.mht import STEP_EIGHTHS
from avr.vpr.task import NUM_MOVES, TERMINATE, state_x

Array = jax.Array


@struct.dataclass
class EpisodeDomain:
    """Test-domain observations of one workspace."""
    obs: Array          # [C, L] int32 discretised PDV of each frame
    log_pdv: Array      # [C, L, C] float32 log PDV of each frame


@struct.dataclass
class Planner:
    """Everything the proposed planner needs (one policy); vmappable over a sweep."""
    model: object       # MOMDP (observation[a, x', c, o] = O(o | x', c) for legal moves)
    alphas: AlphaVectors
    image_obs: Array    # [G + 1, C, O_img] O(o | x, c) of one new image (for the first image)
    costs: Array        # [7] action-observation cost of a1..a7 (vote tie-breaking)
    horizon: int = struct.field(pytree_node=False, default=0)   # task.horizon T (x counts moves)


def pad_alphas(alphas: AlphaVectors, n: int) -> AlphaVectors:
    """Pad to n vectors with owner x = -1 (never selected)."""
    extra = n - int(alphas.values.shape[0])
    if extra < 0:
        raise ValueError(f"pad_alphas: {alphas.values.shape[0]} vectors > {n}")
    y = alphas.values.shape[1]
    return AlphaVectors(values=np.concatenate([np.asarray(alphas.values), np.zeros((extra, y), np.float32)]),
                        action=np.concatenate([np.asarray(alphas.action), np.zeros(extra, np.int32)]),
                        x=np.concatenate([np.asarray(alphas.x), np.full(extra, -1, np.int32)]))


def _normalise(v):
    s = v.sum(-1, keepdims=True)
    return jnp.where(s > 0, v / jnp.where(s > 0, s, 1.0), jnp.full_like(v, 1.0 / v.shape[-1]))


METHODS = ("single", "random", "random_legal", "random_matched", "proposed")


def travel_reach(max_moves: int) -> np.ndarray:
    """[K + 1, R + 1] bool: reach[k, r] = some k moves a1..a6 travel exactly r units of L/8
    (R = k * the longest step). reach[0, 0] only."""
    mags = np.unique(np.abs(STEP_EIGHTHS[:NUM_MOVES]))
    r_n = max_moves * int(mags.max())
    reach = np.zeros((max_moves + 1, r_n + 1), bool)
    reach[0, 0] = True
    for k in range(1, max_moves + 1):
        for m in mags:
            reach[k, m:] |= reach[k - 1, :r_n + 1 - m]
    return reach


def episode(planner: Planner, domain: EpisodeDomain, route: Array, start: Array, hyp_start: Array,
            key: Array, target: Array, target_travel: Array = -1.0, *, method: str,
            route_length: int, cells: int, max_steps: int):
    """One test. route [], start [] (frame), hyp_start [H] (frames), target [] (images) and
    target_travel [] (frames; < 0: not matched), both used by random_matched -> (result dict,
    trace dict).

    result: correct (PDV-product answer, the paper's), correct_belief (argmax of the belief
    averaged over hypotheses), answer, n_obs, travel, clamped, illegal_end.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    num_c = domain.log_pdv.shape[-1]
    num_a = planner.model.reward.shape[0]
    frame0 = jnp.clip(start, 0, route_length - 1).astype(jnp.int32)
    o0 = domain.obs[route, frame0]
    g0 = mht.grid_index(hyp_start, route_length, cells)                                 # [H]
    belief0 = _normalise(planner.image_obs[g0, :, o0])                                   # [H, C]
    init = dict(offset=jnp.float32(0.0), done=jnp.bool_(method == "single"),
                n_obs=jnp.int32(1), travel=jnp.float32(0.0), clamped=jnp.int32(0),
                illegal_end=jnp.bool_(False), log_score=domain.log_pdv[route, frame0], belief=belief0,
                eighths=jnp.int32(0))
    points = cells + 1
    steps_f = jnp.asarray(mht.STEP_EIGHTHS, jnp.float32) * (route_length / 8.0)          # [7]
    mags = jnp.abs(jnp.asarray(STEP_EIGHTHS, jnp.int32))                                 # [7]
    reach = jnp.asarray(travel_reach(max_steps))                                         # [K+1, R+1]
    goal_eighths = jnp.round(target_travel / (route_length / 8.0)).astype(jnp.int32)     # []

    def step(carry, inp):
        t, k = inp
        positions = hyp_start + carry["offset"]                                          # [H]
        legal = jax.vmap(mht.legal_paper_actions, in_axes=(0, None))(positions, route_length).all(0)
        if method == "random":
            action = jax.random.randint(k, (), 0, mht.NUM_PAPER_ACTIONS)
        elif method == "random_legal":
            action = jax.random.choice(k, mht.NUM_PAPER_ACTIONS, p=legal / legal.sum())
        elif method == "random_matched":
            moves = legal.at[TERMINATE].set(False)
            moves = moves & (carry["n_obs"] < target)
            left = goal_eighths - carry["eighths"] - mags                                # [7]
            k_left = jnp.clip(target - carry["n_obs"] - 1, 0, reach.shape[0] - 1)
            exact = moves & (left >= 0) & reach[k_left, jnp.clip(left, 0, reach.shape[1] - 1)]
            exact = exact & (left < reach.shape[1])
            moves = jnp.where((target_travel >= 0) & exact.any(), exact, moves)
            action = jnp.where(moves.any(),
                               jax.random.choice(k, mht.NUM_PAPER_ACTIONS,
                                                 p=moves / jnp.maximum(moves.sum(), 1)),
                               TERMINATE)
        else:
            action, _, _ = mht.hypotheses_step(planner.alphas, positions, carry["belief"],
                                               planner.costs, route_length=route_length,
                                               cells=cells, num_actions=num_a, moves_made=t,
                                               horizon=planner.horizon)
        action = jnp.where(t >= max_steps, TERMINATE, action).astype(jnp.int32)
        active = ~carry["done"]
        # The paper's random: a pick that leaves the route area ends the episode (no image).
        dest = start + carry["offset"] + steps_f[action]
        leaves = (action != TERMINATE) & ((dest < 0) | (dest > route_length - 1))
        illegal = active & leaves if method == "random" else jnp.bool_(False)
        move = active & (action != TERMINATE) & ~illegal
        delta = steps_f[action]
        offset = carry["offset"] + jnp.where(move, delta, 0.0)
        true_pos = start + offset
        inside = (true_pos >= 0) & (true_pos <= route_length - 1)
        frame = jnp.clip(jnp.floor(true_pos + 1e-4), 0, route_length - 1).astype(jnp.int32)
        o = domain.obs[route, frame]
        g = state_x(mht.grid_index(positions, route_length, cells), t, points, planner.horizon, jnp)
        g_next = state_x(mht.grid_index(hyp_start + offset, route_length, cells), t + 1, points,
                         planner.horizon, jnp)                                            # [H]
        a_model = jnp.minimum(action, mht.NUM_MOVES - 1)                                 # moves only
        post, _ = jax.vmap(momdp_belief_update, in_axes=(None, 0, 0, None, 0, None))(
            planner.model, g, carry["belief"], a_model, g_next, o)
        new = dict(offset=offset,
                   done=carry["done"] | (action == TERMINATE) | illegal,
                   illegal_end=carry["illegal_end"] | illegal,
                   n_obs=carry["n_obs"] + move.astype(jnp.int32),
                   travel=carry["travel"] + jnp.where(move, jnp.abs(delta), 0.0),
                   eighths=carry["eighths"] + jnp.where(move, mags[action], 0),
                   clamped=carry["clamped"] + (move & ~inside).astype(jnp.int32),
                   log_score=carry["log_score"] + jnp.where(move, domain.log_pdv[route, frame], 0.0),
                   belief=jnp.where(move, post, carry["belief"]))
        trace = dict(action=jnp.where(active, action, -1), belief=carry["belief"].mean(0),
                     position=start + carry["offset"])
        return new, trace

    steps = jnp.arange(max_steps + 1)
    keys = jax.random.split(key, max_steps + 1)
    final, trace = jax.lax.scan(step, init, (steps, keys))
    answer = jnp.argmax(final["log_score"])
    answer_belief = jnp.argmax(final["belief"].mean(0))
    result = dict(correct=(answer == route), correct_belief=(answer_belief == route), answer=answer,
                  n_obs=final["n_obs"], travel=final["travel"], clamped=final["clamped"],
                  illegal_end=final["illegal_end"])
    return result, trace


@partial(jax.jit, static_argnames=("method", "route_length", "cells", "max_steps"))
def run_tests(planner: Planner, domain: EpisodeDomain, routes, starts, hyp_starts, keys,
              targets=None, target_travel=None, *, method: str, route_length: int, cells: int,
              max_steps: int):
    """Vmapped over tests E: routes [E], starts [E], hyp_starts [E, H], keys [E, 2], targets [E]
    (random_matched's image counts; zeros if None), target_travel [E] (its travel in frames;
    None: images only)."""
    if targets is None:
        targets = jnp.zeros(routes.shape, jnp.int32)
    if target_travel is None:
        target_travel = jnp.full(routes.shape, -1.0, jnp.float32)
    fn = partial(episode, method=method, route_length=route_length, cells=cells, max_steps=max_steps)
    return jax.vmap(fn, in_axes=(None, None, 0, 0, 0, 0, 0, 0))(
        planner, domain, routes, starts, hyp_starts, keys, targets,
        jnp.asarray(target_travel, jnp.float32))


@partial(jax.jit, static_argnames=("route_length", "cells", "max_steps"))
def run_sweep(planners: Planner, domain: EpisodeDomain, routes, starts, hyp_starts, keys, *,
              route_length: int, cells: int, max_steps: int):
    """Proposed method for M stacked planners (sweep points): hyp_starts [M, E, H], keys [M, E, 2]."""
    fn = partial(episode, method="proposed", route_length=route_length, cells=cells,
                 max_steps=max_steps)
    per_test = jax.vmap(fn, in_axes=(None, None, 0, 0, 0, 0, None, None))
    return jax.vmap(per_test, in_axes=(0, None, None, None, 0, 0, None, None))(
        planners, domain, routes, starts, hyp_starts, keys, jnp.int32(0), jnp.float32(-1.0))[0]


def test_set(route_length: int, num_classes: int, num_starts: int, spacing: int):
    """The paper's protocol: num_starts start frames spaced by `spacing` on each route -> routes [E], starts [E]."""
    starts = np.arange(num_starts) * spacing
    if starts[-1] > route_length - 1:
        raise ValueError(f"eval: {num_starts} starts spaced by {spacing} exceed the route ({route_length})")
    routes = np.repeat(np.arange(num_classes), num_starts)
    return routes.astype(np.int32), np.tile(starts, num_classes).astype(np.float32)


def hypothesis_starts(key, starts: np.ndarray, num_hyp: int, spread: float, route_length: int):
    """[E, H] hypothesised starts: the true start plus uniform errors in [-spread, spread] (clipped to the route).

    With H = 1 and spread = 0 the viewpoint is known (the paper's first assumption).
    """
    err = jax.random.uniform(key, (len(starts), num_hyp), minval=-spread, maxval=spread)
    return np.clip(np.asarray(starts)[:, None] + np.asarray(err), 0, route_length - 1).astype(np.float32)


def summarise(result) -> dict:
    """Mean success rate (%), observations and travel (frames) of a result dict of [E] arrays;
    also the belief-argmax answer's success rate and the fraction ended by an illegal pick."""
    out = {"success_rate": float(100.0 * np.mean(np.asarray(result["correct"]))),
           "mean_observations": float(np.mean(np.asarray(result["n_obs"]))),
           "mean_travel": float(np.mean(np.asarray(result["travel"])))}
    if "correct_belief" in result:
        out["success_rate_belief"] = float(100.0 * np.mean(np.asarray(result["correct_belief"])))
    if "illegal_end" in result:
        out["illegal_end_rate"] = float(100.0 * np.mean(np.asarray(result["illegal_end"])))
    return out
