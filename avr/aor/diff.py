"""Paper 2's view cost made differentiable: the AOR task MOMDP with its reward rebuilt in-graph
from J_M, J_E computed by MJX, its value at b0 by `avr.pomdp.diff`, and a smoothed
finite-horizon planner whose plan is scored exactly (tuning (lambda1, lambda2) by gradient).

    pieces = task_pieces(obs_prob, move_cost, decision, wrong, discount)     # lambda-free parts
    template = task_template(pieces)                                         # integer structure
    j_m, j_e = view_terms(am, qs)                                            # MJX, in-graph
    v = plan_value(pieces, template, policy, j_m, j_e, lam, depth=4)          # exact, fixed policy
    jax.grad(lambda lam: plan_value(...))(lam)                               # d v / d (l1, l2)
    jax.grad(lambda m: plan_value(..., *view_terms(with_payload_mass(am, m), qs), lam, ...))

What is differentiated, and how (docs/differentiable.md, "Paper 2"):

* `plan_value`: `avr.pomdp.diff.tree_value` of a FIXED plan over the exact belief tree: the
  greedy actions of an alpha-vector policy for `depth` steps, then the Bayes decision where the
  policy has not decided yet (`undecided_mass` says how often). The task absorbs at "decided"
  with reward 0, so this is the plan's exact infinite-horizon value. Exact gradient in lambda (the
  reward is affine in the view cost) and, through MJX's g(q) in J_E, in the payload mass.
* `bound_value`: `avr.pomdp.diff.backup_lower_bound` of the rebuilt model (envelope gradient: the
  arg-max vector's conditional plan).
* `smoothed_objective`: a finite-horizon planner on the exact belief tree with every arg-max
  replaced by a softmax at `temperature`; its stochastic plan is scored exactly (energy per run
  plus a misclassification penalty), smooth in lambda.
* `tuning_score`: the same planner as the tuning runs play it (an initial scan, then at most
  `horizon` moves), scored on tuning instances (`TuningTruth`, `truth_of`): each scan's
  observation from the instance's recorded test scans, the decision loss against its true object.

The view cost is `avr.robot.ingraph.view_cost`: lambda1 J_M / mean J_M + lambda2 J_E / mean J_E,
the means over the (all reachable) viewpoints of the task. Axis glossary: V viewpoints, H
hypotheses, G guesses, O observations, X = V + 1, A = V + G, L tree nodes of one level.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.aor import task
from avr.pomdp import diff as D
from avr.pomdp.model import AlphaVectors
from avr.robot import ingraph

Array = jax.Array
TINY = 1e-300           # floor of an observation probability before dividing by it (float64)


@struct.dataclass
class TaskPieces:
    """The lambda-free pieces of the AOR task MOMDP (`avr.aor.task.build_momdp`)."""
    obs_prob: Array     # [V, H, O]  Pr(o | v, h)
    move_cost: Array    # [V, V]     cost of moving from x to v' (without the view terms)
    decision: Array     # [G, H]     J_H (eq. 2)
    loss: Array         # [G, H]     the objective's decision loss (J_H, or 1 for a wrong class)
    wrong: Array        # [G, H]     1 where guess g names another class than h (misclassified)
    initial_x: Array    # [V]        start viewpoint distribution
    discount: Array     # []


def task_pieces(obs_prob, move_cost, decision, wrong, discount, initial_x=None, loss=None,
                dtype=jnp.float64) -> TaskPieces:
    """TaskPieces from arrays (initial_x uniform over the viewpoints when None; loss = decision
    when None)."""
    v = np.shape(obs_prob)[0]
    if initial_x is None:
        initial_x = np.full(v, 1.0 / v)
    cast = lambda a: jnp.asarray(np.asarray(a, np.float64), dtype)
    return TaskPieces(obs_prob=cast(obs_prob), move_cost=cast(move_cost),
                      decision=cast(decision), wrong=cast(wrong),
                      loss=cast(decision if loss is None else loss), initial_x=cast(initial_x),
                      discount=cast(discount))


def task_template(pieces: TaskPieces):
    """The task MOMDP (host, NumPy builder) with view cost 0: supplies the integer structure and
    the probabilities; `task_model` puts a traced reward in."""
    return task.build_momdp(np.asarray(pieces.obs_prob), np.asarray(pieces.move_cost),
                            np.zeros(pieces.move_cost.shape[0]), np.asarray(pieces.decision),
                            float(pieces.discount), np.asarray(pieces.initial_x))


def task_reward(move_cost: Array, view_cost: Array, decision: Array) -> Array:
    """`task.build_momdp`'s reward in jnp: -(move(x, v') + view_cost(v')) for "move to v'", -J_H
    for "decide g", 0 in the absorbing "decided" x. -> [A = V + G, X = V + 1, H]."""
    num_v = move_cost.shape[0]
    num_g, num_h = decision.shape
    move = -(move_cost.T + view_cost[:, None])                                     # [v', x]
    r_move = jnp.broadcast_to(move[:, :, None], (num_v, num_v, num_h))
    r_decide = jnp.broadcast_to(-decision[:, None, :], (num_g, num_v, num_h))
    done = lambda n: jnp.zeros((n, 1, num_h), move.dtype)
    return jnp.concatenate([jnp.concatenate([r_move, done(num_v)], axis=1),
                            jnp.concatenate([r_decide, done(num_g)], axis=1)], axis=0)


def task_observation(obs_prob: Array, num_g: int) -> Array:
    """`task.build_momdp`'s observation in jnp: a move to v' observes o ~ Pr(o | v', h) whatever
    x, a decision observes o = 0. -> [A, X, H, O]."""
    num_v, num_h, num_o = obs_prob.shape
    move = jnp.broadcast_to(obs_prob[:, None], (num_v, num_v + 1, num_h, num_o))
    decide = jnp.broadcast_to(jax.nn.one_hot(0, num_o, dtype=obs_prob.dtype),
                              (num_g, num_v + 1, num_h, num_o))
    return jnp.concatenate([move, decide], axis=0)


def task_model(pieces: TaskPieces, template, view_cost: Array):
    """The task MOMDP with reward rebuilt from view_cost [V] and every float leaf taken from
    `pieces` (their dtype, e.g. float64; the template's are float32). Traceable."""
    dtype = pieces.move_cost.dtype
    num_g, num_h = pieces.decision.shape
    return template.replace(
        reward=task_reward(pieces.move_cost, view_cost, pieces.decision),
        observation=task_observation(pieces.obs_prob, num_g),
        next_prob=jnp.asarray(template.next_prob, dtype),
        initial_x=jnp.concatenate([pieces.initial_x, jnp.zeros(1, dtype)]),
        initial_y=jnp.full(template.initial_y.shape, 1.0 / num_h, dtype),
        discount=pieces.discount)


def with_dtype(am: ingraph.ArmModel, dtype=jnp.float64) -> ingraph.ArmModel:
    """am with every floating leaf (MJX model and data, joint limits) cast to dtype: MJX runs in
    float64 under jax.enable_x64, which the finite-difference checks need."""
    def cast(v):
        floating = hasattr(v, "dtype") and jnp.issubdtype(v.dtype, jnp.floating)
        return jnp.asarray(v, dtype) if floating else v
    return jax.tree.map(cast, am)


def view_terms(am: ingraph.ArmModel, qs: Array):
    """(J_M [V], J_E [V]) of the viewpoints' joint configurations qs [V, Q], by MJX in-graph
    (`avr.robot.ingraph.terms_at`: J_M = 1/sqrt(det J J^T), J_E = ||g(q)||^2 with g from
    MJX's recursive Newton-Euler, so J_E moves with the payload mass leaf)."""
    out = ingraph.terms_at(am, qs)
    return out["j_m"], out["j_e"]


def view_cost(j_m: Array, j_e: Array, lam: Array) -> Array:
    """lambda1 J_M / mean J_M + lambda2 J_E / mean J_E [V] (`avr.robot.ingraph.view_cost`, every
    viewpoint of the task reachable). lam [2] = (lambda1, lambda2)."""
    return ingraph.view_cost(j_m, j_e, jnp.ones(j_m.shape, bool), lam[0], lam[1])


# ----------------------------------------------------------------------------------------------
# Values at b0 of the task MOMDP (avr.pomdp.diff).

def decide_vectors(pieces: TaskPieces) -> AlphaVectors:
    """The exact values of deciding now, as vectors owned per x: guess g at viewpoint x has value
    -J_H[g, y] (then absorbed); the "decided" x has one vector 0. Max over a node's vectors is
    the Bayes decision's value, -min_g E_b[J_H(g, .)] (the paper's stopping floor). N = G V + 1."""
    num_g, num_h = pieces.decision.shape
    num_v = pieces.move_cost.shape[0]
    values = jnp.concatenate([jnp.repeat(-pieces.decision, num_v, axis=0),
                              jnp.zeros((1, num_h), pieces.decision.dtype)])         # [N, H]
    action = jnp.concatenate([jnp.repeat(num_v + jnp.arange(num_g), num_v), jnp.array([0])])
    owner = jnp.concatenate([jnp.tile(jnp.arange(num_v), num_g), jnp.array([num_v])])
    return AlphaVectors(values=values, action=action.astype(jnp.int32), x=owner.astype(jnp.int32))


def plan_value(pieces: TaskPieces, template, policy, j_m: Array, j_e: Array, lam: Array, *,
               depth: int) -> Array:
    """Exact value at b0 of a fixed plan in the task rebuilt with view costs from (j_m, j_e,
    lam): act greedily on `policy` (AlphaVectors) for `depth` steps, then decide the guess of
    least expected J_H where not yet decided (`D.tree_value` with the `decide_vectors` leaf).
    Every branch has decided after depth + 1 steps and "decided" earns 0, so this is the plan's
    infinite-horizon value; its actions are held fixed (gradient of the fixed plan). -> []"""
    model = task_model(pieces, template, view_cost(j_m, j_e, lam))
    return D.tree_value(model, policy, depth=depth, leaf=decide_vectors(pieces))


def bound_value(pieces: TaskPieces, template, beliefs, j_m: Array, j_e: Array, lam: Array, *,
                rounds: int) -> D.BackupResult:
    """`D.backup_lower_bound` of the rebuilt task at fixed beliefs [B, S] (envelope gradient)."""
    model = task_model(pieces, template, view_cost(j_m, j_e, lam))
    return D.backup_lower_bound(model, beliefs, rounds=rounds)


def bound_policy(pieces: TaskPieces, template, j_m, j_e, lam, *, belief_depth: int = 2,
                 rounds: int = 8, max_points=None):
    """(AlphaVectors, BackupResult): the point-based bound's vectors at lam as a fixed policy
    (owned per x), at the beliefs reachable within belief_depth steps."""
    model = task_model(pieces, template, view_cost(j_m, j_e, lam))
    beliefs = D.reachable_beliefs(model, belief_depth, max_points=max_points)
    res = _backup(model, jnp.asarray(beliefs, pieces.move_cost.dtype), rounds=rounds)
    return D.flat_alpha_vectors(res.alphas, res.action, template.num_x), res


_backup = jax.jit(D.backup_lower_bound, static_argnames=("rounds",))


def undecided_mass(pieces: TaskPieces, template, policy, *, depth: int) -> Array:
    """Probability that the fixed policy has not decided after `depth` steps (0: `plan_value` is
    the policy's infinite-horizon value). -> []"""
    model = task_model(pieces, template, jnp.zeros(pieces.move_cost.shape[0],
                                                   pieces.move_cost.dtype))
    beta = D.leaf_beliefs(model, policy, depth=depth)                               # [L, S]
    num_h = pieces.obs_prob.shape[1]
    return beta[:, :-num_h].sum()          # mass outside x = "decided" (the last X block)


# ----------------------------------------------------------------------------------------------
# A smoothed finite-horizon planner, scored exactly over its belief tree.

class PlanScore(NamedTuple):
    """Expected per-run quantities of the smoothed plan (undiscounted)."""
    objective: Array    # []  energy + penalty * loss
    energy: Array       # []  sum of J_E over the scans, in units of mean J_E
    loss: Array         # []  expected decision loss (pieces.loss) of the final decision
    p_wrong: Array      # []  probability that the decision names the wrong class
    scans: Array        # []  expected number of scans
    plan_value: Array   # []  the planner's own (soft) value at b0 under its costs


class _Level(NamedTuple):
    belief: Array       # [L, H]   normalised
    x: Array            # [L]      viewpoint the node is at
    prob: Array         # [L, V, O] p(o | belief, scan at v')


def belief_levels(pieces: TaskPieces, horizon: int):
    """The belief tree under every move sequence: level k holds V (V O)^k nodes (child (l, v', o)
    of node l at index (l V + v') O + o), -> (list of `horizon` _Level, last beliefs [L, H])."""
    obs = pieces.obs_prob                                                          # [V, H, O]
    num_v, num_h, num_o = obs.shape
    belief = jnp.full((num_v, num_h), 1.0 / num_h, obs.dtype)
    x = jnp.arange(num_v)
    levels = []
    for _ in range(int(horizon)):
        joint = belief[:, None, None, :] * jnp.transpose(obs, (0, 2, 1))[None]       # [L, V, O, H]
        prob = joint.sum(-1)
        levels.append(_Level(belief=belief, x=x, prob=prob))
        belief = (joint / jnp.maximum(prob, TINY)[..., None]).reshape(-1, num_h)
        x = jnp.broadcast_to(jnp.arange(num_v)[None, :, None], prob.shape).reshape(-1)
    return levels, belief


def smoothed_objective(pieces: TaskPieces, j_m: Array, j_e: Array, lam: Array, *, horizon: int,
                       temperature: float, penalty: float) -> PlanScore:
    """Score of the plan a smoothed planner makes with view costs lam (stated objective).

    Planner: exact finite-horizon dynamic programming over the belief tree (at most `horizon`
    scans, then it must decide), costs move(x, v') + view_cost(v') (lam) and J_H, discount
    gamma, with each arg-max over actions replaced by pi(a | b) = softmax(Q(b, a) / temperature)
    and V(b) = sum_a pi(a | b) Q(b, a). Score: the same stochastic plan, undiscounted, charged
    J_E(v') / mean J_E per scan (energy in units of the mean viewpoint's) plus `penalty` times
    the expected decision loss `pieces.loss` of the final decision. Every node of the tree is
    enumerated, so the score is exact and smooth in lam. -> PlanScore (minimise `objective`).
    """
    levels, last = belief_levels(pieces, horizon)
    cost = view_cost(j_m, j_e, lam)                                                # [V]
    energy = j_e / j_e.mean()                                                      # [V]
    gamma = pieces.discount
    num_v = pieces.move_cost.shape[0]
    t = jnp.asarray(temperature, cost.dtype)
    # score channels C = 4: energy, loss, wrong class, scans
    scan_score = jnp.stack([energy, jnp.zeros_like(energy), jnp.zeros_like(energy),
                            jnp.ones_like(energy)], -1)                            # [V, C]

    def decide(belief):
        """Q of every guess [L, G] and its score [L, G, C]."""
        zero = jnp.zeros(belief.shape[:1] + pieces.decision.shape[:1], belief.dtype)
        return -belief @ pieces.decision.T, jnp.stack(
            [zero, belief @ pieces.loss.T, belief @ pieces.wrong.T, zero], -1)

    q, per_action = decide(last)
    w = jax.nn.softmax(q / t, axis=-1)
    value = (w * q).sum(-1)                                                        # [L]
    score = jnp.einsum("la,lac->lc", w, per_action)                                # [L, C]
    for lv in reversed(levels):
        num_l = lv.belief.shape[0]
        v_next = value.reshape(num_l, num_v, -1)                                    # [L, V, O]
        s_next = jnp.einsum("lvo,lvoc->lvc", lv.prob, score.reshape(num_l, num_v, -1, 4))
        q_move = -(pieces.move_cost[lv.x] + cost[None]) + gamma * (lv.prob * v_next).sum(-1)
        q_dec, s_dec = decide(lv.belief)
        q = jnp.concatenate([q_move, q_dec], axis=-1)                               # [L, V + G]
        w = jax.nn.softmax(q / t, axis=-1)
        value = (w * q).sum(-1)
        per_action = jnp.concatenate([s_next + scan_score[None], s_dec], axis=1)    # [L, A, C]
        score = jnp.einsum("la,lac->lc", w, per_action)
    total = pieces.initial_x @ score                                               # [C]
    return PlanScore(objective=total[0] + penalty * total[1], energy=total[0], loss=total[1],
                     p_wrong=total[2], scans=total[3], plan_value=pieces.initial_x @ value)


# ----------------------------------------------------------------------------------------------
# The same smoothed planner scored on tuning instances: an initial scan at the start, the
# observations of each instance's recorded test scans, the decision loss against its true object.

class TuningTruth(NamedTuple):
    """What scores a plan on I tuning instances that share one planning model (its pieces)."""
    obs: Array          # [I, V, O]  Pr(o | scan at v) of instance i: its recorded test scans' histogram
    loss: Array         # [I, G]     J_H(guess g, the true object of i): eq. 2 at the true yaw
    wrong: Array        # [I, G]     1 where guess g names another class than i's true class


def truth_of(test_obs, true_class, true_yaw, hyp_class, hyp_yaw, yaw_period, wrong_class_cost,
             orientation_weight, num_obs: int, dtype=jnp.float64) -> TuningTruth:
    """TuningTruth of I instances from their test scans test_obs [I, V, M] (observation ids) and
    true (class [I], yaw [I] rad); hypotheses (hyp_class [H], hyp_yaw [H]), class periods [K]
    (0: symmetric). The decision loss is eq. 2 against the true (off-grid) yaw: wrong_class_cost
    across classes, orientation_weight times the yaw distance up to the class's symmetry within."""
    test_obs = np.asarray(test_obs)
    counts = np.stack([np.stack([np.bincount(row, minlength=num_obs) for row in inst])
                       for inst in test_obs]).astype(np.float64)                      # [I, V, O]
    obs = counts / counts.sum(-1, keepdims=True)
    hyp_class, hyp_yaw = np.asarray(hyp_class), np.asarray(hyp_yaw, np.float64)
    loss, wrong = [], []
    for c, yaw in zip(np.asarray(true_class), np.asarray(true_yaw, np.float64)):
        same = hyp_class == c
        ori = task.orientation_distance(hyp_yaw, np.full(hyp_yaw.shape, yaw),
                                        float(np.asarray(yaw_period)[c]))
        loss.append(np.where(same, orientation_weight * ori, wrong_class_cost))
        wrong.append((~same).astype(np.float64))
    cast = lambda a: jnp.asarray(np.asarray(a, np.float64), dtype)
    return TuningTruth(obs=cast(obs), loss=cast(loss), wrong=cast(wrong))


def _scan(belief, obs_prob):
    """Bayes update of beliefs [L, H] by a scan at every viewpoint: (prob [L, V, O], posterior
    [L, V, O, H]) under obs_prob [V, H, O]."""
    joint = belief[:, None, None, :] * jnp.transpose(obs_prob, (0, 2, 1))[None]       # [L, V, O, H]
    prob = joint.sum(-1)
    return prob, joint / jnp.maximum(prob, TINY)[..., None]


def tuning_score(pieces: TaskPieces, truth: TuningTruth, j_m: Array, j_e: Array, lam: Array, *,
                 horizon: int, temperature: float, penalty: float) -> PlanScore:
    """Score on the tuning instances of the plan the smoothed planner makes with view costs lam.

    Episodes as the tuning runs: start at x0 ~ pieces.initial_x, scan there, then at most
    `horizon` moves (each a scan), then decide. Planner: as `smoothed_objective` (exact DP over
    the model's belief tree, costs move + view_cost(lam) and J_H, discount gamma, softmax at
    `temperature`), beliefs by Bayes under pieces.obs_prob from the uniform prior. Score: the same
    stochastic plan with each scan's observation drawn from the instance's own test scans
    (truth.obs, independent draws), charged J_E(v) / mean J_E per scan (the initial one included)
    plus `penalty` times truth.loss of the decision; exact over the tree, mean over the I
    instances. Level k of the tree holds V O (V O)^k nodes. -> PlanScore (minimise objective;
    plan_value: the planner's soft value after the initial scan, mean over the starts)."""
    obs = pieces.obs_prob                                                           # [V, H, O]
    num_v, num_h, num_o = obs.shape
    num_i = truth.obs.shape[0]
    cost = view_cost(j_m, j_e, lam)                                                 # [V]
    energy = j_e / j_e.mean()                                                       # [V]
    gamma, t = pieces.discount, jnp.asarray(temperature, cost.dtype)
    zeros = jnp.zeros_like(energy)
    scan_score = jnp.stack([energy, zeros, zeros, jnp.ones_like(energy)], -1)        # [V, C]
    decide_score = jnp.stack([jnp.zeros_like(truth.loss), truth.loss, truth.wrong,
                              jnp.zeros_like(truth.loss)], -1)                       # [I, G, C]
    # the tree: roots (x0, o0) after the initial scan, then `horizon` levels of moves
    prior = jnp.full((1, num_h), 1.0 / num_h, obs.dtype)
    _, post = _scan(prior, obs)                                                     # [1, V, O, H]
    belief = post.reshape(-1, num_h)                                                # [V O, H]
    x = jnp.repeat(jnp.arange(num_v), num_o)                                        # [V O]
    levels = []
    for _ in range(int(horizon)):
        prob, post = _scan(belief, obs)
        levels.append((belief, x, prob))
        belief = post.reshape(-1, num_h)
        x = jnp.tile(jnp.repeat(jnp.arange(num_v), num_o), levels[-1][0].shape[0])

    def decide(b):
        q = -b @ pieces.decision.T                                                  # [L, G]
        w = jax.nn.softmax(q / t, axis=-1)
        return (w * q).sum(-1), jnp.einsum("lg,igc->lic", w, decide_score)          # [L], [L, I, C]

    value, score = decide(belief)
    for b, xs, prob in reversed(levels):
        num_l = b.shape[0]
        v_next = value.reshape(num_l, num_v, num_o)
        s_next = jnp.einsum("ivo,lvoic->livc", truth.obs,
                            score.reshape(num_l, num_v, num_o, num_i, 4))           # [L, I, V, C]
        q_move = -(pieces.move_cost[xs] + cost[None]) + gamma * (prob * v_next).sum(-1)
        q_dec = -b @ pieces.decision.T
        q = jnp.concatenate([q_move, q_dec], axis=-1)                               # [L, V + G]
        w = jax.nn.softmax(q / t, axis=-1)
        value = (w * q).sum(-1)
        per_action = jnp.concatenate(
            [s_next + scan_score[None, None], jnp.broadcast_to(decide_score[None],
                                                               (num_l,) + decide_score.shape)],
            axis=2)                                                                 # [L, I, A, C]
        score = jnp.einsum("la,liac->lic", w, per_action)
    # the initial scan at x0: its energy, then its observation from the instance's scans
    score0 = scan_score[None] + jnp.einsum("ivo,voic->ivc", truth.obs,
                                           score.reshape(num_v, num_o, num_i, 4))   # [I, V, C]
    total = jnp.einsum("v,ivc->c", pieces.initial_x, score0) / num_i                # [C]
    prob0 = jnp.einsum("h,vho->vo", prior[0], obs)                                  # [V, O]
    value0 = pieces.initial_x @ (prob0 * value.reshape(num_v, num_o)).sum(-1)
    return PlanScore(objective=total[0] + penalty * total[1], energy=total[0], loss=total[1],
                     p_wrong=total[2], scans=total[3], plan_value=value0)


# ----------------------------------------------------------------------------------------------
# A small task: synthetic observation model, the paper's cost terms (configs/aor_small.yaml).

HYP_CLASS = np.array([0, 0, 1, 1])                     # [H] 2 classes x 2 yaws
HYP_YAW = np.array([0.0, np.pi, 0.0, np.pi / 2])       # [H] rad
YAW_PERIOD = [2 * np.pi, np.pi]                        # class 0 asymmetric, class 1 two-fold
WRONG_CLASS_COST = 4.0                                 # cost.wrong_class
ORIENTATION_WEIGHT = 1.0                               # cost.orientation_weight
MOVE_FIXED, MOVE_PER_M = 0.05, 0.5                     # cost.move_fixed, cost.move_per_m
DISCOUNT = 0.99                                        # solver.discount
PAPER_LAMBDA = (0.05, 0.3)                             # proposed.lambda_m, proposed.lambda_e


def small_task(positions, *, num_obs: int = 3, seed: int = 1, sharpness: float = 4.0,
               dtype=jnp.float64) -> TaskPieces:
    """TaskPieces of a small AOR task at camera positions [V, 3] (m): H = 4 hypotheses (2
    classes x 2 yaws), a seeded synthetic Pr(o | v, h) (`synthetic_obs_prob`), J_H of eq. 2
    and moves move_fixed + move_per_m |dp| with configs/aor_small.yaml's constants."""
    positions = np.asarray(positions, np.float64)
    num_v = len(positions)
    decision = task.decision_cost(HYP_CLASS, HYP_YAW, YAW_PERIOD, WRONG_CLASS_COST,
                                  ORIENTATION_WEIGHT)
    move = MOVE_FIXED + MOVE_PER_M * task.viewpoint_distances(positions)
    obs = synthetic_obs_prob(num_v, len(HYP_CLASS), num_obs, seed=seed, sharpness=sharpness)
    return task_pieces(obs, move, decision, wrong_class(HYP_CLASS), DISCOUNT, dtype=dtype)


# ----------------------------------------------------------------------------------------------
# A synthetic observation model for small tasks (the real one is avr.aor.obsmodel's).

def synthetic_obs_prob(num_views: int, num_hyps: int, num_obs: int, seed: int = 0,
                       sharpness: float = 3.0) -> np.ndarray:
    """Pr(o | v, h) [V, H, O], seeded: random logits scaled per viewpoint by an informativeness
    in [0, sharpness] (as avr.problems.routes.route_image_model)."""
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(num_views, num_hyps, num_obs))
    scale = sharpness * rng.uniform(0.0, 1.0, size=(num_views, 1, 1))
    z = np.exp(scale * logits)
    return z / z.sum(-1, keepdims=True)


def wrong_class(hyp_class) -> np.ndarray:
    """[G = H, H] 1 where guess g's class differs from hypothesis h's."""
    c = np.asarray(hyp_class)
    return (c[:, None] != c[None, :]).astype(np.float64)
