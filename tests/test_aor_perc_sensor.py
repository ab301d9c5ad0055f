"""Ray caster and depth camera (avr.aor.sensor) against analytic distances, and the view grid."""
import numpy as np
import pytest

from avr.aor import geometry, objects, recognition, sensor


def _rays(n, rng, origin_box=0.5):
    o = rng.uniform(-origin_box, origin_box, (n, 3)) + np.array([0.0, 0.0, 1.0])
    target = rng.uniform(-0.08, 0.08, (n, 3))
    return o, target - o


def test_plane_depth_image_matches_analytic():
    # Camera 0.5 m above the bare table looking straight down: depth = 0.5 at every pixel.
    intr = sensor.Intrinsics.d415(32, 24)
    pose = geometry.look_at((0.0, 0.0, 0.5), (0.0, 0.0, 0.0))
    img = sensor.render(objects.make_scene([]), pose, intr)
    np.testing.assert_allclose(img.depth, 0.5, atol=1e-12)
    assert np.all(img.labels == sensor.LABEL_TABLE)
    np.testing.assert_allclose(img.normals.reshape(-1, 3), np.tile([0, 0, 1.0], (32 * 24, 1)))
    # Tilted camera: the hit of every pixel lies on z = 0 and on the pixel's ray.
    pose = sensor.viewpoint_pose(0.3, np.deg2rad(40), 0.8, (0.0, 0.0, 0.0))
    cloud = sensor.scan(objects.make_scene([]), pose, noise=sensor.DepthNoise.none(), intrinsics=intr)
    np.testing.assert_allclose(cloud.points[:, 2], 0.0, atol=1e-12)
    rays = sensor.camera_rays(intr)[cloud.pixels] @ pose[:3, :3].T
    t = -pose[2, 3] / rays[:, 2]
    np.testing.assert_allclose(cloud.points, pose[:3, 3] + t[:, None] * rays, atol=1e-12)


def test_sphere_and_cylinder_analytic():
    rng = np.random.default_rng(0)
    o, d = _rays(2000, rng)
    c, r = np.array([0.01, -0.02, 0.03]), 0.05
    t, n = sensor.raycast_primitives(objects.ellipsoid(c, (r, r, r)), o, d)
    # analytic ray-sphere
    oc = o - c
    a = np.sum(d * d, 1)
    b = np.sum(oc * d, 1)
    cc = np.sum(oc * oc, 1) - r * r
    disc = b * b - a * cc
    hit = disc >= 0
    t_ref = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    assert hit.sum() > 500 and (~hit).sum() > 100
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], t_ref[hit], rtol=1e-10)
    p = o[hit] + t[hit, None] * d[hit]
    np.testing.assert_allclose(n[hit], (p - c) / r, atol=1e-9)   # outward faces the camera
    # Closed cylinder of radius 4 cm, height 10 cm (side + top disk): analytic by slabs.
    cyl = objects.revolved([(0, 0), (0.04, 0), (0.04, 0.1), (0, 0.1)])
    t, _ = sensor.raycast_primitives(cyl, o, d)
    # reference: smallest t on the side (x^2 + y^2 = r^2, 0 <= z <= h) or the caps
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    cc = o[:, 0] ** 2 + o[:, 1] ** 2 - 0.04 ** 2
    disc = b * b - a * cc
    ts = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    zs = o[:, 2] + ts * d[:, 2]
    ts = np.where((zs >= 0) & (zs <= 0.1), ts, np.inf)
    caps = []
    for zc in (0.0, 0.1):
        tc = (zc - o[:, 2]) / d[:, 2]
        xy = o[:, :2] + tc[:, None] * d[:, :2]
        caps.append(np.where(np.sum(xy * xy, 1) <= 0.04 ** 2, tc, np.inf))
    t_ref = np.minimum(ts, np.minimum(*caps))
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(t_ref))
    f = np.isfinite(t)
    assert f.sum() > 300
    np.testing.assert_allclose(t[f], t_ref[f], rtol=1e-10)


def test_box_and_torus_hits_lie_on_surface_and_are_first():
    rng = np.random.default_rng(1)
    o, d = _rays(1500, rng)
    # Box: slab method reference.
    half = np.array([0.05, 0.03, 0.02])
    t, _ = sensor.raycast_primitives(objects.box((0, 0, 0.02), half), o, d)
    lo, hi = np.array([-0.05, -0.03, 0.0]), np.array([0.05, 0.03, 0.04])
    t0, t1 = (lo - o) / d, (hi - o) / d
    tn, tf = np.minimum(t0, t1).max(1), np.maximum(t0, t1).min(1)
    ref = np.where(tf >= tn, tn, np.inf)
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
    np.testing.assert_allclose(t[np.isfinite(t)], ref[np.isfinite(t)], rtol=1e-10)
    # Torus (major 5 cm, minor 1.5 cm, axis z): hits satisfy the implicit equation, and sampling
    # along each ray before the hit never enters the solid torus (it is the first hit).
    tor = objects.torus((0, 0, 0), 0.05, 0.015)
    t, _ = sensor.raycast_primitives(tor, o, d)
    f = np.isfinite(t)
    assert f.sum() > 100
    p = o[f] + t[f, None] * d[f]
    sdf = np.hypot(np.hypot(p[:, 0], p[:, 1]) - 0.05, p[:, 2]) - 0.015
    np.testing.assert_allclose(sdf, 0.0, atol=1e-7)
    s = np.linspace(0, 1, 400)[None, :, None]
    for rows, tmax in ((np.nonzero(f)[0], t[f]), (np.nonzero(~f)[0], np.full((~f).sum(), 3.0))):
        q = o[rows, None] + s * (tmax[:, None, None] * (1 - 1e-6)) * d[rows, None]
        sdf = np.hypot(np.hypot(q[..., 0], q[..., 1]) - 0.05, q[..., 2]) - 0.015
        assert np.all(sdf > -1e-9)


def test_depth_noise_statistics_on_plane():
    intr = sensor.Intrinsics.d415(64, 48)
    pose = geometry.look_at((0.0, 0.0, 0.5), (0.0, 0.0, 0.0))   # the view stays on the table
    noise = sensor.DepthNoise(sigma0=0.001, k=0.004, dropout=0.2)
    cloud = sensor.scan(objects.make_scene([]), pose, rng=5, noise=noise, intrinsics=intr)
    frac = len(cloud.points) / intr.num_pixels
    assert 0.75 < frac < 0.85                    # 20 % dropout
    z = 0.5 - cloud.points[:, 2]                 # depth along the optical axis (camera at z = 0.5)
    sigma = 0.001 + 0.004 * 0.25
    assert abs(z.mean() - 0.5) < 4 * sigma / np.sqrt(len(z))
    assert abs(z.std() / sigma - 1.0) < 0.1


def test_scene_labels_and_occlusion():
    # A can in front of a bottle, seen from the side: the bottle's lower part is hidden.
    scene = objects.make_scene([("can", 0.0, 0.0, 0.0), ("bottle", -0.15, 0.0, 0.0)])
    pose = geometry.look_at((0.6, 0.0, 0.05), (0.0, 0.0, 0.05))
    img = sensor.render(scene, pose, sensor.Intrinsics.d415(80, 60))
    centre = img.labels[30, 40]
    assert centre == 0                           # the can occludes the bottle at the image centre
    assert np.any(img.labels == 1)               # the bottle's top shows above the can
    d0 = img.depth[img.labels == 0].min()
    assert abs(d0 - (0.6 - 0.033)) < 0.003       # nearest can point ~ its radius in front


def test_view_grid_geometry():
    grid = recognition.ViewGrid.ring(60.0, (20.0, 50.0), radius=0.6, look_height=0.08)
    assert grid.num == 12
    poses = grid.poses((0.1, -0.05))
    centre = np.array([0.1, -0.05, 0.08])
    for v, pose in enumerate(poses):
        eye = pose[:3, 3]
        np.testing.assert_allclose(np.linalg.norm(eye - centre), 0.6, atol=1e-12)
        np.testing.assert_allclose(pose[:3, 2], (centre - eye) / 0.6, atol=1e-12)   # optical axis
        np.testing.assert_allclose(np.arcsin((eye[2] - 0.08) / 0.6), grid.elevation[v], atol=1e-12)
        np.testing.assert_allclose(recognition.camera_azimuth(eye, centre[:2]),
                                   np.angle(np.exp(1j * grid.azimuth[v])), atol=1e-12)
        assert pose[2, 1] < 0   # image y (down) points downwards in the world: table +z is up
    assert grid.azimuth_index.tolist() == list(range(6)) * 2
    assert grid.elevation_index.tolist() == [0] * 6 + [1] * 6
    with pytest.raises(ValueError, match="divide 360"):
        recognition.ViewGrid.ring(70.0, (20.0,))
    with pytest.raises(ValueError, match="elevations"):
        recognition.ViewGrid((0.0,), (95.0,))


def test_scaled_instance_matches_transformed_primitives():
    # A mug instance (torus handle included) scaled 1.2 radially, 0.85 vertically, yawed and moved,
    # against the same primitives with the transform folded into their affine maps.
    sr, sh, yaw, pos = 1.2, 0.85, 0.7, np.array([0.05, -0.03, 0.0])
    scene = objects.make_scene([("mug", pos[0], pos[1], yaw, sr, sh)])
    lin = geometry.rot_z(yaw) @ np.diag([sr, sr, sh])
    prims = [objects.Primitive(p.kind, np.concatenate([lin @ p.affine[:, :3],
                                                       (lin @ p.affine[:, 3] + pos)[:, None]], 1), p.params)
             for p in objects.get_class("mug").primitives]
    rng = np.random.default_rng(7)
    o = rng.uniform(-0.4, 0.4, (1500, 3)) + np.array([0.0, 0.0, 0.5])
    d = rng.uniform(-0.1, 0.1, (1500, 3)) + np.array([0.05, -0.03, 0.05]) - o
    hits = sensor.raycast(scene, o, d, include_table=False)
    t_ref, n_ref = sensor.raycast_primitives(prims, o, d)
    f = np.isfinite(t_ref)
    assert f.sum() > 200
    np.testing.assert_array_equal(np.isfinite(hits.t), f)
    np.testing.assert_allclose(hits.t[f], t_ref[f], rtol=1e-9)
    np.testing.assert_allclose(hits.normals[f], n_ref[f], atol=1e-7)
    with pytest.raises(ValueError, match="scales must be > 0"):
        objects.make_scene([("mug", 0, 0, 0, 0.0, 1.0)])
