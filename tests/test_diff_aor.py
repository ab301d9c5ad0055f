"""Paper 2 through avr.aor.diff: gradients of a fixed plan's value w.r.t. (lambda1, lambda2) and
the payload mass (through MJX's g(q)) against central finite differences, a NumPy enumeration of
the plan's belief tree and C MuJoCo; the smoothed planner's score against a NumPy recursion.

float64 throughout (MJX too: `avr.aor.diff.with_dtype`). MJX compiles slowly on CPU: one
forward program (module fixture) and one gradient program, 4 viewpoints.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avr import robot
from avr.aor import diff as AD
from avr.aor import task
from avr.robot import ingraph

# The four lowest of the five reachable viewpoints of hemisphere_viewpoints(8, radius 0.4,
# centre (0.45, 0, 0.05), elevation >= 20 deg) (rows 1, 2, 6, 7), with their IK solutions from
# robot.viewpoint_table(restarts=16, seed=0): fixed here so the test runs no IK.
ROWS = [1, 2, 6, 7]
QS = np.array([
    [-0.26360563, -1.25080004, 0.97048677, -2.83009171, 0.53652518, 2.06204716, 1.64027087],
    [-1.75692566, 1.54487826, 1.79046731, -1.76965433, -0.83309058, 1.36545711, -0.70720823],
    [2.12328186, 1.26739122, -1.27386479, -1.9713938, 0.26468354, 1.77062153, 2.68636985],
    [2.2698474, -0.49623257, 2.84589628, -2.16340118, 0.89333084, 1.54478737, -2.04460136]])
DEPTH = 4               # tree levels of the fixed plan (then the Bayes decision)
LAM0 = np.array(AD.PAPER_LAMBDA)
HAND_MASS = 0.73        # the hand+camera payload body's mass (kg)
# float64 central differences: truncation ~ eps^2 f''' and round-off ~ 1e-16 |f| / eps both
# far below 1e-8 relative at these values (|f| ~ 1, eps 1e-6; mass: eps 1e-5 kg).
FD_EPS, FD_EPS_MASS = 1e-6, 1e-5
REL_TOL = 1e-3          # the bound where the value is smooth
ORACLE_TOL = 1e-9       # JAX tree vs the NumPy enumeration: same sums in another order
MUJOCO_RTOL = 1e-6      # MJX (float64 graph) vs C MuJoCo: 1.9e-7 seen in a full run where an earlier module had
                        # put the cached arm model on the device in float32; a dropped term moves it by > 1e-2


@pytest.fixture(scope="module")
def setup():
    """Pieces, template, MJX arm in float64 and J_M, J_E by MJX at QS (one compiled program)."""
    with jax.enable_x64(True):
        views = robot.hemisphere_viewpoints(8, radius=0.4, centre=(0.45, 0.0, 0.05),
                                            min_elevation_deg=20.0)
        pieces = AD.small_task(views.position[ROWS])
        template = AD.task_template(pieces)
        arm = robot.load_panda("hand+camera")
        am = AD.with_dtype(ingraph.arm_model(arm))
        terms = jax.jit(lambda am, mass: AD.view_terms(ingraph.with_payload_mass(am, mass),
                                                       jnp.asarray(QS)))
        j_m, j_e = terms(am, jnp.float64(HAND_MASS))
        policy, _ = AD.bound_policy(pieces, template, j_m, j_e, jnp.asarray(LAM0),
                                    belief_depth=2, rounds=8, max_points=64)
    return dict(pieces=pieces, template=template, arm=arm, am=am, terms=terms,
                j_m=np.asarray(j_m), j_e=np.asarray(j_e), policy=policy)


def np_greedy(policy, x, belief):
    """Action of the best vector owned by x at a normalised belief [H] (first on ties)."""
    values, action, owner = (np.asarray(a) for a in (policy.values, policy.action, policy.x))
    mine = np.flatnonzero(owner == x)
    return int(action[mine[np.argmax(values[mine] @ belief)]])


def np_enumerate_plan(pieces, policy, cost, n_m, n_e, depth):
    """NumPy walk of the fixed plan's belief tree: greedy on `policy` for `depth` steps, then the
    Bayes decision. -> dict value, m = E[sum_t gamma^t n_m(v_t)], e = E[sum_t gamma^t n_e(v_t)],
    visits [V] (expected discounted number of scans at each viewpoint), undecided (probability
    of reaching `depth` steps undecided), n the normalised J terms of the scanned viewpoints."""
    obs, move, dec = (np.asarray(a, np.float64) for a in (pieces.obs_prob, pieces.move_cost,
                                                          pieces.decision))
    gamma = float(pieces.discount)
    num_v, num_h, num_o = obs.shape
    acc = dict(value=0.0, m=0.0, e=0.0, visits=np.zeros(num_v), undecided=0.0)

    def visit(x, belief, prob, t):
        w = prob * gamma ** t
        if t == depth:
            acc["value"] += w * np.max(-dec @ belief)
            acc["undecided"] += prob
            return
        a = np_greedy(policy, x, belief)
        if a >= num_v:                                       # decide: absorbed, reward 0 after
            acc["value"] += w * (-dec[a - num_v] @ belief)
            return
        acc["value"] += w * -(move[x, a] + cost[a])
        acc["m"] += w * n_m[a]
        acc["e"] += w * n_e[a]
        acc["visits"][a] += w
        for o in range(num_o):
            joint = belief * obs[a, :, o]
            if joint.sum() > 0:
                visit(a, joint / joint.sum(), prob * joint.sum(), t + 1)

    for x0, p0 in enumerate(np.asarray(pieces.initial_x)):
        visit(x0, np.full(num_h, 1.0 / num_h), float(p0), 0)
    return acc


def test_task_reward_is_the_numpy_builders():
    """The in-graph model (reward, observation, ...) equals avr.aor.task.build_momdp's for the
    same view costs, in float64."""
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        pieces = AD.small_task(rng.normal(size=(4, 3)))
        cost = rng.uniform(0.1, 1.0, size=4)
        template = AD.task_template(pieces)
        model = AD.task_model(pieces, template, jnp.asarray(cost))
        built = task.build_momdp(np.asarray(pieces.obs_prob), np.asarray(pieces.move_cost),
                                 cost, np.asarray(pieces.decision), 0.99)
        for field in ("reward", "observation", "next_prob", "initial_x", "initial_y"):
            # the builder stores float32: its rounding is the tolerance
            np.testing.assert_allclose(np.asarray(getattr(model, field)),
                                       np.asarray(getattr(built, field)), rtol=1e-6, atol=1e-7,
                                       err_msg=field)
            assert getattr(model, field).dtype == jnp.float64
        # and the view cost is paper 2's (avr.aor.task.view_costs with the means as references)
        j_m, j_e = rng.uniform(5, 20, size=4), rng.uniform(500, 2000, size=4)
        np.testing.assert_allclose(
            np.asarray(AD.view_cost(jnp.asarray(j_m), jnp.asarray(j_e), jnp.array([0.05, 0.3]))),
            task.view_costs(j_m, j_e, 0.05, 0.3, j_m.mean(), j_e.mean()), rtol=1e-12)


def test_lambda_gradient_is_the_plans_discounted_j_terms(setup):
    """d value / d lambda = - E[sum_t gamma^t J(v_t) / mean J] along the fixed plan (NumPy
    enumeration of its belief tree), and = the central difference (rel. error <= 1e-3)."""
    s = setup
    with jax.enable_x64(True):
        value_fn = jax.jit(lambda lam: AD.plan_value(s["pieces"], s["template"], s["policy"],
                                                     jnp.asarray(s["j_m"]), jnp.asarray(s["j_e"]),
                                                     lam, depth=DEPTH))
        grad = np.asarray(jax.jit(jax.grad(value_fn))(jnp.asarray(LAM0)))
        value = float(value_fn(jnp.asarray(LAM0)))
        shifted = lambda sign, e: value_fn(jnp.asarray(LAM0 + sign * FD_EPS * e))
        fd = [float(shifted(1, e) - shifted(-1, e)) / (2 * FD_EPS) for e in np.eye(2)]
    n_m, n_e = s["j_m"] / s["j_m"].mean(), s["j_e"] / s["j_e"].mean()
    cost = LAM0[0] * n_m + LAM0[1] * n_e
    walk = np_enumerate_plan(s["pieces"], s["policy"], cost, n_m, n_e, DEPTH)
    assert value == pytest.approx(walk["value"], rel=ORACLE_TOL)
    assert walk["m"] > 0.5 and walk["e"] > 0.5               # the plan scans: non-vacuous
    np.testing.assert_allclose(grad, [-walk["m"], -walk["e"]], rtol=ORACLE_TOL)
    with jax.enable_x64(True):
        undecided = float(AD.undecided_mass(s["pieces"], s["template"], s["policy"], depth=DEPTH))
    assert undecided == pytest.approx(walk["undecided"], rel=ORACLE_TOL)
    assert 0 < undecided < 0.1                               # the leaf's decision is used
    np.testing.assert_allclose(grad, fd, rtol=REL_TOL)


def value_of_mass(s):
    """value(m) = plan_value at LAM0 with J_M, J_E by MJX at hand mass m."""
    def fn(mass):
        j_m, j_e = AD.view_terms(ingraph.with_payload_mass(s["am"], mass), jnp.asarray(QS))
        return AD.plan_value(s["pieces"], s["template"], s["policy"], j_m, j_e,
                             jnp.asarray(LAM0), depth=DEPTH)
    return fn


def mass_fd(s):
    """Central difference of value(m) in m, by the fixture's compiled MJX terms."""
    with jax.enable_x64(True):
        at = jax.jit(lambda j_m, j_e: AD.plan_value(s["pieces"], s["template"], s["policy"], j_m,
                                                    j_e, jnp.asarray(LAM0), depth=DEPTH))
        hi, lo = (float(at(*s["terms"](s["am"], jnp.float64(HAND_MASS + d))))
                  for d in (FD_EPS_MASS, -FD_EPS_MASS))
    return (hi - lo) / (2 * FD_EPS_MASS)


def test_payload_mass_gradient_through_mjx(setup):
    """d value / d (hand mass) through MJX's gravity term (forward mode: on CPU its compile is
    about half reverse mode's; reverse mode is the slow test below) against the central
    difference, and against C MuJoCo's d J_E / d m chained with the plan's visits (NumPy)."""
    import mujoco
    s = setup
    with jax.enable_x64(True):
        grad = float(jax.jit(jax.jacfwd(value_of_mass(s)))(jnp.float64(HAND_MASS)))
    fd = mass_fd(s)
    assert abs(fd) > 1e-3                                    # the mass does move the value
    assert grad == pytest.approx(fd, rel=REL_TOL)

    # C MuJoCo: J_E(m) = ||g0 + m g1||^2 is quadratic in m, so its central difference is exact
    model = mujoco.MjModel.from_xml_string(s["arm"].mjcf)
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand")
    data = mujoco.MjData(model)

    def j_e_at(mass):
        model.body_mass[hand] = mass
        out = []
        for q in QS:
            data.qpos[:] = q
            data.qvel[:] = 0.0
            mujoco.mj_forward(model, data)
            out.append(np.sum(data.qfrc_bias ** 2))
        return np.array(out)
    j_e = j_e_at(HAND_MASS)
    dj_e = (j_e_at(HAND_MASS + 0.1) - j_e_at(HAND_MASS - 0.1)) / 0.2
    np.testing.assert_allclose(s["j_e"], j_e, rtol=MUJOCO_RTOL)
    # V depends on m only through n_e(v) = J_E(v) / mean J_E, each scan at v charged lambda2 n_e
    n_m, n_e = s["j_m"] / s["j_m"].mean(), j_e / j_e.mean()
    visits = np_enumerate_plan(s["pieces"], s["policy"], LAM0[0] * n_m + LAM0[1] * n_e, n_m,
                               n_e, DEPTH)["visits"]
    dn_e = dj_e / j_e.mean() - j_e * dj_e.mean() / j_e.mean() ** 2
    assert grad == pytest.approx(-LAM0[1] * visits @ dn_e, rel=MUJOCO_RTOL * 10)


@pytest.mark.slow
def test_payload_mass_reverse_mode_gradient_through_mjx(setup):
    """jax.grad (reverse mode through MJX's rne) of value(m) against the central difference."""
    s = setup
    with jax.enable_x64(True):
        grad = float(jax.jit(jax.grad(value_of_mass(s)))(jnp.float64(HAND_MASS)))
    fd = mass_fd(s)
    assert abs(fd) > 1e-3
    assert grad == pytest.approx(fd, rel=REL_TOL)


def np_smoothed(pieces, cost, energy, temperature, horizon, penalty):
    """The smoothed planner and its score by plain recursion over the belief tree (NumPy)."""
    obs, move, dec, loss, wrong = (np.asarray(a, np.float64) for a in (
        pieces.obs_prob, pieces.move_cost, pieces.decision, pieces.loss, pieces.wrong))
    gamma = float(pieces.discount)
    num_v, num_h, num_o = obs.shape

    def softmax(q):
        z = np.exp((q - q.max()) / temperature)
        return z / z.sum()

    def node(x, belief, k):
        """-> (soft value, score [energy, loss, wrong, scans])."""
        q = list(-dec @ belief)
        scores = [np.array([0.0, l, w, 0.0]) for l, w in zip(loss @ belief, wrong @ belief)]
        if k < horizon:
            for v in range(num_v):
                val, sc = -(move[x, v] + cost[v]), np.array([energy[v], 0.0, 0.0, 1.0])
                for o in range(num_o):
                    joint = belief * obs[v, :, o]
                    child_v, child_s = node(v, joint / joint.sum(), k + 1)
                    val += gamma * joint.sum() * child_v
                    sc = sc + joint.sum() * child_s
                q.insert(v, val)
                scores.insert(v, sc)
        w = softmax(np.array(q))
        return float(w @ np.array(q)), w @ np.array(scores)

    total = np.zeros(4)
    for x0, p0 in enumerate(np.asarray(pieces.initial_x)):
        total += p0 * node(x0, np.full(num_h, 1.0 / num_h), 0)[1]
    return total[0] + penalty * total[1], total


def test_smoothed_objective_matches_a_numpy_recursion_and_fd(setup):
    """The smoothed planner's score (horizon 3) equals a NumPy recursion; its lambda gradient
    equals the central difference (rel. error <= 1e-3)."""
    s = setup
    horizon, temperature, penalty = 3, 0.05, 3.0
    lam = np.array([0.12, 0.4])
    with jax.enable_x64(True):
        f = jax.jit(lambda l: AD.smoothed_objective(
            s["pieces"], jnp.asarray(s["j_m"]), jnp.asarray(s["j_e"]), l, horizon=horizon,
            temperature=temperature, penalty=penalty))
        score = f(jnp.asarray(lam))
        grad = np.asarray(jax.jit(jax.grad(lambda l: f(l).objective))(jnp.asarray(lam)))
        fd = [float(f(jnp.asarray(lam + FD_EPS * e)).objective
                    - f(jnp.asarray(lam - FD_EPS * e)).objective) / (2 * FD_EPS)
              for e in np.eye(2)]
    n_m, n_e = s["j_m"] / s["j_m"].mean(), s["j_e"] / s["j_e"].mean()
    want, parts = np_smoothed(s["pieces"], lam[0] * n_m + lam[1] * n_e, n_e, temperature,
                              horizon, penalty)
    assert float(score.objective) == pytest.approx(want, rel=ORACLE_TOL)
    np.testing.assert_allclose([float(score.energy), float(score.loss), float(score.p_wrong),
                                float(score.scans)], parts, rtol=ORACLE_TOL)
    assert np.all(np.abs(fd) > 1e-3)
    np.testing.assert_allclose(grad, fd, rtol=REL_TOL)
