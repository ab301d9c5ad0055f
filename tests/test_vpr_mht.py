"""Paper 1 multiple-hypothesis voting (Section II-E): vote counts and tie-breaking on hand-made cases."""
import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from avr.pomdp.model import AlphaVectors
from avr.vpr import mht

STEPS = [4, -4, 2, -2, 1, -1, 0]            # a1..a7 in L/8 (paper Section II-B)


def _costs(cb=5.0, cl=15.0):
    return jnp.asarray([abs(s) * cl + cb if s else 0.0 for s in STEPS])


def _vote(choices, costs=None, weights=None):
    choices = jnp.asarray(choices, jnp.int32)
    weights = jnp.ones(len(choices)) if weights is None else jnp.asarray(weights, jnp.float32)
    return int(mht.vote(choices, weights, _costs() if costs is None else costs))


@pytest.mark.parametrize("choices,expected", [
    ([0, 0, 2], 0),          # plain majority, even though a1 is the costliest
    ([2, 3], 2),             # a3 vs a4: same cost -> FW
    ([3, 2], 2),             # order of votes does not matter
    ([0, 4], 4),             # a1 vs a5: lower cost wins
    ([6, 4], 6),             # a7 costs nothing
    ([1, 3, 3, 1], 3),       # a2 vs a4 tied 2-2 -> cheaper a4
    ([5, 4, 5, 4, 0], 4),    # a6 vs a5 2-2 -> FW a5
    ([1, 1, 6], 1),          # majority beats cheapness
])
def test_vote_hand_made(choices, expected):
    assert _vote(choices) == expected


def test_vote_ties_with_zero_move_cost_and_abstentions():
    c = _costs(cb=5.0, cl=0.0)                     # all moves cost C_b
    assert _vote([5, 0], c) == 0                   # a6 (BW) vs a1 (FW), equal cost -> FW
    assert _vote([0, 4], c) == 4                   # both FW, equal cost -> shorter move
    assert _vote([0, 0, 4], weights=[0, 0, 1]) == 4   # zero-weight votes abstain


def _reference_vote(choices, costs):
    counts = np.bincount(choices, minlength=7)
    cand = [a for a in range(7) if counts[a] == counts.max()]
    return min(cand, key=lambda a: (costs[a], STEPS[a] < 0, abs(STEPS[a]), a))


def test_vote_matches_brute_force():
    rng = np.random.default_rng(0)
    for cb, cl in [(5.0, 15.0), (0.0, 15.0), (5.0, 0.0), (0.0, 0.0), (20.0, 1.0)]:
        costs = np.array([abs(s) * cl + cb if s else 0.0 for s in STEPS])
        for _ in range(60):
            ch = rng.integers(0, 7, size=rng.integers(1, 8))
            assert _vote(ch, jnp.asarray(costs)) == _reference_vote(ch, costs), (cb, cl, ch)


def test_legal_actions_keep_position_in_route():
    L = 225
    for p in [0.0, 5.0, 27.0, 28.0, 57.0, 112.0, 113.0, 196.0, 200.0, 224.0]:
        got = np.asarray(mht.legal_paper_actions(jnp.float32(p), L))
        want = [0 <= p + s * L / 8 <= L - 1 for s in STEPS[:6]] + [True]
        assert got.tolist() == want, p


def test_grid_index_shifts_exactly_with_moves():
    L = 225
    for refine in (1, 2, 3):
        cells = 8 * refine
        for p, s in itertools.product(np.arange(0.0, 225.0, 0.5), STEPS[:6]):
            q = p + s * L / 8
            if 0 <= q <= L - 1:
                g0 = int(mht.grid_index(jnp.float32(p), L, cells))
                g1 = int(mht.grid_index(jnp.float32(q), L, cells))
                assert g1 == g0 + s * refine, (p, s, refine)


def test_paper_q_and_hypotheses_step():
    # 2 classes, A = 6 moves + 2 answers; vectors at x = 0 and x = 1, one padding vector (x = -1).
    vals = np.array([[10, 10], [50, -50], [-50, 50], [0, 0], [99, 99]], np.float32)
    act = np.array([4, 6, 7, 4, 0], np.int32)
    own = np.array([0, 0, 0, 1, -1], np.int32)
    al = AlphaVectors(values=vals, action=act, x=own)
    q = np.asarray(mht.paper_q(al, jnp.int32(0), jnp.asarray([0.5, 0.5]), 8))
    assert q[4] == 10 and q[6] == 0 and np.isneginf(q[[0, 1, 2, 3, 5]]).all()
    q = np.asarray(mht.paper_q(al, jnp.int32(0), jnp.asarray([1.0, 0.0]), 8))
    assert q[6] == 50
    # three hypotheses at x = 0 (positions 0..10 of a 225-frame route, grid L/8), beliefs differ
    pos = jnp.asarray([0.0, 3.0, 10.0])
    bel = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    a, votes, mask = mht.hypotheses_step(al, pos, bel, _costs(), route_length=225, cells=8, num_actions=8)
    assert np.asarray(votes).tolist() == [6, 6, 4]
    assert int(a) == 6
    assert not bool(mask[1]) and bool(mask[0])      # a2 would leave the route
