"""Paper 1's evaluation and in-graph run (avr/vpr/evaluate.py, avr/vpr/program.py) against
independent references, for the survivors of their mutation run (docs/testing.md, issue 23)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avr.pomdp.model import AlphaVectors
from avr.vpr.evaluate import EpisodeDomain, Planner, pad_alphas, run_sweep, run_tests
from avr.vpr.mht import paper_action_costs
from avr.vpr.task import Costs, Grid, build_momdp

LENGTH, NUM_C, MAX_STEPS = 64, 3, 6


@functools.lru_cache(maxsize=None)
def _case():
    rng = np.random.default_rng(11)
    grid = Grid(LENGTH, 1)
    image_obs = rng.dirichlet(np.ones(NUM_C), size=(grid.num_points, NUM_C))
    model = build_momdp(grid, image_obs, Costs(), 0.95)
    pdv = rng.dirichlet(np.ones(NUM_C), size=(NUM_C, LENGTH)).astype(np.float32)
    domain = EpisodeDomain(obs=pdv.argmax(-1).astype(np.int32), log_pdv=np.log(pdv))
    return grid, image_obs.astype(np.float32), model, domain


def _random_policy(rng, n, num_points, num_actions):
    """Vectors of every owner x (values all negative, so a zero-valued padding row owned by a
    real x would win wherever it is read)."""
    return AlphaVectors(values=rng.uniform(-60.0, -5.0, (n, NUM_C)).astype(np.float32),
                        action=rng.integers(0, num_actions, n).astype(np.int32),
                        x=(np.arange(n) % num_points).astype(np.int32))


def test_pad_alphas_rows_are_owned_by_no_viewpoint():
    """pad_alphas keeps the vectors and adds rows of x = -1 (no owner: never read), value 0,
    action 0; more vectors than n is refused."""
    grid, _, model, _ = _case()
    policy = _random_policy(np.random.default_rng(3), 18, grid.num_points, model.num_actions)
    q = pad_alphas(policy, 24)
    assert q.values.shape == (24, NUM_C) and q.action.shape == q.x.shape == (24,)
    np.testing.assert_array_equal(q.values[:18], policy.values)
    np.testing.assert_array_equal(q.action[:18], policy.action)
    np.testing.assert_array_equal(q.x[:18], policy.x)
    assert (q.x[18:] == -1).all() and (q.values[18:] == 0).all() and (q.action[18:] == 0).all()
    with pytest.raises(ValueError, match="18 vectors > 12"):
        pad_alphas(policy, 12)


@pytest.mark.slow
def test_sweep_of_padded_planners_is_each_planner_alone():
    """run_sweep over M = 2 planners (policies of 18 and 11 vectors padded to 24 by pad_alphas,
    other costs, other hypotheses and keys) gives, test for test, what run_tests('proposed')
    gives each planner with its unpadded policy (two compiles of the proposed episode: slow)."""
    grid, image_obs, model, domain = _case()
    rng = np.random.default_rng(3)
    policies = [_random_policy(rng, n, grid.num_points, model.num_actions) for n in (18, 11)]
    costs = [paper_action_costs(5.0, 15.0), paper_action_costs(1.0, 40.0)]
    planners = [Planner(model=model, alphas=p, image_obs=image_obs, costs=np.asarray(c))
                for p, c in zip(policies, costs)]
    padded = [pad_alphas(p, 24) for p in policies]
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                           *[pl.replace(alphas=q) for pl, q in zip(planners, padded)])
    e = 10
    routes = rng.integers(0, NUM_C, e).astype(np.int32)
    starts = np.concatenate([[0.0, 63.0], rng.integers(0, LENGTH, e - 2)]).astype(np.float32)
    hyp = np.stack([np.clip(starts[:, None] + rng.uniform(-3, 3, (e, 2)), 0, LENGTH - 1)
                    for _ in range(2)]).astype(np.float32)                         # [M, E, H]
    keys = jnp.stack([jax.random.split(jax.random.PRNGKey(s), e) for s in (1, 2)])   # [M, E]
    got = jax.tree.map(np.asarray, run_sweep(stacked, domain, routes, starts, hyp, keys,
                                             route_length=LENGTH, cells=grid.cells,
                                             max_steps=MAX_STEPS))
    moved = 0
    for i, pl in enumerate(planners):
        alone, _ = run_tests(pl, domain, routes, starts, hyp[i], keys[i], method="proposed",
                             route_length=LENGTH, cells=grid.cells, max_steps=MAX_STEPS)
        for k, v in alone.items():
            np.testing.assert_array_equal(got[k][i], np.asarray(v), err_msg=f"{i} {k}")
        moved += int((np.asarray(alone["n_obs"]) > 1).sum())
    assert moved > 0                                   # the policies moved the robot somewhere


def test_zero_evidence_first_image_gives_the_uniform_belief():
    """An image whose symbol no class can produce at the start cell (O(o | x, c) = 0 for all c)
    leaves the belief uniform, 1 / C (not a division by zero); others are normalised."""
    grid, image_obs, model, domain = _case()
    obs = image_obs.copy()
    o0 = int(domain.obs[1, 0])
    obs[0, :, o0] = 0.0                                # start frame 0 is grid point 0
    dummy = AlphaVectors(values=np.zeros((1, NUM_C), np.float32), action=np.zeros(1, np.int32),
                         x=np.zeros(1, np.int32))
    planner = Planner(model=model, alphas=dummy, image_obs=obs,
                      costs=np.asarray(paper_action_costs(5.0, 15.0)))
    routes, starts = np.array([1, 1], np.int32), np.array([0.0, 40.0], np.float32)
    hyp = starts[:, None].astype(np.float32)
    _, trace = run_tests(planner, domain, routes, starts, hyp,
                         jax.random.split(jax.random.PRNGKey(0), 2), method="single",
                         route_length=LENGTH, cells=grid.cells, max_steps=MAX_STEPS)
    belief0 = np.asarray(trace["belief"])[:, 0]                                  # [E, C]
    np.testing.assert_allclose(belief0[0], np.full(NUM_C, 1.0 / NUM_C), rtol=1e-6)
    g = int(np.floor(40.0 * 8 / LENGTH + 0.5))
    want = obs[g, :, int(domain.obs[1, 40])]
    np.testing.assert_allclose(belief0[1], want / want.sum(), rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# avr/vpr/program.py (the in-graph run; configs of tests/test_run_pure.py)

def _vpr_arrays():
    from avr.vpr import run as R
    from test_run_pure import LENGTH as L, ROUTES, vpr_config
    pdv = {r: R.synthetic_pdv(ROUTES, L, 1.5, 1.0, s) for r, s in (("planner", 1), ("test", 2))}
    cfg = vpr_config(image_cost=5.0, move_cost=15.0)
    return cfg, R.prepare(cfg, pdv=pdv)


def test_static_key_ignores_the_leaves_and_sees_every_other_key():
    """static_key: equal for configs that differ only in LEAVES (costs, discount), different
    for a change of anything that sets shapes or programs (eval, mht, solver, task)."""
    from avr.vpr import program as P
    from test_run_pure import vpr_config
    base = vpr_config(image_cost=5.0, move_cost=15.0)
    same = [vpr_config(image_cost=1.0, move_cost=2.0, reward_correct=3.0, penalty_wrong=4.0),
            base.model_copy(update=dict(task=base.task.model_copy(update=dict(discount=0.5))))]
    for c in same:
        assert P.static_key(c) == P.static_key(base)
    other = [base.model_copy(update={sec: getattr(base, sec).model_copy(update={k: v})})
             for sec, k, v in (("eval", "seeds", 3), ("mht", "hypotheses", 2),
                               ("pure_solver", "steps", 9), ("task", "refine", 2))]
    keys = {P.static_key(c) for c in other}
    assert len(keys) == len(other) and P.static_key(base) not in keys
    assert isinstance(P.static_key(base), str)


def test_structure_is_built_once_per_structure_and_discount():
    """structure(): the same object for a config of other costs (the cost leaves are
    arguments of its programs, not constants), another for another discount or returns."""
    from avr.vpr import program as P
    from test_run_pure import vpr_config
    cfg, arrays = _vpr_arrays()
    st = P.structure(cfg, arrays)
    assert P.structure(vpr_config(image_cost=1.0, move_cost=2.0), arrays) is st
    assert P.structure(cfg, arrays, discount=0.8) is not st
    assert P.structure(cfg, arrays, returns=(4, 5)) is not st


def test_program_with_returns_maps_m_leaf_sets_to_m_metrics():
    """The batched program's output (traced by jax.eval_shape, nothing compiled): every metric
    of METRICS, plus return_mean / return_sem when `returns` is given, one per variant."""
    from avr.vpr import program as P
    cfg, arrays = _vpr_arrays()
    m = 3
    stacked = {k: jnp.full((m,), v, jnp.float32) for k, v in P.leaves_of(cfg).items()}
    keys = jax.random.split(jax.random.key(0), m)
    st = P.structure(cfg, arrays, returns=(4, 5))
    metrics, alphas = jax.eval_shape(st.batched, arrays, stacked, keys)
    assert set(metrics) == set(P.METRICS) | {"return_mean", "return_sem"}
    for k, v in metrics.items():
        assert v.shape == (m,), k
    assert alphas.values.shape[0] == m
