"""Paper 1 task MOMDP: action set and rewards against the paper's definitions (Sections II-B, II-C)."""
import numpy as np
import pytest

from avr.vpr.task import Costs, Grid, NUM_MOVES, build_momdp, forbidden_reward, legal_moves

L = 225
# Section II-B, written out independently of the code: displacement of a1..a6 in frames.
PAPER_MOVES = {"a1": L / 2, "a2": -L / 2, "a3": L / 4, "a4": -L / 4, "a5": L / 8, "a6": -L / 8}
COSTS = Costs(reward_correct=100.0, penalty_wrong=80.0, image_cost=5.0, move_cost=15.0)


def _model(refine, num_c=4, num_o=6, seed=0):
    grid = Grid(L, refine)
    obs = np.random.default_rng(seed).dirichlet(np.ones(num_o), size=(grid.num_points, num_c))
    return grid, obs, build_momdp(grid, obs, COSTS, 0.95)


@pytest.mark.parametrize("refine", [1, 2])
def test_moves_rewards_and_forbidden(refine):
    grid, obs, m = _model(refine)
    assert m.action_names[:NUM_MOVES] == tuple(PAPER_MOVES)
    nx, reward = np.asarray(m.next_x), np.asarray(m.reward)
    for a, (name, frames) in enumerate(PAPER_MOVES.items()):
        i = abs(frames) / (L / 8)                           # move of i (L / 8), i in {1, 2, 4}
        for g in range(grid.num_points):
            x = g * L / grid.cells
            dest = x + frames
            if 0 <= dest <= L:
                assert np.allclose(nx[a, g] * L / grid.cells, dest), (name, g)
                # every new image costs C_b, the move i C_l; same for every class
                np.testing.assert_allclose(reward[a, g], -(i * COSTS.move_cost + COSTS.image_cost))
                # the image is observed at the arrived-at viewpoint
                np.testing.assert_allclose(m.observation[a, int(nx[a, g, 0, 0]), :, :-1],
                                           obs[int(nx[a, g, 0, 0])], rtol=1e-5)
            else:                                           # leaving [0, L]: forbidden (-inf)
                assert (nx[a, g] == g).all()
                assert (reward[a, g] == forbidden_reward(COSTS)).all()
                # never better than answering at once, whatever the future brings
                assert forbidden_reward(COSTS) + 0.95 * COSTS.reward_correct / (1 - 0.95) < -COSTS.penalty_wrong \
                    or forbidden_reward(COSTS) < -(COSTS.reward_correct + COSTS.penalty_wrong)
            assert legal_moves(grid, g)[a] == (0 <= dest <= L)


def test_terminate_answers_and_terminal_state():
    grid, _, m = _model(1)
    reward, nx = np.asarray(m.reward), np.asarray(m.next_x)
    num_c = m.num_y
    for c in range(num_c):
        a = NUM_MOVES + c
        for g in range(grid.num_points):
            expect = np.full(num_c, -COSTS.penalty_wrong)
            expect[c] = COSTS.reward_correct                 # +C_r if right, -C_f if wrong
            np.testing.assert_allclose(reward[a, g], expect)
            assert (nx[a, g] == grid.terminal).all()
            assert np.allclose(m.observation[a, grid.terminal, :, -1], 1.0)   # no image after a7
    # terminal state: absorbing, no reward; hidden class never changes
    assert (nx[:, grid.terminal] == grid.terminal).all()
    assert (reward[:, grid.terminal] == 0).all()
    assert (np.asarray(m.next_y) == np.arange(num_c)[None, None, :, None]).all()
    # the K answer actions encode "answer the most likely class": max_c E_b[R] = b_max C_r - (1 - b_max) C_f
    b = np.array([0.1, 0.6, 0.2, 0.1])
    q = reward[NUM_MOVES:, 0] @ b
    assert np.isclose(q.max(), 0.6 * COSTS.reward_correct - 0.4 * COSTS.penalty_wrong)


def test_bad_observation_shape_is_clear():
    with pytest.raises(ValueError, match="viewpoints"):
        build_momdp(Grid(L, 1), np.full((5, 4, 3), 1 / 3), COSTS, 0.95)


def test_pomdpx_export_round_trip(tmp_path):
    from avr.pomdp.io import load_model, save_model
    from avr.pomdp.model import to_flat
    _, _, m = _model(1, num_c=2, num_o=3)
    save_model(m, tmp_path / "vpr.pomdpx")
    back = to_flat(load_model(tmp_path / "vpr.pomdpx"))
    flat = to_flat(m)
    assert back.num_states == flat.num_states and back.num_actions == flat.num_actions
    np.testing.assert_allclose(np.sort(np.asarray(back.reward).ravel()),
                               np.sort(np.asarray(flat.reward).ravel()), rtol=1e-5)
