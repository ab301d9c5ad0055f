"""avr.robot against independent references: C MuJoCo (mj_rne, mj_jacSite), a NumPy modified-DH
chain written here from the published table (FK, finite differences, potential energy), and
pytorch-kinematics. MJX compiles once per payload per session (module-scoped arms, chunk 8; the
persistent cache in conftest.py makes later runs cheap)."""
import numpy as np
import pytest

from avr import robot
from avr.robot import mjcf

# MJX runs in float32: |g| reaches ~80 N m, so 1e-5 relative is ~1e-3 N m.
GRAVITY_ATOL = 2e-3          # N m, MJX (float32) vs C MuJoCo / NumPy (float64)
JAC_ATOL = 2e-5              # m/rad per rad, MJX (float32) vs C MuJoCo / pk (float64)
FD_ATOL = 1e-5               # central differences (h = 1e-5, float64) vs analytic Jacobians
G0 = 9.80665

# Published modified-DH table (Franka docs), typed in again here rather than imported, so that a
# typo in avr/robot/mjcf.py cannot hide itself: (a, d, alpha) per joint, then the flange.
DH_REF = [(0, 0.333, 0), (0, 0, -np.pi / 2), (0, 0.316, np.pi / 2), (0.0825, 0, np.pi / 2),
          (-0.0825, 0.384, -np.pi / 2), (0, 0, np.pi / 2), (0.088, 0, np.pi / 2)]
FLANGE_REF = 0.107
# Gaz et al. 2019 masses and CoMs (link frames) of links 1..7 (panda.md).
MASS_REF = [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522]
COM_REF = [(0.003875, 0.002081, -0.04762), (-0.003141, -0.02872, 0.003495),
           (0.027518, 0.039252, -0.066502), (-0.05317, 0.104419, 0.027454),
           (-0.011953, 0.041065, -0.038437), (0.060149, -0.014117, -0.010517),
           (0.010517, -0.004252, 0.061597)]


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    t = np.eye(4)
    t[:3, 3] = x, y, z
    return t


def dh_frames(q):
    """Link frames 1..7 [7, 4, 4] of the modified-DH chain: T_i = Rx(alpha) Tx(a) Rz(q) Tz(d)."""
    t, out = np.eye(4), []
    for (a, d, alpha), qi in zip(DH_REF, q):
        t = t @ _rx(alpha) @ _trans(a, 0, 0) @ _rz(qi) @ _trans(0, 0, d)
        out.append(t)
    return np.array(out)


def dh_camera(q):
    """Camera optical frame [4, 4] = link 7 frame @ the mount (our choice, from mjcf)."""
    pos, rot = mjcf.camera_site_in_flange()
    mount = np.eye(4)
    mount[:3, :3], mount[:3, 3] = rot, pos
    return dh_frames(q)[-1] @ mount


def potential_energy(q):
    """U(q) = sum_i m_i g0 z_com_i over links 1..7 (payload none), J."""
    frames = dh_frames(q)
    z = [(f @ np.append(c, 1.0))[2] for f, c in zip(frames, COM_REF)]
    return G0 * float(np.dot(MASS_REF, z))


def potential_energy_hand_camera(q):
    """U(q) with the Franka Hand (0.73 kg, CoM (-0.01, 0, 0.03) in the hand frame, -45 deg about
    the flange z; fingers 2 x 0.015 kg at z = 0.0584, panda.md) and the D415 (72 g at the mount)."""
    hand = dh_frames(q)[-1] @ _trans(0, 0, FLANGE_REF) @ _rz(-np.pi / 4)
    parts = [(0.73, (-0.01, 0.0, 0.03)), (0.015, (0, 0, 0.0584)), (0.015, (0, 0, 0.0584)),
             (mjcf.CAMERA_MASS, tuple(mjcf.CAMERA_IN_HAND))]
    return potential_energy(q) + G0 * sum(m * (hand @ np.append(c, 1.0))[2] for m, c in parts)


def central_diff(fn, q, h=1e-5):
    cols = []
    for j in range(7):
        e = np.zeros(7)
        e[j] = h
        cols.append((fn(q + e) - fn(q - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def mujoco_reference(arm, qs):
    """C MuJoCo at rest: (qfrc_bias [Q, 7], mj_jacSite [Q, 6, 7])."""
    import mujoco
    m, d = arm.mj_model, None
    d = mujoco.MjData(m)
    g, jac = [], []
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for q in qs:
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, arm.site_id)
        g.append(d.qfrc_bias.copy())
        jac.append(np.vstack([jp, jr]))
    return np.array(g), np.array(jac)


@pytest.fixture(scope="module")
def arm_none():
    return robot.load_panda("none")


@pytest.fixture(scope="module")
def arm_cam():
    return robot.load_panda("hand+camera")


@pytest.fixture(scope="module")
def qs():
    # 8 configurations (one compiled chunk), away from the limits by 5 % of each range.
    rng = np.random.default_rng(7)
    span = mjcf.Q_MAX - mjcf.Q_MIN
    return rng.uniform(mjcf.Q_MIN + 0.05 * span, mjcf.Q_MAX - 0.05 * span, size=(8, 7))


@pytest.fixture(scope="module")
def terms_none(arm_none, qs):
    return robot.arm_terms(arm_none, qs)


@pytest.fixture(scope="module")
def terms_cam(arm_cam, qs):
    return robot.arm_terms(arm_cam, qs)


def test_dh_reference_home_pose():
    """At q = 0 the flange sits at x = 0.088, z = 0.333 + 0.316 + 0.384 - 0.107 = 0.926 m, with
    its z axis pointing down (the Panda's published zero pose)."""
    flange = dh_frames(np.zeros(7))[-1] @ _trans(0, 0, FLANGE_REF)
    np.testing.assert_allclose(flange[:3, 3], [0.088, 0.0, 0.926], atol=1e-12)
    np.testing.assert_allclose(flange[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)


@pytest.mark.parametrize("which", ["none", "cam"])
def test_mjx_matches_c_mujoco(which, arm_none, arm_cam, terms_none, terms_cam, qs):
    arm, terms = (arm_none, terms_none) if which == "none" else (arm_cam, terms_cam)
    g_ref, jac_ref = mujoco_reference(arm, qs)
    np.testing.assert_allclose(terms.gravity, g_ref, atol=GRAVITY_ATOL)
    np.testing.assert_allclose(terms.jacobian, jac_ref, atol=JAC_ATOL)
    assert np.abs(g_ref).max() > 10.0        # the comparison is not between two near-zeros


def test_payload_changes_gravity_only(terms_none, terms_cam):
    """The camera site is at the same mount for every payload: same J, different g."""
    np.testing.assert_allclose(terms_none.jacobian, terms_cam.jacobian, atol=1e-6)
    assert np.abs(terms_cam.gravity - terms_none.gravity).max() > 0.5


def test_gravity_is_gradient_of_published_potential(terms_none, qs):
    """g(q) = dU/dq with U from the published DH table and Gaz et al. masses / CoMs (NumPy)."""
    grad = np.array([central_diff(lambda x: np.array(potential_energy(x)), q) for q in qs])
    np.testing.assert_allclose(terms_none.gravity, grad, atol=GRAVITY_ATOL)


def test_payload_gravity_is_gradient_of_potential(terms_cam, qs):
    """hand+camera: g(q) = dU/dq with the hand, fingers and camera added to the NumPy potential."""
    grad = np.array([central_diff(lambda x: np.array(potential_energy_hand_camera(x)), q)
                     for q in qs])
    np.testing.assert_allclose(terms_cam.gravity, grad, atol=GRAVITY_ATOL)


@pytest.mark.parametrize("payload, extra", [("none", 0.0), ("hand", 0.76),
                                            ("hand+camera", 0.832)])
def test_payload_masses(payload, extra):
    """Total mass = links 0..7 (Gaz et al.) + hand 0.73 + fingers 2 x 0.015 (+ camera 0.072)."""
    import mujoco
    model = mujoco.MjModel.from_xml_string(robot.panda_mjcf(payload))
    assert model.body_subtreemass[0] == pytest.approx(0.629769 + sum(MASS_REF) + extra, abs=1e-9)


def test_fk_and_jacobian_against_dh_finite_differences(terms_cam, qs):
    """Camera pose equals the NumPy DH chain; J equals central differences of it (linear rows:
    d pos / dq; angular rows: vee(dR/dq R^T))."""
    for q, pos, rot, jac in zip(qs, terms_cam.site_pos, terms_cam.site_rot, terms_cam.jacobian):
        t = dh_camera(q)
        np.testing.assert_allclose(pos, t[:3, 3], atol=1e-6)
        np.testing.assert_allclose(rot, t[:3, :3], atol=1e-6)
        d_pos = central_diff(lambda x: dh_camera(x)[:3, 3], q)                   # [3, 7]
        d_rot = central_diff(lambda x: dh_camera(x)[:3, :3].reshape(9), q)       # [9, 7]
        omega = []
        for j in range(7):
            w = d_rot[:, j].reshape(3, 3) @ t[:3, :3].T                          # skew(omega)
            omega.append([w[2, 1], w[0, 2], w[1, 0]])
        fd = np.vstack([d_pos, np.array(omega).T])
        np.testing.assert_allclose(fd, np.asarray(jac, np.float64), atol=max(FD_ATOL, JAC_ATOL))


def test_jacobian_matches_pytorch_kinematics(terms_cam, qs):
    import torch
    chain = robot.pk_chain()
    jac_pk = chain.jacobian(torch.tensor(qs)).numpy()                            # [Q, 6, 7]
    np.testing.assert_allclose(terms_cam.jacobian, jac_pk, atol=JAC_ATOL)
    fk = chain.forward_kinematics(torch.tensor(qs)).get_matrix().numpy()
    np.testing.assert_allclose(terms_cam.site_pos, fk[:, :3, 3], atol=1e-6)


def test_manipulability_and_cost_terms(arm_cam, terms_cam, qs):
    _, jac_ref = mujoco_reference(arm_cam, qs)
    man_ref = np.sqrt(np.linalg.det(jac_ref @ np.swapaxes(jac_ref, 1, 2)))
    np.testing.assert_allclose(terms_cam.manipulability, man_ref, rtol=1e-4)
    j_m, j_e = robot.cost_terms_from(terms_cam)
    np.testing.assert_allclose(j_m, 1.0 / man_ref, rtol=1e-4)
    g_ref, _ = mujoco_reference(arm_cam, qs)
    np.testing.assert_allclose(j_e, np.sum(g_ref ** 2, axis=1), rtol=1e-4)
    # the public one-call form (arm, q) gives the same terms
    j_m1, j_e1 = robot.cost_terms(arm_cam, qs)
    np.testing.assert_allclose(j_m1, 1.0 / man_ref, rtol=1e-4)
    np.testing.assert_allclose(j_e1, np.sum(g_ref ** 2, axis=1), rtol=1e-4)


def test_manipulability_vanishes_at_singularity(arm_cam):
    """Elbow stretched (q4 at its limit -0.0698) with the wrist aligned (q5 = q6 = 0): joints 1,
    3, 5, 7 nearly share one axis, man drops by > 100x from the 'ready' posture; single [7] q in
    gives a scalar out."""
    ready = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    stretched = np.array([0.0, 0.0, 0.0, -0.0698, 0.0, 0.0, 0.0])
    man = robot.manipulability(arm_cam, np.stack([ready, stretched]))
    assert man.shape == (2,)
    assert man[0] > 0.05 and man[1] < man[0] / 100.0
    single = robot.manipulability(arm_cam, stretched)
    assert np.shape(single) == () and single == pytest.approx(man[1], rel=1e-5, abs=1e-9)


def test_bad_q_raises_or_flags(arm_cam, qs):
    with pytest.raises(robot.JointError, match=r"shape \(3, 6\)"):
        robot.gravity_torque(arm_cam, np.zeros((3, 6)))
    with pytest.raises(robot.JointError, match=r"shape \(2, 2, 7\)"):
        robot.gravity_torque(arm_cam, np.zeros((2, 2, 7)))
    bad = qs[:3].copy()
    bad[1, 2] = np.nan
    with pytest.raises(robot.JointError, match=r"q\[1, 2\] = nan is not finite \(joint3\)"):
        robot.jacobian(arm_cam, bad)
    bad[1, 2] = 0.0
    bad[2, 3] = 0.5                  # joint 4 must be <= -0.0698
    with pytest.raises(robot.JointError, match=r"q\[2, 3\] = 0.5 rad is outside joint4's range"):
        robot.manipulability(arm_cam, bad)
    flagged = robot.arm_terms(arm_cam, bad, check="flag")
    assert np.isnan(flagged.gravity[2]).all() and np.isnan(flagged.manipulability[2])
    np.testing.assert_allclose(flagged.gravity[:2], robot.gravity_torque(arm_cam, bad[:2]))


def test_hemisphere_viewpoints_geometry():
    centre = np.array([0.5, 0.1, 0.02])
    v = robot.hemisphere_viewpoints(60, radius=0.6, centre=centre, min_elevation_deg=10.0)
    assert len(v) == 60
    offset = v.position - centre
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), 0.6, atol=1e-12)
    elev = np.degrees(np.arcsin(offset[:, 2] / 0.6))
    assert elev.min() >= 10.0 and elev.max() <= 90.0
    rot = v.rotation
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot[:, :, 2], -offset / 0.6, atol=1e-12)   # optical axis -> centre
    assert np.all(rot[:, 2, 0] == pytest.approx(0.0, abs=1e-12))         # image x horizontal
    assert np.all(rot[:, 2, 1] < 0)                                      # image y points down
    # Even spread: nearest-neighbour distances within a factor 2 of each other.
    dist = np.linalg.norm(offset[:, None] - offset[None], axis=-1) + np.eye(60) * 9
    nn = dist.min(axis=1)
    assert nn.max() / nn.min() < 2.0
    with pytest.raises(ValueError, match="radius"):
        robot.hemisphere_viewpoints(10, radius=-1.0)


@pytest.fixture(scope="module")
def ik_case(arm_cam, qs):
    """Targets from the camera pose of 6 known configurations, plus one 2 m away."""
    import mujoco
    m, d = arm_cam.mj_model, mujoco.MjData(arm_cam.mj_model)
    poses = []
    for q in qs[:6]:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        t = np.eye(4)
        t[:3, :3] = d.site_xmat[arm_cam.site_id].reshape(3, 3)
        t[:3, 3] = d.site_xpos[arm_cam.site_id]
        poses.append(t)
    far = np.eye(4)
    far[:3, 3] = [2.0, 0.0, 0.3]
    poses.append(far)
    poses = np.array(poses)
    return poses, robot.solve_ik(arm_cam, poses, restarts=8, seed=1)


def test_ik_round_trip(arm_cam, ik_case):
    """Every IK solution, put through C MuJoCo's FK, reaches its target within 1 mm and 0.5 deg
    and lies within the limits; the out-of-reach target is flagged and gets NaN."""
    import mujoco
    poses, res = ik_case
    assert res.reachable[:6].sum() >= 5 and not res.reachable[6]
    assert np.isnan(res.q[6]).all() and np.isnan(res.j_e[6])
    m, d = arm_cam.mj_model, mujoco.MjData(arm_cam.mj_model)
    for v in np.flatnonzero(res.reachable):
        q = res.q[v]
        assert np.all(q >= mjcf.Q_MIN) and np.all(q <= mjcf.Q_MAX)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        assert np.linalg.norm(d.site_xpos[arm_cam.site_id] - poses[v, :3, 3]) <= 1e-3
        rel = d.site_xmat[arm_cam.site_id].reshape(3, 3).T @ poses[v, :3, :3]
        angle = np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))
        assert angle <= 0.5
    # The reported cost terms are those of the returned q (C MuJoCo reference).
    ok = res.reachable
    g_ref, jac_ref = mujoco_reference(arm_cam, res.q[ok])
    np.testing.assert_allclose(res.j_e[ok], np.sum(g_ref ** 2, 1), rtol=1e-4)
    man_ref = np.sqrt(np.linalg.det(jac_ref @ np.swapaxes(jac_ref, 1, 2)))
    np.testing.assert_allclose(res.manipulability[ok], man_ref, rtol=1e-4)


def test_viewpoint_table_cached(arm_cam, tmp_path):
    views = robot.hemisphere_viewpoints(6, centre=(0.4, 0.0, 0.05), min_elevation_deg=40.0)
    t1 = robot.viewpoint_table(arm_cam, views, restarts=4, cache_dir=tmp_path)
    files = list(tmp_path.glob("viewtable-*.npz"))
    assert len(files) == 1 and t1.key in files[0].name
    assert t1.reachable.any()
    t2 = robot.viewpoint_table(arm_cam, views.poses, restarts=4, cache_dir=tmp_path)
    assert t2.key == t1.key
    for f in t1.keys():
        np.testing.assert_array_equal(t1[f], t2[f])
    ok = t1.reachable
    np.testing.assert_allclose(t1["j_m"][ok], 1.0 / t1.manipulability[ok], rtol=1e-6)
    other = robot.table.table_key(arm_cam, views.poses, dict(restarts=5, roll_samples=1, lam=0.0,
                                                             base_keepout=0.2,
                                                             seed=0, payload="hand+camera"))
    assert other != t1.key
    # A camera 5 cm from the base axis is inside the base keep-out: unreachable, NaN row.
    near = views.poses[:1].copy()
    near[0, :3, 3] = [0.05, 0.0, 0.6]
    t3 = robot.viewpoint_table(arm_cam, near, restarts=4, cache_dir=tmp_path)
    assert not t3.reachable[0] and np.isnan(t3.q[0]).all()


def test_trajectory_energy_is_potential_difference(arm_none):
    """Rest to rest without friction, int qdot^T tau dt = U(q1) - U(q0) (U from the DH chain)."""
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    q1 = np.array([0.6, 0.3, -0.4, -1.2, 0.5, 2.2, -0.3])
    w = robot.trajectory_energy(arm_none, q0, q1, duration=1.5, steps=801)
    du = potential_energy(q1) - potential_energy(q0)
    assert abs(du) > 1.0
    assert w == pytest.approx(du, rel=1e-3)
    positive = robot.trajectory_energy(arm_none, q0, q1, duration=1.5, steps=801, mode="positive")
    assert positive >= max(w, 0.0)
    pair = robot.pairwise_trajectory_energy(arm_none, np.stack([q0, q1, np.full(7, np.nan)]),
                                            duration=1.5, steps=801)
    assert pair[0, 1] == pytest.approx(w, rel=1e-9) and pair[1, 0] == pytest.approx(-w, rel=1e-3)
    assert pair[0, 0] == 0.0 and np.isnan(pair[2]).all() and np.isnan(pair[:, 2]).all()


def test_one_compiled_program_for_any_batch(arm_cam, qs):
    """[7], [3, 7] and [13, 7] (two chunks, padded) all run the one compiled chunk program."""
    from avr.robot.arm import _compiled
    fn = _compiled(arm_cam)
    robot.gravity_torque(arm_cam, qs[0])
    before = fn._cache_size()
    g13 = robot.gravity_torque(arm_cam, np.concatenate([qs, qs[:5]]))
    robot.jacobian(arm_cam, qs[:3])
    assert fn._cache_size() == before == 1
    np.testing.assert_allclose(g13[8:], g13[:5], atol=1e-6)


@pytest.mark.slow
def test_traced_q_flags_bad_rows_with_nan(arm_cam, qs):
    """Inside the caller's jit, a bad row cannot raise: it comes back NaN, good rows exact."""
    import jax
    bad = qs[:2].copy()
    bad[1, 3] = 0.5
    g = np.asarray(jax.jit(lambda q: robot.gravity_torque(arm_cam, q))(bad))
    assert np.isnan(g[1]).all()
    np.testing.assert_allclose(g[0], robot.gravity_torque(arm_cam, qs[0]), atol=1e-4)
