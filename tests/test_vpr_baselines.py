"""Paper 1 baselines: the paper's random, random_legal, random_matched; the step-capped MOMDP."""
import functools

import jax
import numpy as np
import pytest

from avr.pomdp.model import AlphaVectors
from avr.vpr.evaluate import EpisodeDomain, Planner, run_tests
from avr.vpr.mht import paper_action_costs
from avr.vpr.task import Costs, Grid, build_momdp, state_x

LENGTH, NUM_C, MAX_STEPS = 64, 3, 6
MOVES = [4, -4, 2, -2, 1, -1]                     # a1..a6 in L/8


@functools.lru_cache(maxsize=None)
def _setup(horizon=0):
    rng = np.random.default_rng(5)
    grid = Grid(LENGTH, 1)
    image_obs = rng.dirichlet(np.ones(NUM_C), size=(grid.num_points, NUM_C))
    model = build_momdp(grid, image_obs, Costs(), 0.95, horizon=horizon)
    pdv = rng.dirichlet(np.ones(NUM_C), size=(NUM_C, LENGTH)).astype(np.float32)
    domain = EpisodeDomain(obs=pdv.argmax(-1).astype(np.int32), log_pdv=np.log(pdv))
    dummy = AlphaVectors(values=np.zeros((1, NUM_C), np.float32), action=np.zeros(1, np.int32),
                         x=np.zeros(1, np.int32))
    planner = Planner(model=model, alphas=dummy, image_obs=image_obs.astype(np.float32),
                      costs=np.asarray(paper_action_costs(5.0, 15.0)), horizon=horizon)
    return grid, planner, domain


def _tests(n, seed=0):
    rng = np.random.default_rng(seed)
    routes = rng.integers(0, NUM_C, n).astype(np.int32)
    starts = rng.integers(0, LENGTH, n).astype(np.float32)
    hyp = np.clip(starts[:, None] + rng.uniform(-3, 3, (n, 2)), 0, LENGTH - 1).astype(np.float32)
    return routes, starts, hyp


def _expected_images(start: float) -> float:
    """Exact E[images] of the paper's random from `start`, by recursion over its 7 choices."""
    @functools.lru_cache(maxsize=None)
    def value(pos, t):                            # images still to come from here
        if t >= MAX_STEPS:
            return 0.0
        total = 0.0                               # a7: 0 more images
        for m in MOVES:
            dest = pos + m * LENGTH / 8
            if 0 <= dest <= LENGTH - 1:
                total += 1.0 + value(dest, t + 1)
            # else: the pick leaves the route and ends the episode (0 more images)
        return total / 7
    return 1.0 + value(float(start), 0)


def test_paper_random_ends_on_illegal_pick():
    grid, planner, domain = _setup()
    routes, starts, hyp = _tests(64)
    keys = jax.random.split(jax.random.PRNGKey(1), len(routes))
    res, tr = jax.tree.map(np.asarray, run_tests(planner, domain, routes, starts, hyp, keys, method="random",
                                                 route_length=LENGTH, cells=grid.cells, max_steps=MAX_STEPS))
    saw_illegal = 0
    for e in range(len(routes)):
        pos, n_obs, travel, ended = float(starts[e]), 1, 0.0, False
        for t, a in enumerate(tr["action"][e]):
            if a < 0:
                break
            if a == 6:
                break
            dest = pos + MOVES[a] * LENGTH / 8
            if not 0 <= dest <= LENGTH - 1:       # illegal pick: the episode ends here
                ended = True
                assert (tr["action"][e, t + 1:] == -1).all()
                break
            pos, n_obs, travel = dest, n_obs + 1, travel + abs(dest - pos)
        saw_illegal += ended
        assert res["illegal_end"][e] == ended
        assert res["n_obs"][e] == n_obs
        assert np.isclose(res["travel"][e], travel)
    assert saw_illegal > 0 and res["clamped"].sum() == 0


def test_paper_random_image_count_matches_exact_expectation():
    """Monte Carlo mean of the paper's random image count vs the exact recursion over a1..a7."""
    grid, planner, domain = _setup()
    starts = np.arange(0, LENGTH, 4).astype(np.float32)
    reps = 400
    starts_r = np.tile(starts, reps)
    routes = np.zeros(len(starts_r), np.int32)
    hyp = np.stack([starts_r, starts_r], 1)
    keys = jax.random.split(jax.random.PRNGKey(2), len(starts_r))
    res, _ = run_tests(planner, domain, routes, starts_r, hyp, keys, method="random",
                       route_length=LENGTH, cells=grid.cells, max_steps=MAX_STEPS)
    n = np.asarray(res["n_obs"]).astype(float)
    exact = np.mean([_expected_images(s) for s in starts])
    # 6,400 episodes, sd of a count ~0.8: standard error ~0.01; 5 standard errors.
    assert abs(n.mean() - exact) < 5 * n.std() / np.sqrt(n.size), (n.mean(), exact)
    # random_legal never stops on an illegal pick, so it takes more images
    res_l, _ = run_tests(planner, domain, routes, starts_r, hyp, keys, method="random_legal",
                         route_length=LENGTH, cells=grid.cells, max_steps=MAX_STEPS)
    assert np.asarray(res_l["n_obs"]).mean() > n.mean() + 0.3


def test_random_matched_takes_exactly_the_target_count():
    grid, planner, domain = _setup()
    routes, starts, hyp = _tests(70, seed=3)
    targets = np.tile(np.arange(1, MAX_STEPS + 2), 10).astype(np.int32)      # 1..7 images
    keys = jax.random.split(jax.random.PRNGKey(4), len(routes))
    res, tr = jax.tree.map(np.asarray, run_tests(planner, domain, routes, starts, hyp, keys, targets,
                                                 method="random_matched", route_length=LENGTH,
                                                 cells=grid.cells, max_steps=MAX_STEPS))
    np.testing.assert_array_equal(res["n_obs"], targets)
    for e in range(len(routes)):
        acts = tr["action"][e]
        moves = acts[(acts >= 0) & (acts < 6)]
        assert len(moves) == targets[e] - 1
        off = np.cumsum([MOVES[a] * LENGTH / 8 for a in moves])
        # every move is legal under every hypothesis
        assert ((hyp[e][None] + off[:, None] >= 0) & (hyp[e][None] + off[:, None] <= LENGTH - 1)).all()
    assert not res["illegal_end"].any()


def test_step_capped_momdp_layers():
    """task.horizon T: x = g + (G + 1) t; moves go one layer up; at t = T every move is forbidden."""
    horizon = 3
    grid = Grid(LENGTH, 1)
    rng = np.random.default_rng(0)
    obs = rng.dirichlet(np.ones(NUM_C), size=(grid.num_points, NUM_C))
    m = build_momdp(grid, obs, Costs(), 0.95, horizon=horizon)
    plain = build_momdp(grid, obs, Costs(), 0.95)
    assert m.num_x == grid.num_points * (horizon + 1) + 1
    nx = np.asarray(m.next_x)[..., 0]                                         # [A, X, Y]
    rw = np.asarray(m.reward)
    for g in range(grid.num_points):
        for t in range(horizon + 1):
            x = int(state_x(g, t, grid.num_points, horizon))
            for a in range(6):
                dest = g + MOVES[a]
                if 0 <= dest <= grid.cells and t < horizon:
                    assert (nx[a, x] == state_x(dest, t + 1, grid.num_points, horizon)).all()
                    np.testing.assert_allclose(rw[a, x], np.asarray(plain.reward)[a, g])
                    np.testing.assert_allclose(np.asarray(m.observation)[a, nx[a, x, 0], :, :NUM_C], obs[dest])
                else:
                    assert (nx[a, x] == x).all() and (rw[a, x] < -1000).all()
            assert (nx[6:, x] == m.num_x - 1).all()                           # answers end it
    with pytest.raises(ValueError, match="horizon"):
        build_momdp(grid, obs, Costs(), 0.95, horizon=-1)


def _reach_brute(k: int, r: int) -> bool:
    """Some k moves a1..a6 travel exactly r units of L/8 (enumeration of all 6^k sequences)."""
    import itertools
    return any(sum(abs(m) for m in seq) == r for seq in itertools.product(MOVES, repeat=k))


def test_travel_reach_table_against_enumeration():
    from avr.vpr.evaluate import travel_reach
    reach = travel_reach(4)
    for k in range(5):
        for r in range(reach.shape[1]):
            assert reach[k, r] == _reach_brute(k, r), (k, r)


def test_random_matched_meets_images_and_travel():
    """Targets (images, travel) that some move sequence meets: images always exact; travel exact
    wherever no sequence of that travel can reach a route end from any hypothesis (then every
    move is allowed at every step and the reachability rule cannot dead-end); without a travel
    target (images only) the travel differs from it on most of those tests."""
    from avr.vpr.evaluate import travel_reach
    grid, planner, domain = _setup()
    rng = np.random.default_rng(8)
    reach = travel_reach(MAX_STEPS)
    n = 240
    k = rng.integers(1, 4, n)                                     # moves
    r = np.array([rng.choice(np.nonzero(reach[kk])[0]) for kk in k])   # reachable travel (L/8)
    routes = rng.integers(0, NUM_C, n).astype(np.int32)
    starts = rng.uniform(0, LENGTH - 1, n).astype(np.float32)
    hyp = np.clip(starts[:, None] + rng.uniform(-2, 2, (n, 2)), 0, LENGTH - 1).astype(np.float32)
    targets = (k + 1).astype(np.int32)
    travel = (r * LENGTH / 8).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(9), n)
    run = lambda tt: jax.tree.map(np.asarray, run_tests(
        planner, domain, routes, starts, hyp, keys, targets, tt, method="random_matched",
        route_length=LENGTH, cells=grid.cells, max_steps=MAX_STEPS))[0]
    res, res_img = run(travel), run(None)
    np.testing.assert_array_equal(res["n_obs"], targets)
    np.testing.assert_array_equal(res_img["n_obs"], targets)
    free = ((hyp.min(1) - travel) >= 0) & ((hyp.max(1) + travel) <= LENGTH - 1)
    assert free.sum() >= 30, free.sum()
    np.testing.assert_allclose(res["travel"][free], travel[free], atol=1e-4)
    # on every test the travel is one that the images taken can reach
    got = np.round(res["travel"] / (LENGTH / 8)).astype(int)
    assert all(reach[kk, g] for kk, g in zip(k, got))
    assert np.mean(np.abs(res_img["travel"][free] - travel[free]) > 1e-4) > 0.5
