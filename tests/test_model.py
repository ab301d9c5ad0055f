"""Model construction: validation messages name the array/action/state; flat <-> MOMDP round
trips; padded successor lists agree with dense tensors (all against NumPy loops)."""
import numpy as np
import pytest

from avr.pomdp.model import (ROW_SUM_TOL, ModelError, MOMDP, POMDP, as_momdp, dense_to_successors,
                             dense_transition, make_momdp, make_pomdp, to_flat)


def random_flat(rng, a=3, s=5, o=4, sparsity=0.5):
    t = rng.random((a, s, s)) * (rng.random((a, s, s)) > sparsity)
    t[:, np.arange(s), np.arange(s)] += 0.1                  # every row has a non-zero
    t /= t.sum(-1, keepdims=True)
    obs = rng.random((a, s, o)) + 0.05
    obs /= obs.sum(-1, keepdims=True)
    b0 = rng.random(s) + 0.1
    return t, obs, rng.normal(size=(a, s)), b0 / b0.sum()


def random_momdp_arrays(rng, a=2, x=3, y=4, o=3, k=3):
    next_x = rng.integers(0, x, (a, x, y, k))
    next_y = rng.integers(0, y, (a, x, y, k))
    prob = rng.random((a, x, y, k)) + 0.05
    prob /= prob.sum(-1, keepdims=True)
    obs = rng.random((a, x, y, o)) + 0.05
    obs /= obs.sum(-1, keepdims=True)
    init_x = rng.random(x) + 0.1
    init_y = rng.random((x, y)) + 0.1
    return dict(next_x=next_x, next_y=next_y, next_prob=prob, observation=obs,
                reward=rng.normal(size=(a, x, y)), initial_x=init_x / init_x.sum(),
                initial_y=init_y / init_y.sum(-1, keepdims=True), discount=0.9)


def flat_kwargs(rng):
    t, obs, r, b0 = random_flat(rng)
    return dict(transition=t, observation=obs, reward=r, discount=0.95, initial_belief=b0)


# ---- validation: one error per defect, naming where it is --------------------------------------

def test_transition_row_sum_names_action_and_state():
    kw = flat_kwargs(np.random.default_rng(0))
    kw["transition"][2, 3, :] *= 1.2
    with pytest.raises(ModelError, match=r"^f\.pomdp: transition: row at action=2, state=3 "
                                         r"sums to 1\.2, not 1"):
        make_pomdp(**kw, source="f.pomdp")


def test_row_within_tolerance_is_accepted_and_renormalised():
    kw = flat_kwargs(np.random.default_rng(1))
    kw["transition"][1, 0, :] *= 1 + ROW_SUM_TOL / 2
    model = make_pomdp(**kw)
    np.testing.assert_allclose(np.asarray(model.next_prob, np.float64).sum(-1), 1.0, atol=1e-6)


def test_observation_negative_and_nan_name_the_entry():
    rng = np.random.default_rng(2)
    kw = flat_kwargs(rng)
    kw["observation"][1, 4, 2] = -0.25
    with pytest.raises(ModelError, match=r"observation: entry at action=1, state'=4, obs=2 is "
                                         r"-0\.25"):
        make_pomdp(**kw)
    kw = flat_kwargs(rng)
    kw["observation"][0, 2, 1] = np.nan
    with pytest.raises(ModelError, match=r"observation: entry at action=0, state'=2, obs=1 is nan"):
        make_pomdp(**kw)


def test_observation_row_sum_names_end_state():
    kw = flat_kwargs(np.random.default_rng(3))
    kw["observation"][2, 1] *= 0.5
    with pytest.raises(ModelError, match=r"observation: row at action=2, state'=1 sums to"):
        make_pomdp(**kw)


def test_unreachable_observation_rows_may_be_empty():
    # State 1 is never entered, so its all-zero observation row is harmless.
    t = np.zeros((1, 2, 2))
    t[0, :, 0] = 1.0
    obs = np.array([[[1.0, 0.0], [0.0, 0.0]]])
    model = make_pomdp(t, obs, np.zeros((1, 2)), 0.9, np.array([1.0, 0.0]))
    assert model.num_states == 2


def test_nan_reward_and_bad_initial_belief():
    rng = np.random.default_rng(4)
    kw = flat_kwargs(rng)
    kw["reward"][1, 3] = np.nan
    with pytest.raises(ModelError, match=r"reward: entry at action=1, state=3 is nan"):
        make_pomdp(**kw)
    kw = flat_kwargs(rng)
    kw["initial_belief"] = kw["initial_belief"] * 0.5
    with pytest.raises(ModelError, match=r"initial_belief: sums to 0\.5"):
        make_pomdp(**kw)
    kw = flat_kwargs(rng)
    kw["initial_belief"] = np.array([1.5, -0.5, 0.0, 0.0, 0.0])
    with pytest.raises(ModelError, match=r"initial_belief: entry at state=1 is -0\.5"):
        make_pomdp(**kw)


def test_negative_reward_is_fine():
    kw = flat_kwargs(np.random.default_rng(5))
    kw["reward"] = -np.abs(kw["reward"]) - 1.0
    assert float(np.max(make_pomdp(**kw).reward)) < 0


@pytest.mark.parametrize("key, bad, pattern", [
    ("transition", np.full((3, 5, 4), 0.25), r"transition must be \[A, S, S\], got \(3, 5, 4\)"),
    ("observation", np.full((3, 4, 4), 0.25), r"observation must be \[A=3, S=5, O\], got \(3, 4, 4\)"),
    ("reward", np.zeros((2, 5)), r"reward must be \[A=3, S=5\], got \(2, 5\)"),
    ("reward", np.zeros(5), r"reward must be \[A, S\], got \(5,\)"),
    ("initial_belief", np.full(4, 0.25), r"initial_belief must be \[S=5\], got \(4,\)"),
])
def test_flat_shape_mismatch(key, bad, pattern):
    kw = flat_kwargs(np.random.default_rng(6))
    kw[key] = bad
    with pytest.raises(ModelError, match=pattern):
        make_pomdp(**kw)


@pytest.mark.parametrize("discount", [0.0, 1.5, -0.1])
def test_discount_out_of_range(discount):
    kw = flat_kwargs(np.random.default_rng(7))
    kw["discount"] = discount
    with pytest.raises(ModelError, match="discount must be in"):
        make_pomdp(**kw)


def test_momdp_validation_names_action_x_y():
    rng = np.random.default_rng(8)
    kw = random_momdp_arrays(rng)
    kw["next_prob"][1, 2, 3, 0] += 0.3
    with pytest.raises(ModelError, match=r"^m\.pomdpx: transition: row at action=1, x=2, y=3 "
                                         r"sums to 1\.3"):
        make_momdp(**kw, source="m.pomdpx")
    kw = random_momdp_arrays(rng)
    kw["next_x"][0, 1, 2, 1] = 7
    with pytest.raises(ModelError, match=r"next_x: successor id 7 out of range \[0, 3\) at "
                                         r"action=0, x=1, y=2"):
        make_momdp(**kw)
    kw = random_momdp_arrays(rng)
    kw["observation"][1, 0, 1, 2] = -1.0
    with pytest.raises(ModelError, match=r"observation: entry at action=1, x'=0, y'=1, obs=2"):
        make_momdp(**kw)
    kw = random_momdp_arrays(rng)
    kw["initial_y"][2] *= 2
    with pytest.raises(ModelError, match=r"initial_y: row at x=2 sums to 2"):
        make_momdp(**kw)
    kw = random_momdp_arrays(rng)
    kw["reward"] = kw["reward"][:, :2]
    with pytest.raises(ModelError, match=r"reward must be \[A=2, X=3, Y=4\], got \(2, 2, 4\)"):
        make_momdp(**kw)


def test_momdp_initial_y_of_impossible_x_is_not_checked():
    kw = random_momdp_arrays(np.random.default_rng(9))
    kw["initial_x"] = np.array([0.0, 1.0, 0.0])
    kw["initial_y"][0] = 0.0                     # x = 0 never starts: its row may be empty
    model = make_momdp(**kw)
    assert model.num_x == 3


def test_flat_successor_out_of_range():
    rng = np.random.default_rng(10)
    t, obs, r, b0 = random_flat(rng)
    nxt, prob = dense_to_successors(t)
    nxt[1, 2, 0] = 9
    with pytest.raises(ModelError, match=r"next_state: successor id 9 out of range \[0, 5\) at "
                                         r"action=1, state=2"):
        make_pomdp(next_state=nxt, next_prob=prob, observation=obs, reward=r, discount=0.9)


# ---- representations: dense vs sparse, flat vs MOMDP -------------------------------------------

def test_dense_to_successors_matches_nonzeros():
    rng = np.random.default_rng(11)
    t, *_ = random_flat(rng, a=2, s=7, sparsity=0.7)
    nxt, prob = dense_to_successors(t)
    assert nxt.shape[-1] == (t > 0).sum(-1).max()                  # K = the widest row
    for a in range(t.shape[0]):
        for s in range(t.shape[1]):
            row = np.zeros(t.shape[2])
            for k in range(nxt.shape[-1]):
                row[nxt[a, s, k]] += prob[a, s, k]
            np.testing.assert_allclose(row, t[a, s], atol=1e-7)
            live = nxt[a, s][prob[a, s] > 0]
            assert len(set(live.tolist())) == len(live)            # no successor listed twice


def test_sparse_and_dense_construction_agree():
    rng = np.random.default_rng(12)
    t, obs, r, b0 = random_flat(rng, sparsity=0.6)
    dense = make_pomdp(t, obs, r, 0.9, b0)
    nxt, prob = dense_to_successors(t)
    # The same rows with two extra padding slots (p = 0) pointing anywhere.
    pad_s = np.concatenate([nxt, rng.integers(0, t.shape[1], nxt.shape[:2] + (2,))], -1)
    pad_p = np.concatenate([prob, np.zeros(nxt.shape[:2] + (2,))], -1)
    sparse = make_pomdp(next_state=pad_s, next_prob=pad_p, observation=obs, reward=r,
                        discount=0.9, initial_belief=b0)
    assert sparse.num_successors == dense.num_successors + 2
    np.testing.assert_allclose(dense_transition(sparse), t, atol=1e-6)
    np.testing.assert_allclose(dense_transition(dense), t, atol=1e-6)
    np.testing.assert_allclose(sparse.observation, dense.observation)
    np.testing.assert_allclose(sparse.reward, dense.reward)


def test_flat_as_momdp_to_flat_round_trip():
    rng = np.random.default_rng(13)
    t, obs, r, b0 = random_flat(rng)
    flat = make_pomdp(t, obs, r, 0.9, b0, state_names=tuple(f"s{i}" for i in range(5)),
                      action_names=("a", "b", "c"))
    m = as_momdp(flat)
    assert isinstance(m, MOMDP) and (m.num_x, m.num_y) == (1, 5)
    assert as_momdp(m) is m and to_flat(flat) is flat
    back = to_flat(m)
    assert isinstance(back, POMDP)
    for field in ("next_state", "next_prob", "observation", "reward", "initial_belief"):
        np.testing.assert_array_equal(np.asarray(getattr(back, field)),
                                      np.asarray(getattr(flat, field)))
    assert back.discount == flat.discount and back.action_names == flat.action_names


def test_momdp_to_flat_matches_loop():
    rng = np.random.default_rng(14)
    kw = random_momdp_arrays(rng)
    m = make_momdp(**kw, x_names=("p", "q", "r"), y_names=("u", "v", "w", "z"))
    flat = to_flat(m)
    a, x, y, k = kw["next_prob"].shape
    s = x * y
    t_ref = np.zeros((a, s, s))
    for ai in range(a):
        for xi in range(x):
            for yi in range(y):
                for ki in range(k):
                    t_ref[ai, xi * y + yi, kw["next_x"][ai, xi, yi, ki] * y
                          + kw["next_y"][ai, xi, yi, ki]] += kw["next_prob"][ai, xi, yi, ki]
    np.testing.assert_allclose(dense_transition(flat), t_ref, atol=1e-6)
    for xi in range(x):
        for yi in range(y):
            np.testing.assert_allclose(flat.observation[:, xi * y + yi], kw["observation"][:, xi, yi],
                                       atol=1e-6)
            np.testing.assert_allclose(flat.reward[:, xi * y + yi], kw["reward"][:, xi, yi], atol=1e-6)
            assert flat.initial_belief[xi * y + yi] == pytest.approx(
                kw["initial_x"][xi] * kw["initial_y"][xi, yi], abs=1e-6)
            assert flat.state_names[xi * y + yi] == f"{'pqr'[xi]}_{'uvwz'[yi]}"
    # The flat model passes validation too (it is a proper POMDP).
    again = make_pomdp(transition=dense_transition(flat), observation=flat.observation,
                       reward=flat.reward, discount=flat.discount,
                       initial_belief=flat.initial_belief)
    np.testing.assert_allclose(dense_transition(again), t_ref, atol=1e-6)


def test_models_are_pytrees_with_jax_leaves_and_discount_leaf():
    import jax
    import jax.numpy as jnp
    model = make_pomdp(**flat_kwargs(np.random.default_rng(15)), state_names=tuple("abcde"))
    leaves = jax.tree_util.tree_leaves(model)
    assert len(leaves) == 6                          # five arrays and the discount; names static
    assert all(isinstance(v, jax.Array) for v in leaves)
    assert model.next_state.dtype == jnp.int32 and model.reward.dtype == jnp.float32
    assert model.discount.shape == () and model.discount.dtype == jnp.float32
    doubled = jax.tree_util.tree_map(lambda v: v * 2, model)
    assert float(doubled.discount) == pytest.approx(1.9)
    assert doubled.state_names == model.state_names
    m = make_momdp(**random_momdp_arrays(np.random.default_rng(16)))
    assert len(jax.tree_util.tree_leaves(m)) == 8 and m.next_x.dtype == jnp.int32


# ---- stacking same-shape variants ----------------------------------------------------------------

def _variants(rng, n=3):
    """n same-shape flat POMDPs that differ in every float leaf (and one in its discount)."""
    t, obs, r, b0 = random_flat(rng, sparsity=0.0)      # dense rows: every variant has one K
    out = []
    for i in range(n):
        ti = t + rng.random(t.shape) * 0.1
        out.append(make_pomdp(ti / ti.sum(-1, keepdims=True), obs, r + i, 0.9 - 0.1 * i, b0))
    return out


def test_stack_unstack_round_trip():
    import jax
    from avr.pomdp.model import num_variants, select, stack, unstack
    rng = np.random.default_rng(17)
    models = _variants(rng)
    stacked = stack(models)
    assert num_variants(stacked) == 3
    assert stacked.next_prob.shape == (3,) + models[0].next_prob.shape
    assert stacked.discount.shape == (3,)
    # Size properties read the trailing axes, so they ignore the variant axis.
    assert (stacked.num_actions, stacked.num_states, stacked.num_observations) == (3, 5, 4)
    for i, (back, orig) in enumerate(zip(unstack(stacked), models)):
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(orig)
        for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(orig)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(select(stacked, i).reward), np.asarray(orig.reward))
    # as_momdp / to_flat keep the variant axis and agree with converting one by one.
    sm = as_momdp(stacked)
    assert sm.next_prob.shape == (3, 3, 1, 5, models[0].num_successors)
    for i, orig in enumerate(models):
        for field in ("next_x", "next_y", "next_prob", "observation", "reward", "initial_x",
                      "initial_y", "discount"):
            np.testing.assert_array_equal(np.asarray(getattr(sm, field))[i],
                                          np.asarray(getattr(as_momdp(orig), field)))
        back = select(to_flat(sm), i)
        np.testing.assert_array_equal(np.asarray(back.next_state), np.asarray(orig.next_state))
        np.testing.assert_array_equal(np.asarray(back.initial_belief),
                                      np.asarray(orig.initial_belief))


def test_stack_refuses_what_does_not_stack():
    from avr.pomdp.model import AlphaVectors, pad_alphas, stack
    rng = np.random.default_rng(18)
    a, b = make_pomdp(**flat_kwargs(rng)), make_pomdp(**flat_kwargs(rng))
    with pytest.raises(ModelError, match=r"stack: variant 1 has next_state of shape"):
        stack([a, b])                                 # different K from different sparsity
    c = a.replace(state_names=tuple("vwxyz"))
    with pytest.raises(ModelError, match=r"variant 1 has other state_names than variant 0"):
        stack([a, c])
    with pytest.raises(ModelError, match=r"variant 1 is a MOMDP, variant 0 a POMDP"):
        stack([a, as_momdp(a)])
    with pytest.raises(ModelError, match="got no models"):
        stack([])
    small = AlphaVectors(values=np.ones((2, 5), np.float32), action=np.zeros(2, np.int32),
                         x=np.zeros(2, np.int32))
    big = AlphaVectors(values=np.ones((3, 5), np.float32), action=np.zeros(3, np.int32),
                       x=np.zeros(3, np.int32))
    with pytest.raises(ModelError, match="pad_alphas"):
        stack([small, big])
    both = stack([pad_alphas(small, 3), big])
    assert both.values.shape == (2, 3, 5)
    np.testing.assert_array_equal(np.asarray(both.valid), [[True, True, False], [True] * 3])
    with pytest.raises(ModelError, match="has 3 vectors, more than num_vectors=2"):
        pad_alphas(big, 2)


def test_pad_and_drop_padding_round_trip():
    from avr.pomdp.model import AlphaVectors, drop_padding, pad_alphas
    rng = np.random.default_rng(19)
    alphas = AlphaVectors(values=rng.normal(size=(4, 3)).astype(np.float32),
                          action=np.array([2, 0, 1, 1], np.int32), x=np.array([1, 0, 2, 0], np.int32))
    padded = pad_alphas(alphas, 7)
    assert padded.num_vectors == 7 and int(np.asarray(padded.valid).sum()) == 4
    assert (np.asarray(padded.x)[4:] == -1).all()
    back = drop_padding(padded)
    for field in ("values", "action", "x"):
        np.testing.assert_array_equal(getattr(back, field), getattr(alphas, field))


def test_grad_through_model_leaves():
    # d/dR of the expected immediate reward under b0 is b0 itself for each action, and the
    # discount is a differentiable leaf: d/dgamma of gamma^3 * (b0 . R_0) by hand.
    import jax
    import jax.numpy as jnp
    model = make_pomdp(**flat_kwargs(np.random.default_rng(20)))

    def value(m):
        return (m.discount ** 3) * (m.reward @ m.initial_belief).sum()

    grads = jax.grad(value, allow_int=True)(model)      # int index leaves get float0 zeros
    b0 = np.asarray(model.initial_belief, np.float64)
    gamma = float(model.discount)
    np.testing.assert_allclose(np.asarray(grads.reward), np.broadcast_to(gamma ** 3 * b0, (3, 5)),
                               rtol=1e-5)
    expect = 3 * gamma ** 2 * float((np.asarray(model.reward, np.float64) @ b0).sum())
    assert float(grads.discount) == pytest.approx(expect, rel=1e-5)
