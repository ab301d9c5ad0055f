"""Differentiable values at b0: pure, jittable functions of an explicit parameter pytree.

What is differentiated (docs/differentiable.md has the full table and the finite-difference
checks):

    tree_value(model, alphas, depth=d, leaf=...)   value of a FIXED alpha-vector policy, exact
                                                   over a belief tree of depth d
    score_function_surrogate(model, alphas, key,   one episode; the mean of its gradient over
                             horizon=H)            keys is unbiased (score term included)
    graph_value(model, graph)                      value of a FIXED policy graph, exact (infinite
                                                   horizon, one linear solve)
    graph_envelope(model, graph)                   max over the graph's nodes at b0 (envelope)
    backup_lower_bound(model, beliefs, rounds=R)   lower bound after R point-based backups at a
                                                   fixed belief set (lax.scan; envelope gradient)
    smoothed_backup_score(dm, plan_reward, beliefs, the same backups with every arg-max a softmax:
                          rounds=R, temperature=T) the exact score of a smoothed planner's plan
                                                   (tuning costs by gradient)

each with respect to the reward, the observation and transition probabilities (through
`DiffParams`: softmax logits keep every row on the simplex) and the discount. The model may be
a flat POMDP or a MOMDP; internally it is a dense flat model (`dense_model`) over S = X Y states
(x-major) and Z = X O joint observations z = (x', o), since x' is observed in a MOMDP. Dense
means S^2 floats per action: for small models (Tiger, RockSample(4,4), small route tasks).

The tree value: at a node with unnormalised belief beta(s) = p(history, s) (its mass is the
probability of reaching the node),

    V_d(beta) = sum_s beta(s) R(s, a(beta)) + gamma sum_z V_{d-1}(beta'_z),
    beta'_z(s') = sum_s beta(s) T(s' | s, a) Z(z | s', a),

so V_d(b) = R(b, a) + gamma sum_z p(z | b, a) V_{d-1}(b'_z) for normalised b: working with
unnormalised beliefs keeps p(z | b, a) = beta'_z.sum() inside the value, so its gradient (the
likelihood or score term) is part of the exact gradient, and no division by p ever happens
(branches of probability 0 contribute exactly 0, with gradient 0). The leaf V_0 is
`leaf="alpha"`: the policy's own value max_n alpha_n . beta (a constant set of vectors, so it
moves only through beta), or `leaf="zero"`: 0 (the d-step return).

Actions: a(beta) is the greedy action of the alpha vectors at the node (owner x's vectors only, as
`avr.pomdp.policy.best_action`). It is piecewise constant in the parameters and is held fixed:
the gradient is that of the value of the fixed conditional plan the policy executes in the tree,
exact wherever no arg-max is tied (the value is continuous but only piecewise smooth across a
tie; finite differences across a tie disagree with it).
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.belief import momdp_belief_update
from avr.pomdp.model import MOMDP, AlphaVectors, as_momdp
from avr.pomdp.policy import best_action

Array = jax.Array

# Logit standing in for log 0: exp(LOG_ZERO - max) is exactly 0.0 in float32 and float64, while
# a finite value keeps a row that is all zero (unreachable rows of hand-written files) from turning
# into NaN (it becomes uniform, and stays unreachable).
LOG_ZERO = -1e9


class NotDifferentiableError(TypeError):
    """`jax.grad` / `jax.jvp` reached a quantity whose exact derivative this code cannot give
    (e.g. a sampled observation in a Monte-Carlo rollout, which would silently drop the score
    term). The message names the quantity and where the differentiable alternative lives."""


# ----------------------------------------------------------------------------------------------
# Parameters on the simplex.

@struct.dataclass
class DiffParams:
    """The differentiable parameters of a MOMDP (a flat POMDP has X = 1, Y = S).

    Probabilities are softmax(logits) over the last axis, so any real logits give valid rows;
    structural zeros (padding slots, impossible observations) sit at LOG_ZERO and get gradient 0.
    """
    reward: Array               # [A, X, Y]     R(x, y, a)
    observation_logits: Array   # [A, X, Y, O]  p(o | a, x', y') = softmax over O
    transition_logits: Array    # [A, X, Y, K]  p(slot k | a, x, y) = softmax over the K slots
    discount: Array             # []


def _logits(p: Array) -> Array:
    p = jnp.asarray(p)
    return jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), LOG_ZERO)


def params_of(model, dtype=None) -> DiffParams:
    """A model's parameters as DiffParams (log-probabilities as logits). dtype: e.g. float64."""
    m = as_momdp(model)
    cast = (lambda v: jnp.asarray(v, dtype)) if dtype is not None else jnp.asarray
    return DiffParams(reward=cast(m.reward), observation_logits=cast(_logits(m.observation)),
                      transition_logits=cast(_logits(m.next_prob)), discount=cast(m.discount))


def model_of(params: DiffParams, template) -> MOMDP:
    """The MOMDP with `params` in place of the template's reward, probabilities and discount.

    template supplies the integer successor structure (next_x, next_y) and the initial belief.
    Traceable: this is the function to differentiate through.
    """
    m = as_momdp(template)
    return m.replace(reward=params.reward,
                     observation=jax.nn.softmax(params.observation_logits, axis=-1),
                     next_prob=jax.nn.softmax(params.transition_logits, axis=-1),
                     discount=params.discount,
                     initial_x=jnp.asarray(m.initial_x, params.reward.dtype),
                     initial_y=jnp.asarray(m.initial_y, params.reward.dtype))


# ----------------------------------------------------------------------------------------------
# Dense flat form.

class DenseModel(NamedTuple):
    """A MOMDP as a dense flat model: s = x Y + y, joint observation z = x' O + o."""
    transition: Array    # [A, S, S]  p(s' | s, a)
    observation: Array   # [A, S, Z]  p(z | a, s'), zero unless z's x' is s''s x
    reward: Array        # [A, S]
    discount: Array      # []
    roots: Array         # [X, S]  p(x0) e_x0 (x) initial_y[x0]: one unnormalised root per x0
    num_x: int           # X (static)


def dense_model(model) -> DenseModel:
    """Dense flat form of a POMDP or MOMDP (jnp only: traceable in every float leaf)."""
    m = as_momdp(model)
    num_a, num_x, num_y, num_k = m.next_prob.shape
    num_o = m.observation.shape[-1]
    num_s = num_x * num_y
    dtype = m.reward.dtype
    succ = (m.next_x * num_y + m.next_y).reshape(num_a, num_s, num_k)               # [A, S, K]
    prob = jnp.asarray(m.next_prob, dtype).reshape(num_a, num_s, num_k)
    rows = jnp.broadcast_to(jnp.arange(num_s)[None, :, None], succ.shape)
    acts = jnp.broadcast_to(jnp.arange(num_a)[:, None, None], succ.shape)
    transition = jnp.zeros((num_a, num_s, num_s), dtype).at[acts, rows, succ].add(prob)
    eye_x = jnp.eye(num_x, dtype=dtype)
    obs = jnp.asarray(m.observation, dtype)                                         # [A, X, Y, O]
    joint = eye_x[None, :, None, :, None] * obs[:, :, :, None, :]                  # [A, X, Y, X, O]
    roots = (eye_x[:, :, None] * (jnp.asarray(m.initial_x, dtype)[:, None, None]
                                  * jnp.asarray(m.initial_y, dtype)[:, None, :]))   # [X, X, Y]
    return DenseModel(transition=transition,
                      observation=joint.reshape(num_a, num_s, num_x * num_o),
                      reward=jnp.asarray(m.reward, dtype).reshape(num_a, num_s),
                      discount=jnp.asarray(m.discount, dtype),
                      roots=roots.reshape(num_x, num_s), num_x=int(num_x))


def _children(dm: DenseModel, beta: Array, action: Array) -> Array:
    """Unnormalised successor beliefs. beta [L, S], action [L] -> [L, Z, S]."""
    predicted = jnp.einsum("ls,lst->lt", beta, dm.transition[action])                # [L, S']
    return predicted[:, None, :] * jnp.swapaxes(dm.observation[action], 1, 2)        # [L, Z, S']


# ----------------------------------------------------------------------------------------------
# (a) Fixed alpha-vector policy, exact over a belief tree.

def _greedy(alphas: AlphaVectors, beta: Array, num_x: int):
    """Greedy vector at unnormalised beliefs. beta [L, S] -> (value [L], action [L] int32).

    Only vectors owned by the node's x compete (a node's belief lies in one x block); a node of
    mass 0 gets value 0 and action 0 (it contributes nothing either way).
    """
    values = jnp.asarray(alphas.values, beta.dtype)                                 # [N, Y]
    owner = jnp.asarray(alphas.x)                                                   # [N]
    by = beta.reshape(beta.shape[0], num_x, -1)                                     # [L, X, Y]
    mass = by.sum(-1)                                                               # [L, X]
    own = jnp.clip(owner, 0, num_x - 1)
    scores = jnp.einsum("ny,lny->ln", values, by[:, own])                            # [L, N]
    ok = (owner >= 0)[None, :] & (mass[:, own] > 0)                                  # [L, N]
    scores = jnp.where(ok, scores, -jnp.inf)
    best = jnp.argmax(scores, axis=1)                                               # [L]
    found = ok.any(axis=1)
    value = jnp.where(found, jnp.take_along_axis(scores, best[:, None], 1)[:, 0], 0.0)
    action = jnp.where(found, jnp.asarray(alphas.action)[best], 0).astype(jnp.int32)
    return value, action


def tree_value(model, alphas: AlphaVectors, *, depth: int, leaf="alpha") -> Array:
    """Value at b0 of the greedy policy of `alphas`, exact over a belief tree of `depth` levels.

    V(b0) = sum_x0 p(x0) V_depth(x0, initial_y[x0]) with V_d as in the module docstring;
    leaf "alpha": V_0 = the policy's own value max_n alpha_n . b (so depth 0 is the alpha-vector
    value at b0); "zero": V_0 = 0 (the depth-step discounted return); an AlphaVectors: V_0 = max_n
    over ITS vectors owned by the leaf's x (e.g. the exact value of a final action, held
    constant: it moves only through b). -> [] in the model's dtype.
    Cost: Z^depth nodes of S floats (Z = X O joint observations). The actions are held fixed
    (piecewise constant); the value is differentiable in every float leaf of `model`.
    """
    if not isinstance(leaf, AlphaVectors) and leaf not in ("alpha", "zero"):
        raise ValueError(f"tree_value: leaf must be 'alpha', 'zero' or AlphaVectors, got {leaf!r}")
    dm = dense_model(model)
    beta = dm.roots                                                                 # [X, S]
    total = jnp.zeros((), dm.reward.dtype)
    weight = jnp.ones((), dm.reward.dtype)
    for _ in range(int(depth)):                  # static depth: the level sizes grow as Z^l
        _, action = _greedy(alphas, jax.lax.stop_gradient(beta), dm.num_x)
        total = total + weight * jnp.einsum("ls,ls->", beta, dm.reward[action])
        beta = _children(dm, beta, action).reshape(-1, beta.shape[-1])             # [L Z, S]
        weight = weight * dm.discount
    if isinstance(leaf, AlphaVectors):
        total = total + weight * _greedy(leaf, beta, dm.num_x)[0].sum()
    elif leaf == "alpha":
        total = total + weight * _greedy(alphas, beta, dm.num_x)[0].sum()
    return total


def leaf_beliefs(model, alphas: AlphaVectors, *, depth: int) -> Array:
    """The unnormalised beliefs beta(s) = p(history, s) at the leaves of `tree_value`'s tree (the
    greedy actions of `alphas` for `depth` steps; x-major, S = X Y). -> [X Z^depth, S]"""
    dm = dense_model(model)
    beta = dm.roots
    for _ in range(int(depth)):
        _, action = _greedy(alphas, jax.lax.stop_gradient(beta), dm.num_x)
        beta = _children(dm, beta, action).reshape(-1, beta.shape[-1])
    return beta


# ----------------------------------------------------------------------------------------------
# Policy graphs: exact (linear solve) and envelope values.

@struct.dataclass
class PolicyGraph:
    """A finite-state controller: node n acts action[n], then moves to successor[n, z] on the
    joint observation z = x' O + o (flat POMDP: z = o)."""
    action: Array       # [N] int32
    successor: Array    # [N, Z] int32
    start: Array        # [X] int32  the node used at each initial x0


def graph_alphas(model, graph: PolicyGraph) -> Array:
    """Value vectors of every node, exactly: alpha = R_a + gamma sum_z T_a Z_a(z) alpha_succ,
    one dense linear solve of N S unknowns. -> [N, S]."""
    dm = dense_model(model)
    num_n, num_z = graph.successor.shape
    num_s = dm.reward.shape[1]
    act = jnp.asarray(graph.action)
    # step[n, z, s, s'] = T(s' | s, a_n) Z(z | s', a_n)
    step = dm.transition[act][:, None] * jnp.swapaxes(dm.observation[act], 1, 2)[:, :, None, :]
    onehot = jax.nn.one_hot(graph.successor, num_n, dtype=dm.reward.dtype)          # [N, Z, N]
    kernel = jnp.einsum("nzst,nzm->nsmt", step, onehot).reshape(num_n * num_s, num_n * num_s)
    lhs = jnp.eye(num_n * num_s, dtype=dm.reward.dtype) - dm.discount * kernel
    return jnp.linalg.solve(lhs, dm.reward[act].reshape(-1)).reshape(num_n, num_s)


def graph_value(model, graph: PolicyGraph) -> Array:
    """Exact infinite-horizon value at b0 of a policy graph started at graph.start[x0]. -> []"""
    dm = dense_model(model)
    alphas = graph_alphas(model, graph)                                             # [N, S]
    return jnp.einsum("xs,xs->", dm.roots, alphas[jnp.asarray(graph.start)])


def graph_envelope(model, graph: PolicyGraph) -> Array:
    """sum_x0 max_n alpha_n . root_x0 over the graph's node values (each an exact fixed-policy
    value). Its gradient is the arg-max node's (envelope theorem; ties: any maximiser). -> []"""
    dm = dense_model(model)
    alphas = graph_alphas(model, graph)                                             # [N, S]
    return (dm.roots @ alphas.T).max(axis=1).sum()


# ----------------------------------------------------------------------------------------------
# (b) Lower bound after a fixed number of point-based backups (lax.scan), envelope gradient.

class BackupResult(NamedTuple):
    value: Array          # []  sum_x0 max_n alpha_n . root_x0 over the final vectors
    alphas: Array         # [A + B, S]  final vectors: A blind, then one per belief point
    action: Array         # [A + B] int32
    graph: PolicyGraph    # nodes: A blind, then rounds x B (node A + r B + i: round r, point i)


def blind_vectors(dm: DenseModel) -> Array:
    """Exact blind-policy values (always action a): alpha_a = (I - gamma T_a)^-1 R_a. -> [A, S]"""
    num_s = dm.reward.shape[1]
    lhs = jnp.eye(num_s, dtype=dm.reward.dtype)[None] - dm.discount * dm.transition
    return jnp.linalg.solve(lhs, dm.reward[..., None])[..., 0]


def backup_lower_bound(model, beliefs: Array, *, rounds: int) -> BackupResult:
    """Lower bound at b0 after `rounds` point-based backups at fixed `beliefs` [B, S].

    Start: the exact blind vectors (A of them, functions of the parameters). Each round backs up
    one vector per belief point against the current set (the A blind vectors and the B point
    vectors of the previous round; before round 0 each point holds its best blind vector):
        alpha_{b, a} = R_a + gamma sum_z g_{a, z}^{m*},  g_{a, z}^m = T_a diag(Z_a(z)) alpha_m,
        m*(a, z) = argmax_m g_{a, z}^m . b,  a*(b) = argmax_a alpha_{b, a} . b.
    The selections m*, a* are held fixed (stop_gradient), so every vector is the exact value of a
    fixed conditional plan (recorded in `graph`), and value = max_n alpha_n . root is a valid lower
    bound whose reverse-mode gradient (through lax.scan) is the arg-max vector's: the envelope
    theorem. Flat vectors over S serve every x (beliefs lie in one x block).
    """
    if int(rounds) < 1:
        raise ValueError(f"backup_lower_bound: rounds must be >= 1, got {rounds}")
    dm = dense_model(model)
    beliefs = jnp.asarray(beliefs, dm.reward.dtype)                                 # [B, S]
    num_a, num_s = dm.reward.shape
    num_b = beliefs.shape[0]
    blind = blind_vectors(dm)                                                       # [A, S]
    start_pick = jnp.argmax(jax.lax.stop_gradient(beliefs @ blind.T), axis=1)       # [B]
    # step[a, z, s, s'] = T(s' | s, a) Z(z | s', a)
    step = dm.transition[:, None] * jnp.swapaxes(dm.observation, 1, 2)[:, :, None, :]

    def backup(points, _):
        """points [B, S] -> (new points [B, S], (action [B], successor [B, Z] in [0, A + B)))."""
        candidates = jnp.concatenate([blind, points])                               # [M, S]
        g = jnp.einsum("azst,mt->azms", step, candidates)                            # [A, Z, M, S]
        scores = jnp.einsum("azms,bs->bazm", jax.lax.stop_gradient(g), beliefs)      # [B, A, Z, M]
        pick = jnp.argmax(scores, axis=-1)                                          # [B, A, Z]
        chosen = jnp.take_along_axis(g[None], pick[..., None, None], axis=3)[..., 0, :]
        # chosen [B, A, Z, S]: g at each point's pick
        per_action = dm.reward[None] + dm.discount * chosen.sum(axis=2)             # [B, A, S]
        q = jnp.einsum("bas,bs->ba", jax.lax.stop_gradient(per_action), beliefs)
        best = jnp.argmax(q, axis=1)                                                # [B]
        new = jnp.take_along_axis(per_action, best[:, None, None], axis=1)[:, 0]     # [B, S]
        successor = jnp.take_along_axis(pick, best[:, None, None], axis=1)[:, 0]     # [B, Z]
        return new, (best.astype(jnp.int32), successor.astype(jnp.int32))

    points, (acts, succ) = jax.lax.scan(backup, blind[start_pick], None, length=int(rounds))
    final = jnp.concatenate([blind, points])                                        # [A + B, S]
    value = (dm.roots @ final.T).max(axis=1).sum()
    graph = _backup_graph(acts, succ, start_pick, num_a, num_b, dm.observation.shape[2],
                          dm.roots @ jax.lax.stop_gradient(final).T)
    return BackupResult(value=value, alphas=final,
                        action=jnp.concatenate([jnp.arange(num_a, dtype=jnp.int32), acts[-1]]),
                        graph=graph)


def smoothed_backup_score(dm: DenseModel, plan_reward: Array, beliefs: Array, *, rounds: int,
                          temperature: float, score_reward: Optional[Array] = None,
                          score_model: Optional[DenseModel] = None) -> Array:
    """Exact score of the plan a SMOOTHED point-based planner makes with reward `plan_reward`.

    The planner is `backup_lower_bound` at `beliefs` [B, S] for `rounds` rounds with every arg-max
    (successor vector per (a, z), action per point, vector at each root) replaced by a softmax at
    `temperature` (reward units): a stochastic conditional plan, smooth in every parameter.
    Planner vectors P use plan_reward [A, S] and dm's dynamics and choose the weights; score
    vectors E use score_reward [A, S] (dm.reward when None) and score_model's dynamics (dm when
    None: e.g. the observation model of another domain) with the same weights. ->
    sum_x0 softmax(P . root_x0 / T) . (E . root_x0) [], exact (no sampling)."""
    if int(rounds) < 1:
        raise ValueError(f"smoothed_backup_score: rounds must be >= 1, got {rounds}")
    score_model = dm if score_model is None else score_model
    r_plan = jnp.asarray(plan_reward, dm.reward.dtype)                              # [A, S]
    r_score = dm.reward if score_reward is None else jnp.asarray(score_reward, dm.reward.dtype)
    beliefs = jnp.asarray(beliefs, dm.reward.dtype)                                 # [B, S]
    t = jnp.asarray(temperature, dm.reward.dtype)

    def blind(model, r):
        lhs = jnp.eye(r.shape[1], dtype=r.dtype)[None] - model.discount * model.transition
        return jnp.linalg.solve(lhs, r[..., None])[..., 0]                          # [A, S]

    def steps(model):                                  # [A, Z, S, S'] T(s'|s, a) Z(z|s', a)
        return model.transition[:, None] * jnp.swapaxes(model.observation, 1, 2)[:, :, None, :]

    step_p, step_e = steps(dm), steps(score_model)
    p_blind, e_blind = blind(dm, r_plan), blind(score_model, r_score)
    w0 = jax.nn.softmax(beliefs @ p_blind.T / t, axis=1)                            # [B, A]

    def backup(carry, _):
        p_pts, e_pts = carry                                                        # [B, S] each
        g_p = jnp.einsum("azst,mt->azms", step_p, jnp.concatenate([p_blind, p_pts]))  # [A, Z, M, S]
        g_e = jnp.einsum("azst,mt->azms", step_e, jnp.concatenate([e_blind, e_pts]))
        w = jax.nn.softmax(jnp.einsum("azms,bs->bazm", g_p, beliefs) / t, -1)       # [B, A, Z, M]
        q_p = r_plan[None] + dm.discount * jnp.einsum("bazm,azms->bas", w, g_p)    # [B, A, S]
        q_e = r_score[None] + score_model.discount * jnp.einsum("bazm,azms->bas", w, g_e)
        wa = jax.nn.softmax(jnp.einsum("bas,bs->ba", q_p, beliefs) / t, -1)         # [B, A]
        return (jnp.einsum("ba,bas->bs", wa, q_p), jnp.einsum("ba,bas->bs", wa, q_e)), None

    (p_pts, e_pts), _ = jax.lax.scan(backup, (w0 @ p_blind, w0 @ e_blind), None,
                                     length=int(rounds))
    final_p = jnp.concatenate([p_blind, p_pts])                                     # [A + B, S]
    final_e = jnp.concatenate([e_blind, e_pts])
    w_root = jax.nn.softmax(dm.roots @ final_p.T / t, axis=1)                        # [X, A + B]
    return jnp.sum(w_root * (dm.roots @ final_e.T))


def _backup_graph(acts, succ, start_pick, num_a, num_b, num_z, root_scores) -> PolicyGraph:
    """The conditional plans of `backup_lower_bound` as one layered policy graph.

    acts [R, B], succ [R, B, Z] (index into blind + previous round's points), root_scores [X, A+B].
    Blind node a loops on itself; round r's point i is node A + r B + i; its successors in
    [A, A + B) refer to round r - 1 (round 0: the blind vector the point started from).
    """
    rounds = acts.shape[0]
    blind_act = jnp.arange(num_a, dtype=jnp.int32)
    blind_succ = jnp.broadcast_to(blind_act[:, None], (num_a, num_z))
    layer = jnp.arange(rounds)[:, None, None]                                       # [R, 1, 1]
    prev_point = succ - num_a                                                       # [R, B, Z]
    from_start = start_pick[jnp.clip(prev_point, 0, num_b - 1)].astype(jnp.int32)
    from_prev = num_a + (layer - 1) * num_b + prev_point
    to_point = jnp.where(layer == 0, from_start, from_prev)
    successor = jnp.where(succ < num_a, succ, to_point).reshape(rounds * num_b, num_z)
    best = jnp.argmax(root_scores, axis=1)                                  # [X] in [0, A + B)
    last_layer = num_a + (rounds - 1) * num_b + (best - num_a)
    start = jnp.where(best < num_a, best, last_layer).astype(jnp.int32)
    return PolicyGraph(action=jnp.concatenate([blind_act, acts.reshape(-1)]),
                       successor=jnp.concatenate([blind_succ, successor]).astype(jnp.int32),
                       start=start)


# ----------------------------------------------------------------------------------------------
# Host helpers.

def reachable_beliefs(model, depth: int, max_points: Optional[int] = None,
                      min_prob: float = 1e-9) -> np.ndarray:
    """Distinct normalised beliefs reachable from the roots within `depth` steps under any
    actions (breadth first, NumPy float64): a fixed belief set for `backup_lower_bound`.
    -> [B, S]; at most max_points (the shallowest first)."""
    dm = jax.tree.map(lambda v: np.asarray(v, np.float64), dense_model(model)._asdict())
    roots = dm["roots"]
    level = roots[roots.sum(1) > 0]
    level = level / level.sum(1, keepdims=True)
    found = [level]
    for _ in range(int(depth)):
        pred = np.einsum("ls,ast->lat", level, dm["transition"])                  # [L, A, S']
        joint = pred[:, :, None, :] * np.swapaxes(dm["observation"], 1, 2)[None]    # [L, A, Z, S']
        joint = joint.reshape(-1, joint.shape[-1])
        mass = joint.sum(1)
        level = _distinct(joint[mass > min_prob] / mass[mass > min_prob, None])
        found.append(level)
    points = _distinct(np.concatenate(found))
    return points[:max_points] if max_points is not None else points


def _distinct(rows: np.ndarray) -> np.ndarray:
    """Rows equal to 12 decimals dropped, first occurrence kept (order preserved). [L, S]"""
    _, first = np.unique(np.round(rows, 12), axis=0, return_index=True)
    return rows[np.sort(first)]


def flat_alpha_vectors(alphas: Array, action: Array, num_x: int) -> AlphaVectors:
    """Flat vectors [N, S] (S = X Y) as AlphaVectors owned per x: N X vectors [N X, Y]."""
    alphas = jnp.asarray(alphas)
    num_n, num_s = alphas.shape
    num_y = num_s // num_x
    values = alphas.reshape(num_n, num_x, num_y).reshape(num_n * num_x, num_y)
    return AlphaVectors(values=values,
                        action=jnp.repeat(jnp.asarray(action, jnp.int32), num_x),
                        x=jnp.tile(jnp.arange(num_x, dtype=jnp.int32), num_n))


# ----------------------------------------------------------------------------------------------
# Score-function (likelihood-ratio) estimator for horizons too long for the tree.

def score_function_surrogate(model, alphas: AlphaVectors, key: Array, *, horizon: int) -> Array:
    """One episode's surrogate whose gradient is an unbiased estimate of d E[return] / d params.

    Same episode as `avr.pomdp.simulate.rollout` (greedy actions of `alphas`, `horizon` steps),
    but the sampled indices are kept out of autodiff and the surrogate is
        G + sum_t log p_t . stop_gradient(G_{>t}),
    G = sum_t gamma^t R(x_t, y_t, a_t) (pathwise in reward and discount), p_t the probability of
    step t's sampled (slot, observation) (t = -1: the initial state), G_{>t} the discounted
    rewards after that sample (reward to go: rewards before a sample do not depend on it). Its
    value is G (score - stop_gradient(score) is 0 on the forward pass). Actions are held fixed,
    as everywhere here. Variance: docs/differentiable.md. -> [] (grad per key, then the mean)
    """
    model = as_momdp(model)
    fixed = jax.lax.stop_gradient(model)
    key_init, key_run = jax.random.split(key)
    key_x, key_y = jax.random.split(key_init)
    x0 = jax.random.categorical(key_x, jnp.log(fixed.initial_x)).astype(jnp.int32)
    y0 = jax.random.categorical(key_y, jnp.log(fixed.initial_y[x0])).astype(jnp.int32)
    logp0 = jnp.log(model.initial_x[x0]) + jnp.log(model.initial_y[x0, y0])
    belief0 = fixed.initial_y[x0]

    def step(carry, t):
        x, y, belief, weight = carry
        key_next, key_obs = jax.random.split(jax.random.fold_in(key_run, t))
        action = best_action(alphas, x, belief)
        reward = weight * model.reward[action, x, y]
        slot = jax.random.categorical(key_next, jnp.log(fixed.next_prob[action, x, y]))
        x_next = fixed.next_x[action, x, y, slot]
        y_next = fixed.next_y[action, x, y, slot]
        obs = jax.random.categorical(key_obs, jnp.log(fixed.observation[action, x_next, y_next]))
        logp = (jnp.log(model.next_prob[action, x, y, slot])
                + jnp.log(model.observation[action, x_next, y_next, obs]))
        belief, _ = momdp_belief_update(fixed, x, belief, action, x_next, obs)
        return (x_next, y_next, belief, weight * model.discount), (reward, logp)

    one = jnp.ones((), model.reward.dtype)
    _, (rewards, logps) = jax.lax.scan(step, (x0, y0, belief0, one), jnp.arange(horizon))
    total = rewards.sum()
    after = jax.lax.stop_gradient(total - jnp.cumsum(rewards))         # [T] rewards after step t
    score = logp0 * jax.lax.stop_gradient(total) + jnp.sum(logps * after)
    return total + score - jax.lax.stop_gradient(score)
