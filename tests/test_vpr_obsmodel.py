"""Paper 1 observation model from PDVs, PDV-product scoring, and the belief recursion of an episode."""
import jax
import numpy as np
import pytest

from avr.pomdp.model import AlphaVectors
from avr.vpr import obsmodel
from avr.vpr.evaluate import Planner, EpisodeDomain, run_tests
from avr.vpr.mht import paper_action_costs
from avr.vpr.obsmodel import ObsConfig
from avr.vpr.task import Costs, Grid, build_momdp


def test_discretise_hand_made():
    cfg = ObsConfig(kind="top1_conf", edges=(0.6, 0.9))
    pdv = np.array([[0.7, 0.1, 0.1, 0.1], [0.1, 0.3, 0.5, 0.1], [0.0, 0.0, 0.05, 0.95]])
    assert obsmodel.discretise(cfg, pdv).tolist() == [0 * 3 + 1, 2 * 3 + 0, 3 * 3 + 2]
    assert obsmodel.discretise(ObsConfig(kind="top1"), pdv).tolist() == [0, 2, 3]
    assert obsmodel.num_observations(cfg, 4) == 12
    with pytest.raises(ValueError, match="obs.kind"):
        ObsConfig(kind="bogus")


def test_observation_model_counts_and_smoothing():
    rng = np.random.default_rng(1)
    num_c, length, cells = 3, 40, 4
    pdv = rng.dirichlet(np.ones(num_c) * 0.5, size=(num_c, length))
    cfg0 = ObsConfig(kind="top1", prior_weight=0.0)
    model = obsmodel.estimate_observation_model(cfg0, pdv, cells)
    # reference: loop over frames, nearest grid point at spacing L / G
    ref = np.zeros((cells + 1, num_c, num_c))
    for c in range(num_c):
        for f in range(length):
            g = int(np.floor(f * cells / length + 0.5))
            ref[g, c, int(np.argmax(pdv[c, f]))] += 1
    ref /= ref.sum(-1, keepdims=True)
    np.testing.assert_allclose(model, ref)
    smooth = obsmodel.estimate_observation_model(ObsConfig(kind="top1_conf"), pdv, cells)
    assert smooth.shape == (cells + 1, num_c, 3 * num_c)
    np.testing.assert_allclose(smooth.sum(-1), 1.0)
    assert (smooth > 0).all()                      # no observation is impossible


def test_pdv_mean_rows_are_mean_pdvs():
    """obs.kind pdv_mean: O(o = k | x, c) is the mean PDV mass on k of the frames nearest x."""
    rng = np.random.default_rng(4)
    num_c, length, cells = 4, 50, 8
    pdv = rng.dirichlet(np.ones(num_c) * 0.7, size=(num_c, length))
    model = obsmodel.estimate_observation_model(ObsConfig(kind="pdv_mean", prior_weight=0.0), pdv, cells)
    ref = np.zeros((cells + 1, num_c, num_c))
    n = np.zeros((cells + 1, num_c))
    for c in range(num_c):
        for f in range(length):
            g = int(np.floor(f * cells / length + 0.5))
            for k in range(num_c):
                ref[g, c, k] += pdv[c, f, k]
            n[g, c] += 1
    np.testing.assert_allclose(model, ref / n[..., None], rtol=1e-12)
    # With pseudo-frames the rows move towards the route's mean PDV, by w / (n + w).
    w = 3.0
    smooth = obsmodel.estimate_observation_model(ObsConfig(kind="pdv_mean", prior_weight=w), pdv, cells)
    route_mean = pdv.mean(1)                                            # [C, K]
    want = (ref + w * route_mean[None]) / (n[..., None] + w)
    np.testing.assert_allclose(smooth, want, rtol=1e-12)
    # Test-time symbol is the argmax class.
    assert obsmodel.num_observations(ObsConfig(kind="pdv_mean"), num_c) == num_c
    np.testing.assert_array_equal(obsmodel.discretise(ObsConfig(kind="pdv_mean"), pdv), pdv.argmax(-1))


def test_score_is_log_of_pdv_product():
    pdvs = np.array([[0.5, 0.3, 0.2], [0.1, 0.6, 0.3], [0.2, 0.5, 0.3]])
    np.testing.assert_allclose(obsmodel.score_log(pdvs), np.log(pdvs.prod(0)))
    assert obsmodel.answer(obsmodel.score_log(pdvs)) == 1


def test_episode_belief_and_score_match_numpy():
    """random_legal episodes: belief = Bayes recursion with O(o | x, c); score = PDV product."""
    rng = np.random.default_rng(2)
    num_c, length, o_n = 3, 64, 3
    grid = Grid(length, 1)
    image_obs = rng.dirichlet(np.ones(o_n), size=(grid.num_points, num_c))
    model = build_momdp(grid, image_obs, Costs(), 0.95)
    pdv = rng.dirichlet(np.ones(num_c), size=(num_c, length)).astype(np.float32)
    obs = pdv.argmax(-1).astype(np.int32)
    domain = EpisodeDomain(obs=obs, log_pdv=np.log(pdv))
    dummy = AlphaVectors(values=np.zeros((1, num_c), np.float32), action=np.zeros(1, np.int32),
                         x=np.zeros(1, np.int32))
    planner = Planner(model=model, alphas=dummy, image_obs=image_obs.astype(np.float32),
                      costs=np.asarray(paper_action_costs(5.0, 15.0)))
    routes = np.array([0, 1, 2, 1], np.int32)
    starts = np.array([0.0, 20.0, 40.0, 63.0], np.float32)
    hyp = np.stack([starts, np.clip(starts + 3, 0, length - 1)], 1)        # H = 2
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    res, tr = run_tests(planner, domain, routes, starts, hyp, keys, method="random_legal",
                        route_length=length, cells=grid.cells, max_steps=6)
    res, tr = jax.tree.map(np.asarray, (res, tr))
    for e in range(4):
        acts = tr["action"][e]
        n_moves = int(((acts >= 0) & (acts < 6)).sum())
        assert res["n_obs"][e] == 1 + n_moves
        pos = starts[e]
        b = np.array([image_obs[int(np.floor(h * 8 / length + 0.5)), :, obs[routes[e], int(starts[e])]]
                      for h in hyp[e]])
        b /= b.sum(1, keepdims=True)
        score = np.log(pdv[routes[e], int(pos)]).astype(np.float64)
        travel = 0.0
        for t, a in enumerate(acts):
            np.testing.assert_allclose(tr["belief"][e, t], b.mean(0), rtol=1e-4, atol=1e-6)
            if a < 0 or a == 6:
                break
            d = [4, -4, 2, -2, 1, -1][a] * length / 8
            pos, travel = pos + d, travel + abs(d)
            assert 0 <= pos <= length - 1
            o = obs[routes[e], int(np.floor(pos + 1e-4))]
            g = [int(np.floor((h + pos - starts[e]) * 8 / length + 0.5)) for h in hyp[e]]
            b = b * np.array([image_obs[gi, :, o] for gi in g])
            b /= b.sum(1, keepdims=True)
            score += np.log(pdv[routes[e], int(np.floor(pos + 1e-4))])
        assert np.isclose(res["travel"][e], travel)
        assert res["answer"][e] == np.argmax(score)
    # "single" takes exactly one image and never moves
    res1, _ = run_tests(planner, domain, routes, starts, hyp, keys, method="single",
                        route_length=length, cells=grid.cells, max_steps=6)
    assert (np.asarray(res1["n_obs"]) == 1).all() and (np.asarray(res1["travel"]) == 0).all()
    assert (np.asarray(res1["answer"]) == pdv[routes, starts.astype(int)].argmax(-1)).all()
