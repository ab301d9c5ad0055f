"""Tag (Pineau, Gordon & Thrun 2003) as in APPL's TagAvoid.pomdpx (MOMDP) and TagAvoid.pomdp (flat).

The map has 29 cells: rows v = 4 and v = 3 span columns h = 0..9, rows v = 2, 1, 0 only columns
5..7 (North is v - 1, South v + 1, East h + 1, West h - 1; a move into a wall stays). Cells are
ordered v = 4, 3, 2, 1, 0 and h ascending within a row, as in the files.

State (x, y): x the robot's cell (observed), y the target's cell or `tagged` (hidden, last).
Moves cost 1 and the target moves away from the robot's previous cell: with probability 0.4 along
each axis away from the robot (split 0.2 / 0.2 over both directions where the two share that
coordinate), staying with probability 0.2; a blocked step stays. `Catch` costs 10 unless the two
share a cell (+10, y' = tagged); the target does not move on a catch. `tagged` is absorbing and
the robot stops there (moves still cost 1, Catch 0). The robot observes its own cell, or `yes`
when after a move it shares the target's cell; Catch always observes the robot's cell.
Initial belief: robot and target uniform and independent over the 29 cells.
"""
from __future__ import annotations

import numpy as np

from avr.pomdp.model import MOMDP, POMDP, make_momdp, to_flat, make_pomdp

TAG_ROWS = ((4, range(10)), (3, range(10)), (2, range(5, 8)), (1, range(5, 8)), (0, range(5, 8)))
MOVE_COST = -1.0
TAG_REWARD = 10.0
MISS = -10.0
STEPS = ((-1, 0), (1, 0), (0, 1), (0, -1))          # North South East West as (dv, dh)


def tag_cells(rows=TAG_ROWS) -> tuple:
    """((v, h), ...) in the files' cell order."""
    return tuple((v, h) for v, hs in rows for h in hs)


def _target_moves(cells, index, rv, rh, tv, th):
    """{y': p} of the target at (tv, th) moving away from the robot at (rv, rh)."""
    def step(dv, dh):
        c = (tv + dv, th + dh)
        return index.get(c, index[(tv, th)])
    out = {}

    def add(c, p):
        out[c] = out.get(c, 0.0) + p
    add(index[(tv, th)], 0.2)
    if th == rh:
        add(step(0, 1), 0.2)
        add(step(0, -1), 0.2)
    else:
        add(step(0, 1 if th > rh else -1), 0.4)
    if tv == rv:
        add(step(-1, 0), 0.2)
        add(step(1, 0), 0.2)
    else:
        add(step(1 if tv > rv else -1, 0), 0.4)
    return out


def tag_momdp(discount: float = 0.95, rows=TAG_ROWS) -> MOMDP:
    """Tag as a MOMDP: X = C robot cells, Y = C + 1 (target cells, tagged), A = 5, O = C + 1."""
    cells = tag_cells(rows)
    index = {c: i for i, c in enumerate(cells)}
    nc = len(cells)
    num_a, num_x, num_y, num_o, k = 5, nc, nc + 1, nc + 1, 5
    tagged, yes = nc, nc
    nx = np.zeros((num_a, num_x, num_y, k), np.int64)
    ny = np.zeros((num_a, num_x, num_y, k), np.int64)
    prob = np.zeros((num_a, num_x, num_y, k))
    rew = np.zeros((num_a, num_x, num_y))
    obs = np.zeros((num_a, num_x, num_y, num_o))
    for x, (rv, rh) in enumerate(cells):
        for a in range(num_a):
            nx[a, x] = x                              # padding points at the state itself
            ny[a, x] = np.arange(num_y)[:, None]
            # the tagged state is absorbing: the robot stops
            prob[a, x, tagged, 0] = 1.0
            rew[a, x, tagged] = 0.0 if a == 4 else MOVE_COST
        for y, (tv, th) in enumerate(cells):
            for a, (dv, dh) in enumerate(STEPS):
                x2 = index.get((rv + dv, rh + dh), x)
                for slot, (y2, p) in enumerate(sorted(_target_moves(cells, index, rv, rh, tv,
                                                                    th).items())):
                    nx[a, x, y, slot], ny[a, x, y, slot], prob[a, x, y, slot] = x2, y2, p
                rew[a, x, y] = MOVE_COST
            ny[4, x, y, 0] = tagged if x == y else y
            prob[4, x, y, 0] = 1.0
            rew[4, x, y] = TAG_REWARD if x == y else MISS
    for x in range(num_x):                            # observation of the end state (x', y')
        obs[:, x, :, x] = 1.0
        obs[:4, x, x, x] = 0.0
        obs[:4, x, x, yes] = 1.0
    names = [f"v{v}{'h'}{h}" for v, h in cells]
    x0 = np.full(num_x, 1.0 / nc)
    y0 = np.append(np.full(nc, 1.0 / nc), 0.0)
    return make_momdp(nx, ny, prob, obs, rew, x0, y0, discount,
                      action_names=("North", "South", "East", "West", "Catch"),
                      observation_names=tuple(f"Or{n.replace('h', 'rh')}" for n in names) + ("yes",),
                      x_names=tuple(f"Sr{n.replace('h', 'rh')}" for n in names),
                      y_names=tuple(f"Tt{n.replace('h', 'th')}" for n in names) + ("tagged",),
                      source="tag_momdp")


def tag(discount: float = 0.95, rows=TAG_ROWS) -> POMDP:
    """Tag flat, s = x (Y) + y as in TagAvoid.pomdp (S = 870 for the standard map)."""
    m = to_flat(tag_momdp(discount, rows))
    return make_pomdp(next_state=m.next_state, next_prob=m.next_prob, observation=m.observation,
                      reward=m.reward, discount=discount, initial_belief=m.initial_belief,
                      action_names=m.action_names,
                      observation_names=tuple(f"o{i}" for i in range(m.num_observations - 1))
                      + ("yes",), state_names=tuple(f"s{i}" for i in range(m.num_states)),
                      source="tag")
