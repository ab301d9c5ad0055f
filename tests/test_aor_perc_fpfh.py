"""FPFH (avr.aor.fpfh) against Open3D's compute_fpfh_feature (tests/data reference) and against an
independent per-point Python loop written from the PCL/Open3D source description."""
import math
from pathlib import Path

import numpy as np
import pytest

from avr.aor import fpfh

DATA = Path(__file__).resolve().parent / "data" / "aor_fpfh_open3d.npz"


# -- independent slow reference ----------------------------------------------------------------

def _pair_loop(ps, ns, pt, nt):
    """Open3D ComputePairFeatures, scalar, straight from the C++ control flow."""
    d = [pt[i] - ps[i] for i in range(3)]
    dist = math.sqrt(sum(x * x for x in d))
    if dist == 0.0:
        return (0.0, 0.0, 0.0, 0.0)
    n1, n2 = list(ns), list(nt)
    angle1 = sum(n1[i] * d[i] for i in range(3)) / dist
    angle2 = sum(n2[i] * d[i] for i in range(3)) / dist
    if math.acos(min(1.0, abs(angle1))) > math.acos(min(1.0, abs(angle2))):
        n1, n2 = n2, n1
        d = [-x for x in d]
        f3 = -angle2
    else:
        f3 = angle1
    v = [d[1] * n1[2] - d[2] * n1[1], d[2] * n1[0] - d[0] * n1[2], d[0] * n1[1] - d[1] * n1[0]]
    vn = math.sqrt(sum(x * x for x in v))
    if vn == 0.0:
        return (0.0, 0.0, 0.0, 0.0)
    v = [x / vn for x in v]
    w = [n1[1] * v[2] - n1[2] * v[1], n1[2] * v[0] - n1[0] * v[2], n1[0] * v[1] - n1[1] * v[0]]
    f2 = sum(v[i] * n2[i] for i in range(3))
    f1 = math.atan2(sum(w[i] * n2[i] for i in range(3)), sum(n1[i] * n2[i] for i in range(3)))
    return (f1, f2, f3, dist)


def _fpfh_loop(points, normals, radius, convention):
    P = len(points)
    nbrs = []
    for p in range(P):
        d2 = np.sum((points - points[p]) ** 2, axis=1)
        nbrs.append([(q, d2[q]) for q in range(P) if q != p and d2[q] <= radius * radius])
    spfh = np.zeros((P, 33))
    for p in range(P):
        k = len(nbrs[p])
        for q, _ in nbrs[p]:
            f1, f2, f3, _ = _pair_loop(points[p], normals[p], points[q], normals[q])
            b1 = min(10, max(0, int(math.floor(11 * (f1 + math.pi) / (2 * math.pi)))))
            b2 = min(10, max(0, int(math.floor(11 * (f2 + 1.0) * 0.5))))
            b3 = min(10, max(0, int(math.floor(11 * (f3 + 1.0) * 0.5))))
            spfh[p, b1] += 100.0 / k
            spfh[p, 11 + b2] += 100.0 / k
            spfh[p, 22 + b3] += 100.0 / k
    out = np.zeros((P, 33))
    for p in range(P):
        if not nbrs[p]:
            continue
        acc = np.zeros(33)
        for q, d2 in nbrs[p]:
            if d2 > 0:
                acc += spfh[q] / d2
        for s in range(3):
            tot = acc[11 * s:11 * (s + 1)].sum()
            if tot > 0:
                acc[11 * s:11 * (s + 1)] *= 100.0 / tot
        out[p] = acc + (spfh[p] if convention == "open3d" else 0.0)
    return out


# -- tests ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("cloud", ["random", "surface"])
@pytest.mark.parametrize("key,radius,max_nn", [("r20", 0.02, None), ("r40", 0.04, None),
                                                ("r40_nn12", 0.04, 12)])
def test_fpfh_matches_open3d(cloud, key, radius, max_nn):
    z = np.load(DATA)
    ref = z[f"{cloud}_{key}"]
    got = fpfh.fpfh(z[f"{cloud}_points"], z[f"{cloud}_normals"], radius, max_nn=max_nn)
    assert got.shape == ref.shape == (len(z[f"{cloud}_points"]), 33)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    # Open3D sub-histograms sum to 200 (renormalised FPFH + SPFH(p)) where a point has neighbours.
    sums = got.reshape(len(got), 3, 11).sum(-1)
    has = sums[:, 0] > 0
    assert has.sum() > len(got) // 2
    np.testing.assert_allclose(sums[has], 200.0, atol=1e-9)


@pytest.mark.parametrize("convention", ["open3d", "pcl"])
def test_fpfh_matches_python_loop(convention):
    rng = np.random.default_rng(3)
    # A curved patch with exact normals plus some random-normal points (ties and swaps both occur).
    u, v = rng.uniform(-0.03, 0.03, (2, 60))
    pts = np.stack([u, v, 4.0 * (u * u - v * v)], 1)
    nrm = np.stack([-8.0 * u, 8.0 * v, np.ones_like(u)], 1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    extra = rng.uniform(-0.03, 0.03, (15, 3))
    en = rng.normal(size=(15, 3))
    en /= np.linalg.norm(en, axis=1, keepdims=True)
    pts, nrm = np.concatenate([pts, extra]), np.concatenate([nrm, en])
    # one isolated point: zeros by convention
    pts = np.concatenate([pts, [[1.0, 1.0, 1.0]]])
    nrm = np.concatenate([nrm, [[0.0, 0.0, 1.0]]])
    ref = _fpfh_loop(pts, nrm, 0.025, convention)
    got = fpfh.fpfh(pts, nrm, 0.025, convention=convention)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    assert np.all(got[-1] == 0.0)
    q = np.array([0, 5, 40, 70])
    np.testing.assert_allclose(fpfh.fpfh(pts, nrm, 0.025, query_indices=q, convention=convention),
                               ref[q], atol=1e-9)


def test_pair_features_hand_values():
    # s at origin with normal +z, t at (1, 0, 0) with normal +x: |n_s.d| = 0 < |n_t.d| = 1 -> swap.
    f = fpfh.pair_features(np.zeros((1, 3)), np.array([[0.0, 0, 1]]), np.array([[1.0, 0, 0]]),
                           np.array([[1.0, 0, 0]]))[0]
    # swapped: u = (1,0,0), d = (-1,0,0), f3 = -n_t.d^ = -1; v = d x u = 0 -> all zero.
    np.testing.assert_allclose(f, 0.0)
    # t at (1, 0, 0) normal (0, 0, 1), s normal (0.6, 0, 0.8): a1 = 0.6, a2 = 0 -> no swap.
    f = fpfh.pair_features(np.zeros((1, 3)), np.array([[0.6, 0, 0.8]]), np.array([[1.0, 0, 0]]),
                           np.array([[0.0, 0, 1]]))[0]
    # u = (0.6,0,0.8); v = d x u = (0,-0.8,0)/0.8 = (0,-1,0); w = u x v = (0.8, 0, -0.6)
    # f2 = v.n_t = 0; f1 = atan2(w.n_t, u.n_t) = atan2(-0.6, 0.8); f3 = 0.6; f4 = 1
    np.testing.assert_allclose(f, [math.atan2(-0.6, 0.8), 0.0, 0.6, 1.0], atol=1e-12)


def test_uniform_keypoints_one_per_voxel_nearest_centre():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 0.1, (400, 3))
    leaf = 0.03
    keys = fpfh.uniform_keypoints(pts, leaf)
    ijk = np.floor(pts / leaf).astype(int)
    expect = []
    for cell in {tuple(c) for c in ijk}:
        members = np.nonzero((ijk == cell).all(1))[0]
        centre = (np.array(cell) + 0.5) * leaf
        expect.append(members[np.argmin(np.sum((pts[members] - centre) ** 2, 1))])
    assert sorted(expect) == keys.tolist()


def test_estimate_normals_sphere_and_orientation():
    rng = np.random.default_rng(2)
    d = rng.normal(size=(800, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > 0.2]
    pts = 0.1 * d
    n = fpfh.estimate_normals(pts, 0.03, camera_position=(0.0, 0.0, 1.0))
    # oriented towards a camera above: same sign as the outward normal where it faces the camera
    cos = np.abs(np.sum(n * d, 1))
    assert np.median(cos) > 0.995
    facing = d[:, 2] > 0.6
    assert np.all(np.sum(n[facing] * d[facing], 1) > 0.9)


def test_fpfh_bag_rectified_and_shaped():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 0.05, (300, 3))
    bag = fpfh.fpfh_bag(pts, camera_position=(0, 0, 1))
    assert bag.shape[1] == 33 and bag.shape[0] == len(fpfh.uniform_keypoints(pts, fpfh.KEYPOINT_LEAF))
    assert bag.min() >= 0 and bag.max() <= 100
    assert not np.any((bag > 0) & (bag < fpfh.RECTIFY_MIN))
    with pytest.raises(ValueError, match="points must be"):
        fpfh.fpfh_bag(np.zeros((3, 2)))
