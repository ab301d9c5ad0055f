"""Bayes filter (paper 2, eq. 10) vs NumPy loops over dense tensors, for POMDPs and MOMDPs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avr.pomdp.belief import (belief_update, belief_update_batch, momdp_belief_update,
                              momdp_belief_update_batch, predict)
from avr.pomdp.model import make_momdp, make_pomdp, to_flat

# float32 filter vs float64 loop, sums of <= 12 products of probabilities.
TOL = 2e-6

# Jitted once for the loops below (eager calls would compile primitive by primitive).
update = jax.jit(belief_update)
momdp_update = jax.jit(momdp_belief_update)


def random_pomdp(rng, a=3, s=6, o=4, sparsity=0.5):
    t = rng.random((a, s, s)) * (rng.random((a, s, s)) > sparsity)
    t[:, np.arange(s), rng.integers(0, s, s)] += 0.05
    t /= t.sum(-1, keepdims=True)
    obs = rng.random((a, s, o)) * (rng.random((a, s, o)) > 0.3) + 1e-3
    obs /= obs.sum(-1, keepdims=True)
    return make_pomdp(t, obs, rng.normal(size=(a, s)), 0.9), t, obs


def random_momdp(rng, a=2, x=3, y=4, o=3, k=3):
    next_x = rng.integers(0, x, (a, x, y, k))
    next_y = rng.integers(0, y, (a, x, y, k))
    prob = rng.random((a, x, y, k)) + 0.05
    prob /= prob.sum(-1, keepdims=True)
    obs = rng.random((a, x, y, o)) + 0.05
    obs /= obs.sum(-1, keepdims=True)
    init_y = rng.random((x, y)) + 0.1
    return make_momdp(next_x, next_y, prob, obs, rng.normal(size=(a, x, y)), np.full(x, 1 / x),
                      init_y / init_y.sum(-1, keepdims=True), 0.9)


def random_beliefs(rng, n, size):
    b = rng.random((n, size)) ** 2
    b[:, 0] *= rng.random(n) > 0.5                    # some beliefs with zeros
    return b / b.sum(-1, keepdims=True)


def np_update(t, obs, belief, a, o):
    """b'(s') = O(o|a,s') sum_s T(s'|s,a) b(s) / evidence, by loops over dense T."""
    s_num = t.shape[1]
    post = np.zeros(s_num)
    for s2 in range(s_num):
        for s in range(s_num):
            post[s2] += t[a, s, s2] * belief[s]
        post[s2] *= obs[a, s2, o]
    evidence = post.sum()
    return post / evidence, evidence


def np_momdp_update(model, x, belief, a, x2, o):
    """Dense loop over (y, slot): keep successors landing on x2, weight by O(o | a, x2, y')."""
    model = jax.tree.map(np.asarray, model)                 # NumPy leaves for the loops
    num_y, k = model.next_prob.shape[2:]
    post = np.zeros(num_y)
    for y in range(num_y):
        for slot in range(k):
            if int(model.next_x[a, x, y, slot]) == x2:
                y2 = int(model.next_y[a, x, y, slot])
                post[y2] += belief[y] * float(model.next_prob[a, x, y, slot]) \
                    * float(model.observation[a, x2, y2, o])
    evidence = post.sum()
    return (post / evidence if evidence > 0 else post), evidence


def test_pomdp_update_matches_numpy_loop():
    rng = np.random.default_rng(0)
    model, t, obs = random_pomdp(rng)
    for belief in random_beliefs(rng, 5, model.num_states):
        for a in range(model.num_actions):
            for o in range(model.num_observations):
                post, ev = update(model, jnp.asarray(belief), a, o)
                ref, ev_ref = np_update(t, obs, belief, a, o)
                np.testing.assert_allclose(np.asarray(post), ref, atol=TOL)
                assert float(ev) == pytest.approx(ev_ref, abs=TOL)


def test_evidence_is_a_distribution_over_observations():
    rng = np.random.default_rng(1)
    model, _, _ = random_pomdp(rng)
    belief = jnp.asarray(random_beliefs(rng, 1, model.num_states)[0])
    for a in range(model.num_actions):
        total = sum(float(update(model, belief, a, o)[1])
                    for o in range(model.num_observations))
        assert total == pytest.approx(1.0, abs=1e-5)


def test_tiger_listen_by_hand():
    # Tiger: listening keeps the state; hearing "left" twice from b = (1/2, 1/2) gives
    # 0.85^2 / (0.85^2 + 0.15^2) = 0.9698 on tiger-left; evidence of the 2nd hearing 0.745.
    t = np.zeros((3, 2, 2))
    t[0] = np.eye(2)
    t[1:] = 0.5
    obs = np.full((3, 2, 2), 0.5)
    obs[0] = [[0.85, 0.15], [0.15, 0.85]]
    model = make_pomdp(t, obs, np.zeros((3, 2)), 0.95, np.array([0.5, 0.5]))
    b, ev1 = belief_update(model, model.initial_belief, 0, 0)
    b, ev2 = belief_update(model, b, 0, 0)
    assert float(ev1) == pytest.approx(0.5)
    assert float(ev2) == pytest.approx(0.85 * 0.85 + 0.15 * 0.15)
    assert float(b[0]) == pytest.approx(0.85 ** 2 / (0.85 ** 2 + 0.15 ** 2), abs=1e-6)
    b, _ = belief_update(model, b, 1, 1)                 # opening a door resets to uniform
    np.testing.assert_allclose(np.asarray(b), [0.5, 0.5], atol=1e-6)


def test_zero_probability_observation_is_flagged_not_nan():
    # Observation 1 is impossible after action 0 from every state.
    t = np.array([[[0.7, 0.3, 0.0], [0.0, 0.5, 0.5], [1.0, 0.0, 0.0]]])
    obs = np.array([[[0.6, 0.0, 0.4], [1.0, 0.0, 0.0], [0.2, 0.0, 0.8]]])
    model = make_pomdp(t, obs, np.zeros((1, 3)), 0.9)
    belief = jnp.asarray([0.2, 0.3, 0.5])
    post, ev = belief_update(model, belief, 0, 1)
    assert float(ev) == 0.0
    assert np.all(np.isfinite(np.asarray(post)))
    # The posterior falls back to the predicted belief (prior pushed through T), normalised.
    pred = np.asarray(belief) @ t[0]
    np.testing.assert_allclose(np.asarray(post), pred / pred.sum(), atol=TOL)
    np.testing.assert_allclose(np.asarray(predict(model, belief, 0)), pred, atol=TOL)
    # Possible when the belief reaches it: an observation that only some states allow.
    post, ev = belief_update(model, belief, 0, 2)
    ref, ev_ref = np_update(t, obs, np.asarray(belief), 0, 2)
    np.testing.assert_allclose(np.asarray(post), ref, atol=TOL)
    assert float(ev) == pytest.approx(ev_ref)


def test_momdp_update_matches_numpy_loop():
    rng = np.random.default_rng(2)
    model = random_momdp(rng)
    beliefs = random_beliefs(rng, 4, model.num_y)
    for belief in beliefs:
        for x in range(model.num_x):
            for a in range(model.num_actions):
                for x2 in range(model.num_x):
                    for o in range(model.num_observations):
                        post, ev = momdp_update(model, x, jnp.asarray(belief), a, x2, o)
                        ref, ev_ref = np_momdp_update(model, x, belief, a, x2, o)
                        assert float(ev) == pytest.approx(ev_ref, abs=TOL)
                        if ev_ref > 0:
                            np.testing.assert_allclose(np.asarray(post), ref, atol=TOL)
                        else:                    # x2 unreachable: no NaN, evidence flags it
                            assert np.all(np.isfinite(np.asarray(post)))


def test_momdp_update_agrees_with_flat_filter_conditioned_on_x():
    # The flat filter on s = x * Y + y, restricted to the block of the observed x' and
    # renormalised, is the MOMDP filter; the block's mass is the evidence p(x', o).
    rng = np.random.default_rng(3)
    model = random_momdp(rng)
    flat = to_flat(model)
    num_x, num_y = model.num_x, model.num_y
    belief = random_beliefs(rng, 1, num_y)[0]
    for x in range(num_x):
        joint_b = np.zeros(num_x * num_y)
        joint_b[x * num_y:(x + 1) * num_y] = belief
        for a in range(model.num_actions):
            for o in range(model.num_observations):
                post_flat, ev_flat = update(flat, jnp.asarray(joint_b), a, o)
                blocks = np.asarray(post_flat).reshape(num_x, num_y) * float(ev_flat)
                for x2 in range(num_x):
                    post, ev = momdp_update(model, x, jnp.asarray(belief), a, x2, o)
                    assert float(ev) == pytest.approx(blocks[x2].sum(), abs=TOL)
                    if blocks[x2].sum() > 1e-6:
                        np.testing.assert_allclose(np.asarray(post),
                                                   blocks[x2] / blocks[x2].sum(), atol=1e-5)


def test_momdp_unreachable_x_gives_zero_evidence():
    # x' = 1 is never reached from x = 0.
    a, x, y = 1, 2, 2
    next_x = np.zeros((a, x, y, 1), int)
    next_y = np.broadcast_to(np.arange(y)[None, None, :, None], (a, x, y, 1))
    model = make_momdp(next_x, next_y, np.ones((a, x, y, 1)), np.full((a, x, y, 2), 0.5),
                       np.zeros((a, x, y)), np.array([1.0, 0.0]), np.full((x, y), 0.5), 0.9)
    post, ev = momdp_belief_update(model, 0, jnp.asarray([0.3, 0.7]), 0, 1, 0)
    assert float(ev) == 0.0 and np.all(np.isfinite(np.asarray(post)))


def test_batched_updates_equal_one_by_one():
    rng = np.random.default_rng(4)
    model, t, obs = random_pomdp(rng)
    beliefs = random_beliefs(rng, 9, model.num_states)
    post, ev = belief_update_batch(model, jnp.asarray(beliefs), 2, 1)
    assert post.shape == (9, model.num_states) and ev.shape == (9,)
    for i, b in enumerate(beliefs):
        ref, ev_ref = np_update(t, obs, b, 2, 1)
        np.testing.assert_allclose(np.asarray(post[i]), ref, atol=TOL)
        assert float(ev[i]) == pytest.approx(ev_ref, abs=TOL)

    momdp = random_momdp(rng)
    xs = rng.integers(0, momdp.num_x, 9)
    beliefs = random_beliefs(rng, 9, momdp.num_y)
    post, ev = momdp_belief_update_batch(momdp, jnp.asarray(xs), jnp.asarray(beliefs), 1, 2, 0)
    for i in range(9):
        ref, ev_ref = np_momdp_update(momdp, int(xs[i]), beliefs[i], 1, 2, 0)
        assert float(ev[i]) == pytest.approx(ev_ref, abs=TOL)
        if ev_ref > 0:
            np.testing.assert_allclose(np.asarray(post[i]), ref, atol=TOL)


def test_update_jits_with_traced_action_and_observation():
    rng = np.random.default_rng(5)
    model, t, obs = random_pomdp(rng)
    step = jax.jit(belief_update)
    belief = random_beliefs(rng, 1, model.num_states)[0]
    for a, o in [(0, 0), (2, 3), (1, 2)]:
        post, _ = step(model, jnp.asarray(belief), jnp.int32(a), jnp.int32(o))
        np.testing.assert_allclose(np.asarray(post), np_update(t, obs, belief, a, o)[0], atol=TOL)


def test_zero_evidence_fallback_is_normalised():
    # From x = 0 under a = 0, y = 0 moves to x' = 0 and y = 1 to x' = 1, so the predicted mass on
    # x' = 0 is b(0) = 0.3 < 1; observation 1 is impossible at x' = 0. The posterior must be the
    # predicted belief normalised (sum 1), not the predicted mass itself (sum 0.3).
    a, x, y = 1, 2, 2
    next_x = np.array([[[[0], [1]], [[1], [1]]]])
    next_y = np.array([[[[1], [0]], [[0], [1]]]])
    obs = np.zeros((a, x, y, 2))
    obs[0, 0] = [1.0, 0.0]
    obs[0, 1] = [0.5, 0.5]
    model = make_momdp(next_x, next_y, np.ones((a, x, y, 1)), obs, np.zeros((a, x, y)),
                       np.array([1.0, 0.0]), np.full((x, y), 0.5), 0.9)
    belief = jnp.asarray([0.3, 0.7])
    post, ev = momdp_update(model, 0, belief, 0, 0, 1)
    assert float(ev) == 0.0
    np.testing.assert_allclose(np.asarray(post), [0.0, 1.0], atol=TOL)   # predicted [0, 0.3] / 0.3
    # The same step with the possible observation: the filter proper, against the loop.
    post, ev = momdp_update(model, 0, belief, 0, 0, 0)
    ref, ev_ref = np_momdp_update(model, 0, np.asarray(belief), 0, 0, 0)
    np.testing.assert_allclose(np.asarray(post), ref, atol=TOL)
    assert float(ev) == pytest.approx(ev_ref, abs=TOL) and ev_ref == pytest.approx(0.3)
    # x' = 0 is unreachable from x = 1: no predicted mass at all, so the prior comes back.
    post, ev = momdp_update(model, 1, belief, 0, 0, 0)
    assert float(ev) == 0.0
    np.testing.assert_allclose(np.asarray(post), np.asarray(belief), atol=TOL)


def test_vmap_over_stacked_models_equals_per_model_loop():
    # Variants of one shape (different T, O, discount) stacked on a leading axis M; one vmapped
    # filter step per variant equals the loop over variants and the NumPy reference.
    from avr.pomdp.model import stack
    rng = np.random.default_rng(6)
    a, s, o = 3, 5, 4
    models, dense = [], []
    for i in range(4):
        t = rng.random((a, s, s)) + 0.01                     # dense rows: every variant has K = S
        t /= t.sum(-1, keepdims=True)
        obs = rng.random((a, s, o)) + 0.05
        obs /= obs.sum(-1, keepdims=True)
        models.append(make_pomdp(t, obs, rng.normal(size=(a, s)), 0.9 - 0.05 * i))
        dense.append((t, obs))
    stacked = stack(models)
    beliefs = random_beliefs(rng, 4, s)
    actions, observations = np.array([0, 2, 1, 2]), np.array([3, 0, 1, 2])
    post, ev = jax.jit(jax.vmap(belief_update))(stacked, jnp.asarray(beliefs),
                                                jnp.asarray(actions), jnp.asarray(observations))
    assert post.shape == (4, s) and ev.shape == (4,)
    for i, model in enumerate(models):
        one, ev_one = update(model, jnp.asarray(beliefs[i]), actions[i], observations[i])
        np.testing.assert_allclose(np.asarray(post[i]), np.asarray(one), atol=1e-7)
        ref, ev_ref = np_update(*dense[i], beliefs[i], actions[i], observations[i])
        np.testing.assert_allclose(np.asarray(post[i]), ref, atol=TOL)
        assert float(ev[i]) == pytest.approx(ev_ref, abs=TOL)
