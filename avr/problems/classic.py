"""Tiger (Kaelbling, Littman & Cassandra 1998) and a cost ring, small problems for tests."""
from __future__ import annotations

import numpy as np

from avr.pomdp.model import POMDP, make_pomdp


def tiger(offset: float = 0.0, listen_accuracy: float = 0.85, discount: float = 0.95) -> POMDP:
    """Tiger as in Tiger.pomdp: states (tiger-left, tiger-right), actions (listen, open-left,
    open-right), observations (obs-left, obs-right). Listening costs 1 and hears the tiger's side
    with `listen_accuracy`; opening a door gives +10 (no tiger) or -100 and resets the tiger
    uniformly. `offset` is added to every reward (offset -50: exact value -980.6 at b0)."""
    identity, uniform = np.eye(2), np.full((2, 2), 0.5)
    transition = np.stack([identity, uniform, uniform])                    # [A, S, S']
    q = listen_accuracy
    observation = np.stack([[[q, 1 - q], [1 - q, q]], uniform, uniform])   # [A, S', O]
    reward = np.array([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]]) + offset   # [A, S]
    return make_pomdp(transition, observation, reward, discount, np.full(2, 0.5),
                      action_names=("listen", "open-left", "open-right"),
                      observation_names=("obs-left", "obs-right"),
                      state_names=("tiger-left", "tiger-right"),
                      source=f"tiger(offset={offset})")


def cost_ring(num_states: int = 4, step_cost: float = 1.0, slip: float = 0.2,
              accuracy: float = 0.8, goal_reward: float = 0.0,
              discount: float = 0.95) -> POMDP:
    """A ring of S cells with every step costing `step_cost` (all rewards <= 0 by default).

    Actions: clockwise, counter-clockwise (each slips back to the same cell with `slip`), and
    stay. The robot hears "at cell 0" with `accuracy` when there, else a false alarm with
    1 - accuracy. Being at cell 0 after a move pays `goal_reward`. Uniform initial belief.
    """
    s = num_states
    eye = np.eye(s)
    cw = (1 - slip) * np.roll(eye, 1, axis=1) + slip * eye
    ccw = (1 - slip) * np.roll(eye, -1, axis=1) + slip * eye
    transition = np.stack([cw, ccw, eye])                                   # [A, S, S']
    at_goal = np.zeros((s, 2))
    at_goal[:, 1] = 1 - accuracy
    at_goal[0, 1] = accuracy
    at_goal[:, 0] = 1 - at_goal[:, 1]
    observation = np.broadcast_to(at_goal, (3, s, 2))                       # [A, S', O]
    reward = -step_cost * np.ones((3, s)) + goal_reward * transition[:, :, 0]   # [A, S]
    return make_pomdp(transition, observation, reward, discount, np.full(s, 1.0 / s),
                      action_names=("cw", "ccw", "stay"), observation_names=("no", "goal"),
                      state_names=tuple(f"c{i}" for i in range(s)), source="cost_ring")
