"""Tests that kill the survivors of the sampled mutation run of the solver core at HEAD
(docs/testing.md, "25 Dec: the solver core at HEAD"; issue 23). Each asserts a property
against an independent reference: a NumPy enumeration, brute force or a hand-computed case.
"""
from __future__ import annotations

import numpy as np
import pytest

from avr.pomdp import solver as S
from avr.pomdp.bounds import prepare
from avr.pomdp.model import as_momdp
from avr.pomdp.solver.backup import _point_chunk
from test_backup import mixed_momdp, numpy_backup, random_state
from test_solver import random_pomdp


def numpy_sawtooth(ref, xp, t):
    """The sawtooth of owner xp at the unnormalised t, every stored point (test_backup's rule)."""
    c = ref["corner"][xp].astype(np.float64)
    best = 0.0
    for pb, pv in zip(ref["pb"][ref["pown"] == xp], ref["pv"][ref["pown"] == xp]):
        sup = pb > 0
        best = min(best, np.min(t[sup] / pb[sup]) * (pv - pb @ c))
    return t @ c + best


@pytest.mark.parametrize("seed", [0, 1])
def test_dense_single_owner_backup_matches_numpy_enumeration(seed):
    """A flat POMDP takes the dense (X = 1) layout and the one-owner kernels (the mixed MOMDP of
    test_backup.py takes neither): both bounds, the new vector and the bounds at the node,
    against the enumeration over its X = 1 MOMDP form."""
    model = random_pomdp(seed, s=4, a=3, o=3)
    pm = prepare(model)
    assert pm.dense and pm.succ.shape[0] == 1
    rng = np.random.default_rng(300 + seed)
    st, ref = random_state(pm, rng)
    mo = as_momdp(model)
    for saw_rows in (64, 2):
        cfg = S.SolverConfig(saw_rows=saw_rows, tier_saw_rows=saw_rows)
        for _ in range(2):
            b = (rng.random(4) + 0.05)
            b = (b / b.sum()).astype(np.float32)
            out = S.backup_point(pm, st, np.int32(0), b, True, cfg)
            q_low, q_up, vec = numpy_backup(mo, ref, 0, b.astype(np.float64))
            np.testing.assert_allclose(np.asarray(out.q_lower), q_low, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(np.asarray(out.new_vector), vec, rtol=1e-5, atol=1e-4)
            here = numpy_sawtooth(ref, 0, b.astype(np.float64))
            np.testing.assert_allclose(float(out.upper_here), here, rtol=1e-5, atol=1e-4)
            lo_here = np.max(ref["vals"].astype(np.float64) @ b)
            np.testing.assert_allclose(float(out.lower_here), lo_here, rtol=1e-5, atol=1e-4)
            if saw_rows >= 64:
                np.testing.assert_allclose(np.asarray(out.q_upper), q_up, rtol=1e-5, atol=1e-4)
            else:
                assert np.all(np.asarray(out.q_upper) >= q_up - 1e-4)


@pytest.mark.parametrize("saw_rows", [64, 2])
def test_backup_bounds_at_the_node_are_its_own_sawtooth_and_best_vector(saw_rows):
    """upper_here / lower_here of a backup are the bounds at the node's own belief (the
    sawtooth over x's points, the best of x's vectors), also when the sawtooth is capped to
    the loosest successor rows (the node's row then rides at the end of the selection)."""
    model = mixed_momdp(0)
    pm = prepare(model)
    rng = np.random.default_rng(7)
    st, ref = random_state(pm, rng)
    cfg = S.SolverConfig(tier_saw_rows=saw_rows, saw_rows=saw_rows)
    for _ in range(3):
        x = int(rng.integers(model.num_x))
        b = rng.random(pm.shape[2]) ** 2 + 0.01
        b = (b / b.sum()).astype(np.float32)
        out = S.backup_point(pm, st, np.int32(x), b, False, cfg)
        bb = b.astype(np.float64)
        np.testing.assert_allclose(float(out.upper_here), numpy_sawtooth(ref, x, bb),
                                   rtol=1e-5, atol=1e-4)
        mine = ref["vals"][ref["own"] == x].astype(np.float64)
        np.testing.assert_allclose(float(out.lower_here), np.max(mine @ bb), rtol=1e-5, atol=1e-4)


def test_point_chunk_halves_to_the_8192_entry_budget_but_not_below_4():
    """The sawtooth's points per chunk: the chunk halved while a [CH, Y] block exceeds 8192
    entries, never below 4; brute force over chunk sizes and belief lengths."""
    for chunk in (1, 4, 16, 64, 256):
        for y_n in (1, 2, 3, 100, 128, 129, 2048, 4096, 20000):
            # the fewest halvings k that reach the budget or the floor
            want = next(chunk >> k for k in range(40)
                        if chunk >> k <= 4 or (chunk >> k) * y_n <= 8192)
            assert _point_chunk(chunk, y_n) == want, (chunk, y_n)
    assert _point_chunk(64, 2) == 64            # short beliefs keep the whole chunk
    assert _point_chunk(64, 2048) == 4          # RockSample_11_11's documented case
    assert _point_chunk(64, 4096) == 4          # never 0 (a chunk of 0 points never ends)


# --- round.py -------------------------------------------------------------------------------

def test_start_probs_weigh_the_greedy_root_action_its_plausible_rivals_and_the_gap():
    """Hand-computed start distribution of a root split: the upper-greedy action weight 1,
    another action whose upper Q reaches the best lower Q weight `explore`, the rest 0; times
    the entry's p(o | b0, a) and its gap. Without a split: weight times gap. And when no entry
    of a plausible action carries weight, the fallback is the start weights (a distribution,
    never 0 / 0)."""
    from types import SimpleNamespace
    import jax.numpy as jnp
    from avr.pomdp.solver.round import start_probs
    cfg = S.SolverConfig(explore=0.25)
    lo_r, up_r = jnp.array([0.0, 1.0, 2.0, 0.0]), jnp.array([1.0, 3.0, 3.0, 3.0])  # gaps 1 2 1 3
    q_lo, q_up = jnp.array([0.0, 5.0, 1.0]), jnp.array([6.0, 7.0, 4.0])
    st = SimpleNamespace(start_action=jnp.array([0, 0, 1, 2]),
                         start_weight=jnp.array([0.3, 0.2, 0.4, 0.1]))
    p = np.asarray(start_probs(None, st, cfg, lo_r, up_r, q_lo, q_up))
    # w = (0.25, 1, 0): action 0 plausible (6 >= 5), action 1 greedy (7), action 2 not (4 < 5)
    want = np.array([0.25 * 0.3 * 1, 0.25 * 0.2 * 2, 1.0 * 0.4 * 1, 0.0])
    np.testing.assert_allclose(p, want / want.sum(), rtol=1e-6)
    flat = SimpleNamespace(start_action=jnp.array([-1, -1, -1, -1]), start_weight=st.start_weight)
    p = np.asarray(start_probs(None, flat, cfg, lo_r, up_r, q_lo, q_up))
    want = np.array([0.3 * 1, 0.2 * 2, 0.4 * 1, 0.1 * 3])
    np.testing.assert_allclose(p, want / want.sum(), rtol=1e-6)
    # No entry of the greedy action 1, and action 0 / 2 implausible: every p is 0.
    none = SimpleNamespace(start_action=jnp.array([0, 0, 2, 2]), start_weight=st.start_weight)
    p = np.asarray(start_probs(None, none, cfg, lo_r, up_r, jnp.array([0.0, 9.0, 0.0]), q_up))
    np.testing.assert_allclose(p, np.asarray(st.start_weight) / 1.0, rtol=1e-6)


def test_round_start_activates_exactly_the_first_n_active_trials():
    """n_active trial slots of B run; the others start stopped."""
    import jax
    import jax.numpy as jnp
    from test_solver import tiger
    pm = prepare(tiger())
    cfg = S.resolve(S.SolverConfig(trials=5), float(np.asarray(pm.discount)), pm.shape[2])
    st = S.init(pm, cfg, capacity=(64, 64))
    for n in (0, 2, 5):
        c, *_ = S.round_start(pm, st, jax.random.key(0), jnp.bool_(True), cfg,
                              n_active=jnp.int32(n))
        np.testing.assert_array_equal(np.asarray(c.active), np.arange(5) < n)


def numpy_capped_upper(model, ref, x, b, cap):
    """q_upper [A] of a backup whose sawtooth is capped to `cap` successor rows: every live
    (a, x', o) row gets b . corner, and the `cap` rows where that exceeds the best lower
    vector the most get the sawtooth instead (backup_point's documented rule), by enumeration."""
    nx, ny = np.asarray(model.next_x), np.asarray(model.next_y)
    p, obs = np.asarray(model.next_prob, np.float64), np.asarray(model.observation, np.float64)
    r, gamma = np.asarray(model.reward, np.float64), float(model.discount)
    a_n, x_n, y_n, k_n = p.shape
    rows = []                                   # (a, t, owner)
    for a in range(a_n):
        for xp in range(x_n):
            for o in range(obs.shape[-1]):
                t = np.zeros(y_n)
                for y in range(y_n):
                    for k in range(k_n):
                        if nx[a, x, y, k] == xp:
                            t[ny[a, x, y, k]] += b[y] * p[a, x, y, k] * obs[a, xp, ny[a, x, y, k], o]
                if t.sum() > 0:
                    rows.append((a, t, xp))
    corner = [t @ ref["corner"][xp].astype(np.float64) for _, t, xp in rows]
    lower = [np.max(ref["vals"][ref["own"] == xp].astype(np.float64) @ t) for _, t, xp in rows]
    loose = np.asarray(corner) - np.asarray(lower)
    top = set(np.argsort(-loose)[:cap].tolist())
    q = np.array([r[a, x] @ b for a in range(a_n)])
    for i, (a, t, xp) in enumerate(rows):
        q[a] += gamma * (numpy_sawtooth(ref, xp, t) if i in top else corner[i])
    return q


@pytest.mark.parametrize("cap", [2, 5, 27])
def test_capped_sawtooth_goes_to_the_loosest_rows_only(cap):
    """With saw_rows = cap below the A * L successor rows, the upper Q-values are the corner
    interpolation everywhere but at the `cap` loosest live rows (not the sawtooth at every row,
    which the tiered kernel would give). Cap 27: the model's tiers hold 40 row slots per owner
    (4 x 1 x 12, 4 x 1 x 10, 4 x 2 x 9), so the tiered kernel is not allowed."""
    model = mixed_momdp(0)
    pm = prepare(model)
    rng = np.random.default_rng(11)
    st, ref = random_state(pm, rng)
    cfg = S.SolverConfig(tier_saw_rows=cap, saw_rows=cap)
    for _ in range(3):
        x = int(rng.integers(model.num_x))
        b = rng.random(pm.shape[2]) + 0.05
        b = (b / b.sum()).astype(np.float32)
        out = S.backup_point(pm, st, np.int32(x), b, False, cfg)
        want = numpy_capped_upper(model, ref, x, b.astype(np.float64), cap)
        np.testing.assert_allclose(np.asarray(out.q_upper), want, rtol=1e-5, atol=1e-4)


# --- prune.py -------------------------------------------------------------------------------

def _vec(values, owners, children=None):
    lv = np.asarray(values, np.float32)
    n, y_n = lv.shape
    lc = np.full((n, 1), -1, np.int32) if children is None else np.asarray(children, np.int32)
    return (lv, lv.copy(), np.arange(n, dtype=np.int32) % 3, np.asarray(owners, np.int32), lc)


def test_drop_dominated_by_hand_keeps_the_first_of_ties_and_redirects_children():
    """Owner 0: (2, 2) dominates (1, 1); owner 1: (0, 3) and (3, 0), neither dominates; owner 2:
    two equal vectors, the first kept. The child pointing at the dropped (1, 1) now points at
    (2, 2), renumbered."""
    from avr.pomdp.solver.prune import _drop_dominated
    vec = _vec([[1, 1], [2, 2], [0, 3], [3, 0], [1, 1], [1, 1]], [0, 0, 1, 1, 2, 2],
               [[-1], [-1], [0], [-1], [-1], [-1]])
    lv, lb, la, lo, lc = _drop_dominated(vec)
    np.testing.assert_array_equal(lv, [[2, 2], [0, 3], [3, 0], [1, 1]])
    np.testing.assert_array_equal(lo, [0, 1, 1, 2])
    np.testing.assert_array_equal(la, [1, 2, 0, 1])
    np.testing.assert_array_equal(lc[:, 0], [-1, 0, -1, -1])


def test_prune_vectors_keeps_the_best_at_each_witness_and_everything_past_the_deadline():
    """Owner 0's vectors (1, 0), (0, 1), (0.4, 0.4) created at (1, 0), (0, 1), (0.5, 0.5): at
    the last the first two tie at 0.5 (argmax keeps the first), so (0.4, 0.4) is best nowhere
    and goes; owner 1's one vector stays. A deadline already past keeps every vector."""
    import time
    from avr.pomdp.solver.prune import prune_vectors
    lv = np.array([[1, 0], [0, 1], [0.4, 0.4], [0.2, 0.1]], np.float32)
    lb = np.array([[1, 0], [0, 1], [0.5, 0.5], [0.5, 0.5]], np.float32)
    vec = (lv, lb, np.array([0, 1, 2, 0], np.int32), np.array([0, 0, 0, 1], np.int32),
           np.full((4, 1), -1, np.int32))
    pts = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32))
    starts = (np.array([0], np.int32), np.array([[1.0, 0.0]], np.float32))
    init_y = np.array([[0.0, 1.0], [0.5, 0.5]], np.float32)
    out = prune_vectors(vec, pts, starts, init_y)
    np.testing.assert_array_equal(out[0], lv[[0, 1, 3]])
    out = prune_vectors(vec, pts, starts, init_y, until=time.perf_counter() - 1.0)
    np.testing.assert_array_equal(out[0], lv)
    np.testing.assert_array_equal(out[3], vec[3])


def numpy_saw(pb, pv, corner, b):
    """The sawtooth at belief b over points (pb, pv) with corner values, by the formula."""
    val = b @ corner
    best = 0.0
    for p, v in zip(pb, pv):
        sup = p > 0
        best = min(best, np.min(b[sup] / p[sup]) * (v - p @ corner))
    return val + best


def test_prune_points_by_hand_and_lossless_at_random_beliefs():
    """Hand case (corner 0): (0.5, 0.5) at -1 makes (0.5, 0.5) at -0.5 redundant, (1, 0) at
    -0.2 is not (the first point's term is 0 there), (0, 1) at +0.3 never lowers the bound.
    Then random points of two owners: the pruned set gives the same sawtooth at 300 random
    beliefs and at every point, and it does drop some."""
    from avr.pomdp.solver.prune import prune_points
    pb = np.array([[0.5, 0.5], [0.5, 0.5], [1.0, 0.0], [0.0, 1.0]], np.float32)
    pv = np.array([-1.0, -0.5, -0.2, 0.3], np.float32)
    kb, kv, ko = prune_points((pb, pv, np.zeros(4, np.int32)), np.zeros((1, 2)))
    np.testing.assert_array_equal(kb, pb[[0, 2]])
    np.testing.assert_array_equal(kv, pv[[0, 2]])
    rng = np.random.default_rng(5)
    y_n, m = 4, 40
    corner = rng.uniform(1, 2, (2, y_n))
    pb = rng.random((m, y_n)) * (rng.random((m, y_n)) > 0.3) + 1e-3 * (np.arange(y_n) == 0)
    pb = (pb / pb.sum(-1, keepdims=True)).astype(np.float32)
    po = (np.arange(m) % 2).astype(np.int32)
    pv = (np.sum(pb * corner[po], -1) - rng.uniform(-0.2, 1, m)).astype(np.float32)
    kb, kv, ko = prune_points((pb, pv, po), corner)
    assert 0 < len(kv) < m
    for x in (0, 1):
        for b in list(rng.dirichlet(np.ones(y_n), 300)) + list(pb[po == x].astype(np.float64)):
            np.testing.assert_allclose(
                numpy_saw(kb[ko == x].astype(np.float64), kv[ko == x], corner[x], b),
                numpy_saw(pb[po == x].astype(np.float64), pv[po == x], corner[x], b),
                rtol=1e-6, atol=1e-6)


# --- anytime.py -----------------------------------------------------------------------------

def test_trivial_result_is_the_constant_reward_bounds_by_hand():
    """Tiger (rewards -100 .. 10, discount 0.95): one constant vector of -100 / 0.05 = -2000
    over the S = 2 states, upper 10 / 0.05 = 200; a MOMDP gets one per observed value."""
    from avr.pomdp.solver.anytime import _trivial_result
    from test_solver import tiger
    res = _trivial_result(tiger(0.95), 0.0)
    assert res.lower == pytest.approx(-2000.0, rel=1e-6)
    assert res.upper == pytest.approx(200.0, rel=1e-6)
    np.testing.assert_allclose(res.alphas.values, np.full((1, 2), -2000.0), rtol=1e-6)
    model = mixed_momdp(0, x_n=4, y_n=3, a_n=4, discount=0.8)
    r = np.asarray(model.reward)
    res = _trivial_result(model, 0.0)
    assert res.lower == pytest.approx(r.min() / 0.2, rel=1e-6)
    assert res.upper == pytest.approx(r.max() / 0.2, rel=1e-6)
    assert res.alphas.values.shape == (4, 3)
    np.testing.assert_array_equal(res.alphas.x, np.arange(4))


def _deadline_spy(monkeypatch, refuse):
    """Replace anytime's before_deadline by one that records (until, which) and refuses
    (returns None, as a call that would overrun) the calls named in `refuse`: 'bounds' (the
    bounds at b0), 'compile' (the round's compilation), 'round' (the first round)."""
    from avr.pomdp.solver import anytime
    real, calls = anytime.before_deadline, []

    def spy(until, f):
        which = "compile" if f.__code__.co_name == "compile_round" else \
            "round" if "fresh" in f.__code__.co_freevars else "bounds"
        calls.append((which, until))
        return None if which in refuse else real(until, f)
    monkeypatch.setattr(anytime, "before_deadline", spy)
    return calls


def test_bounds_that_cannot_compile_in_time_are_the_reward_bounds(monkeypatch):
    """When the bounds at b0 cannot be had before the deadline, solve reports R_min / (1 - g)
    and R_max / (1 - g): Tiger's -2000 and 200."""
    from test_solver import tiger
    _deadline_spy(monkeypatch, {"bounds", "compile", "round"})
    res = S.solve(tiger(0.95), timeout=30.0, compile_grace=0.0)
    assert res.history[0]["lower"] == pytest.approx(-2000.0, rel=1e-6)
    assert res.history[0]["upper"] == pytest.approx(200.0, rel=1e-6)
    assert res.upper == pytest.approx(200.0, rel=1e-6)


def test_first_round_runs_under_a_deadline_5_percent_past_the_timeout(monkeypatch):
    """The first round (cost unknown) may end up to 0.05 x timeout past the deadline; if it
    cannot, solve stops with the bounds it has, after no round."""
    from test_solver import tiger
    calls = _deadline_spy(monkeypatch, {"round"})
    timeout = 40.0
    res = S.solve(tiger(0.95), timeout=timeout, compile_grace=0.0)
    until = dict(calls)
    assert "round" in until and "bounds" in until
    # compile_grace 0: the bounds' deadline is the timeout's
    assert until["round"] - until["bounds"] == pytest.approx(0.05 * timeout, abs=1e-6)
    assert len(res.history) == 1 and res.upper == pytest.approx(res.history[0]["upper"])
    assert res.lower <= res.upper


def test_ensure_room_prunes_redundant_points_when_their_buffer_is_full():
    """A full point buffer drops the points the sawtooth does not need before growing: of two
    points at (0.5, 0.5) the higher is redundant (hand case), so one point stays."""
    from avr.pomdp.solver.anytime import _ensure_room
    from test_solver import tiger
    pm = prepare(tiger(0.95))
    cfg = S.resolve(S.SolverConfig(), float(np.asarray(pm.discount)), pm.shape[2])
    st = S.init(pm, cfg, capacity=(64, 8))
    corner = np.asarray(st.corner)[0].astype(np.float64)
    b = np.array([[0.5, 0.5], [0.5, 0.5]], np.float32)
    c = float(b[0] @ corner)
    pts = (b, np.array([c - 5.0, c - 2.0], np.float32), np.zeros(2, np.int32))
    vec = (np.full((1, 2), -2000.0, np.float32), np.full((1, 2), 0.5, np.float32),
           np.zeros(1, np.int32), np.zeros(1, np.int32))
    st = S.with_contents(st, vec, pts, (64, 8))
    assert int(st.num_upper) == 2
    out = _ensure_room(pm, st, cfg, per_round=7)             # 2 + 7 > 8: the buffer is full
    assert int(out.num_upper) == 1
    np.testing.assert_allclose(np.asarray(out.upper_values)[:1], [c - 5.0], rtol=1e-6)


# --- reduce.py ------------------------------------------------------------------------------

def _ring_at_zero(reward_scale=1.0):
    """test_solver's hidden ring with the position known at the start (x = 0): every reachable
    belief stays inside one position's pair of states {2x, 2x + 1} (hand: 4 blocks of 2)."""
    from test_solver import hidden_ring
    m = hidden_ring()
    b0 = np.zeros(m.num_states, np.float32)
    b0[:2] = 0.5
    return m.replace(initial_belief=b0, reward=np.asarray(m.reward, np.float32) * reward_scale)


def test_unstack_and_reduce_batch_take_a_stack_and_refuse_a_single_or_mixed_model():
    """A stacked model of 2 variants unstacks into 2; a single model is refused, and so are
    POMDPs mixed with MOMDPs. Block-structured variants are reduced as each alone would be
    (hand partition: s -> block s // 2, index s % 2)."""
    from avr.pomdp.model import ModelError, stack
    from avr.pomdp.solver.reduce import blocks_to_momdp, observed_blocks, unstack_models
    a, b = _ring_at_zero(1.0), _ring_at_zero(2.0)
    block, index, sizes = observed_blocks(a)
    s = np.arange(a.num_states)
    np.testing.assert_array_equal(block[:, None] == block[None, :], (s // 2)[:, None] == (s // 2)[None, :])
    np.testing.assert_array_equal(index, [np.sum(block[:i] == block[i]) for i in s])
    np.testing.assert_array_equal(sizes, [2, 2, 2, 2])
    got = unstack_models(stack([a, b]))
    assert len(got) == 2
    np.testing.assert_allclose(np.asarray(got[1].reward), np.asarray(b.reward))
    with pytest.raises(ModelError, match="not a stacked batch"):
        unstack_models(a)
    with pytest.raises(ModelError, match="all be POMDPs or all MOMDPs"):
        S.reduce_batch([a, as_momdp(a)], S.SolverConfig())
    moms, reds = S.reduce_batch([a, b], S.SolverConfig())
    for m, mo, red in zip((a, b), moms, reds):
        want = blocks_to_momdp(m, block, index, sizes)
        assert red.flat is m and red.flat_map is not None
        for f in ("next_x", "next_y", "next_prob", "observation", "reward", "initial_x", "initial_y"):
            np.testing.assert_allclose(np.asarray(getattr(mo, f)), np.asarray(getattr(want, f)))


def test_first_trial_step_takes_the_upper_greedy_action():
    """With explore 0 every trial's first action is the argmax of the upper Q-values at its
    start (the tie-break noise is 1e-6 of the improvement tolerance, far below any gap). Tiger
    at b0: listen (upper Q about -1 + 0.95 x 200 against -45 + ... for opening) is greedy, so
    every trial moves to a listen posterior (0.85, 0.15) or (0.15, 0.85), never to the uniform
    belief an opening gives."""
    import jax
    import jax.numpy as jnp
    from test_solver import tiger
    pm = prepare(tiger(0.95))
    cfg = S.resolve(S.SolverConfig(trials=16, explore=0.0), float(np.asarray(pm.discount)),
                    pm.shape[2])
    st = S.init(pm, cfg, capacity=(64, 64))
    b0 = np.asarray(st.start_beliefs)[0]
    out = S.backup_point(pm, st, np.int32(0), b0, True, cfg)
    q = np.asarray(out.q_upper)
    assert int(np.argmax(q)) == 0 and q[0] > np.max(q[1:]) + 1.0
    c, eps_t, _, _ = S.round_start(pm, st, jax.random.key(3), jnp.bool_(True), cfg)
    c = S.trial_step(pm, eps_t, c, cfg)
    nb = np.asarray(c.belief)
    np.testing.assert_allclose(np.abs(nb[:, 0] - 0.5), 0.35, atol=1e-5)
    # A near tie: a second listen, 70 % accurate, costing 1e-3 more. Its upper Q at b0 is
    # exactly 1e-3 lower (no sawtooth points yet: both successors' corner values sum to
    # b0 . T . corner, the same), 50 times the improvement tolerance (1e-8 x 110 x 20 =
    # 2.2e-5), so the greedy action is still the first listen, in every trial.
    from avr.pomdp.model import make_pomdp
    t = np.zeros((4, 2, 2))
    t[0] = t[1] = np.eye(2)
    t[2] = t[3] = 0.5
    z = np.full((4, 2, 2), 0.5)
    z[0] = [[0.85, 0.15], [0.15, 0.85]]
    z[1] = [[0.7, 0.3], [0.3, 0.7]]
    r = np.array([[-1.0, -1.0], [-1.001, -1.001], [-100.0, 10.0], [10.0, -100.0]])
    pm = prepare(make_pomdp(t, z, r, 0.95, np.array([0.5, 0.5])))
    st = S.init(pm, cfg, capacity=(64, 64))
    q = np.asarray(S.backup_point(pm, st, np.int32(0), b0, True, cfg).q_upper)
    np.testing.assert_allclose(q[0] - q[1], 1e-3, rtol=1e-2)
    for k in range(3):
        c, eps_t, _, _ = S.round_start(pm, st, jax.random.key(k), jnp.bool_(True), cfg)
        nb = np.asarray(S.trial_step(pm, eps_t, c, cfg).belief)
        np.testing.assert_allclose(np.abs(nb[:, 0] - 0.5), 0.35, atol=1e-5)


# --- bounds.py ------------------------------------------------------------------------------

def test_prepared_structure_fields_are_static_and_prepare_batch_refuses_no_models():
    """Prepared's structure fields (static_a, other_a, num_groups, ...) are static metadata,
    not pytree leaves: every leaf is an array (a Python int leaf would be traced under jit and
    retrace per value). prepare_batch([]) is a ModelError naming the call."""
    import jax
    from avr.pomdp.bounds import prepare_batch
    from avr.pomdp.model import ModelError
    pm = prepare(mixed_momdp(0))
    leaves, treedef = jax.tree_util.tree_flatten(pm)
    assert all(hasattr(leaf, "shape") and hasattr(leaf, "dtype") for leaf in leaves), \
        [type(leaf).__name__ for leaf in leaves if not hasattr(leaf, "shape")]
    assert pm.num_groups >= 1 and isinstance(pm.num_groups, int)
    with pytest.raises(ModelError, match="prepare_batch: no models given"):
        prepare_batch([])
    # Two variants of one structure (rewards x 1 and x 2): each variant's leaves are what
    # prepare gives it alone (same support, so the same index tables).
    m = mixed_momdp(0)
    m2 = m.replace(reward=np.asarray(m.reward) * 2.0)
    pb = prepare_batch([m, m2])
    for i, mi in enumerate((m, m2)):
        one = prepare(mi)
        for f in ("reward", "next_prob", "observation", "succ", "live_x"):
            np.testing.assert_allclose(np.asarray(getattr(pb, f))[i] if f in ("reward", "next_prob", "observation")
                                       else np.asarray(getattr(pb, f)), np.asarray(getattr(one, f)))


def test_root_successors_of_tiger_by_hand():
    """b0 = (0.7, 0.3). Listen: p(o = left) = 0.7 x 0.85 + 0.3 x 0.15 = 0.64, posterior
    (0.595, 0.045) / 0.64; opening resets: each o at 0.5 with the uniform posterior. R(b0, a) =
    b0 . R(a)."""
    from test_solver import tiger
    m = tiger(0.95).replace(initial_belief=np.array([0.7, 0.3], np.float32))
    succ, r0 = S.root_successors(m)
    got = {(a, o): (pr, t) for a, o, pr, t in succ}
    assert sorted(got) == [(a, o) for a in range(3) for o in range(2)]
    np.testing.assert_allclose(got[0, 0][0], 0.64, rtol=1e-6)
    np.testing.assert_allclose(got[0, 1][0], 0.36, rtol=1e-6)
    np.testing.assert_allclose(got[0, 0][1], np.array([0.595, 0.045]) / 0.64, rtol=1e-6)
    np.testing.assert_allclose(got[0, 1][1], np.array([0.105, 0.255]) / 0.36, rtol=1e-6)
    for a in (1, 2):
        for o in (0, 1):
            np.testing.assert_allclose(got[a, o][0], 0.5, rtol=1e-6)
            np.testing.assert_allclose(got[a, o][1], [0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(r0, [-1.0, -0.7 * 100 + 0.3 * 10, 0.7 * 10 - 0.3 * 100], rtol=1e-6)


def test_solve_records_a_compile_time_per_round_shape(monkeypatch, capsys):
    """Each round shape solve uses gets its compile time recorded (the time guard reads the
    last one when the buffers grow; AVR_SOLVER_DEBUG prints the list): a Tiger solve compiles
    (or loads) at least one round shape, so the list is not empty."""
    import re
    from test_solver import tiger
    monkeypatch.setenv("AVR_SOLVER_DEBUG", "1")
    res = S.solve(tiger(0.95), timeout=60.0, precision=1e-2)
    assert res.upper - res.lower <= 1e-2 + 1e-6
    err = capsys.readouterr().err
    got = re.search(r"solver: compile \[([^\]]*)\] s, rounds \[([^\]]*)\] s", err)
    assert got, err
    compiles = [float(v) for v in got.group(1).split(",") if v.strip()]
    rounds = [float(v) for v in got.group(2).split(",") if v.strip()]
    assert len(compiles) >= 1 and len(rounds) >= 1
    assert all(t >= 0 for t in compiles + rounds)
