"""Gradients of plan values (avr.pomdp.diff) against central finite differences, the
sensitivity of paper 1's task to its costs (C_b, C_l), and tuning (C_b, C_l) by gradient
against a grid: the raw numbers of docs/differentiable.md.

    python -m experiments.diff_tuning [fd] [rollout] [route] [score] > docs/bench/diff_fd.txt
    python -m experiments.diff_tuning tune > docs/bench/diff_tuning_vpr.txt

fd: float64 on CPU; for each case and parameter group the gradient along a seeded random
direction u, the central difference (f(p + eps u) - f(p - eps u)) / (2 eps) along it, and their
relative error. rollout: the issue's silent rollout case against the exact tree. route: d value /
d (C_b, C_l). tune: the smoothed-planner objective of `make_objective`, by multi-start Adam (and
the earlier single start) and by a grid, timed in the same run (experiments.tuning).
score: the score-function estimator's mean and spread against the exact gradient.
"""
from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from avr.pomdp import diff as D
from avr.pomdp.model import AlphaVectors, as_momdp, dense_transition, make_pomdp
from avr.pomdp.simulate import episode_returns
from avr.problems import rocksample, route_classification, tiger
from avr.vpr import diff as VD
from avr.vpr.task import Costs, Grid, build_momdp
from avr.problems.routes import route_image_model
from avr.provenance import provenance
from experiments import tuning

FIELDS = ("reward", "observation_logits", "transition_logits", "discount")
FD_EPS = 1e-6
NOISE = 0.1


def perturbed(model, seed):
    rng = np.random.default_rng(seed)
    p = D.params_of(model, jnp.float64)

    def move(v):
        v = np.asarray(v)
        return jnp.asarray(np.where(v > D.LOG_ZERO / 2, v + NOISE * rng.normal(size=v.shape), v))
    return p.replace(reward=move(p.reward), observation_logits=move(p.observation_logits),
                     transition_logits=move(p.transition_logits),
                     discount=jnp.asarray(float(p.discount) - 0.01))


def fd_rows(case, value_fn, params, seed=0):
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    value, grads = jax.jit(jax.value_and_grad(value_fn))(params)
    t_grad = time.perf_counter() - t0
    f = jax.jit(value_fn)
    for field in FIELDS:
        leaf = np.asarray(getattr(params, field))
        u = jnp.asarray(np.where(leaf > D.LOG_ZERO / 2, rng.normal(size=leaf.shape), 0.0))
        hi = float(f(params.replace(**{field: getattr(params, field) + FD_EPS * u})))
        lo = float(f(params.replace(**{field: getattr(params, field) - FD_EPS * u})))
        fd = (hi - lo) / (2 * FD_EPS)
        g = float(jnp.sum(getattr(grads, field) * u))
        rel = abs(g - fd) / abs(fd) if fd != 0 else float("nan")
        print(f"{case:44s} {field:19s} grad {g:+.10e}  fd {fd:+.10e}  rel {rel:.1e}", flush=True)
    print(f"{case:44s} value {float(value):+.8f}  value_and_grad (compile + run) {t_grad:.2f} s",
          flush=True)


def threshold_policy():
    return AlphaVectors(values=np.array([[0.0, 0.0], [-100.0, 10.0], [10.0, -100.0]]),
                        action=np.array([0, 1, 2], np.int32), x=np.zeros(3, np.int32))


def check_rock_policy(model):
    s = model.num_states
    bits = np.array([((i % 16) >> 1) & 1 for i in range(s - 1)] + [0])
    good = np.where(bits > 0, 10.0, -10.0)
    good[-1] = 0.0
    return AlphaVectors(values=np.stack([np.full(s, 4.7), good, -good]),
                        action=np.array([6, 0, 1], np.int32), x=np.zeros(3, np.int32))


def rollout_vs_exact():
    """The issue's silent case: d(return)/d(listen accuracy) on Tiger, three ways.

    The rollouts run in float32 (rollout's integer carries are int32; under x64 the sampled
    indices are int64), the exact tree in float64."""
    horizon, episodes = 10, 200_000
    q0, dq = 0.85, 1e-2

    def with_accuracy(q, dtype):
        base = as_momdp(tiger())
        base = jax.tree.map(lambda v: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating)
                            else v, base)
        q = jnp.asarray(q, dtype)
        listen = jnp.stack([jnp.stack([q, 1 - q]), jnp.stack([1 - q, q])])
        return base.replace(observation=base.observation.at[0, 0].set(listen))
    with jax.enable_x64(True):
        exact = lambda q: D.tree_value(with_accuracy(q, jnp.float64), threshold_policy(),
                                       depth=horizon, leaf="zero")
        g_exact = float(jax.jit(jax.grad(exact))(jnp.float64(q0)))
        f_exact = jax.jit(exact)
        fd_exact = float((f_exact(q0 + 1e-6) - f_exact(q0 - 1e-6)) / 2e-6)
        v_exact = float(f_exact(q0))
    key = jax.random.PRNGKey(0)
    mc = lambda q: np.asarray(episode_returns(with_accuracy(q, jnp.float32), threshold_policy(),
                                              key, episodes=episodes, horizon=horizon),
                              np.float64)
    hi, lo, mid = mc(q0 + dq), mc(q0 - dq), mc(q0)
    fd_mc = float((hi.mean() - lo.mean()) / (2 * dq))
    # common random numbers (one key): the paired difference's standard error
    se_mc = float(np.std(hi - lo, ddof=1) / np.sqrt(episodes) / (2 * dq))
    print(f"tiger d(H={horizon} return)/d(listen accuracy) at q={q0}: exact tree grad "
          f"{g_exact:+.6f}, tree fd {fd_exact:+.6f}, Monte-Carlo fd (E={episodes}, dq={dq}) "
          f"{fd_mc:+.3f} +- {1.96 * se_mc:.3f} (95%); rollout grad: raises "
          f"NotDifferentiableError (was 0.0)", flush=True)
    print(f"tiger H={horizon} return: exact tree {v_exact:+.6f}, Monte-Carlo {mid.mean():+.4f} "
          f"+- {1.96 * mid.std(ddof=1) / np.sqrt(episodes):.4f}", flush=True)


def route_cost_sensitivity():
    """Paper 1's task (synthetic images, 2 routes): d value / d (C_b, C_l), by the envelope
    gradient of the point-based bound and by the exact tree value of its greedy policy."""
    with jax.enable_x64(True):
        _route_cost_sensitivity()


def _route_cost_sensitivity():
    grid = Grid(route_length=225, refine=1)
    image = route_image_model(2, grid.num_points, 3, seed=0, sharpness=3.0)

    def rewards(costs):
        return np.asarray(build_momdp(grid, image, costs, 0.95).reward, np.float64)
    base_costs = Costs()
    template = build_momdp(grid, image, base_costs, 0.95)
    r0 = rewards(Costs(image_cost=0.0, move_cost=0.0))
    d_image = rewards(Costs(image_cost=1.0, move_cost=0.0)) - r0      # reward is affine in C
    d_move = rewards(Costs(image_cost=0.0, move_cost=1.0)) - r0
    params = D.params_of(template, jnp.float64)
    beliefs = D.reachable_beliefs(D.model_of(params, template), depth=2, max_points=30)

    def with_costs(c):                       # c = (C_b, C_l)
        return params.replace(reward=jnp.asarray(r0) + c[0] * d_image + c[1] * d_move)
    bound = lambda c: D.backup_lower_bound(D.model_of(with_costs(c), template), beliefs,
                                           rounds=6)
    c0 = jnp.array([base_costs.image_cost, base_costs.move_cost], jnp.float64)
    t0 = time.perf_counter()
    res = jax.jit(bound)(c0)
    g = jax.jit(jax.grad(lambda c: bound(c).value))(c0)
    t = time.perf_counter() - t0
    policy = D.flat_alpha_vectors(res.alphas, res.action, template.num_x)
    tree = lambda c: D.tree_value(D.model_of(with_costs(c), template), policy, depth=3)
    g_tree = jax.jit(jax.grad(tree))(c0)
    bound_value, tree_value = jax.jit(lambda c: bound(c).value), jax.jit(tree)
    for i, name in enumerate(("C_b", "C_l")):
        e = jnp.zeros(2).at[i].set(1e-6)
        fd = float((bound_value(c0 + e) - bound_value(c0 - e)) / 2e-6)
        fdt = float((tree_value(c0 + e) - tree_value(c0 - e)) / 2e-6)
        print(f"route task d/d{name} at (C_b, C_l) = (5, 15): bound {float(res.value):+.6f} "
              f"envelope grad {float(g[i]):+.8f} fd {fd:+.8f} | tree(depth 3) "
              f"{float(tree_value(c0)):+.6f} grad {float(g_tree[i]):+.8f} fd {fdt:+.8f}",
              flush=True)
    print(f"route task bound: B = {beliefs.shape[0]} points, 6 rounds, value + grad {t:.2f} s",
          flush=True)


def fd_cases():
    with jax.enable_x64(True):
        print(f"# jax {jax.__version__}, {jax.devices()[0].platform}, float64, FD_EPS {FD_EPS}")
        t = tiger()
        fd_rows("tiger tree(depth 5, threshold policy)",
                lambda p: D.tree_value(D.model_of(p, t), threshold_policy(), depth=5),
                perturbed(t, 2))
        pt = perturbed(t, 3)
        beliefs = D.reachable_beliefs(D.model_of(pt, t), depth=2)
        fd_rows("tiger backup bound(6 rounds, envelope)",
                lambda p: D.backup_lower_bound(D.model_of(p, t), beliefs, rounds=6).value, pt)
        res = D.backup_lower_bound(D.model_of(pt, t), beliefs, rounds=6)
        fd_rows("tiger graph value(linear solve)",
                lambda p: D.graph_value(D.model_of(p, t), res.graph), pt)
        rs = rocksample(4, 4)
        fd_rows("rocksample44 tree(depth 4, check-rock policy)",
                lambda p: D.tree_value(D.model_of(p, rs), check_rock_policy(rs), depth=4),
                perturbed(rs, 5))
        tt = dense_transition(rs)
        flip = np.arange(tt.shape[1])
        flip[:-1] ^= 2
        slip = make_pomdp(0.95 * tt + 0.05 * tt[:, :, flip], np.asarray(rs.observation),
                          np.asarray(rs.reward), 0.95, np.asarray(rs.initial_belief))
        fd_rows("rocksample44+rock-flip tree(depth 4)",
                lambda p: D.tree_value(D.model_of(p, slip), check_rock_policy(slip), depth=4),
                perturbed(slip, 6))
        rt = route_classification(num_routes=2, refine=1, num_images=3)
        pr = perturbed(rt, 7)
        bel = D.reachable_beliefs(D.model_of(pr, rt), depth=1, max_points=10)
        bound = lambda p: D.backup_lower_bound(D.model_of(p, rt), bel, rounds=3)
        fd_rows("route task bound(3 rounds, envelope)", lambda p: bound(p).value, pr)
        r = bound(pr)
        pol = D.flat_alpha_vectors(r.alphas, r.action, rt.num_x)
        fd_rows("route task tree(depth 2, bound's policy)",
                lambda p: D.tree_value(D.model_of(p, rt), pol, depth=2), pr)


# ----------------------------------------------------------------------------------------------
# Tuning (C_b, C_l) by gradient vs a grid, on a smoothed planner (stated objective below).

TEMPERATURE = VD.TEMPERATURE    # 2.0: softmax temperature of the smoothed planner (reward units)
TUNE_ROUNDS = VD.ROUNDS         # 6 point-based backup rounds
GRID_B = np.linspace(0.0, 20.0, 21)      # C_b grid, spacing 1
GRID_L = np.linspace(0.0, 40.0, 21)      # C_l grid, spacing 2
SPACING = np.array([GRID_B[1] - GRID_B[0], GRID_L[1] - GRID_L[0]])
TRUE_COSTS = Costs()                     # the costs the objective charges: C_b 5, C_l 15
# The earlier single run (kept for comparison): Adam from the paper's costs, 40 steps, rate 0.5.
SINGLE_STEPS, SINGLE_RATE = 40, 0.5
# Multi-start rule: the paper's costs and the centres of the grid box's four quadrants; from each
# 20 Adam steps, the step size decaying geometrically from 2 to 0.1 grid spacings per coordinate.
# (A first try of this rule with 0.5 -> 0.05 cost units reached 24.092 only: too slow to cross
# the box from the far starts; docs/differentiable.md.)
TUNE_STEPS = 20
TUNE_RATE, TUNE_FINAL_RATE = 2.0 * SPACING, 0.1 * SPACING


def make_objective(image, grid, beliefs_depth=2, max_points=30):
    """J(C_b, C_l): expected discounted return under TRUE_COSTS of the plan a smoothed
    point-based planner makes when it plans with costs (C_b, C_l): `avr.vpr.diff.smoothed_objective`
    (backup_lower_bound with every arg-max a softmax at TEMPERATURE, TUNE_ROUNDS rounds;
    `avr.pomdp.diff.smoothed_backup_score`). -> (J, number of belief points)."""
    pieces = VD.cost_pieces(grid, image, TRUE_COSTS, 0.95)
    return VD.smoothed_objective(pieces, temperature=TEMPERATURE, rounds=TUNE_ROUNDS,
                                 beliefs_depth=beliefs_depth, max_points=max_points)


def tune():
    """Multi-start Adam on J (and the earlier single start) against the grid GRID_B x GRID_L of
    J, all timed in this run (experiments.tuning)."""
    meta = provenance(command="python -m experiments.diff_tuning tune")
    print(f"# provenance: {json.dumps(meta)}")
    jax.config.update("jax_enable_compilation_cache", False)     # cold compiles, as reported
    with jax.enable_x64(True):
        grid = Grid(route_length=225, refine=1)
        image = route_image_model(2, grid.num_points, 3, seed=0, sharpness=3.0)
        objective, num_b = make_objective(image, grid)
        paper = np.array([TRUE_COSTS.image_cost, TRUE_COSTS.move_cost])
        starts = np.concatenate([paper[None], tuning.quadrant_centres(
            (GRID_B[0], GRID_B[-1]), (GRID_L[0], GRID_L[-1]))])
        single = tuning.multistart_adam(objective, paper[None], steps=SINGLE_STEPS,
                                        rate=SINGLE_RATE, final_rate=SINGLE_RATE, lower=0.0)
        multi = tuning.multistart_adam(objective, starts, steps=TUNE_STEPS, rate=TUNE_RATE,
                                       final_rate=TUNE_FINAL_RATE, lower=0.0)
        sweep = tuning.grid_search(objective, GRID_B, GRID_L)
        print(f"# tuning: objective J(C_b, C_l) = expected discounted return under the true costs "
              f"(C_b {TRUE_COSTS.image_cost}, C_l {TRUE_COSTS.move_cost}, C_r = C_f = 100) of the "
              f"smoothed point-based plan (T = {TEMPERATURE}, {TUNE_ROUNDS} rounds, B = {num_b}) "
              f"made with (C_b, C_l); route task, 2 routes, 9 viewpoints, 3 image classes "
              f"(synthetic images)", flush=True)
        j_paper = float(jax.jit(objective)(jnp.asarray(paper)))
        print(f"J at the paper's costs (5, 15): {j_paper:+.6f}")
        for name, res, pts in (("single", single, paper[None]), ("multi", multi, starts)):
            for k in range(len(pts)):
                row = " ".join(f"({p[0]:.3f},{p[1]:.3f}) {p[2]:+.4f}" for p in res.trace[:, k])
                print(f"adam {name} start {k} {pts[k].tolist()}: {row}")
        print(f"gradient, single start (5, 15), {SINGLE_STEPS} steps, rate {SINGLE_RATE}: best "
              f"C_b {single.best_point[0]:.4f} C_l {single.best_point[1]:.4f} J "
              f"{single.best_value:+.6f}, {single.seconds:.2f} s (+ {single.compile_seconds:.2f} s "
              f"compile); criterion {json.dumps(tuning.criterion(single, sweep, SPACING))}")
        print(f"gradient, {len(starts)} starts (the paper's costs, then the centres of the grid "
              f"box's quadrants) x {TUNE_STEPS} steps, step size {TUNE_RATE.tolist()} -> "
              f"{TUNE_FINAL_RATE.tolist()} (geometric): best C_b {multi.best_point[0]:.4f} C_l "
              f"{multi.best_point[1]:.4f} J {multi.best_value:+.6f}, {multi.seconds:.2f} s "
              f"(+ {multi.compile_seconds:.2f} s compile); criterion "
              f"{json.dumps(tuning.criterion(multi, sweep, SPACING))}")
        print(f"grid {len(GRID_B)}x{len(GRID_L)} (spacing {SPACING[0]:g}, {SPACING[1]:g}): best "
              f"C_b {sweep.best_point[0]:.4f} C_l {sweep.best_point[1]:.4f} J "
              f"{sweep.best_value:+.6f}, {sweep.seconds:.2f} s (+ {sweep.compile_seconds:.2f} s "
              f"compile)")
        for i, b in enumerate(GRID_B):
            print("grid C_b %5.1f: " % b + " ".join(f"{x:+.3f}" for x in sweep.values[i]))


def score_function():
    """The score-function estimator on Tiger (threshold policy, H = 8): mean of E per-episode
    gradients against the exact tree gradient, and the per-episode standard deviation."""
    base, horizon, episodes = tiger(), 8, 20_000
    params = D.params_of(base)
    surrogate = lambda p, k: D.score_function_surrogate(D.model_of(p, base), threshold_policy(),
                                                        k, horizon=horizon)
    keys = jax.random.split(jax.random.PRNGKey(0), episodes)
    t0 = time.perf_counter()
    grads = jax.jit(jax.vmap(jax.grad(surrogate), in_axes=(None, 0)))(params, keys)
    jax.block_until_ready(grads)
    t = time.perf_counter() - t0
    with jax.enable_x64(True):
        exact = jax.grad(lambda p: D.tree_value(D.model_of(p, base), threshold_policy(),
                                                depth=horizon, leaf="zero"))(
            D.params_of(base, jnp.float64))
    print(f"# score-function estimator, tiger, H={horizon}, E={episodes} episodes "
          f"({t:.2f} s incl. compile): per component exact / mean +- 1.96 SE / per-episode std")
    for field in FIELDS:
        est = np.asarray(getattr(grads, field), np.float64).reshape(episodes, -1)
        want = np.asarray(getattr(exact, field)).reshape(-1)
        mean, std = est.mean(0), est.std(0, ddof=1)
        for i in np.flatnonzero(np.abs(want) + std > 0)[:4]:
            print(f"{field:19s}[{i:2d}] exact {want[i]:+10.5f}  mean {mean[i]:+10.5f} +- "
                  f"{1.96 * std[i] / np.sqrt(episodes):.5f}  std {std[i]:9.4f}", flush=True)


def main(parts):
    for part in parts:
        {"fd": fd_cases, "rollout": rollout_vs_exact, "route": route_cost_sensitivity,
         "tune": tune, "score": score_function}[part]()


if __name__ == "__main__":
    import sys
    main(sys.argv[1:] or ["fd", "rollout", "route", "score"])
