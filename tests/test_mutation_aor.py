"""Paper 2's evaluation and run modules (avr/aor/evaluate.py, avr/aor/run.py) against NumPy
references and hand-made cases, for the survivors of their mutation run (docs/testing.md,
issue 23)."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

# float32 episode arithmetic against float64 NumPy.
F32_RTOL = 1e-5


def scripted_choose(script, x, belief, key, steps):
    """The episode's choose kernel that scans script[0], script[1], ... (V = stop)."""
    return script[steps - 1]


def _episode_case():
    """3 views, hypotheses (class 0 at yaws 0.3 and 0.9, class 1), class 0 8-fold symmetric
    (period 2 pi / 8 < 1 rad), random scans, centroids, offsets and seen flags."""
    from avr.aor import evaluate
    rng = np.random.default_rng(7)
    v, h, o, m = 3, 3, 3, 4
    tab = dict(obs_prob=rng.dirichlet(np.ones(o), size=(v, h)),
               decision=1.0 - np.eye(h), torque=rng.uniform(1, 5, v),
               test_obs=rng.integers(0, o, (v, m)), test_centroid=rng.normal(0, 0.05, (v, m, 3)),
               test_seen=rng.uniform(size=(v, m)) < 0.6,
               centroid_offset=rng.normal(0, 0.02, (v, h, 3)), hyp_class=np.array([0, 0, 1]),
               hyp_yaw=np.array([0.3, 0.9, 0.0]), yaw_period=np.array([2 * np.pi / 8, 0.0]),
               true_class=0, true_yaw=1.25, true_position=rng.normal(0, 0.05, 3))
    tables = evaluate.EpisodeTables(**{k: jnp.asarray(val, jnp.int32 if k in (
        "test_obs", "hyp_class", "true_class") else bool if k == "test_seen" else jnp.float32)
        for k, val in tab.items()}, num_classes=2, horizon=3)
    return tab, tables


def _reference(tab, x0, offset, script):
    """NumPy episode: scans x0 then the script until stop; -> guess, e_ori_deg, e_loc_cm."""
    v, m = tab["test_obs"].shape
    b = np.full(3, 1.0 / 3)
    visits = np.zeros(v, int)
    scans = []
    for view in [x0] + [s for s in script[:3]]:
        if view >= v:
            break
        k = (offset[view] + visits[view]) % m
        visits[view] += 1
        b = b * tab["obs_prob"][view, :, tab["test_obs"][view, k]]
        b /= b.sum()
        scans.append((view, k))
    g = int(np.argmin(tab["decision"] @ b))
    period = tab["yaw_period"][tab["true_class"]]
    if tab["hyp_class"][g] == tab["true_class"] and period > 0:
        d = np.mod(tab["hyp_yaw"][g] - tab["true_yaw"], period)
        ori = np.degrees(min(d, period - d))
    else:
        ori = np.nan
    est = [tab["test_centroid"][w, k] - tab["centroid_offset"][w, g] for w, k in scans
           if tab["test_seen"][w, k]]
    loc = 100 * np.linalg.norm(np.mean(est, 0) - tab["true_position"]) if est else np.nan
    return g, ori, loc, len(est)


@pytest.mark.parametrize("seen", ["some", "none"])
def test_episode_location_and_orientation_errors_against_numpy(seen):
    """e_ori_deg = K(r_hat, r) in degrees up to the true class's symmetry (here 8-fold, a
    period under 1 rad; NaN for a wrong class), e_loc_cm = 100 x the distance of the mean
    over the seen scans (view 0 included) of centroid - the guess's offset from the truth
    (NaN when no scan saw the object), each run against a NumPy loop."""
    from avr.aor import evaluate
    tab, tables = _episode_case()
    if seen == "none":
        tab["test_seen"] = np.zeros_like(tab["test_seen"])
        tables = tables.replace(test_seen=jnp.zeros(tab["test_seen"].shape, bool))
    rng = np.random.default_rng(1)
    runs = 24
    x0 = rng.integers(0, 3, runs)
    offsets = rng.integers(0, 4, (runs, 3))
    script = np.array([2, 0, 3])                       # then stop (action V = 3)
    out = jax.tree.map(np.asarray, evaluate.run_batch_jit(
        scripted_choose, jnp.asarray(script), tables, jax.random.split(jax.random.key(0), runs),
        jnp.asarray(x0), jnp.asarray(offsets, jnp.int32)))
    ori_seen, n_seen = 0, set()
    for r in range(runs):
        g, ori, loc, n = _reference(tab, int(x0[r]), offsets[r], list(script))
        n_seen.add(n)
        assert int(out["guess"][r]) == g, r
        np.testing.assert_allclose(out["e_ori_deg"][r], ori, rtol=F32_RTOL, atol=1e-3)
        np.testing.assert_allclose(out["e_loc_cm"][r], loc, rtol=F32_RTOL, atol=1e-4)
        ori_seen += np.isfinite(ori)
    assert 0 < ori_seen < runs                         # both right and wrong guesses occur
    assert (0 in x0) and (np.isnan(out["e_loc_cm"]).all() == (seen == "none"))
    assert n_seen == ({0} if seen == "none" else {0, 1, 2})   # one seen scan is enough


# ---------------------------------------------------------------------------------------------
# avr/aor/run.py

def test_prepare_reads_the_pipeline_stages_of_its_scene_seed_and_object(monkeypatch):
    """prepare() with the pipeline's stages replaced by recorders: by default scene 0 under
    eval.seeds[0]; the object's catalogue class, yaw (degrees -> rad) and position become the
    truth; the gravity split reads the IK configurations of the planning views, on the hand
    (a payload) or link7 (none); a second call is served from memory."""
    import types
    from avr.aor import objects, pipeline, planning, scenes, viewtable
    from avr.aor import run as R
    from avr.config import AORConfig
    import avr.robot
    from avr.robot import ingraph
    calls = {}
    names = objects.class_names()
    om = types.SimpleNamespace(hyps=types.SimpleNamespace(hyp_class=np.array([0, 1]),
                                                          hyp_yaw=np.array([0.0, 1.0])),
                               class_ids=[objects.class_index(names[2]),
                                          objects.class_index(names[1])])
    inst = types.SimpleNamespace(estimate=["est0", "est1"],
                                 spec=[(names[2], 0.1, 0.2, 30.0), (names[1], -0.3, 0.4, 90.0)])
    v = 3
    pm = types.SimpleNamespace(views=np.array([4, 0, 2]), obs_prob=np.full((v, 2, 2), 0.5),
                               move_cost=np.ones((v, v)), decision=1 - np.eye(2),
                               j_m=np.ones(v), offset=np.zeros((v, 2, 3)),
                               yaw_period=np.zeros(2))
    table = {"q": np.arange(5 * 7, dtype=float).reshape(5, 7)}
    monkeypatch.setattr(R, "_PREPARED", {})
    monkeypatch.setattr(pipeline, "check_config", lambda cfg: cfg)
    monkeypatch.setattr(pipeline, "perception", lambda cfg, progress: ("rec", om))
    monkeypatch.setattr(scenes, "scenes", lambda cfg: ["scene0", "scene1"])
    monkeypatch.setattr(scenes, "scene_instance", lambda cfg, sc, seed, i: calls.update(
        instance=(sc, seed, i)) or inst)
    monkeypatch.setattr(scenes, "plan_key", lambda cfg, est: calls.update(plan=est) or "pkey")
    monkeypatch.setattr(viewtable, "robot_table", lambda cfg, key: table)
    monkeypatch.setattr(planning, "planning_model", lambda cfg, om_, table_, key: pm)
    monkeypatch.setattr(scenes, "test_scans", lambda cfg, rec, om_, inst_, obj, views, progress: {
        "obs": np.zeros((v, 2), int), "centroid": np.zeros((v, 2, 3)),
        "seen": np.ones((v, 2), bool)})
    monkeypatch.setattr(avr.robot, "load_panda", lambda payload: calls.update(panda=payload))
    monkeypatch.setattr(ingraph, "arm_model", lambda arm, link: calls.update(link=link) or "am")

    def split(am, qs):
        calls["qs"] = np.asarray(qs)
        return np.ones((v, 7)), 2 * np.ones((v, 7)), 0.5
    monkeypatch.setattr(R, "gravity_split", split)
    cfg = AORConfig()
    arrays = R.prepare(cfg)
    assert calls["instance"] == ("scene0", cfg.eval.seeds[0], 0) and calls["plan"] == "est0"
    assert calls["link"] == "hand" and calls["panda"] == cfg.robot.payload
    np.testing.assert_array_equal(calls["qs"], table["q"][[4, 0, 2]])
    assert int(arrays.true_class) == 0 and float(arrays.true_yaw) == pytest.approx(np.pi / 6)
    np.testing.assert_allclose(np.asarray(arrays.true_position), [0.1, 0.2, 0.0], rtol=1e-6)
    assert float(arrays.payload_mass) == 0.5 and arrays.num_classes == 2
    assert R.prepare(cfg) is arrays
    other = R.prepare(cfg.model_copy(update=dict(robot=cfg.robot.model_copy(
        update=dict(payload="none")))), seed=7, scene=1, obj=1)
    assert calls["instance"] == ("scene1", 7, 1) and calls["plan"] == "est1"
    assert calls["link"] == "link7"
    assert int(other.true_class) == 1 and float(other.true_yaw) == pytest.approx(np.pi / 2)


def test_gravity_split_recovers_a_torque_linear_in_the_payload_mass(monkeypatch):
    """With gravity(q; m) = a(q) + m b(q) (a stand-in for MJX), gravity_split returns a, b and
    the arm's own payload mass."""
    from avr.aor import run as R
    from avr.robot import ingraph
    rng = np.random.default_rng(0)
    w0, w1 = rng.normal(size=(7, 7)), rng.normal(size=(7, 7))
    monkeypatch.setattr(ingraph, "with_payload_mass", lambda am, m: dict(am, mass=m))
    monkeypatch.setattr(ingraph, "payload_mass", lambda am: am["mass"])
    monkeypatch.setattr(ingraph, "terms", lambda am, q: __import__("types").SimpleNamespace(
        gravity=jnp.sin(q) @ w0 + am["mass"] * (jnp.cos(q) @ w1)))
    qs = rng.uniform(-1, 1, (4, 7))
    g0, g1, mass = R.gravity_split({"mass": jnp.float32(0.73)}, qs)
    np.testing.assert_allclose(g0, np.sin(qs) @ w0, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(g1, np.cos(qs) @ w1, rtol=1e-4, atol=1e-4)
    assert mass == pytest.approx(0.73)


def test_episode_inputs_start_uniformly_on_the_evaluation_split():
    """x0 is uniform over the evaluation split's views (odd indices), offsets uniform over the
    test scans: counts within 5 standard errors of the expected."""
    from avr.aor import run as R
    runs, views, scans = 1200, 7, 3
    keys, x0, offsets = jax.jit(R.episode_inputs, static_argnums=(1, 2, 3))(
        jax.random.key(0), views, scans, runs)
    x0, offsets = np.asarray(x0), np.asarray(offsets)
    assert keys.shape == (runs,) and offsets.shape == (runs, views)
    counts = np.bincount(x0, minlength=views)
    assert set(np.flatnonzero(counts)) == {1, 3, 5}
    se = np.sqrt(runs * (1 / 3) * (2 / 3))
    assert np.abs(counts[[1, 3, 5]] - runs / 3).max() < 5 * se
    oc = np.bincount(offsets.ravel(), minlength=scans)
    assert len(oc) == scans and np.abs(oc - runs * views / scans).max() < 5 * np.sqrt(
        runs * views * (1 / scans) * (1 - 1 / scans))


def test_run_batch_stacks_lambdas_and_payloads_and_refuses_other_changes(monkeypatch):
    """run_batch's leaves: each config's lambdas, the given payload masses (else the arrays'
    mass); configs that differ in anything but LEAVES are refused before any work."""
    import types
    from avr.aor import run as R
    from avr.config import AORConfig
    seen = {}
    fake = types.SimpleNamespace(batched=lambda arrays, stacked, keys: seen.update(
        jax.tree.map(np.asarray, stacked)) or ({"accuracy": jnp.zeros(2)}, None))
    monkeypatch.setattr(R, "structure", lambda cfg, arrays: fake)
    arrays = types.SimpleNamespace(payload_mass=np.float32(0.73))
    cfgs = [AORConfig(proposed=dict(lambda_m=lm, lambda_e=le)) for lm, le in ((0.1, 0.5),
                                                                              (0.0, 2.0))]
    keys = jax.random.split(jax.random.key(0), 2)
    R.run_batch(cfgs, keys, arrays)
    np.testing.assert_allclose(seen["lambda_m"], [0.1, 0.0])
    np.testing.assert_allclose(seen["lambda_e"], [0.5, 2.0])
    np.testing.assert_allclose(seen["payload_mass"], [0.73, 0.73])
    R.run_batch(cfgs, keys, arrays, payload_mass=[1.5, 2.5])
    np.testing.assert_allclose(seen["payload_mass"], [1.5, 2.5])
    prepared = []                                       # no arrays: prepare(configs[0])
    monkeypatch.setattr(R, "prepare", lambda cfg: prepared.append(cfg) or arrays)
    R.run_batch(cfgs, keys)
    assert prepared == [cfgs[0]]
    np.testing.assert_allclose(seen["payload_mass"], [0.73, 0.73])
    other = AORConfig(eval=dict(runs=cfgs[0].eval.runs + 1))
    with pytest.raises(ValueError, match=r"run_batch: config 1 differs from config 0"):
        R.run_batch([cfgs[0], other], keys, arrays)
