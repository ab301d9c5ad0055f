"""Paper 1's costs (C_b, C_l) made tunable by gradient: the task MOMDP's reward as an affine
function of (C_b, C_l), a smoothed point-based planner scored exactly, and the calibration
instance's observation model (never the run's scenes).

    pieces = cost_pieces(grid, image_obs, Costs(), discount)      # reward = base + C_b db + C_l dl
    objective, num_b = smoothed_objective(pieces)                   # J(c [2]) -> [], smooth in c
    cal, arrays = calibration_arrays(config, workspace)             # scene seed calibration.scene_seed

The objective (docs/differentiable.md, "Paper 1"): plan with costs c by the point-based backups
of `avr.pomdp.diff.backup_lower_bound` (`rounds` rounds at the beliefs reachable within
`beliefs_depth` steps) with every arg-max replaced by a softmax at `temperature`
(`avr.pomdp.diff.smoothed_backup_score`); J(c) = the expected discounted return of that
stochastic plan under the true costs (`pieces.costs`). Axis letters: A actions, S = X Y states.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

from avr.pomdp import diff as D
from avr.vpr.task import Costs, Grid, build_momdp

TEMPERATURE = 2.0       # softmax temperature of the smoothed planner, in reward units
ROUNDS = 6              # point-based backup rounds
BELIEF_DEPTH = 2        # the planner's beliefs: those reachable within 2 steps ...
MAX_POINTS = 30         # ... the first 30 of them (breadth first)


class CostPieces(NamedTuple):
    """The task MOMDP at the true costs and its reward's affine parts in (C_b, C_l)."""
    template: object        # MOMDP at `costs` (structure, probabilities, the true reward)
    base: np.ndarray        # [A, S] reward at C_b = C_l = 0 (answers, forbidden moves)
    d_image: np.ndarray     # [A, S] d reward / d C_b (minus one per image)
    d_move: np.ndarray      # [A, S] d reward / d C_l (minus the travel in L/8 units)
    costs: Costs            # the true costs the objective charges


def cost_pieces(grid: Grid, image_obs, costs: Costs, discount: float,
                horizon: int = 0) -> CostPieces:
    """The reward of `avr.vpr.task.build_momdp` is affine in (C_b, C_l) at fixed (C_r, C_f):
    its parts from builds at three cost settings. image_obs [G + 1, C, O_img]."""
    def reward(c_b, c_l):
        c = Costs(reward_correct=costs.reward_correct, penalty_wrong=costs.penalty_wrong,
                  image_cost=c_b, move_cost=c_l)
        m = build_momdp(grid, image_obs, c, discount, horizon=horizon)
        return np.asarray(m.reward, np.float64).reshape(m.reward.shape[0], -1)
    base = reward(0.0, 0.0)
    return CostPieces(template=build_momdp(grid, image_obs, costs, discount, horizon=horizon),
                      base=base, d_image=reward(1.0, 0.0) - base, d_move=reward(0.0, 1.0) - base,
                      costs=costs)


def reward_at(pieces: CostPieces, c) -> jnp.ndarray:
    """The planner's reward [A, S] at costs c = (C_b, C_l) (traceable in c)."""
    return (jnp.asarray(pieces.base) + c[0] * jnp.asarray(pieces.d_image)
            + c[1] * jnp.asarray(pieces.d_move))


def smoothed_objective(pieces: CostPieces, *, temperature: float = TEMPERATURE,
                       rounds: int = ROUNDS, beliefs_depth: int = BELIEF_DEPTH,
                       max_points: Optional[int] = MAX_POINTS,
                       score_template=None) -> tuple[Callable, int]:
    """(J, B): J(c [2]) = expected discounted return under pieces.costs of the smoothed plan made
    with costs c (module doc); B the number of belief points. float64 (call under
    jax.enable_x64). score_template: a task MOMDP of the same shape (e.g. `build_momdp` with
    another domain's observation model) whose dynamics and reward score the plan instead of the
    template's (the planner still plans with the template's)."""
    params = D.params_of(pieces.template, jnp.float64)
    dm = D.dense_model(D.model_of(params, pieces.template))
    beliefs = jnp.asarray(D.reachable_beliefs(D.model_of(params, pieces.template),
                                              beliefs_depth, max_points=max_points))
    score_model = None if score_template is None else D.dense_model(
        D.model_of(D.params_of(score_template, jnp.float64), score_template))
    true_reward = dm.reward if score_model is None else score_model.reward

    def objective(c):
        return D.smoothed_backup_score(dm, reward_at(pieces, c), beliefs, rounds=rounds,
                                       temperature=temperature, score_reward=true_reward,
                                       score_model=score_model)
    return objective, int(beliefs.shape[0])


def calibration_arrays(config, workspace: int, perception: Optional[Callable] = None):
    """(calibration config, VPRArrays) of one workspace's CALIBRATION instance: scene seed
    calibration.scene_seed at the workspace's calibrated difficulty, its CNN's planner-domain
    PDVs -> the observation model the pipeline builds for the planner
    (`avr.vpr.pipeline.prepare`). Never renders or reads the run's scenes (config.seed): the
    perception stage is called with the calibration config only. perception: a stand-in in
    tests (default avr.vpr.perception.perception)."""
    from avr.vpr.calibrate import calibration_config
    from avr.vpr.perception import scene_of
    from avr.vpr.pipeline import prepare
    if perception is None:
        from avr.vpr.perception import perception
    difficulty = scene_of(config, workspace).difficulty
    cal = calibration_config(config, difficulty)
    if cal.seed == config.seed:                             # calibration_config refuses it too
        raise ValueError(f"calibration instance would render the run's scenes (seed {config.seed})")
    per = perception(cal, workspace)
    return cal, prepare(cal, per.pdv)
