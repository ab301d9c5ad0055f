"""Paper 2 by gradient: d value / d (lambda1, lambda2, payload mass) through MJX's J_M and J_E
against central finite differences, and tuning (lambda1, lambda2) by gradient against a grid on a
stated objective. The raw numbers of docs/differentiable.md ("Paper 2").

    python -m experiments.diff_tuning_aor [fd] [tune] > docs/bench/diff_tuning_aor.txt

The tuning instance (`instance`): the Panda with the hand+camera payload (MJX, float64), the 8
viewpoints of hemisphere_viewpoints(8, radius 0.4 m, centre (0.45, 0, 0.05), elevation >= 20 deg),
IK by avr.robot.viewpoint_table (pytorch-kinematics, 16 restarts, seed 0; cached), the four
lowest reachable ones kept (the exact trees grow as (V + 1)^depth); J_M, J_E by MJX in-graph;
H = 4 hypotheses and a seeded synthetic Pr(o | v, h) (`avr.aor.diff.small_task`; not the
perception pipeline's observation model: see docs/differentiable.md, "Not done").

fd: F(theta) = (exact value of a fixed plan, point-based bound (envelope), smoothed-planner
objective) at theta = (lambda1, lambda2, hand mass), its Jacobian by jax.jacrev (through MJX for
the mass) against (F(theta + eps e_i) - F(theta - eps e_i)) / (2 eps).
tune: minimise the smoothed planner's J(lambda) (`avr.aor.diff.smoothed_objective`) by
multi-start Adam (experiments.tuning) and by a 21 x 21 grid, timed in the same run.
"""
from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from avr import robot
from avr.aor import diff as AD
from avr.pomdp import diff as D
from avr.provenance import provenance
from avr.robot import ingraph
from experiments import tuning

NUM_VIEWS = 4
PLAN_DEPTH = 4          # fixed plan: greedy on the bound's vectors for 4 steps, then decide
BOUND_ROUNDS = 8
HORIZON = 4             # smoothed planner: at most 4 scans
TEMPERATURE = 0.05      # softmax temperature of the smoothed planner (reward units)
PENALTY = 3.0           # objective: energy (mean-J_E units) + PENALTY * E[J_H of the decision]
FD_EPS = 1e-6           # lambda (dimensionless)
FD_EPS_MASS = 1e-5      # kg
GRID_L1 = np.linspace(0.0, 0.5, 21)      # lambda1 grid, spacing 0.025
GRID_L2 = np.linspace(0.0, 1.5, 21)      # lambda2 grid, spacing 0.075
SPACING = np.array([GRID_L1[1] - GRID_L1[0], GRID_L2[1] - GRID_L2[0]])
# Adam: the rule of experiments/diff_tuning.py (paper 1), in grid spacings per coordinate
ADAM_STEPS = 20
ADAM_RATE, ADAM_FINAL_RATE = 2.0 * SPACING, 0.1 * SPACING


def instance() -> dict:
    """The tuning instance (module doc). float64 throughout; call under jax.enable_x64."""
    arm = robot.load_panda("hand+camera")
    views = robot.hemisphere_viewpoints(8, radius=0.4, centre=(0.45, 0.0, 0.05),
                                        min_elevation_deg=20.0)
    table = robot.viewpoint_table(arm, views, restarts=16, seed=0)
    reachable = np.flatnonzero(table.reachable)
    rows = np.sort(reachable[np.argsort(views.elevation[reachable])[:NUM_VIEWS]])
    am = AD.with_dtype(ingraph.arm_model(arm))
    qs = jnp.asarray(table.q[rows], jnp.float64)
    mass = float(ingraph.payload_mass(am))
    t0 = time.perf_counter()
    terms = jax.jit(lambda am, m: AD.view_terms(ingraph.with_payload_mass(am, m), qs))
    j_m, j_e = terms(am, jnp.float64(mass))
    t_terms = time.perf_counter() - t0
    pieces = AD.small_task(views.position[rows])
    template = AD.task_template(pieces)
    print(f"# instance: viewpoints {rows.tolist()} of 8 (reachable {reachable.tolist()}), "
          f"elevation {np.degrees(views.elevation[rows]).round(1).tolist()} deg, azimuth "
          f"{np.degrees(views.azimuth[rows]).round(1).tolist()} deg; hand mass {mass} kg; "
          f"MJX J_M {np.asarray(j_m).round(4).tolist()}, J_E (N^2 m^2) "
          f"{np.asarray(j_e).round(3).tolist()} ({t_terms:.1f} s incl. compile); "
          f"H = {pieces.obs_prob.shape[1]}, O = {pieces.obs_prob.shape[2]}, "
          f"discount {float(pieces.discount)}", flush=True)
    return dict(arm=arm, am=am, qs=qs, mass=mass, j_m=j_m, j_e=j_e, pieces=pieces,
                template=template, rows=rows)


def fd_section(inst: dict) -> None:
    pieces, template = inst["pieces"], inst["template"]
    lam0 = jnp.asarray(AD.PAPER_LAMBDA)
    policy, res = AD.bound_policy(pieces, template, inst["j_m"], inst["j_e"], lam0,
                                  belief_depth=2, rounds=BOUND_ROUNDS, max_points=64)
    model = AD.task_model(pieces, template, AD.view_cost(inst["j_m"], inst["j_e"], lam0))
    beliefs = jnp.asarray(D.reachable_beliefs(model, 2, max_points=64))
    undecided = float(AD.undecided_mass(pieces, template, policy, depth=PLAN_DEPTH))
    names = (f"plan value (tree, depth {PLAN_DEPTH} + decide; exact)",
             f"backup bound ({BOUND_ROUNDS} rounds, B = {beliefs.shape[0]}; envelope)",
             f"smoothed J (horizon {HORIZON}, T = {TEMPERATURE}, penalty {PENALTY}; exact)")

    def values(theta):
        j_m, j_e = AD.view_terms(ingraph.with_payload_mass(inst["am"], theta[2]), inst["qs"])
        lam = theta[:2]
        return jnp.stack([
            AD.plan_value(pieces, template, policy, j_m, j_e, lam, depth=PLAN_DEPTH),
            AD.bound_value(pieces, template, beliefs, j_m, j_e, lam, rounds=BOUND_ROUNDS).value,
            AD.smoothed_objective(pieces, j_m, j_e, lam, horizon=HORIZON,
                                  temperature=TEMPERATURE, penalty=PENALTY).objective])

    theta = jnp.array([AD.PAPER_LAMBDA[0], AD.PAPER_LAMBDA[1], inst["mass"]])
    t0 = time.perf_counter()
    jac = np.asarray(jax.jit(jax.jacrev(values))(theta))                           # [3, 3]
    t_jac = time.perf_counter() - t0
    f = jax.jit(values)
    t0 = time.perf_counter()
    f0 = np.asarray(f(theta))
    t_f = time.perf_counter() - t0
    print(f"# fd: at (lambda1, lambda2) = {AD.PAPER_LAMBDA}, hand mass {inst['mass']} kg; "
          f"jacrev compile + run {t_jac:.1f} s, value compile + run {t_f:.1f} s; the fixed plan "
          f"has not decided after {PLAN_DEPTH} steps with probability {undecided:.4f} (then "
          f"decides the Bayes guess)", flush=True)
    for i, (var, eps) in enumerate((("lambda1", FD_EPS), ("lambda2", FD_EPS),
                                    ("hand mass", FD_EPS_MASS))):
        e = jnp.zeros(3).at[i].set(eps)
        fd = (np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * eps)
        for k, name in enumerate(names):
            rel = abs(jac[k, i] - fd[k]) / abs(fd[k]) if fd[k] != 0 else float("nan")
            print(f"{name:52s} d/d{var:9s} grad {jac[k, i]:+.10e}  fd {fd[k]:+.10e}  "
                  f"rel {rel:.1e}  (value {f0[k]:+.8f})", flush=True)


def tune_section(inst: dict) -> None:
    pieces = inst["pieces"]
    j_m, j_e = inst["j_m"], inst["j_e"]

    def score(lam):
        return AD.smoothed_objective(pieces, j_m, j_e, lam, horizon=HORIZON,
                                     temperature=TEMPERATURE, penalty=PENALTY)
    objective = lambda lam: -score(lam).objective                       # maximised
    starts = np.concatenate([np.array([AD.PAPER_LAMBDA]),
                             tuning.quadrant_centres((GRID_L1[0], GRID_L1[-1]),
                                                     (GRID_L2[0], GRID_L2[-1]))])
    adam = tuning.multistart_adam(objective, starts, steps=ADAM_STEPS, rate=ADAM_RATE,
                                  final_rate=ADAM_FINAL_RATE, lower=0.0)
    grid = tuning.grid_search(objective, GRID_L1, GRID_L2)
    spacing = SPACING
    crit = tuning.criterion(adam, grid, spacing)
    print(f"# tune: minimise J(lambda) = E[sum over scans of J_E(v) / mean J_E] + {PENALTY} "
          f"E[J_H(decision, h)] of the smoothed plan (horizon {HORIZON}, T = {TEMPERATURE}) "
          f"made with view costs lambda1 J_M / mean + lambda2 J_E / mean; values below are "
          f"-J (maximised)", flush=True)
    print(f"# adam: {len(starts)} starts (the paper's lambda, then the centres of the grid box's "
          f"quadrants), {ADAM_STEPS} steps each, step size {ADAM_RATE.tolist()} -> "
          f"{ADAM_FINAL_RATE.tolist()} (2 -> 0.1 grid spacings, geometric), lambda >= 0")
    for k in range(len(starts)):
        row = " ".join(f"({p[0]:.4f},{p[1]:.4f}) {p[2]:+.5f}" for p in adam.trace[:, k])
        print(f"adam start {k} {starts[k].tolist()}: {row}")
    for name, lam in (("paper", np.array(AD.PAPER_LAMBDA)), ("adam best", adam.best_point),
                      ("grid best", grid.best_point)):
        s = jax.jit(score)(jnp.asarray(lam))
        print(f"{name:9s} lambda ({lam[0]:.5f}, {lam[1]:.5f}): J {float(s.objective):.6f} = energy "
              f"{float(s.energy):.5f} + {PENALTY} x loss {float(s.loss):.5f}; p(wrong class) "
              f"{float(s.p_wrong):.5f}, scans {float(s.scans):.4f}")
    print(f"gradient: best lambda ({adam.best_point[0]:.5f}, {adam.best_point[1]:.5f}) J "
          f"{-adam.best_value:.6f}, {adam.seconds:.2f} s (+ {adam.compile_seconds:.2f} s compile), "
          f"{len(starts)} x {ADAM_STEPS} value-and-grad steps")
    print(f"grid {len(GRID_L1)}x{len(GRID_L2)} (spacing {spacing[0]:g}, {spacing[1]:g}): best "
          f"lambda ({grid.best_point[0]:.5f}, {grid.best_point[1]:.5f}) J {-grid.best_value:.6f}, "
          f"{grid.seconds:.2f} s (+ {grid.compile_seconds:.2f} s compile)")
    print(f"criterion: {json.dumps(crit)}")
    print("grid J: rows lambda1, columns lambda2 " + " ".join(f"{x:.3f}" for x in GRID_L2))
    for i, l1 in enumerate(GRID_L1):
        print(f"grid lambda1 {l1:.3f}: " + " ".join(f"{-x:.4f}" for x in grid.values[i]))


def main(parts):
    # Cold compiles: avr.robot.load_panda turns on JAX's persistent cache, which would make the
    # reported compile times cache hits of an earlier run.
    jax.config.update("jax_enable_compilation_cache", False)
    command = "python -m experiments.diff_tuning_aor " + " ".join(parts)
    print(f"# provenance: {json.dumps(provenance(command=command))}")
    print(f"# jax {jax.__version__}, {jax.devices()[0].platform}, float64", flush=True)
    with jax.enable_x64(True):
        inst = instance()
        for part in parts:
            {"fd": fd_section, "tune": tune_section}[part](inst)


if __name__ == "__main__":
    import sys
    main(sys.argv[1:] or ["fd", "tune"])
