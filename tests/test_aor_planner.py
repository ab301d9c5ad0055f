"""Paper 2's planning half: cost terms, observation model, greedy IG, the MOMDP planner, episodes."""
import functools
import types
import itertools

import numpy as np
import pytest

from avr.aor import obsmodel, task

# Float32 kernels vs float64 references: beliefs and entropies agree to ~1e-6; 1e-5 leaves room.
F32_TOL = 1e-5


# ---------------------------------------------------------------------------------------------
# Cost terms.

def _rotation_angle(yaw_a, yaw_b):
    """Angle of R_z(a)^T R_z(b) from its trace, an independent route to eq. 3."""
    def rz(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    r = rz(yaw_a).T @ rz(yaw_b)
    return np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))


def test_quaternion_distance_hand_values():
    deg = np.radians
    cases = [(0, 0, 0.0), (0, 90, np.pi / 2), (0, 180, np.pi), (30, 330, np.pi / 3),
             (270, 0, np.pi / 2), (350, 10, deg(20))]
    for a, b, expected in cases:
        k = task.quaternion_distance(task.yaw_quaternion(deg(a)), task.yaw_quaternion(deg(b)))
        assert k == pytest.approx(expected, abs=1e-9), (a, b)
        assert k == pytest.approx(_rotation_angle(deg(a), deg(b)), abs=1e-7)
    # q and -q are one rotation: |<p, p_hat>| makes the distance 0.
    q = task.yaw_quaternion(deg(40))
    assert task.quaternion_distance(q, -q) == pytest.approx(0.0, abs=1e-7)


def test_decision_cost_matrix():
    # classes: 0 = mug (asymmetric), 1 = bottle (symmetric); hypotheses mug@0, mug@90, mug@180, bottle
    hyp_class = np.array([0, 0, 0, 1])
    hyp_yaw = np.radians([0, 90, 180, 0])
    j = task.decision_cost(hyp_class, hyp_yaw, yaw_period=[2 * np.pi, None], wrong_class_cost=5.0,
                           orientation_weight=1.0)
    expected = np.array([
        [0, np.pi / 2, np.pi, 5],
        [np.pi / 2, 0, np.pi / 2, 5],
        [np.pi, np.pi / 2, 0, 5],
        [5, 5, 5, 0]])
    np.testing.assert_allclose(j, expected, atol=1e-9)
    # A symmetric class has no orientation cost even between different yaw labels.
    j2 = task.decision_cost([1, 1], np.radians([0, 90]), [2 * np.pi, None], 5.0)
    np.testing.assert_allclose(j2, 0.0, atol=1e-12)
    # 2-fold symmetry (a box, period pi): 0 vs 150 degrees is 30 degrees away from 180 == 0.
    j3 = task.decision_cost([0, 0, 0], np.radians([0, 150, 90]), [np.pi], 5.0)
    np.testing.assert_allclose(j3[0], [0, np.pi / 6, np.pi / 2], atol=1e-9)
    with pytest.raises(ValueError, match="wrong_class"):
        task.decision_cost(hyp_class, hyp_yaw, [2 * np.pi, None], wrong_class_cost=3.0)


# ---------------------------------------------------------------------------------------------
# Observation model.

def test_laplace_rows_and_counts():
    counts = np.array([[[8, 2, 0], [1, 1, 8]],
                       [[0, 0, 10], [5, 5, 0]]])          # [V=2, H=2, O=3]
    p = obsmodel.laplace_confusion(counts, alpha=1.0)
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-12)
    # (n + 1) / (10 + 3), by hand
    np.testing.assert_allclose(p[0, 0], [9 / 13, 3 / 13, 1 / 13])
    np.testing.assert_allclose(p[1, 1], [6 / 13, 6 / 13, 1 / 13])
    np.testing.assert_allclose(obsmodel.laplace_confusion(counts, 0.5)[1, 0],
                               [0.5 / 11.5, 0.5 / 11.5, 10.5 / 11.5])
    with pytest.raises(ValueError, match="laplace"):
        obsmodel.laplace_confusion(counts, 0.0)


def test_count_observations_matches_loop():
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 5, size=(3, 4, 7))              # [V, F, N]
    f2p = np.array([0, 0, 1, 2])                          # two full hypotheses merged
    counts = obsmodel.count_observations(ids, f2p, 3, 5)
    ref = np.zeros((3, 3, 5), int)
    for v, f, n in itertools.product(range(3), range(4), range(7)):
        ref[v, f2p[f], ids[v, f, n]] += 1
    np.testing.assert_array_equal(counts, ref)
    assert counts.sum() == ids.size


def test_observation_ids_and_hypotheses():
    two_pi = 2 * np.pi
    lay = obsmodel.observation_layout([two_pi, None, two_pi, np.pi], yaw_bins=4)
    # mug: ids 0-3, bottle: 4, third: 5-8, box (period pi): 9-10, missed: 11
    assert lay.num_observations == 4 + 1 + 4 + 2 + 1 and lay.missed == 11
    ids = obsmodel.observation_id(lay, [0, 0, 0, 1, 2, -1, 0, 3, 3, 3],
                                  np.radians([0, 44, 46, 123, 350, 0, 271, 10, 190, 100]))
    np.testing.assert_array_equal(ids, [0, 0, 1, 4, 5, 11, 3, 9, 9, 10])
    hs = obsmodel.planner_hypotheses([0, 0, 1, 1, 2, 2, 2], np.radians([0, 90, 0, 90, 0, 90, 180]),
                                     [two_pi, None, np.pi], ("mug", "bottle", "box"))
    assert hs.names == ("mug@0", "mug@90", "bottle", "box@0", "box@90")
    np.testing.assert_array_equal(hs.full_to_planner, [0, 1, 2, 2, 3, 4, 3])


# ---------------------------------------------------------------------------------------------
# Greedy information gain against a brute-force NumPy expectation.

def _entropy_np(p):
    p = np.asarray(p, np.float64)
    return -sum(x * np.log(x) for x in p if x > 0)


def test_greedy_information_gain_brute_force():
    import jax.numpy as jnp
    from avr.aor import baselines
    rng = np.random.default_rng(1)
    obs_prob = rng.dirichlet(np.ones(4), size=(3, 5))     # [V, H, O]
    belief = rng.dirichlet(np.ones(5))
    ig = np.asarray(baselines.expected_information_gain(jnp.asarray(obs_prob, jnp.float32),
                                                        jnp.asarray(belief, jnp.float32)))
    for v in range(3):
        expected_h = 0.0
        for o in range(4):
            joint = [belief[h] * obs_prob[v, h, o] for h in range(5)]
            p_o = sum(joint)
            expected_h += p_o * _entropy_np([j / p_o for j in joint])
        assert ig[v] == pytest.approx(_entropy_np(belief) - expected_h, abs=F32_TOL)
    # The greedy rule: best positive score, else stop (action V).
    params = baselines.GreedyParams(obs_prob=jnp.asarray(obs_prob, jnp.float32),
                                    move_cost=jnp.zeros((3, 3)), beta=1.0)
    assert int(baselines.greedy_choose(params, 0, jnp.asarray(belief), None, 1)) == int(np.argmax(ig))
    params = params.replace(move_cost=jnp.full((3, 3), 10.0))
    assert int(baselines.greedy_choose(params, 0, jnp.asarray(belief), None, 1)) == 3


# ---------------------------------------------------------------------------------------------
# The planner on a hand-checkable instance, against brute-force expectimax.

# Instance: 2 hypotheses (two symmetric classes), 3 viewpoints. v0 is useless (50/50), v1 is
# (almost) perfectly informative, v2 says the truth 80 % of the time. Deciding blind costs
# K*/2 = 1; going to v1 costs 0.1 and leaves ~0 error; v2 costs 0.1 per scan and leaves 20 %.
TINY_OBS = np.array([[[0.5, 0.5], [0.5, 0.5]],
                     [[0.999, 0.001], [0.001, 0.999]],
                     [[0.8, 0.2], [0.2, 0.8]]])           # [V=3, H=2, O=2]
TINY_MOVE = np.full((3, 3), 0.1)
TINY_DECISION = np.array([[0.0, 2.0], [2.0, 0.0]])
TINY_DISCOUNT = 0.99
# The solve stops once upper - lower <= TINY_PRECISION, or after TINY_ROUNDS rounds (rounds, not
# seconds, as avr.aor.planning solves the experiment: the test does not depend on the load).
# With the expensive v1 the batched driver's bounds stalled at a gap of 0.0098 (the same after 64
# and 256 rounds, 23 Dec; 0.00014 since the absorbing rows are solved, 25 Dec); TINY_GAP bounds
# what is accepted.
TINY_ROUNDS = 64
TINY_PRECISION = 5e-3
TINY_GAP = 0.02
# The solver's policy must match a depth-limited expectimax; 6 steps is beyond any optimal
# episode here (each scan costs >= 0.1 and the error to remove is at most 1).
EXPECTIMAX_DEPTH = 6


def _expectimax(obs, move, view, decision, discount, x, b, depth, leaf_upper=False):
    """Exact finite-depth optimal (value, action) by enumeration; actions as in avr.aor.task.

    The episode must decide by `depth` scans: a lower bound on the optimal value (it rises with
    depth where more scans pay: the expensive-v1 case gives -0.496, -0.433, -0.413, -0.407 at
    depths 2, 3, 5, 7). leaf_upper: at the depth limit the hypothesis is revealed for free
    instead (every reward is <= 0, so no continuation beats deciding with perfect information):
    an upper bound on the optimal value."""
    nv = obs.shape[0]
    q = [-(move[x, v] + view[v]) for v in range(nv)] if depth > 0 else []
    if depth > 0:
        for v in range(nv):
            for o in range(obs.shape[2]):
                joint = b * obs[v, :, o]
                p = joint.sum()
                if p > 1e-12:
                    q[v] += discount * p * _expectimax(obs, move, view, decision, discount, v,
                                                       joint / p, depth - 1, leaf_upper)[0]
    elif leaf_upper:
        q = [float(b @ np.max(-decision, axis=0))]
    q += list(-(decision @ b))
    a = int(np.argmax(q))
    return q[a], a


def _tiny_policy(view_cost):
    return _tiny_policy_cached(tuple(float(c) for c in view_cost))


@functools.lru_cache(maxsize=None)   # one solve per view-cost vector across tests
def _tiny_policy_cached(view_cost):
    from avr.aor import planner
    view_cost = np.array(view_cost)
    model = task.build_momdp(TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION, TINY_DISCOUNT,
                             initial_x=[1.0, 0.0, 0.0])
    import jax
    from avr.pomdp import solve_batch
    res = solve_batch([model], key=jax.random.key(0), steps=TINY_ROUNDS, precision=TINY_PRECISION)
    result = types.SimpleNamespace(alphas=res.alphas[0], lower=float(res.lower[0]),
                                   upper=float(res.upper[0]), rounds=int(res.rounds[0]))
    assert result.upper - result.lower <= TINY_GAP, result
    return model, result, planner.make_alpha_policy(result.alphas, TINY_OBS, TINY_MOVE, view_cost,
                                                    TINY_DECISION, TINY_DISCOUNT)


@pytest.mark.parametrize("expensive_v1", [False, True])
def test_planner_tiny_instance(expensive_v1):
    import jax.numpy as jnp
    from avr.aor import planner
    view_cost = np.array([0.0, 100.0 if expensive_v1 else 0.0, 0.0])
    model, result, policy = _tiny_policy(view_cost)
    uniform = np.array([0.5, 0.5])
    value, action = _expectimax(TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION, TINY_DISCOUNT, 0,
                                uniform, EXPECTIMAX_DEPTH)
    assert action == (2 if expensive_v1 else 1)           # the hand-derived answer
    assert int(planner.alpha_action(policy, 0, jnp.asarray(uniform))) == action
    # The solver's bounds bracket the optimum, which lies between the depth-limited expectimax
    # (decide by the depth: below) and the same with the hypothesis revealed at the depth (above).
    ceiling, _ = _expectimax(TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION, TINY_DISCOUNT, 0,
                             uniform, EXPECTIMAX_DEPTH, leaf_upper=True)
    assert value <= ceiling + 1e-12
    assert result.lower <= ceiling + 1e-3 and result.upper >= value - 1e-3
    if not expensive_v1:
        # Moved to v1 and saw o = 0 (hypothesis 0): now it stops, deciding hypothesis 0 (action V + 0).
        post = TINY_OBS[1, :, 0] * uniform
        post /= post.sum()
        assert int(planner.alpha_action(policy, 1, jnp.asarray(post))) == 3 + 0
    else:
        # Along the v2 route every decision matches expectimax.
        b = uniform
        for o in (0, 0, 1):
            b = TINY_OBS[2, :, o] * b
            b /= b.sum()
            _, a_ref = _expectimax(TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION, TINY_DISCOUNT,
                                   2, b, EXPECTIMAX_DEPTH)
            assert int(planner.alpha_action(policy, 2, jnp.asarray(b))) == a_ref


# ---------------------------------------------------------------------------------------------
# The episode loop.

def _tables(obs_prob, decision, test_obs, torque, horizon, hyp_class=(0, 1), periods=(0.0, 0.0),
            true_class=0):
    import jax.numpy as jnp
    from avr.aor import evaluate
    v, h, _ = obs_prob.shape
    m = test_obs.shape[1]
    return evaluate.EpisodeTables(
        obs_prob=jnp.asarray(obs_prob, jnp.float32), decision=jnp.asarray(decision, jnp.float32),
        torque=jnp.asarray(torque, jnp.float32), test_obs=jnp.asarray(test_obs, jnp.int32),
        test_centroid=jnp.zeros((v, m, 3)), test_seen=jnp.ones((v, m), bool),
        centroid_offset=jnp.zeros((v, h, 3)), hyp_class=jnp.asarray(hyp_class, jnp.int32),
        hyp_yaw=jnp.zeros(h), yaw_period=jnp.asarray(periods, jnp.float32),
        true_class=jnp.asarray(true_class), true_yaw=jnp.asarray(0.0),
        true_position=jnp.zeros(3), num_classes=len(periods), horizon=horizon)


def test_episode_planner_moves_once_then_stops():
    import jax
    import jax.numpy as jnp
    from avr.aor import evaluate, planner
    view_cost = np.zeros(3)
    _, _, policy = _tiny_policy(view_cost)
    # Truth: hypothesis 0; every test scan reports it (o = 0), except useless v0 which says 1.
    test_obs = np.array([[1, 1], [0, 0], [0, 0]])
    torque = np.array([10.0, 20.0, 40.0])
    tables = _tables(TINY_OBS, TINY_DECISION, test_obs, torque, horizon=5)
    out = evaluate.run_batch_jit(planner.alpha_choose, policy, tables,
                                 jax.random.split(jax.random.PRNGKey(0), 1), jnp.array([0]),
                                 jnp.zeros((1, 3), jnp.int32))
    assert int(out["steps"][0]) == 2                       # initial scan at v0, then v1
    assert float(out["torque"][0]) == pytest.approx(30.0)  # ||g||^2 of v0 + v1
    assert list(np.asarray(out["trace_views"][0][:3])) == [0, 1, -1]
    assert bool(out["correct"][0]) and int(out["guess"][0]) == 0
    assert float(out["belief"][0]) == pytest.approx(0.999, abs=F32_TOL)


def _greedy_episode_numpy(obs_prob, move, beta, test_obs, torque, decision, x0, offset, horizon):
    """Reference greedy episode: plain Python loop with float64 NumPy."""
    v, h, o = obs_prob.shape
    b = np.full(h, 1.0 / h)
    visits = np.zeros(v, int)

    def scan_at(view, b):
        obs = test_obs[view, (offset[view] + visits[view]) % test_obs.shape[1]]
        visits[view] += 1
        post = b * obs_prob[view, :, obs]
        return post / post.sum()

    b, x, steps, energy = scan_at(x0, b), x0, 1, torque[x0]
    for _ in range(horizon):
        scores = []
        for w in range(v):
            ent = 0.0
            for oo in range(o):
                joint = b * obs_prob[w, :, oo]
                ent += joint.sum() * _entropy_np(joint / joint.sum())
            scores.append(_entropy_np(b) - ent - beta * move[x, w])
        w = int(np.argmax(scores))
        if scores[w] <= 0:
            break
        b, x, steps, energy = scan_at(w, b), w, steps + 1, energy + torque[w]
    return b, steps, energy, int(np.argmin(decision @ b))


def test_episode_greedy_matches_numpy_loop():
    import jax
    import jax.numpy as jnp
    from avr.aor import baselines, evaluate
    rng = np.random.default_rng(3)
    v, h, o, m = 4, 3, 3, 3
    obs_prob = rng.dirichlet(np.ones(o) * 0.7, size=(v, h))
    move = rng.uniform(0.0, 0.2, size=(v, v))
    test_obs = rng.integers(0, o, size=(v, m))
    torque = rng.uniform(5, 50, size=v)
    decision = np.where(np.eye(h) > 0, 0.0, 4.0)
    tables = _tables(obs_prob, decision, test_obs, torque, horizon=6, hyp_class=(0, 1, 2),
                     periods=(0.0, 0.0, 0.0))
    params = baselines.GreedyParams(obs_prob=jnp.asarray(obs_prob, jnp.float32),
                                    move_cost=jnp.asarray(move, jnp.float32), beta=0.5)
    x0 = np.array([0, 1, 2, 3])
    offsets = rng.integers(0, m, size=(4, v))
    out = evaluate.run_batch_jit(baselines.greedy_choose, params, tables,
                                 jax.random.split(jax.random.PRNGKey(1), 4), jnp.asarray(x0),
                                 jnp.asarray(offsets, jnp.int32))
    for r in range(4):
        b, steps, energy, guess = _greedy_episode_numpy(obs_prob, move, 0.5, test_obs, torque,
                                                        decision, x0[r], offsets[r], 6)
        assert int(out["steps"][r]) == steps
        assert float(out["torque"][r]) == pytest.approx(energy, rel=F32_TOL)
        assert int(out["guess"][r]) == guess
        assert float(out["belief"][r]) == pytest.approx(b[0], abs=F32_TOL)


# ---------------------------------------------------------------------------------------------
# Cost terms assembled into the MOMDP.

def test_view_costs_and_model_rewards_by_hand():
    j_m = np.array([2.0, 4.0, 6.0])
    j_e = np.array([100.0, 300.0, 200.0])
    vc = task.view_costs(j_m, j_e, lambda_m=0.5, lambda_e=2.0, reference_j_m=4.0,
                         reference_j_e=200.0)
    np.testing.assert_allclose(vc, [0.5 * 0.5 + 2 * 0.5, 0.5 * 1 + 2 * 1.5, 0.5 * 1.5 + 2 * 1.0])
    pos = np.array([[0.0, 0, 0], [0.3, 0.4, 0], [0, 0, 1.0]])
    dist = task.viewpoint_distances(pos)
    np.testing.assert_allclose(dist[0], [0, 0.5, 1.0])
    np.testing.assert_allclose(dist, dist.T)
    move = 0.05 + 0.5 * dist
    decision = np.array([[0.0, 4.0], [4.0, 0.0]])
    obs = np.full((3, 2, 2), 0.5)
    model = task.build_momdp(obs, move, vc, decision, 0.95)
    # Actions: move to v' (0..2), decide h (3, 4); x = 3 is "decided".
    assert model.num_actions == 5 and model.num_x == 4 and model.num_y == 2
    r = np.asarray(model.reward)
    for x in range(3):
        for v in range(3):
            # R(x, y, move v') = -(move(x, v') + lambda1 J_M(v')/ref + lambda2 J_E(v')/ref), any y.
            np.testing.assert_allclose(r[v, x], -(move[x, v] + vc[v]), rtol=1e-6)
        np.testing.assert_allclose(r[3, x], [0.0, -4.0])
        np.testing.assert_allclose(r[4, x], [-4.0, 0.0])
    np.testing.assert_allclose(r[:, 3], 0.0)                    # absorbed: nothing more
    nx = np.asarray(model.next_x)[..., 0]
    assert (nx[:3, :3] == np.arange(3)[:, None, None]).all()    # move: x' = v'
    assert (nx[3:] == 3).all() and (nx[:, 3] == 3).all()         # decide / absorbed -> decided
    assert (np.asarray(model.next_y)[..., 0] == np.arange(2)).all()  # static hypothesis


def test_experiment_planning_model_costs():
    """avr.aor.planning assembles eq. 1's terms: NVP has no view terms, proposed the lambdas."""
    from avr.aor import planning as aor
    from avr.aor.pipeline import config_from
    cfg = config_from(dict(classes=["mug", "bottle"], proposed=dict(lambda_m=0.1, lambda_e=0.4),
                           eval=dict(targets=["mug"])))
    j_m = np.array([10.0, 20.0, 30.0])
    j_e = np.array([500.0, 1000.0, 3000.0])
    pm = aor.PlanningModel(views=np.arange(3), obs_prob=np.full((3, 2, 2), 0.5),
                           move_cost=np.zeros((3, 3)), decision=np.zeros((2, 2)), j_m=j_m,
                           j_e=j_e, offset=np.zeros((3, 2, 3)), yaw_period=np.zeros(2))
    np.testing.assert_allclose(aor.view_cost(cfg, pm, "nvp"), 0.0)
    np.testing.assert_allclose(aor.view_cost(cfg, pm, "proposed"),
                               0.1 * j_m / 20.0 + 0.4 * j_e / 1500.0)


def test_mujoco_viewpoint_costs_consistent():
    """The C MuJoCo viewpoint table: the IK pose is the requested one, J_E = ||qfrc_inverse||^2 at
    rest (an independent MuJoCo route to g(q)), an out-of-reach pose is flagged unreachable."""
    import mujoco
    from avr.aor import geometry
    from avr.aor import viewtable as aor
    from avr.robot import mjcf
    eye = np.array([0.45, 0.1, 0.45])
    target = np.array([0.55, 0.0, 0.0])
    reachable = geometry.look_at(eye, target)
    far = geometry.look_at(np.array([1.6, 0.0, 0.3]), np.array([2.0, 0.0, 0.0]))
    t = aor.mujoco_viewpoint_costs("hand+camera", np.stack([reachable, far]))
    assert list(t["reachable"]) == [True, False]
    model = mujoco.MjModel.from_xml_string(mjcf.panda_mjcf("hand+camera"))
    data = mujoco.MjData(model)
    data.qpos[:] = t["q"][0]
    mujoco.mj_forward(model, data)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "camera")
    assert np.linalg.norm(data.site_xpos[site] - eye) < aor.IK_POS_TOL
    axis = data.site_xmat[site].reshape(3, 3)[:, 2]               # optical axis (OpenCV z)
    want = (target - eye) / np.linalg.norm(target - eye)
    assert np.degrees(np.arccos(np.clip(axis @ want, -1, 1))) < 2.0
    data.qacc[:] = 0.0
    mujoco.mj_inverse(model, data)
    assert t["j_e"][0] == pytest.approx(float(np.sum(data.qfrc_inverse ** 2)), rel=1e-6)
    assert t["j_m"][0] > 0


def test_log_so3_against_rodrigues():
    from avr.aor import viewtable as aor
    rng = np.random.default_rng(4)
    for angle in (0.0, 0.3, 2.0, np.pi - 1e-3, np.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        r = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        w = aor.log_so3(r)
        if angle == np.pi:     # +-axis are the same rotation
            w = w if w @ axis > 0 else -w
        np.testing.assert_allclose(w, angle * axis, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Baselines as defined.

def test_random_and_static_baselines():
    import jax
    import jax.numpy as jnp
    from avr.aor import baselines
    hyp_class = jnp.array([0, 0, 1])
    params = baselines.RandomParams(hyp_class=hyp_class, num_views=4, num_classes=2,
                                    stop_belief=0.9, max_steps=5)
    flat = jnp.array([0.3, 0.3, 0.4])
    picks = [int(baselines.random_choose(params, 2, flat, k, 1))
             for k in jax.random.split(jax.random.PRNGKey(0), 200)]
    assert 2 not in picks and set(picks) == {0, 1, 3}          # uniform over the other views
    counts = np.bincount(picks, minlength=4)[[0, 1, 3]]
    assert counts.min() > 40                                    # 200 draws, 66.7 expected each
    # Stops (action V) once a class marginal reaches stop_belief: 0.45 + 0.46 = 0.91 for class 0.
    assert int(baselines.random_choose(params, 2, jnp.array([0.45, 0.46, 0.09]),
                                       jax.random.PRNGKey(1), 1)) == 4
    # ... or after max_steps scans.
    assert int(baselines.random_choose(params, 2, flat, jax.random.PRNGKey(1), 5)) == 4
    assert int(baselines.random_choose(params, 2, flat, jax.random.PRNGKey(1), 4)) != 4
    static = baselines.StaticParams(num_views=4)
    assert int(baselines.static_choose(static, 1, flat, jax.random.PRNGKey(0), 1)) == 4


def test_static_episode_is_one_scan():
    import jax
    import jax.numpy as jnp
    from avr.aor import baselines, evaluate
    obs_prob = TINY_OBS
    test_obs = np.array([[1, 1], [0, 0], [0, 0]])
    tables = _tables(obs_prob, TINY_DECISION, test_obs, np.array([10.0, 20.0, 40.0]), horizon=4)
    out = evaluate.run_batch_jit(baselines.static_choose, baselines.StaticParams(num_views=3),
                                 tables, jax.random.split(jax.random.PRNGKey(0), 3),
                                 jnp.array([0, 1, 2]), jnp.zeros((3, 3), jnp.int32))
    np.testing.assert_array_equal(np.asarray(out["steps"]), [1, 1, 1])
    np.testing.assert_allclose(np.asarray(out["torque"]), [10.0, 20.0, 40.0])
    # From v1 (o = 0, p = 0.999) it answers hypothesis 0; v0's 50/50 evidence leaves 0.5.
    assert float(out["belief"][1]) == pytest.approx(0.999, abs=F32_TOL)
    assert float(out["belief"][0]) == pytest.approx(0.5, abs=F32_TOL)


def test_summary_and_comparison():
    from avr.aor import evaluate
    from experiments import aor
    m = dict(belief=np.array([0.9, 0.7]), steps=np.array([2, 4]), torque=np.array([100.0, 300.0]),
             correct=np.array([True, False]), e_loc_cm=np.array([3.0, 4.0]),
             e_ori_deg=np.array([np.nan, np.nan]))
    s = evaluate.summarise(m)
    assert s["belief"] == pytest.approx(0.8) and s["steps"] == 3 and s["torque"] == 200
    assert s["accuracy"] == 0.5 and s["e_loc_cm"] == pytest.approx(np.sqrt(12.5))
    assert np.isnan(s["e_ori_deg"])
    summary = {"mug": {"proposed": dict(torque=70.0, accuracy=1.0),
                       "nvp": dict(torque=100.0, accuracy=1.0)},
               "bottle": {"proposed": dict(torque=90.0, accuracy=0.8),
                          "nvp": dict(torque=100.0, accuracy=0.6)}}
    c = aor.comparison(summary)
    assert c["saving"] == pytest.approx(0.2) and c["accuracy_proposed"] == pytest.approx(0.9)
    assert not c["goal_met"]
    assert c["per_object"]["mug"]["saving"] == pytest.approx(0.3)


def test_config_errors_name_the_key(tmp_path):
    from avr.aor.pipeline import load_config
    from avr.config import ConfigError
    bad = tmp_path / "bad.yaml"
    bad.write_text("eval:\n  runz: 5\n")
    with pytest.raises(ConfigError, match=r"bad.yaml:2: 'eval.runz': unknown key"):
        load_config(bad)
    bad.write_text("classes: [mug, spaceship]\neval:\n  targets: [mug]\n")
    with pytest.raises(ConfigError, match="'classes': unknown class 'spaceship'"):
        load_config(bad)
    bad.write_text("eval:\n  distractors: [[spaceship, 0.1, 0.1, 0.0]]\n")
    with pytest.raises(ConfigError, match=r"'eval.distractors.0'.*'spaceship'"):
        load_config(bad)
    bad.write_text("cost:\n  wrong_class: 2.0\n")
    with pytest.raises(ConfigError, match="cost.wrong_class"):
        load_config(bad)
    good = tmp_path / "good.yaml"
    good.write_text("classes: [mug, bottle]\neval:\n  targets: [mug]\n")
    cfg = load_config(good, ["eval.runs=7"])
    assert cfg.classes == ("mug", "bottle") and cfg.eval.runs == 7


def test_lookahead_floors_leaves_at_the_exact_decision_value():
    """A vector set whose decide vectors carry a loose bound on the absorbed state (offset -5)
    must not make stopping look better than scanning: the leaves of the lookahead are floored at
    the exact value of deciding, so the action equals the depth-1 expectimax (leaf = decide)."""
    import jax.numpy as jnp
    from avr.aor import planner
    from avr.pomdp.model import AlphaVectors
    view_cost = np.zeros(3)
    owners, values, actions = [], [], []
    for x in range(3):
        for g in range(2):
            owners.append(x)
            values.append(-TINY_DECISION[g] - 5.0)
            actions.append(3 + g)
    alphas = AlphaVectors(values=np.array(values), action=np.array(actions), x=np.array(owners))
    uniform = np.array([0.5, 0.5])
    for lookahead in (True, False):
        policy = planner.make_alpha_policy(alphas, TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION,
                                           TINY_DISCOUNT, lookahead=lookahead)
        got = int(planner.alpha_action(policy, 0, jnp.asarray(uniform)))
        if lookahead:
            _, ref = _expectimax(TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION, TINY_DISCOUNT, 0,
                                 uniform, 1)
            assert ref == 1 and got == ref                 # scan at the informative v1
        else:
            assert got == 3                                # no lookahead: decide (exact -1 > -6)
    # Certain belief: deciding the right hypothesis beats any scan.
    policy = planner.make_alpha_policy(alphas, TINY_OBS, TINY_MOVE, view_cost, TINY_DECISION,
                                       TINY_DISCOUNT, lookahead=True)
    assert int(planner.alpha_action(policy, 1, jnp.asarray([0.0, 1.0]))) == 4
