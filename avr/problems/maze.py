"""Hallway-style maze navigation (Littman, Cassandra & Kaelbling 1995), in the sizes of the
public Hallway (60 states, 5 actions, 21 observations) and Hallway2 (92 / 5 / 17) files.

These are not those files' models (their noise tables are not published with them); they are
mazes on the same grid maps (the files' header comments), with states = cell x heading, actions
stay / forward / turn right / turn left / turn around, and observations = the 16 wall patterns
(front, right, back, left, each sensed correctly with `sensor_accuracy`), one observation per
landmark cell, and the goal. Entering a goal state pays 1; from a goal state every action resets
the robot uniformly over the non-goal states, which is also the initial belief.
"""
from __future__ import annotations

import numpy as np

from avr.pomdp.model import POMDP, make_pomdp

# '*' free cell, '+' goal, 'L' landmark (a free cell with its own observation), ' ' wall.
HALLWAY = ("LL*********",
           "  L * L + ")
HALLWAY2 = (" *****",
            "** * **",
            " * * *",
            "** * *+",
            " *****")
HEADINGS = ((-1, 0), (0, 1), (1, 0), (0, -1))       # N E S W as (drow, dcol)


def maze(layout=HALLWAY, forward_success: float = 0.8, turn_success: float = 0.8,
         sensor_accuracy: float = 0.9, discount: float = 0.95) -> POMDP:
    """Maze POMDP on `layout` (rows of '*', '+', 'L', ' '). S = 4 cells, A = 5, O = 16 + L + 1."""
    cells = [(r, c) for r, row in enumerate(layout) for c, ch in enumerate(row) if ch in "*+L"]
    index = {rc: i for i, rc in enumerate(cells)}
    kind = {rc: layout[rc[0]][rc[1]] for rc in cells}
    landmarks = [rc for rc in cells if kind[rc] == "L"]
    goal = [rc for rc in cells if kind[rc] == "+"]
    # goal cells last, so that the goal states are the last 4 (as in the files)
    cells = [rc for rc in cells if kind[rc] != "+"] + goal
    index = {rc: i for i, rc in enumerate(cells)}
    num_s, num_o = 4 * len(cells), 16 + len(landmarks) + 1
    goal_states = [4 * index[g] + h for g in goal for h in range(4)]
    start = np.ones(num_s)
    start[goal_states] = 0.0
    start /= start.sum()
    t = np.zeros((5, num_s, num_s))
    obs = np.zeros((5, num_s, num_o))
    for rc in cells:
        for h in range(4):
            s = 4 * index[rc] + h
            if s in goal_states:
                t[:, s] = start
                continue
            t[0, s, s] = 1.0
            dr, dc = HEADINGS[h]
            ahead = (rc[0] + dr, rc[1] + dc)
            if ahead in index:
                t[1, s, 4 * index[ahead] + h] += forward_success
                t[1, s, s] += 1 - forward_success
            else:
                t[1, s, s] = 1.0
            for a, turn in ((2, 1), (3, 3), (4, 2)):
                t[a, s, 4 * index[rc] + (h + turn) % 4] += turn_success
                t[a, s, s] += 1 - turn_success
    for rc in cells:
        for h in range(4):
            s = 4 * index[rc] + h
            if kind[rc] == "+":
                obs[:, s, num_o - 1] = 1.0
            elif kind[rc] == "L":
                obs[:, s, 16 + landmarks.index(rc)] = 1.0
            else:
                # wall bits relative to the heading: front, right, back, left
                walls = [(rc[0] + HEADINGS[(h + k) % 4][0], rc[1] + HEADINGS[(h + k) % 4][1])
                         not in index for k in range(4)]
                for pattern in range(16):
                    bits = [(pattern >> k) & 1 for k in range(4)]
                    p = np.prod([sensor_accuracy if b == w else 1 - sensor_accuracy
                                 for b, w in zip(bits, walls)])
                    obs[:, s, pattern] = p
    into_goal = t[:, :, goal_states].sum(-1)                                # [A, S]
    names = tuple(f"r{r}c{c}{'NESW'[h]}" for r, c in cells for h in range(4))
    return make_pomdp(t, obs, into_goal, discount, start,
                      action_names=("stay", "forward", "right", "left", "about"),
                      observation_names=tuple(f"w{p:04b}" for p in range(16))
                      + tuple(f"landmark{i}" for i in range(len(landmarks))) + ("goal",),
                      state_names=names, source="maze")


def hallway(which: int = 1, **kw) -> POMDP:
    """maze on the Hallway (which=1: 60 / 5 / 21) or Hallway2 (which=2: 92 / 5 / 17) map."""
    return maze(HALLWAY if which == 1 else HALLWAY2, **kw)
