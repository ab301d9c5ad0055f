"""Tests that kill the survivors of the sampled mutation run of the solver's drivers and
buffers (avr/pomdp/solver/{batch,state,fixed,insert,setup,config}.py; docs/testing.md,
"25 Dec (later): batch, state, fixed, insert, setup, config"; issue 23). Each checks a property
against an independent reference (a NumPy loop, a hand-built case, the unpadded program) on
inputs that reach the path the mutant changed.
"""
from __future__ import annotations

import time

import jax
import numpy as np
import pytest

from avr.pomdp.bounds import prepare
from avr.pomdp.solver import SolverConfig, init, with_contents
from avr.pomdp.solver import batch
from avr.pomdp.solver.batch import narrow_vectors
from test_batch_prune import _index_lists, numpy_narrow
from test_solver import random_momdp, random_pomdp

CFG = SolverConfig(trials=4, depth=16)


def _oldest_point_state():
    """A random MOMDP (X = 3, Y = 3) state whose owner 0 holds three vectors made at the
    uniform belief, v0 = 0.5 (best there and at owner 0's start belief), v1 = (-10, 1, -10) and
    v2 = (-10, -10, 1), and two upper-bound points: first (slot 0) e2, then e1. v2 is best only
    at the owner's FIRST point."""
    model = random_momdp(0, x=3, y=3)
    pm = prepare(model)
    st = init(pm, CFG, blind=np.zeros((2, 3, 3), np.float32),         # no bounds to compile
              corner=np.full((3, 3), 10.0, np.float32), capacity=(64, 64))
    x = 0
    lv = np.array([[0.5, 0.5, 0.5], [-10, 1, -10], [-10, -10, 1]], np.float32)
    vec = (lv, np.full((3, 3), 1 / 3, np.float32), np.zeros(3, np.int32), np.full(3, x, np.int32))
    pb = np.array([[0, 0, 1], [0, 1, 0]], np.float32)
    corner = np.asarray(st.corner, np.float64)
    pv = (np.sum(pb * corner[x], -1) - 0.5).astype(np.float32)
    pts = (pb, pv, np.full(2, x, np.int32))
    return pm, with_contents(st, vec, pts, (64, 64)), vec, pts, x


@pytest.mark.parametrize("point_window", [2, 8])
def test_narrow_vectors_counts_the_owners_first_point_as_a_witness(point_window):
    """batch.py:123 (`p_slot >= 0` -> `>= 1`): the window of an owner's newest points includes
    its oldest one (slot 0) when it holds no more than the window. Reference: test_batch_prune's
    NumPy witness rule; the case is built so that the answer depends on that point."""
    pm, st, vec, pts, x = _oldest_point_state()
    out = jax.jit(narrow_vectors, static_argnums=(1, 2))(st, 8, point_window)
    want = numpy_narrow(st, vec, pts, 8, point_window)
    assert want[x] == [0, 1, 2]                     # v2 kept: best at the first point only
    without_first = numpy_narrow(st, vec, (pts[0][1:], pts[1][1:], pts[2][1:]), 8, point_window)
    assert without_first[x] == [0, 1]               # (so the case does reach that point)
    assert _index_lists(out) == want


def test_shard_lays_batched_leaves_over_the_variant_axis_and_replicates_the_rest():
    """batch.py:382 (`P("variants") if a == 0` -> `a == 1`: every leaf replicated, the
    sharded solve silently unsharded). On a one-device mesh the layout is still visible: the
    leaves with variant axis 0 (batch_axes) carry PartitionSpec('variants'), the shared index
    tables PartitionSpec()."""
    from jax.sharding import Mesh, PartitionSpec as P
    from avr.pomdp.bounds import batch_axes, prepare_batch
    models = [random_pomdp(3, s=3, a=2, o=2), random_pomdp(3, s=3, a=2, o=2)]
    momdps, _ = batch.reduce_batch(models, CFG)
    pm = prepare_batch(momdps)
    axes = batch_axes(pm)
    mesh = Mesh(np.asarray(jax.devices()[:1]), ("variants",))
    out = batch._shard(pm, axes, mesh)
    leaves = jax.tree_util.tree_leaves(out)
    ax = jax.tree_util.tree_structure(pm).flatten_up_to(axes)
    assert 0 in ax and None in ax
    for leaf, a in zip(leaves, ax):
        assert leaf.sharding.spec == (P("variants") if a == 0 else P()), (a, leaf.sharding)
    for a, b in zip(jax.tree_util.tree_leaves(pm), leaves):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _loop_free_dominance(values):
    """Brute force: i is kept unless some j != i is >= it everywhere and either > somewhere or
    equal with j < i (ties keep the first)."""
    n = len(values)
    out = np.ones(n, bool)
    for i in range(n):
        for j in range(n):
            ge = np.all(values[j] >= values[i])
            if j != i and ge and (np.any(values[j] > values[i]) or j < i):
                out[i] = False
    return out


def test_dominance_filter_by_hand_and_against_brute_force():
    """state.py:288 (`keep[i] = False` removed: no blind vector was ever dropped). By hand: a
    dominated vector goes, an incomparable pair stays, of two equal vectors the first stays;
    then 200 random small-integer sets (many ties and dominances) against brute force."""
    from avr.pomdp.solver.state import dominance_filter
    v = np.array([[1, 1], [0, 1], [2, 0], [0, 2], [1, 1]], float)
    assert dominance_filter(v).tolist() == [True, False, True, True, False]
    rng = np.random.default_rng(0)
    dropped = 0
    for _ in range(200):
        vals = rng.integers(0, 3, size=(rng.integers(1, 7), rng.integers(1, 4))).astype(float)
        want = _loop_free_dominance(vals)
        assert dominance_filter(vals).tolist() == want.tolist(), vals
        dropped += int((~want).sum())
    assert dropped > 100


def test_host_init_equals_init_and_blind_children_repeat_the_action_at_the_next_owner():
    """state.py:308 (`np.where(kids >= 0, ..., -1)` -> `..., -0)`: host_init's blind vectors
    gave their unreachable successor rows child 0, a live vector, instead of -1, so the
    policy's closure kept vector 0 for rows nothing reaches). `host_init` (what `solve` starts
    from) must give `init`'s state leaf for leaf, on a MOMDP (X = 3) whose action 0 observes
    nothing (unreachable rows) and with a dominated blind action at one owner (rows dropped,
    so the packed positions shift); and by the
    definition of the blind vectors, each child of vector (a, x) on live row l is the vector of
    action a (or one that dominates it) owned by live_x[x, a, l]."""
    from avr.pomdp.bounds import BOUND_MAX_ITERS, bound_iterations, bound_start
    from avr.pomdp.solver.state import default_starts, host_init
    from avr.pomdp.model import make_momdp
    m = random_momdp(2, x=3, y=2, a=3)
    obs = np.array(m.observation)
    obs[0] = [1.0, 0.0]                             # action 0 observes nothing: half its rows
    model = make_momdp(m.next_x, m.next_y, m.next_prob, obs, m.reward, m.initial_x,
                       m.initial_y, m.discount)     # of (x', o) are unreachable (child -1)
    pm = prepare(model)
    blind = np.array(bound_iterations(pm, bound_start(pm, "blind"), BOUND_MAX_ITERS,
                                       kind="blind")[0])
    blind[2, 1] = blind[0, 1] - 1.0                 # action 2 dominated at owner 1
    corner = np.asarray(bound_iterations(pm, bound_start(pm, "qmdp"), BOUND_MAX_ITERS,
                                         kind="qmdp")[0].max(0))
    starts, cap = default_starts(pm), (64, 64)
    ref = init(pm, CFG, blind=blind, corner=corner, starts=starts, capacity=cap, precision=1e-3)
    got = host_init(pm, CFG, blind, corner, starts, cap, 1e-3)
    n = int(got.num_lower)
    assert n == int(ref.num_lower) < 9
    for f in ("lower_values", "lower_action", "lower_owner", "lower_children", "lower_index",
              "lower_count", "upper_count", "num_upper", "corner", "start_x"):
        np.testing.assert_allclose(np.asarray(getattr(got, f)), np.asarray(getattr(ref, f)),
                                   err_msg=f)
    kids = np.asarray(got.lower_children)[:n]
    act, own = np.asarray(got.lower_action)[:n], np.asarray(got.lower_owner)[:n]
    vals = np.asarray(got.lower_values)[:n]
    live_x = np.asarray(pm.live_x)
    hits = unreach = 0
    for i in range(n):
        for l, c in enumerate(kids[i]):
            if c < 0:
                unreach += 1
                continue
            hits += 1
            assert own[c] == live_x[own[i], act[i], l]
            assert act[c] == act[i] or np.all(vals[c] >= blind[act[i], own[c]] - 1e-6)
    assert hits > 0 and unreach > 0


def test_compact_keeps_the_newest_points_of_each_owner_up_to_half_the_buffer_per_owner():
    """state.py:440 (`u_cap // (2 * X)` -> `// (3 * X)`): with no config cap that binds
    (owner_point_cap(3) = 4096 here), `compact` keeps each owner's newest u_cap // (2 X) points
    (64 // 6 = 10), plus those setting the bound at the start nodes. Reference: the host rule
    `prune.newest_points` on the same points (50 over 3 owners, ~17 each)."""
    from avr.pomdp.solver import compact
    from avr.pomdp.solver.prune import newest_points
    from test_batch_prune import fabricated
    pm, st, vec, pts = fabricated(0)
    assert np.bincount(pts[2]).min() > 10
    out = jax.jit(compact, static_argnums=1)(st, CFG)
    starts = (np.asarray(st.start_x), np.asarray(st.start_beliefs))
    pb, pv, po = newest_points(pts, 64 // 6, starts, np.asarray(st.corner))
    m = int(out.num_upper)
    assert m == len(pv) < len(pts[1])
    np.testing.assert_allclose(np.asarray(out.upper_beliefs)[:m], pb, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.upper_values)[:m], pv, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.upper_owner)[:m], po)


def test_fixed_capacity_is_the_least_power_of_two_holding_the_blind_vectors_and_two_rounds():
    """fixed.py:41 (`a_n * x_n + 2 * per_round` -> `- 2 * per_round`: a large A * X got a
    buffer too small for its blind vectors plus two rounds). Brute force over a grid, with
    A * X up to 2000 so that the blind vectors, not the 256 floor, set the size: N is the least
    power of two >= max(A X + 2 per_round, 4 per_round, 256), U = 2 N."""
    from avr.pomdp.solver import fixed_capacity
    big = 0
    for trials, depth in [(1, 1), (2, 8), (4, 16), (8, 40)]:
        cfg = SolverConfig(trials=trials, depth=depth)
        per = trials * depth
        for a_n, x_n in [(2, 1), (3, 7), (10, 25), (7, 71), (20, 25), (4, 500), (1, 2000)]:
            need = max(a_n * x_n + 2 * per, 4 * per, 256)
            n = 1
            while n < need:
                n *= 2
            assert fixed_capacity(cfg, a_n, x_n) == (n, 2 * n), (trials, depth, a_n, x_n)
            big += a_n * x_n + 2 * per > max(4 * per, 256)
    assert big >= 8


def test_solve_fixed_reports_an_overflow_that_a_later_compaction_cleared(monkeypatch):
    """fixed.py:80 (`over = over | st.overflow` removed: the flag was read only off the last
    state, and `compact` clears it). A stand-in for `step` drops an insertion in round 0 only
    (overflow set while the depth limit is still the first one) and inserts nothing later; the
    overflow makes round 1 compact (which clears the state's flag), so solve_fixed must still
    report it after 1, 2 and 3 rounds (and none after 0)."""
    from avr.pomdp.solver import fixed
    from avr.pomdp.solver.state import first_depth
    from avr.problems.classic import tiger
    pm = prepare(tiger())
    cfg = fixed.fixed_config(trials=2, depth=4, discount=0.95, y_n=2)
    first = int(first_depth(cfg))

    def stand_in(p, st, key, config):
        hit = st.depth_limit == first
        return st.replace(overflow=st.overflow | hit, depth_limit=st.depth_limit + 1), None
    monkeypatch.setattr(fixed, "step", stand_in)
    cap = fixed.fixed_capacity(cfg, 3, 1)
    run = jax.jit(lambda n: fixed.solve_fixed(pm, jax.random.key(0), cfg, steps=n, capacity=cap,
                                              bound_iters=50)[3])   # one program, n traced
    assert [bool(run(n)) for n in (0, 1, 2, 3)] == [False, True, True, True]


def _numpy_dedupe(x, beliefs, ok):
    """Keep an ok item unless an EARLIER ok item has the same x and (within 1e-7) belief."""
    out = np.array(ok, bool)
    for i in range(len(x)):
        for j in range(i):
            if ok[j] and x[j] == x[i] and np.max(np.abs(beliefs[j] - beliefs[i])) < 1e-7:
                out[i] = False
    return out


def test_dedupe_keeps_the_first_ok_copy_by_hand_and_against_a_numpy_loop():
    """insert.py:30 (`jnp.any(..., axis=1)` -> `axis=0`: an item was dropped when a LATER item
    repeated it, even one not being stored (a trial still going forward, a masked trial slot
    at the root), so that backup was lost). By hand, then 300 random batches with repeats."""
    from avr.pomdp.solver.insert import dedupe
    b = np.array([[0.5, 0.5]] * 3, np.float32)
    got = dedupe(np.array([0, 0, 1]), b, np.array([True, False, True]))
    assert np.asarray(got).tolist() == [True, False, True]
    got = dedupe(np.array([0, 0, 0]), b, np.array([True, True, True]))
    assert np.asarray(got).tolist() == [True, False, False]
    rng = np.random.default_rng(0)
    f = jax.jit(dedupe)
    for _ in range(300):
        n = 6
        x = rng.integers(0, 2, n)
        beliefs = np.eye(3, dtype=np.float32)[rng.integers(0, 2, n)]
        ok = rng.random(n) < 0.6
        assert np.asarray(f(x, beliefs, ok)).tolist() == _numpy_dedupe(x, beliefs, ok).tolist()


def test_insertions_refuse_beliefs_of_mass_at_most_1e_20_and_keep_the_rest_normalised():
    """insert.py:59 (`belief.sum(-1) > 1e-20` -> `>=`). The threshold is the code's rule for
    "no mass" (an empty point's sawtooth ratio is inf): a belief of mass exactly float32(1e-20)
    is refused, one of 2e-20 is stored normalised (1, 0) with its value, and a non-finite value
    is refused; the vectors' insertion has the same rule. This pins the boundary itself: the
    mutant differs from the original only at a mass of exactly 1e-20."""
    from avr.pomdp.solver.insert import insert_points, insert_vectors
    from avr.problems.classic import tiger
    st = init(prepare(tiger()), CFG, blind=np.zeros((3, 1, 2), np.float32),
              corner=np.zeros((1, 2), np.float32), capacity=(64, 64))    # no bounds to compile
    tiny = np.float32(1e-20)
    belief = np.array([[tiny, 0], [2 * tiny, 0], [0.25, 0.75]], np.float32)
    owner, ok = np.zeros(3, np.int32), np.ones(3, bool)
    out = insert_points(st, belief, np.array([1.0, 2.0, np.inf], np.float32), owner, ok)
    assert int(out.num_upper) == int(st.num_upper) + 1
    m = int(st.num_upper)
    np.testing.assert_array_equal(np.asarray(out.upper_beliefs)[m], [1.0, 0.0])
    assert float(np.asarray(out.upper_values)[m]) == 2.0
    n0 = int(st.num_lower)
    vec = np.ones((3, 2), np.float32)
    kids = np.zeros((3, st.lower_children.shape[1]), np.int32)
    out = insert_vectors(st, vec, belief, np.zeros(3, np.int32), owner, ok, kids)
    assert int(out.num_lower) == n0 + 2
    np.testing.assert_array_equal(np.asarray(out.lower_beliefs)[n0:n0 + 2], belief[1:])


def _two_state_model(discount):
    """Two states; action 0 swaps them and hears noise, action 1 mostly stays and hears the
    state with accuracy 0.8."""
    from avr.pomdp.model import make_pomdp
    t = np.zeros((2, 2, 2))
    t[0] = [[0, 1], [1, 0]]
    t[1] = [[0.9, 0.1], [0.1, 0.9]]
    z = np.full((2, 2, 2), 0.5)
    z[1] = [[0.8, 0.2], [0.2, 0.8]]
    r = np.array([[0.0, 1.0], [0.5, 0.2]])
    return make_pomdp(t, z, r, discount, np.array([0.5, 0.5])), t, z, r


def test_batched_bounds_converge_at_discount_0999_against_numpy():
    """setup.py:158 (`20.0 / (1.0 - gamma)` -> `20.0 * (1.0 - gamma)`: at most BOUND_MAX_ITERS
    = 5000 iterations, which at discount 0.999 leave the bounds ~0.7 % short of their fixed
    point: gamma^5000 = e^-5; float32 rounding alone leaves ~1e-4). Reference: each blind policy's value (I - g T_a)^-1 R_a and the
    fast informed bound iterated to convergence in float64 NumPy (Hauskrecht 2000)."""
    from avr.pomdp.bounds import batch_axes, prepare_batch
    from avr.pomdp.solver.setup import batched_bounds
    g = 0.999
    m, t, z, r = _two_state_model(g)
    momdps, _ = batch.reduce_batch([m, m], CFG)
    pm = prepare_batch(momdps)
    blind, corner = batched_bounds(pm, batch_axes(pm))
    exact = np.stack([np.linalg.solve(np.eye(2) - g * t[a], r[a]) for a in range(2)])
    q = np.full((2, 2), r.max() / (1 - g))
    for _ in range(40_000):        # FIB: Q(a,s) = R + g sum_o max_a' sum_s' T Z Q(a', s')
        tz = t[:, :, :, None] * z[:, None, :, :]                        # [A, S, S', O]
        q = r + g * np.max(np.einsum("astu,bt->asub", tz, q), -1).sum(-1)
    for v in range(2):
        np.testing.assert_allclose(np.asarray(blind)[v, :, 0], exact, rtol=5e-4)   # f32: ~1e-4 at 0.999
        np.testing.assert_allclose(np.asarray(corner)[v, 0], q.max(0), rtol=5e-4)


def test_setup_bounds_runs_qmdp_before_fib_only_past_the_size_threshold(monkeypatch):
    """setup.py:129 (FIB_QMDP_FIRST = 1 << 24 -> 0 << 24: every problem iterated QMDP before
    FIB, on small ones a wasted pass; the converged bound is the same). The order of the bound
    iterations `setup_bounds` asks for, recorded by a stand-in for `_bound`: blind then FIB on
    a small problem with several slots per (x', o) group; blind then QMDP on one whose groups are
    singletons (FIB = QMDP); blind, QMDP, FIB once A * |prob_obs| passes the threshold."""
    from avr.pomdp.solver import setup
    from avr.problems.rocksample import rocksample_momdp
    calls = []

    def stand_in(prepared, kind, q, deadline, max_iters):
        calls.append(kind)
        return q, True
    monkeypatch.setattr(setup, "_bound", stand_in)
    m, *_ = _two_state_model(0.9)
    pm = prepare(m)
    assert not pm.singleton_groups
    assert pm.prob_obs.size * pm.reward.shape[0] <= setup.FIB_QMDP_FIRST
    setup.setup_bounds(pm, time.perf_counter() + 60)
    assert calls == ["blind", "fib"]
    calls.clear()
    monkeypatch.setattr(setup, "FIB_QMDP_FIRST", pm.prob_obs.size * pm.reward.shape[0] - 1)
    setup.setup_bounds(pm, time.perf_counter() + 60)
    assert calls == ["blind", "qmdp", "fib"]
    calls.clear()
    pt = prepare(rocksample_momdp(2, 1))         # deterministic moves: singleton groups
    assert pt.singleton_groups
    setup.setup_bounds(pt, time.perf_counter() + 60)
    assert calls == ["blind", "qmdp"]


def test_trial_depth_keeps_the_trial_paths_within_64_mb_by_brute_force():
    """config.py:197 (`config.trials * y_n` -> `config.trials / y_n` in `_path_room`: with
    Y >= trials the 64 MB room was never applied, so a wide belief got paths of
    max_depth x B x Y floats). Brute force: the depth is the largest T <= min(horizon,
    max_depth) whose [T, B, Y] float32 paths fit in 64 MiB, but never below min_depth; the
    static path length likewise with the horizon left out."""
    import math
    from avr.pomdp.solver.config import path_length, trial_depth
    capped = 0
    for trials in (1, 4, 16):
        for y_n in (1, 3, 1000, 30_000, 200_000, 10 ** 6):
            for g in (0.5, 0.95, 0.999):
                cfg = SolverConfig(trials=trials)
                horizon = math.ceil(math.log(cfg.horizon_tail) / math.log(g))
                top = min(horizon, cfg.max_depth)
                fits = [t for t in range(1, top + 1) if 4 * t * trials * y_n <= 64 << 20]
                want = max(max(fits, default=0), cfg.min_depth)
                assert trial_depth(cfg, g, y_n) == want, (trials, y_n, g)
                capped += want < top
            fits = [t for t in range(1, cfg.max_depth + 1) if 4 * t * trials * y_n <= 64 << 20]
            assert path_length(cfg, y_n) == max(max(fits, default=0), cfg.min_depth)
    assert capped >= 6


@pytest.mark.slow
def test_padded_trial_slots_cap_points_when_the_unpadded_program_does():
    """batch.py:248 (`trials = config.trials if n_trials is None else n_trials` flipped: with
    n_trials given, as solve_batch always gives it, `drive`'s room tests counted the program's
    trial SLOTS instead of the active trials). tests/test_batch.py's trial-slots test with
    point_cap 8, which fires (one owner of a variant holds 14 points, 2 * 8 the limit) and
    compaction on (CAP cannot hold 12 rounds): 2 trials in 4 slots must give the 2-slot
    program's bounds, rounds, point counts and policies exactly; counting the slots capped the
    padded program earlier and moved an upper bound by 8e-4. Slow: two programs with the cap
    compile in ~100 s on CPU."""
    from avr.pomdp.solver.batch import solve_batch
    from test_batch import CAP, pomdp_variants
    models = pomdp_variants()
    cfg2 = SolverConfig(trials=2, depth=16)
    kw = dict(steps=12, capacity=CAP, point_cap=8)
    plain = solve_batch(models, cfg2, jax.random.key(3), **kw)
    padded = solve_batch(models, cfg2, jax.random.key(3), trial_slots=4, **kw)
    cnt = np.asarray(plain.state.upper_count)
    assert cnt.max() > 8                                  # the cap had work to do
    np.testing.assert_array_equal(plain.rounds, padded.rounds)
    np.testing.assert_array_equal(plain.lower, padded.lower)
    np.testing.assert_array_equal(plain.upper, padded.upper)
    np.testing.assert_array_equal(cnt, np.asarray(padded.state.upper_count))
    for a, b in zip(plain.alphas, padded.alphas):
        np.testing.assert_array_equal(np.asarray(a.values), np.asarray(b.values))
        np.testing.assert_array_equal(np.asarray(a.action), np.asarray(b.action))
