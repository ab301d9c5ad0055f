"""The active visual route classification task (paper 1, Sections II-A to II-C) as a MOMDP.

State s = (x, c): x the viewpoint along the route (observed, discretised on a grid of G = 8 r
cells of L / G frames, plus one absorbing terminal value), c the route class (hidden, K values).

Paper actions (Section II-B), in frames of a route of L frames:

    a1 +L/2   a2 -L/2   a3 +L/4   a4 -L/4   a5 +L/8   a6 -L/8   a7 terminate (answer argmax)

Rewards (Section II-C): a move of i (L/8) (i in {1, 2, 4}) costs i C_l plus C_b for the new image;
a7 gives +C_r if the answer is right and -C_f if wrong; leaving [0, L] is forbidden.

Encoding choices (documented in docs/vpr.md):

* "a7 answers the most likely class" is a reward that depends on the belief, not on the state.
  The MOMDP therefore has K answer actions a7_c (reward +C_r if c is the true class, else -C_f).
  Since C_r and C_f do not depend on c, max_c E_b[R(a7_c)] = b_max C_r - (1 - b_max) C_f, which
  is exactly the expected reward of "answer the most likely class": the K answer actions are an
  exact linear encoding of a7. The planner collapses them back into one a7 (max over c).
* The paper's -inf for leaving [0, L] becomes FORBIDDEN: the robot stays, gets no image (the null
  observation) and the reward `forbidden_reward(costs)` = -10 (C_r + C_f). Any policy using it is
  worse than answering at once: Q(forbidden) <= P + gamma C_r < -C_f <= Q(a7). The planner also
  masks these actions (`legal_moves`), so they are never executed.
* Observations: index 0..O_img-1 are the discretised PDVs of the new image (avr.vpr.obsmodel),
  index O_img is "none" (after a7, after a forbidden move, and in the terminal state).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avr.pomdp.model import MOMDP, make_momdp

# Paper action table: (name, step in units of L/8, is_forward). a7 has step 0.
PAPER_ACTIONS = (
    ("a1", +4), ("a2", -4), ("a3", +2), ("a4", -2), ("a5", +1), ("a6", -1), ("a7", 0))
NUM_MOVES = 6                      # a1..a6
TERMINATE = 6                      # index of a7 among the 7 paper actions
NUM_PAPER_ACTIONS = 7
MOVE_STEPS = np.array([s for _, s in PAPER_ACTIONS[:NUM_MOVES]], dtype=np.int64)  # [6] in L/8 units


@dataclass(frozen=True)
class Costs:
    """Reward parameters of Section II-C (defaults are the paper's)."""
    reward_correct: float = 100.0   # C_r
    penalty_wrong: float = 100.0    # C_f
    image_cost: float = 5.0         # C_b
    move_cost: float = 15.0         # C_l per L/8 of travel


def forbidden_reward(costs: Costs) -> float:
    """Stand-in for the paper's -inf: low enough that a forbidden move is never optimal (see module doc)."""
    return -10.0 * (costs.reward_correct + costs.penalty_wrong)


def move_cost(action: int, costs: Costs) -> float:
    """Action-observation cost of paper action index 0..6 (a7: 0, it takes no image and does not move)."""
    if action == TERMINATE:
        return 0.0
    return abs(int(MOVE_STEPS[action])) * costs.move_cost + costs.image_cost


def action_costs(costs: Costs) -> np.ndarray:
    """[7] cost of each paper action (used for vote tie-breaking)."""
    return np.array([move_cost(a, costs) for a in range(NUM_PAPER_ACTIONS)], dtype=np.float64)


def tie_break_rank() -> np.ndarray:
    """[7] rank of each paper action for tie-breaking: lower cost first, then forward before backward.

    The costs order the actions the same way for every C_l, C_b >= 0 (a7 < a5/a6 < a3/a4 < a1/a2),
    so the rank is a constant: a7, a5, a6, a3, a4, a1, a2.
    """
    order = [TERMINATE, 4, 5, 2, 3, 0, 1]
    rank = np.empty(NUM_PAPER_ACTIONS, dtype=np.int32)
    rank[order] = np.arange(NUM_PAPER_ACTIONS)
    return rank


@dataclass(frozen=True)
class Grid:
    """Viewpoint grid: G = 8 r cells over a route of L frames; grid index g <-> x = g L / G."""
    route_length: int = 225      # L frames
    refine: int = 1              # r: grid cells per L/8

    @property
    def cells(self) -> int:      # G
        return 8 * self.refine

    @property
    def num_points(self) -> int:  # G + 1 grid points 0..G
        return self.cells + 1

    @property
    def terminal(self) -> int:   # index of the terminal x value
        return self.num_points

    @property
    def num_x(self) -> int:
        return self.num_points + 1

    @property
    def cell_frames(self) -> float:
        return self.route_length / self.cells

    def step_cells(self) -> np.ndarray:
        """[6] displacement of a1..a6 in grid cells."""
        return MOVE_STEPS * self.refine

    def position(self, g) -> np.ndarray:
        """Grid index -> position in frames (continuous, in [0, L])."""
        return np.asarray(g) * self.cell_frames


def frame_of(position, route_length: int, xp=np):
    """Continuous position in [0, L] -> frame index 0..L-1 (xp = numpy or jax.numpy)."""
    return xp.clip(xp.floor(position + 1e-6), 0, route_length - 1).astype(xp.int32)


def legal_moves(grid: Grid, g) -> np.ndarray:
    """[..., 7] bool: which paper actions are available at grid index g (a7 always; terminal: none)."""
    g = np.asarray(g)
    dest = g[..., None] + grid.step_cells()                                   # [..., 6]
    moves = (dest >= 0) & (dest <= grid.cells) & (g[..., None] < grid.num_points)
    return np.concatenate([moves, np.ones(g.shape + (1,), bool)], axis=-1)


def momdp_action_names(num_classes: int) -> tuple:
    return tuple(n for n, _ in PAPER_ACTIONS[:NUM_MOVES]) + tuple(
        f"a7_c{c}" for c in range(num_classes))


def state_x(g, t, num_points: int, horizon: int, xp=np):
    """MOMDP x index of grid point g after t moves: g (horizon 0), else g + (G + 1) min(t, T)."""
    if horizon <= 0:
        return g
    return g + num_points * xp.minimum(t, horizon)


def build_momdp(grid: Grid, image_observation: np.ndarray, costs: Costs, discount: float,
                initial_y: np.ndarray | None = None, horizon: int = 0) -> MOMDP:
    """The task MOMDP.

    image_observation: [G + 1, K, O_img] p(o | x = grid point, c) of a new image (rows sum to 1).
    Returns a MOMDP with A = 6 + K actions (a1..a6, a7_c0..a7_c{K-1}), Y = K, O = O_img + 1
    (last = none), deterministic transitions (K = 1 successor slot).

    horizon = 0: X = G + 2 (grid points, terminal). horizon = T > 0 ("step cap"): x also counts the
    moves made, x = g + (G + 1) t for t = 0..T, X = (G + 1)(T + 1) + 1; at t = T every move is
    forbidden, so every policy answers within T moves and a discount near 1 gives values within
    (1 - discount^T) C of the undiscounted ones (the paper has no discount).
    """
    image_observation = np.asarray(image_observation, dtype=np.float64)
    g1, k, o_img = image_observation.shape
    if g1 != grid.num_points:
        raise ValueError(f"image_observation has {g1} viewpoints, grid has {grid.num_points}")
    if horizon < 0:
        raise ValueError(f"task.horizon must be >= 0, got {horizon}")
    layers = horizon + 1
    num_a, num_o = NUM_MOVES + k, o_img + 1
    num_x = grid.num_points * layers + 1
    terminal = num_x - 1
    none = o_img
    next_x = np.zeros((num_a, num_x, k, 1), np.int64)
    next_y = np.broadcast_to(np.arange(k)[None, None, :, None], (num_a, num_x, k, 1)).copy()
    next_prob = np.ones((num_a, num_x, k, 1))
    reward = np.zeros((num_a, num_x, k))
    observation = np.zeros((num_a, num_x, k, num_o))
    observation[..., none] = 1.0                       # default: no image
    bad = forbidden_reward(costs)
    steps = grid.step_cells()
    for x in range(num_x):
        g, t = x % grid.num_points, x // grid.num_points
        for a in range(num_a):
            if x == terminal:                          # absorbing, nothing happens
                next_x[a, x] = x
                continue
            if a >= NUM_MOVES:                         # a7_c: answer c, go to terminal
                c = a - NUM_MOVES
                next_x[a, x] = terminal
                reward[a, x] = -costs.penalty_wrong
                reward[a, x, c] = costs.reward_correct
                continue
            dest = g + steps[a]
            if 0 <= dest <= grid.cells and (horizon == 0 or t < horizon):
                x_dest = dest + grid.num_points * (t + 1 if horizon else 0)
                next_x[a, x] = x_dest
                reward[a, x] = -(abs(MOVE_STEPS[a]) * costs.move_cost + costs.image_cost)
                # The observation is conditioned on the end state: a legal move to x' gives an image at x'.
                observation[a, x_dest] = 0.0
                observation[a, x_dest, :, :o_img] = image_observation[dest]
            else:                                      # forbidden: stay, no image
                next_x[a, x] = x
                reward[a, x] = bad
    # observation[a, x'] is conditioned on the end state only, so a forbidden (a, x) that stays at
    # x sees an image wherever a legal move with the same a ends at x. Harmless: it is never
    # optimal (see module doc) and the planner masks it.
    initial_x = np.zeros(num_x)
    initial_x[: grid.num_points] = 1.0 / grid.num_points     # t = 0 layer
    if initial_y is None:
        initial_y = np.full(k, 1.0 / k)
    x_names = tuple(f"x{x % grid.num_points}" + (f"_t{x // grid.num_points}" if horizon else "")
                    for x in range(num_x - 1)) + ("done",)
    o_names = tuple(f"o{i}" for i in range(o_img)) + ("none",)
    return make_momdp(next_x, next_y, next_prob, observation, reward, initial_x, initial_y, discount,
                      action_names=momdp_action_names(k), observation_names=o_names,
                      x_names=x_names, y_names=tuple(f"route{c}" for c in range(k)),
                      source="vpr task")
