"""Segmentation (table-plane removal + Euclidean clustering) and the object catalogue."""
import numpy as np
import pytest

from avr.aor import geometry, objects, segmentation, sensor


@pytest.mark.parametrize("plane", ["known", "ransac"])
def test_two_object_scene_segments_into_pure_clusters(plane):
    scene = objects.make_scene([("mug", 0.06, 0.08, 0.4), ("bottle", -0.05, -0.09, 0.0)])
    pose = sensor.viewpoint_pose(np.deg2rad(-20), np.deg2rad(45), 0.6, (0.0, 0.0, 0.06))
    cloud = sensor.scan(scene, pose, rng=0, intrinsics=sensor.Intrinsics.d415(128, 96))
    clusters = segmentation.segment_scene(cloud.points, plane=plane, rng=1)
    assert len(clusters) == 2
    found = set()
    for c in clusters:
        labels = cloud.labels[c.indices]
        # pure: every point of a cluster comes from one object
        assert np.all(labels == labels[0]) and labels[0] >= 0
        obj = scene.objects[labels[0]]
        found.add(int(labels[0]))
        # complete: the cluster holds the object's points above the table threshold
        above = (cloud.labels == labels[0]) & (cloud.points[:, 2] > segmentation.PLANE_THRESHOLD + 0.004)
        assert np.isin(np.nonzero(above)[0], c.indices).mean() > 0.98
        assert np.hypot(c.centroid[0] - obj.x, c.centroid[1] - obj.y) < 0.05
    assert found == {0, 1}


def test_ransac_recovers_a_tilted_plane():
    rng = np.random.default_rng(0)
    n_true = np.array([0.1, -0.2, 1.0])
    n_true /= np.linalg.norm(n_true)
    basis = np.linalg.svd(n_true[None])[2][1:]
    plane = rng.uniform(-0.3, 0.3, (600, 2)) @ basis + 0.02 * n_true \
        + rng.normal(0, 0.001, (600, 1)) * n_true
    clutter = rng.uniform(-0.1, 0.1, (150, 3)) + np.array([0, 0, 0.15])
    pts = np.concatenate([plane, clutter])
    normal, offset, inliers = segmentation.ransac_plane(pts, rng=2)
    assert abs(normal @ n_true) > 0.999
    assert abs(offset + 0.02) < 0.002
    assert inliers[:600].mean() > 0.99 and inliers[600:].mean() < 0.05


def test_euclidean_clusters_against_brute_force_components():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(c, 0.01, (40, 3)) for c in ([0, 0, 0], [0.2, 0, 0], [0, 0.2, 0])]
                         + [rng.uniform(-0.3, 0.5, (10, 3))])
    r = 0.02
    clusters = segmentation.euclidean_clusters(pts, radius=r, min_points=1)
    # brute-force flood fill
    n = len(pts)
    adj = np.linalg.norm(pts[:, None] - pts[None], axis=-1) <= r
    label = -np.ones(n, int)
    for s in range(n):
        if label[s] >= 0:
            continue
        stack, label[s] = [s], s
        while stack:
            i = stack.pop()
            for j in np.nonzero(adj[i] & (label < 0))[0]:
                label[j] = s
                stack.append(j)
    ref = sorted(sorted(np.nonzero(label == l)[0].tolist()) for l in np.unique(label))
    got = sorted(sorted(c.indices.tolist()) for c in clusters)
    assert got == ref
    sizes = [c.size for c in segmentation.euclidean_clusters(pts, radius=r, min_points=20)]
    assert sizes == sorted(sizes, reverse=True) and all(s >= 20 for s in sizes)
    with pytest.raises(ValueError, match="radius"):
        segmentation.euclidean_clusters(pts, radius=0.0)


def test_catalogue_and_hypotheses():
    names = objects.class_names()
    assert len(names) == 23 and len(set(names)) == 23
    for required in ("mug", "bottle", "handlebottle", "glasses", "pot", "brush"):
        assert required in names
    assert objects.num_hypotheses() == 276
    h = objects.hypotheses()
    assert h.shape == (276, 2)
    np.testing.assert_array_equal(objects.hypothesis_index(h[:, 0], h[:, 1]), np.arange(276))
    assert sum(c.symmetric for c in objects.catalogue()) >= 5
    with pytest.raises(ValueError, match="unknown object class 'cup'"):
        objects.class_index("cup")


def test_symmetric_classes_render_identically_under_yaw():
    intr = sensor.Intrinsics.d415(48, 36)
    pose = sensor.viewpoint_pose(0.3, np.deg2rad(35), 0.5, (0.0, 0.0, 0.06))
    for i, cls in enumerate(objects.catalogue()):
        a = sensor.render(objects.make_scene([(i, 0, 0, 0.0)]), pose, intr)
        b = sensor.render(objects.make_scene([(i, 0, 0, 1.1)]), pose, intr)
        same = np.allclose(a.depth, b.depth, atol=1e-9)
        if cls.symmetric:
            assert same, cls.name
        elif cls.yaw_period == np.pi:
            c = sensor.render(objects.make_scene([(i, 0, 0, np.pi)]), pose, intr)
            assert np.allclose(a.depth, c.depth, atol=1e-9), cls.name
            assert not same, cls.name
        else:
            assert not same, cls.name


def test_orientation_costs_hand_values():
    # eq. (3): 2 arccos |<p, q>| with p, q yaw quaternions; yaw 0 vs 90 deg -> 90 deg
    assert np.isclose(geometry.quaternion_distance(geometry.yaw_to_quaternion(0.0),
                                                   geometry.yaw_to_quaternion(np.pi / 2)), np.pi / 2)
    # q and -q are the same rotation
    q = np.array([0.5, 0.5, 0.5, 0.5])
    assert np.isclose(geometry.quaternion_distance(q, -q), 0.0)
    # 30 vs 330 deg is 60 deg, not 300
    assert np.isclose(objects.orientation_cost(objects.class_index("mug"), np.deg2rad(30), np.deg2rad(330)),
                      np.deg2rad(60))
    assert objects.orientation_cost(objects.class_index("bottle"), 0.0, 2.0) == 0.0
    assert np.isclose(objects.orientation_cost(objects.class_index("book"), 0.0, np.pi), 0.0)
    C = objects.hypothesis_cost_matrix(5.0)
    assert C.shape == (276, 276) and np.all(np.diag(C) == 0) and C[0, 12] == 5.0


def test_make_scene_errors():
    with pytest.raises(ValueError, match="overlap"):
        objects.make_scene([("mug", 0, 0, 0), ("bottle", 0.03, 0, 0)])
    with pytest.raises(ValueError, match="off the table"):
        objects.make_scene([("mug", 2.0, 0, 0)])
