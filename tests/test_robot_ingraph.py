"""avr.robot.ingraph (MJX terms, payload mass as a leaf, JAX IK) against the existing
viewpoint table (pytorch-kinematics IK + MJX terms) and C MuJoCo. MJX compiles slowly on CPU:
few viewpoints, fixed shapes (one compile each, reused through the persistent cache), the IK
behind --runslow."""
import numpy as np
import pytest

from avr import robot
from avr.robot import ingraph

V = 6                       # viewpoints: fixed so that compiled programs are reused
TABLE_RTOL = 1e-5           # same float32 MJX kernels, different program (lax.map vs chunked)
MUJOCO_RTOL = 1e-4          # float32 MJX vs float64 C MuJoCo (as tests/test_robot.py)
POS_TOL, ROT_TOL_DEG = 1e-3, 0.5   # the pytorch-kinematics IK's acceptance (avr/robot/ik.py)


def c_mujoco(arm, qs, hand_mass=None):
    """(||g||^2 [V], 1 / sqrt(det(J J^T)) [V], site positions [V, 3], site rotations) by C
    MuJoCo (mj_forward, mj_jacSite), optionally with the hand's mass changed."""
    import mujoco
    m = arm.mj_model.__copy__() if hasattr(arm.mj_model, "__copy__") else arm.mj_model
    m = mujoco.MjModel.from_xml_string(arm.mjcf)
    if hand_mass is not None:
        m.body_mass[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")] = hand_mass
    d = mujoco.MjData(m)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    je, jm, pos, rot = [], [], [], []
    for q in qs:
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, arm.site_id)
        j = np.vstack([jp, jr])
        je.append(np.sum(d.qfrc_bias ** 2))
        jm.append(1.0 / np.sqrt(np.linalg.det(j @ j.T)))
        pos.append(d.site_xpos[arm.site_id].copy())
        rot.append(d.site_xmat[arm.site_id].reshape(3, 3).copy())
    return np.array(je), np.array(jm), np.array(pos), np.array(rot)


@pytest.fixture(scope="module")
def arm():
    return robot.load_panda("hand+camera")


@pytest.fixture(scope="module")
def table(arm, tmp_path_factory):
    views = robot.hemisphere_viewpoints(V, centre=(0.45, 0.0, 0.05), min_elevation_deg=25.0,
                                        radius=0.4)
    return views, robot.viewpoint_table(arm, views, restarts=8, seed=3,
                                        cache_dir=tmp_path_factory.mktemp("vt"))


@pytest.fixture(scope="module")
def terms_fn():
    import jax
    # one program: payload masses [2] x configurations [V, 7], vmapped over the masses
    return jax.jit(jax.vmap(lambda am, mass, qs: ingraph.terms_at(
        ingraph.with_payload_mass(am, mass), qs, 0.05, 0.3), in_axes=(None, 0, None)))


def test_ingraph_terms_equal_the_table_and_c_mujoco(arm, table, terms_fn):
    _, tab = table
    ok = tab.reachable
    assert ok.sum() >= 3
    am = ingraph.arm_model(arm)
    hand = float(ingraph.payload_mass(am))
    assert hand == pytest.approx(0.73)
    qs = np.where(ok[:, None], tab.q, 0.5 * (arm.q_min + arm.q_max)).astype(np.float32)
    out = terms_fn(am, np.array([hand, 2.0], np.float32), qs)
    j_m, j_e = np.asarray(out["j_m"]), np.asarray(out["j_e"])              # [2, V]
    np.testing.assert_allclose(j_m[0][ok], tab.j_m[ok], rtol=TABLE_RTOL)
    np.testing.assert_allclose(j_e[0][ok], tab.j_e[ok], rtol=TABLE_RTOL)
    je_ref, jm_ref, _, _ = c_mujoco(arm, qs)
    np.testing.assert_allclose(j_e[0], je_ref, rtol=MUJOCO_RTOL)
    np.testing.assert_allclose(j_m[0], jm_ref, rtol=MUJOCO_RTOL)
    # the payload leaf: C MuJoCo with the hand's mass set to 2 kg; J_M does not depend on mass
    je_heavy, _, _, _ = c_mujoco(arm, qs, hand_mass=2.0)
    np.testing.assert_allclose(j_e[1], je_heavy, rtol=MUJOCO_RTOL)
    assert np.all(j_e[1] > j_e[0])
    np.testing.assert_allclose(j_m[1], j_m[0], rtol=1e-6)
    # view cost = avr.aor.task.view_costs with the means as references
    from avr.aor.task import view_costs
    ref = view_costs(j_m[0], j_e[0], 0.05, 0.3, j_m[0].mean(), j_e[0].mean())
    np.testing.assert_allclose(np.asarray(out["view_cost"])[0], ref, rtol=1e-5)


@pytest.mark.slow
def test_jax_ik_reaches_the_pytorch_kinematics_accuracy_and_moves_with_the_base(arm, table):
    """The JAX DLS IK (same random starts as a pk solve) reaches every target the pk IK reaches,
    within 1 mm and 0.5 deg by C MuJoCo's FK; shifting the base and the targets together gives
    the same joint solution; J_M, J_E of its q equal C MuJoCo's."""
    import jax
    import jax.numpy as jnp
    views, tab = table
    am = ingraph.arm_model(arm)
    rng = np.random.default_rng(3)
    starts = rng.uniform(arm.q_min, arm.q_max, size=(4, 7))
    starts[0] = 0.5 * (arm.q_min + arm.q_max)
    fn = jax.jit(lambda am, poses, base, starts: ingraph.viewpoint_terms(
        am, poses, base, starts, 0.05, 0.3))
    poses = jnp.asarray(views.poses, jnp.float32)
    res = {k: np.asarray(v) for k, v in fn(am, poses, jnp.zeros(3), starts).items()}
    assert np.all(res["reachable"][tab.reachable])
    ok = res["reachable"]
    je_ref, jm_ref, pos, rot = c_mujoco(arm, res["q"][ok])
    assert np.all(np.linalg.norm(pos - views.poses[ok, :3, 3], axis=1) <= POS_TOL)
    rel = np.swapaxes(rot, 1, 2) @ views.poses[ok, :3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.all(ang <= ROT_TOL_DEG)
    print(f"\nJAX DLS IK: {int(ok.sum())} of {len(ok)} viewpoints reached (pk: "
          f"{int(tab.reachable.sum())}); max position error "
          f"{1e3 * np.linalg.norm(pos - views.poses[ok, :3, 3], axis=1).max():.4f} mm, max "
          f"rotation error {ang.max():.4f} deg (C MuJoCo FK)")
    assert np.all(res["q"][ok] >= arm.q_min - 1e-6) and np.all(res["q"][ok] <= arm.q_max + 1e-6)
    np.testing.assert_allclose(res["j_e"][ok], je_ref, rtol=MUJOCO_RTOL)
    np.testing.assert_allclose(res["j_m"][ok], jm_ref, rtol=MUJOCO_RTOL)
    # base placement: targets given in the table frame; base and targets moved by the same d
    d = np.array([0.05, -0.04, 0.0], np.float32)
    moved = poses.at[:, :3, 3].add(d)
    res2 = {k: np.asarray(v) for k, v in fn(am, moved, jnp.asarray(d), starts).items()}
    np.testing.assert_array_equal(res2["reachable"], ok)
    np.testing.assert_allclose(res2["q"][ok], res["q"][ok], atol=1e-3)
