"""Policy execution vs NumPy loops: greedy alpha-vector action, value, one-step lookahead."""
import numpy as np
import jax
import jax.numpy as jnp
import pytest

from avr.pomdp.model import AlphaVectors, make_momdp, make_pomdp
from avr.pomdp.policy import (PolicyError, best_action, best_action_batch, check_alphas,
                              lookahead_action, lookahead_action_batch, lookahead_values_batch,
                              prepare_policy, successor_x_sets, uncovered_x, value_batch)

# float32 dot products of O(10) terms of O(10) magnitude vs float64 NumPy.
VALUE_TOL = 1e-4


def random_momdp(rng, num_a=3, num_x=3, num_y=4, num_o=3, k=3):
    next_x = rng.integers(0, num_x, (num_a, num_x, num_y, k))
    next_y = rng.integers(0, num_y, (num_a, num_x, num_y, k))
    prob = rng.random((num_a, num_x, num_y, k)) * (rng.random((num_a, num_x, num_y, k)) > 0.3)
    prob[..., 0] += 0.1                                       # every row has a live slot
    prob /= prob.sum(-1, keepdims=True)
    obs = rng.random((num_a, num_x, num_y, num_o)) + 0.05
    obs /= obs.sum(-1, keepdims=True)
    reward = rng.normal(size=(num_a, num_x, num_y)) * 5
    init_x = rng.random(num_x) + 0.1
    init_y = rng.random((num_x, num_y)) + 0.1
    return make_momdp(next_x, next_y, prob, obs, reward, init_x / init_x.sum(),
                      init_y / init_y.sum(-1, keepdims=True), 0.9)


def random_alphas(rng, model, n=7, skip_x=None):
    owners = rng.integers(0, model.num_x, n)
    if skip_x is not None:
        owners = np.where(owners == skip_x, (skip_x + 1) % model.num_x, owners)
    return AlphaVectors(values=(rng.normal(size=(n, model.num_y)) * 10).astype(np.float32),
                        action=rng.integers(0, model.num_actions, n).astype(np.int32),
                        x=owners.astype(np.int32))


def random_beliefs(rng, model, b=20):
    beliefs = rng.random((b, model.num_y)) ** 3
    return beliefs / beliefs.sum(-1, keepdims=True), rng.integers(0, model.num_x, b)


def np_best(alphas, x, belief):
    """Reference: loop over vectors, keep the best one owned by x (first on ties)."""
    best_v, best_a = -np.inf, 0
    for n in range(len(alphas.action)):
        if alphas.x[n] != x:
            continue
        v = float(np.dot(np.asarray(alphas.values[n], np.float64), belief))
        if v > best_v:
            best_v, best_a = v, int(alphas.action[n])
    return best_v, best_a


def np_lookahead_q(model, alphas, x, belief):
    """Reference: enumerate actions, successors x', observations; filter by hand; V by np_best."""
    model = jax.tree.map(np.asarray, model)                 # NumPy leaves for the loops
    num_a, num_x, num_y, k = model.next_prob.shape
    q = np.zeros(num_a)
    for a in range(num_a):
        q[a] = float(np.dot(belief, model.reward[a, x]))
        for x2 in range(num_x):
            pred = np.zeros(num_y)
            for y in range(num_y):
                for s in range(k):
                    if model.next_x[a, x, y, s] == x2:
                        pred[model.next_y[a, x, y, s]] += belief[y] * model.next_prob[a, x, y, s]
            for o in range(model.num_observations):
                joint = pred * model.observation[a, x2, :, o]
                p = joint.sum()
                if p <= 0:
                    continue
                v, _ = np_best(alphas, x2, joint / p)
                if np.isfinite(v):
                    q[a] += model.discount * p * v
    return q


PREPARED = ["alphas", "masked", "grouped"]


def as_arg(model, alphas, prepared):
    if prepared == "alphas":
        return alphas
    return prepare_policy(model, alphas, grouped=prepared == "grouped")


@pytest.mark.parametrize("prepared", PREPARED)
def test_best_action_and_value_match_numpy_loop(prepared):
    rng = np.random.default_rng(0)
    model = random_momdp(rng)
    alphas = random_alphas(rng, model)
    beliefs, xs = random_beliefs(rng, model)
    arg = as_arg(model, alphas, prepared)
    actions = np.asarray(best_action_batch(arg, jnp.asarray(xs), jnp.asarray(beliefs)))
    values = np.asarray(value_batch(arg, jnp.asarray(xs), jnp.asarray(beliefs)))
    for i in range(len(xs)):
        v_ref, a_ref = np_best(alphas, xs[i], beliefs[i])
        assert actions[i] == a_ref
        assert values[i] == pytest.approx(v_ref, abs=VALUE_TOL)


def test_flat_pomdp_alphas_all_owned_by_x0():
    rng = np.random.default_rng(1)
    t = rng.random((2, 3, 3))
    t /= t.sum(-1, keepdims=True)
    o = rng.random((2, 3, 2))
    o /= o.sum(-1, keepdims=True)
    model = make_pomdp(t, o, rng.normal(size=(2, 3)), 0.9)
    alphas = AlphaVectors(values=rng.normal(size=(5, 3)).astype(np.float32),
                          action=np.array([0, 1, 1, 0, 1], np.int32), x=np.zeros(5, np.int32))
    belief = np.array([0.2, 0.5, 0.3])
    ref = int(alphas.action[np.argmax(alphas.values @ belief)])
    assert int(best_action(alphas, 0, jnp.asarray(belief))) == ref
    assert int(best_action(prepare_policy(model, alphas), 0, jnp.asarray(belief))) == ref


def test_x_without_vectors_gives_minus_inf_and_action_0():
    rng = np.random.default_rng(2)
    model = random_momdp(rng)
    alphas = random_alphas(rng, model, skip_x=1)
    beliefs, _ = random_beliefs(rng, model, b=3)
    xs = np.ones(3, np.int64)
    for arg in [as_arg(model, alphas, p) for p in PREPARED]:
        assert np.all(np.isneginf(np.asarray(value_batch(arg, xs, beliefs))))
        assert np.all(np.asarray(best_action_batch(arg, xs, beliefs)) == 0)


@pytest.mark.parametrize("prepared", PREPARED)
def test_lookahead_matches_numpy_enumeration(prepared):
    rng = np.random.default_rng(3)
    model = random_momdp(rng)
    alphas = random_alphas(rng, model, n=9)
    beliefs, xs = random_beliefs(rng, model, b=12)
    arg = as_arg(model, alphas, prepared)
    q = np.asarray(lookahead_values_batch(model, arg, jnp.asarray(xs), jnp.asarray(beliefs)))
    acts = np.asarray(lookahead_action_batch(model, arg, jnp.asarray(xs), jnp.asarray(beliefs)))
    for i in range(len(xs)):
        q_ref = np_lookahead_q(model, alphas, xs[i], beliefs[i])
        np.testing.assert_allclose(q[i], q_ref, atol=VALUE_TOL, rtol=VALUE_TOL)
        assert acts[i] == int(np.argmax(q_ref))


def test_lookahead_single_and_flat_model():
    rng = np.random.default_rng(4)
    t = rng.random((3, 4, 4))
    t /= t.sum(-1, keepdims=True)
    o = rng.random((3, 4, 2))
    o /= o.sum(-1, keepdims=True)
    flat = make_pomdp(t, o, rng.normal(size=(3, 4)), 0.95)
    from avr.pomdp.model import as_momdp
    momdp = as_momdp(flat)
    alphas = AlphaVectors(values=rng.normal(size=(6, 4)).astype(np.float32),
                          action=rng.integers(0, 3, 6).astype(np.int32), x=np.zeros(6, np.int32))
    belief = np.array([0.1, 0.2, 0.3, 0.4])
    q_ref = np_lookahead_q(momdp, alphas, 0, belief)
    # Unbatched, on the flat model itself (jitted: eager vmaps compile primitive by primitive).
    assert int(jax.jit(lookahead_action)(flat, alphas, 0, jnp.asarray(belief))) == int(np.argmax(q_ref))


def test_successor_sets_are_the_distinct_live_successors():
    rng = np.random.default_rng(5)
    model = random_momdp(rng, num_x=5)
    table, valid = successor_x_sets(model)
    for a in range(model.num_actions):
        for x in range(model.num_x):
            live = np.asarray(model.next_prob[a, x]) > 0
            expect = set(np.asarray(model.next_x[a, x])[live].tolist())
            assert set(table[a, x][valid[a, x]].tolist()) == expect
            assert len(table[a, x][valid[a, x]]) == len(expect)


def test_uncovered_x_finds_reachable_gaps():
    # x: 0 -> 1 under every action, 1 -> 1, 2 unreachable. Vectors only for x = 0.
    a, y = 2, 2
    next_x = np.zeros((a, 3, y, 1), int)
    next_x[:, 0] = 1
    next_x[:, 1] = 1
    next_x[:, 2] = 2
    next_y = np.broadcast_to(np.arange(y)[None, None, :, None], (a, 3, y, 1))
    model = make_momdp(next_x, next_y, np.ones((a, 3, y, 1)), np.full((a, 3, y, 2), 0.5),
                       np.zeros((a, 3, y)), np.array([1.0, 0, 0]), np.full((3, y), 0.5), 0.9)
    alphas = AlphaVectors(values=np.zeros((1, y), np.float32), action=np.zeros(1, np.int32),
                          x=np.zeros(1, np.int32))
    assert uncovered_x(model, alphas) == [1]


def test_check_alphas_rejects_wrong_length_and_owner():
    rng = np.random.default_rng(6)
    model = random_momdp(rng)
    bad_len = AlphaVectors(values=np.zeros((2, model.num_y + 1), np.float32),
                           action=np.zeros(2, np.int32), x=np.zeros(2, np.int32))
    with pytest.raises(PolicyError, match="length 5 but the model has 4"):
        check_alphas(model, bad_len, "p.policy")
    bad_x = AlphaVectors(values=np.zeros((2, model.num_y), np.float32),
                         action=np.zeros(2, np.int32), x=np.array([0, 7], np.int32))
    with pytest.raises(PolicyError, match="vector 1 has obsValue 7"):
        check_alphas(model, bad_x, "p.policy")


def test_padding_rows_are_never_chosen():
    # Padding rows (x = -1) made huge so that they would win any comparison they entered.
    from avr.pomdp.model import pad_alphas
    rng = np.random.default_rng(6)
    model = random_momdp(rng)
    alphas = random_alphas(rng, model)
    padded = pad_alphas(alphas, 12)
    padded = padded.replace(values=np.where(np.asarray(padded.x)[:, None] < 0, 1e4,
                                            np.asarray(padded.values)).astype(np.float32),
                            action=np.where(np.asarray(padded.x) < 0, 2, padded.action).astype(np.int32))
    beliefs, xs = random_beliefs(rng, model, b=8)
    xs, beliefs = jnp.asarray(xs), jnp.asarray(beliefs)
    for arg in (padded, prepare_policy(model, padded), prepare_policy(model, padded, grouped=True)):
        np.testing.assert_array_equal(np.asarray(best_action_batch(arg, xs, beliefs)),
                                      np.asarray(best_action_batch(alphas, xs, beliefs)))
        np.testing.assert_allclose(np.asarray(value_batch(arg, xs, beliefs)),
                                   np.asarray(value_batch(alphas, xs, beliefs)), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(lookahead_values_batch(model, arg, xs, beliefs)),
                                   np.asarray(lookahead_values_batch(model, alphas, xs, beliefs)),
                                   rtol=1e-5, atol=1e-4)
    assert uncovered_x(model, padded) == uncovered_x(model, alphas)
    with pytest.raises(PolicyError, match="vector 7 has obsValue -1"):
        check_alphas(model, padded)                   # a .policy file may not hold padding
