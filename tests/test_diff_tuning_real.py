"""Tuning on the papers' own data (experiments/diff_tuning_real.py): the objectives' values
against brute-force references, their gradients against central differences, and that paper 1's
calibration tuning never reads the run's (test) scenes."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avr.aor import diff as AD
from avr.pomdp import diff as D
from avr.problems import tiger
from avr.vpr import diff as VD
from avr.vpr.task import Costs, Grid

FD_EPS = 1e-6
FD_REL = 1e-5           # central differences of smooth float64 objectives at eps 1e-6
VALUE_ATOL = 1e-10      # float64 recursion against a NumPy loop over the same tree
HARD_T = 1e-4           # a softmax temperature far below the gaps between backed-up values


# ----------------------------------------------------------------------------------------------
# Paper 2: the tuning-instance score of the smoothed planner.

def tiny_aor(seed=0, num_v=3, num_h=4, num_o=3, num_i=2):
    """A fabricated task: seeded Pr(o | v, h), move costs, J_H, two instances' scans."""
    rng = np.random.default_rng(seed)
    obs = AD.synthetic_obs_prob(num_v, num_h, num_o, seed=seed, sharpness=3.0)
    pos = rng.normal(size=(num_v, 3))
    move = 0.05 + 0.5 * np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    hyp_class, hyp_yaw = np.array([0, 0, 1, 1]), np.array([0.0, np.pi, 0.0, np.pi / 2])
    from avr.aor import task
    decision = task.decision_cost(hyp_class, hyp_yaw, [2 * np.pi, np.pi], 4.0, 1.0)
    init = np.zeros(num_v)
    init[0::2] = 1.0
    pieces = AD.task_pieces(obs, move, decision, AD.wrong_class(hyp_class), 0.99,
                            initial_x=init / init.sum())
    test_obs = rng.integers(0, num_o, size=(num_i, num_v, 3))
    truth = AD.truth_of(test_obs, np.array([0, 1]), np.array([0.3, 1.2]), hyp_class, hyp_yaw,
                        np.array([2 * np.pi, np.pi]), 4.0, 1.0, num_o)
    j_m, j_e = jnp.asarray(rng.uniform(5, 20, num_v)), jnp.asarray(rng.uniform(500, 2000, num_v))
    return pieces, truth, j_m, j_e


def numpy_tuning_score(pieces, truth, j_m, j_e, lam, horizon, temperature, penalty):
    """tuning_score by recursion over one node at a time (NumPy float64)."""
    obs = np.asarray(pieces.obs_prob)
    dec, move = np.asarray(pieces.decision), np.asarray(pieces.move_cost)
    j_m, j_e = np.asarray(j_m), np.asarray(j_e)
    cost = lam[0] * j_m / j_m.mean() + lam[1] * j_e / j_e.mean()
    energy = j_e / j_e.mean()
    gamma = float(pieces.discount)
    num_v, num_h, num_o = obs.shape
    t_obs, t_loss = np.asarray(truth.obs), np.asarray(truth.loss)

    def soft(q):
        w = np.exp((q - q.max()) / temperature)
        return w / w.sum()

    def node(b, x, left, i):
        """(planner value, expected energy, expected loss) of belief b at x, `left` moves left."""
        q_dec = -dec @ b
        if left == 0:
            w = soft(q_dec)
            return w @ q_dec, 0.0, w @ t_loss[i]
        q, s_e, s_l = [], [], []
        for v in range(num_v):
            p = obs[v].T @ b                                                # [O]
            val = e = l = 0.0
            for o in range(num_o):
                child = b * obs[v, :, o] / p[o]
                cv, ce, cl = node(child, v, left - 1, i)
                val += p[o] * cv
                e += t_obs[i, v, o] * ce
                l += t_obs[i, v, o] * cl
            q.append(-(move[x, v] + cost[v]) + gamma * val)
            s_e.append(energy[v] + e)
            s_l.append(l)
        q = np.concatenate([q, q_dec])
        w = soft(q)
        return (w @ q, w[:num_v] @ np.array(s_e),
                w[:num_v] @ np.array(s_l) + w[num_v:] @ t_loss[i])

    init = np.asarray(pieces.initial_x)
    total_e = total_l = 0.0
    for i in range(t_obs.shape[0]):
        for x0 in range(num_v):
            if init[x0] == 0:
                continue
            prior = np.full(num_h, 1.0 / num_h)
            for o in range(num_o):
                b = prior * obs[x0, :, o]
                _, e, l = node(b / b.sum(), x0, horizon, i)
                total_e += init[x0] * t_obs[i, x0, o] * (energy[x0] + e)
                total_l += init[x0] * t_obs[i, x0, o] * l
    n = t_obs.shape[0]
    return (total_e + penalty * total_l) / n


@pytest.mark.parametrize("horizon", [0, 2])
def test_tuning_score_matches_a_numpy_walk_of_its_tree(horizon):
    with jax.enable_x64(True):
        pieces, truth, j_m, j_e = tiny_aor()
        lam = np.array([0.07, 0.4])
        got = AD.tuning_score(pieces, truth, j_m, j_e, jnp.asarray(lam), horizon=horizon,
                              temperature=0.05, penalty=3.0)
        want = numpy_tuning_score(pieces, truth, j_m, j_e, lam, horizon, 0.05, 3.0)
        assert abs(float(got.objective) - want) <= VALUE_ATOL * max(1.0, abs(want))


def test_tuning_score_gradient_matches_central_differences():
    with jax.enable_x64(True):
        pieces, truth, j_m, j_e = tiny_aor(seed=3)
        f = jax.jit(lambda lam: AD.tuning_score(pieces, truth, j_m, j_e, lam, horizon=2,
                                                temperature=0.05, penalty=3.0).objective)
        lam = jnp.array([0.05, 0.3])
        g = np.asarray(jax.grad(f)(lam))
        assert np.all(np.abs(g) > 1e-6), g          # a slope in both, so the check means something
        for k in range(2):
            e = jnp.zeros(2).at[k].set(FD_EPS)
            fd = float(f(lam + e) - f(lam - e)) / (2 * FD_EPS)
            assert abs(g[k] - fd) <= FD_REL * abs(fd), (k, g[k], fd)


def test_truth_of_counts_scans_and_scores_the_true_yaw():
    hyp_class, hyp_yaw = np.array([0, 0, 1, 1]), np.array([0.0, np.pi, 0.0, np.pi / 2])
    with jax.enable_x64(True):
        tr = AD.truth_of(np.array([[[0, 0, 2]], [[1, 1, 1]]]), np.array([0, 1]),
                         np.array([0.25, np.pi - 0.1]), hyp_class, hyp_yaw,
                         np.array([2 * np.pi, np.pi]), 4.0, 1.0, 3)
    np.testing.assert_allclose(tr.obs[0, 0], [2 / 3, 0, 1 / 3])
    np.testing.assert_allclose(tr.obs[1, 0], [0, 1, 0])
    # class 0 (no symmetry), truth 0.25 rad: guesses 0 and pi are 0.25 and pi - 0.25 away
    np.testing.assert_allclose(tr.loss[0], [0.25, np.pi - 0.25, 4.0, 4.0], atol=1e-12)
    # class 1 (period pi), truth pi - 0.1: guess 0 is 0.1 away (mod pi), guess pi/2 is pi/2 - 0.1
    np.testing.assert_allclose(tr.loss[1], [4.0, 4.0, 0.1, np.pi / 2 - 0.1], atol=1e-12)
    np.testing.assert_array_equal(tr.wrong, [[0, 0, 1, 1], [1, 1, 0, 0]])


# ----------------------------------------------------------------------------------------------
# Paper 1: the smoothed point-based planner (avr.pomdp.diff.smoothed_backup_score).

def test_smoothed_backup_score_tends_to_the_backup_bound_as_temperature_falls():
    """At a temperature far below every gap the softmaxes are the arg-maxes: the score of the
    plan under its own reward is backup_lower_bound's value (an independent implementation)."""
    with jax.enable_x64(True):
        t = tiger()
        p = D.params_of(t, jnp.float64)
        p = p.replace(reward=p.reward + 0.1 * jnp.asarray(
            np.random.default_rng(0).normal(size=p.reward.shape)))
        model = D.model_of(p, t)
        beliefs = jnp.asarray(D.reachable_beliefs(model, 2))
        want = float(D.backup_lower_bound(model, beliefs, rounds=4).value)
        dm = D.dense_model(model)
        got = float(D.smoothed_backup_score(dm, dm.reward, beliefs, rounds=4, temperature=HARD_T))
        assert abs(got - want) <= 1e-6 * abs(want), (got, want)


def synthetic_route_pieces():
    grid = Grid(route_length=225, refine=1)
    from avr.problems.routes import route_image_model
    image = route_image_model(2, grid.num_points, 3, seed=0, sharpness=3.0)
    return VD.cost_pieces(grid, image, Costs(), 0.95)


def test_cost_pieces_are_the_builder_at_other_costs():
    """The reward is affine in (C_b, C_l): base + C_b d_image + C_l d_move equals a build at
    (C_b, C_l) = (3, 7)."""
    from avr.vpr.task import build_momdp
    pieces = synthetic_route_pieces()
    grid = Grid(route_length=225, refine=1)
    from avr.problems.routes import route_image_model
    image = route_image_model(2, grid.num_points, 3, seed=0, sharpness=3.0)
    want = np.asarray(build_momdp(grid, image, Costs(image_cost=3.0, move_cost=7.0), 0.95).reward,
                      np.float64).reshape(pieces.base.shape)
    np.testing.assert_allclose(np.asarray(VD.reward_at(pieces, np.array([3.0, 7.0]))), want,
                               atol=1e-12)


def test_route_objective_gradient_matches_central_differences():
    with jax.enable_x64(True):
        objective, _ = VD.smoothed_objective(synthetic_route_pieces(), rounds=2, max_points=8)
        f = jax.jit(objective)
        c = jnp.array([5.0, 15.0])
        g = np.asarray(jax.jit(jax.grad(objective))(c))
        assert np.all(np.abs(g) > 1e-6), g
        for k in range(2):
            e = jnp.zeros(2).at[k].set(FD_EPS)
            fd = float(f(c + e) - f(c - e)) / (2 * FD_EPS)
            assert abs(g[k] - fd) <= FD_REL * abs(fd), (k, g[k], fd)


# ----------------------------------------------------------------------------------------------
# Paper 1: the calibration tuning reads the calibration instance only.

def test_calibration_tuning_never_reads_the_test_scenes(tmp_path):
    """experiments.diff_tuning_real builds paper 1's instances through the perception stage; a
    stand-in refuses the run's scene seed, so this fails if any config of the run's scenes (the
    test split) reaches perception."""
    from avr.vpr.pipeline import load_config, synthetic_pdv
    from experiments import diff_tuning_real as R
    cfg = load_config("configs/vpr_small.yaml", [f"cache_dir={tmp_path}"])
    seen = []

    class Fake:
        def __init__(self, cal):
            sc = cal.scene
            p = synthetic_pdv(sc.num_routes, sc.route_length, 3.0, 1.0, seed=cal.seed)
            self.pdv = {r: p for r in ("classifier", "planner", "test")}
            self.accuracy = {r: 0.0 for r in self.pdv}
            self.key = "fake"

    def stand_in(cal, workspace, **_):
        if cal.seed == cfg.seed:
            raise AssertionError(f"perception asked for the run's scenes (seed {cfg.seed})")
        seen.append((cal.seed, workspace, cal.scene.difficulty))
        return Fake(cal)

    out = R.vpr_instances(cfg, workspaces=[0, 1], perception=stand_in)
    assert [s[0] for s in seen] == [cfg.calibration.scene_seed] * 2
    assert [s[2] for s in seen] == [cfg.scene.difficulty_by_workspace[w] for w in (0, 1)]
    assert [o["scene_seed"] for o in out] == [cfg.calibration.scene_seed] * 2


def test_calibration_arrays_refuse_the_run_seed():
    from avr.vpr.pipeline import load_config
    cfg = load_config("configs/vpr_small.yaml", ["calibration.scene_seed=0"])
    with pytest.raises(ValueError, match="scene_seed"):
        VD.calibration_arrays(cfg, 0, perception=lambda *a, **k: pytest.fail("perception called"))
