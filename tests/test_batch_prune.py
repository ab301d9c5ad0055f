"""In-graph pruning of `solve_batch` (avr.pomdp.solver.batch): `cap_points` and `narrow_vectors`.

References: prune.newest_points (the host rule `solve` uses for its point cap) and a NumPy
loop for the witness rule on fabricated states; exact value iteration (`test_solver.exact_vi`)
for the bounds of a pruned batch; `simulate` (its own rollout code) for the exported policy."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from avr.pomdp.solver import batch
from avr.pomdp.solver.batch import cap_points, narrow_vectors, solve_batch
from avr.pomdp.bounds import prepare
from avr.pomdp.model import make_momdp
from avr.pomdp.solver import SolverConfig, bounds_at_start, init, with_contents
from avr.pomdp.solver.prune import newest_points
from test_solver import exact_vi, momdp_as_pomdp, random_momdp, vi_error

CFG = SolverConfig(trials=4, depth=16)


def fabricated(seed=0, n=40, m=50, x_n=3, y_n=3, one_belief=False):
    """A solver state of a random MOMDP (X = 3, Y = 3) holding n random vectors and m random
    points with random owners, and the host arrays it was built from. one_belief: every vector
    was created at the uniform belief (then the points are the witnesses that matter)."""
    rng = np.random.default_rng(seed)
    model = random_momdp(seed, x=x_n, y=y_n)
    pm = prepare(model)
    st = init(pm, CFG, capacity=(64, 64))
    norm = lambda a: a / a.sum(-1, keepdims=True)
    vec = (rng.normal(size=(n, y_n)).astype(np.float32),
           norm(rng.random((n, y_n)) ** 2).astype(np.float32),
           rng.integers(0, 2, n).astype(np.int32), rng.integers(0, x_n, n).astype(np.int32))
    if one_belief:
        vec = (vec[0], np.full((n, y_n), 1.0 / y_n, np.float32)) + vec[2:]
    corner = np.asarray(st.corner, np.float64)
    pb = norm(rng.random((m, y_n)) ** 2 * (rng.random((m, y_n)) > 0.2) + 1e-3)
    po = rng.integers(0, x_n, m).astype(np.int32)
    pv = (np.sum(pb * corner[po], -1) - rng.random(m) * 3.0).astype(np.float32)   # below corner
    pts = (pb.astype(np.float32), pv, po)
    st = with_contents(st, vec, pts, (64, 64))
    return pm, st, vec, pts


def _index_lists(st):
    idx, cnt = np.asarray(st.lower_index), np.asarray(st.lower_count)
    return [idx[x, :cnt[x]].tolist() for x in range(len(cnt))]


def numpy_narrow(st, vec, pts, window, point_window):
    """Per owner: of its first `window` vectors (position order), those best at one of their own
    creation beliefs, the owner's newest `point_window` points or its start nodes; the rest of
    its list is kept as it is."""
    lv, lb, _, lo = vec
    pb, _, po = pts
    sx, sb = np.asarray(st.start_x), np.asarray(st.start_beliefs)
    out = []
    for x in range(np.asarray(st.corner).shape[0]):
        ids = np.nonzero(lo == x)[0]
        scanned, rest = ids[:window], ids[window:]
        wit = np.concatenate([lb[scanned], pb[po == x][-point_window:], sb[sx == x]], 0)
        keep = set()
        if len(scanned):
            keep = set(scanned[np.unique(np.argmax(wit @ lv[scanned].T, 1))].tolist())
        out.append(sorted(keep) + rest.tolist())
    return out


@pytest.mark.parametrize("seed,window,point_window,one_belief",
                         [(0, 64, 64, False), (1, 8, 5, False), (2, 4, 64, False),
                          (5, 64, 6, True)])
def test_narrow_vectors_matches_numpy_and_keeps_the_bounds_at_b0(seed, window, point_window,
                                                                 one_belief):
    pm, st, vec, pts = fabricated(seed, one_belief=one_belief)
    out = jax.jit(narrow_vectors, static_argnums=(1, 2))(st, window, point_window)
    want = numpy_narrow(st, vec, pts, window, point_window)
    assert _index_lists(out) == want
    assert sum(map(len, want)) < len(vec[3])             # something was taken off the lists
    # the buffer itself is untouched (the policy's children stay), only the lists shrink
    assert int(out.num_lower) == int(st.num_lower)
    np.testing.assert_array_equal(np.asarray(out.lower_values), np.asarray(st.lower_values))
    lo0, up0 = bounds_at_start(pm, st, CFG)
    lo1, up1 = bounds_at_start(pm, out, CFG)
    assert float(lo1) == pytest.approx(float(lo0), abs=1e-6)
    assert float(up1) == pytest.approx(float(up0), abs=1e-6)


@pytest.mark.parametrize("seed,per_owner", [(0, 4), (3, 10), (4, 1)])
def test_cap_points_matches_solvers_host_rule_and_keeps_the_bounds_at_b0(seed, per_owner):
    pm, st, vec, pts = fabricated(seed)
    out = jax.jit(cap_points, static_argnums=1)(st, per_owner)
    starts = (np.asarray(st.start_x), np.asarray(st.start_beliefs))
    pb, pv, po = newest_points(pts, per_owner, starts, np.asarray(st.corner))
    m = int(out.num_upper)
    assert m == len(pv) < len(pts[1])
    np.testing.assert_allclose(np.asarray(out.upper_beliefs)[:m], pb, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.upper_values)[:m], pv, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.upper_owner)[:m], po)
    np.testing.assert_array_equal(np.asarray(out.upper_count), np.bincount(po, minlength=3))
    lo0, up0 = bounds_at_start(pm, st, CFG)
    lo1, up1 = bounds_at_start(pm, out, CFG)
    assert float(lo1) == pytest.approx(float(lo0), abs=1e-6)
    assert float(up1) == pytest.approx(float(up0), abs=1e-5)


def momdp_variants():
    base = random_momdp(5)
    return [make_momdp(base.next_x, base.next_y, base.next_prob, base.observation,
                       np.asarray(base.reward) * sc + of, base.initial_x, base.initial_y, g)
            for sc, of, g in [(1.0, 0.0, 0.7), (0.5, -2.0, 0.65)]]


@pytest.fixture(scope="module")
def pruned():
    """Two MOMDP variants solved with tight caps (8 points, 8 scanned vectors per owner), so
    that both prunes run many times within the budget (default capacity: no compaction)."""
    models = momdp_variants()
    res = solve_batch(models, CFG, jax.random.key(1), steps=40, point_cap=8, vector_cap=8)
    return models, res


@pytest.mark.slow
def test_pruned_batch_brackets_exact_value_iteration(pruned):
    models, res = pruned
    st = res.state
    # the caps held and the prunes ran: vectors were taken off the lists (archived), and no
    # owner holds more points than 2 * point_cap
    assert np.all(np.asarray(st.lower_count).sum(-1) < np.asarray(st.num_lower))
    assert np.asarray(st.upper_count).max() <= 2 * 8
    for m, lo, up in zip(models, res.lower, res.upper):
        flat = momdp_as_pomdp(m)
        h = 25   # discount <= 0.7: vi_error ~ 0.7^25 max|R| / 0.3, within the tolerance
        exact = float(np.max(exact_vi(flat, h) @ np.asarray(flat.initial_belief)))
        err = vi_error(flat, h) + 1e-4
        assert lo <= exact + err and up >= exact - err, (lo, exact, up)
        assert up - lo < 0.05 * max(1.0, abs(exact))


def test_pruned_batch_policy_earns_its_lower_bound(pruned):
    """The exported vectors (children closed, archived ones included) are a policy whose
    simulated return reaches the batch's lower bound at b0."""
    from avr.pomdp.simulate import simulate
    models, res = pruned
    for k, (m, lo, al) in enumerate(zip(models, res.lower, res.alphas)):
        sim = simulate(m, al, jax.random.key(7 + k), episodes=20_000, horizon=100)
        assert sim["ci_high"] >= lo - 0.02, (sim, lo)


def test_caps_must_leave_room_for_a_trial_step():
    with pytest.raises(ValueError, match="point_cap"):
        solve_batch(momdp_variants(), CFG, steps=1, capacity=(256, 512), point_cap=3)
    with pytest.raises(ValueError, match="vector_cap"):
        solve_batch(momdp_variants(), CFG, steps=1, capacity=(256, 512), vector_cap=3)


@pytest.mark.parametrize("block_entries", [1 << 24, 64 * 5, 64 * 7])
def test_witness_keep_in_blocks_matches_numpy(block_entries, monkeypatch):
    """`compact`'s witness rule, scored a block of witnesses at a time (one block, blocks of 5
    and of 7 witnesses, the last one padded), keeps exactly the vectors that a NumPy loop finds
    best for their owner at a stored vector's creation belief, a point or a start node."""
    from avr.pomdp.solver import state as S
    monkeypatch.setattr(S, "WITNESS_BLOCK_ENTRIES", block_entries)
    pm, st, vec, pts = fabricated(3)
    got = np.asarray(jax.jit(S._witness_keep)(st))
    n = int(st.num_lower)
    lv, lb, lo = (np.asarray(a)[:n] for a in (st.lower_values, st.lower_beliefs, st.lower_owner))
    wit = np.concatenate([lb, pts[0], np.asarray(st.start_beliefs)], 0)
    wit_own = np.concatenate([lo, pts[2], np.asarray(st.start_x)], 0)
    want = np.zeros(len(got), bool)
    for b, x in zip(wit, wit_own):
        mine = np.nonzero(lo == x)[0]
        if len(mine):
            want[mine[np.argmax(lv[mine] @ b)]] = True
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < n                   # some vectors are kept, some are not
