"""Fast Point Feature Histograms (Rusu, Blodow, Beetz, ICRA 2009), vectorised with cKDTree + NumPy.

`fpfh` follows Open3D's `pipelines.registration.compute_fpfh_feature` exactly
(convention="open3d"), or PCL's `FPFHEstimation` (convention="pcl"):

* Pair features (Open3D `ComputePairFeatures` = PCL `computePairFeatures`): source s, target t,
  d = p_t - p_s. If acos|n_s.d^| > acos|n_t.d^| the two are swapped (d negated, f3 = -n_t.d^),
  else f3 = n_s.d^. Frame u = n_s, v = (d x u)/|d x u|, w = u x v; f2 = v.n_t,
  f1 = atan2(w.n_t, u.n_t). All zero if |d| = 0 or |d x u| = 0.
* SPFH(p): over neighbours within `radius` (p itself excluded), each pair adds 100/k to bin
  floor(11 (f1 + pi) / 2pi) of the first, floor(11 (f2 + 1) / 2) of the second and
  floor(11 (f3 + 1) / 2) of the third 11-bin sub-histogram (clamped to 0..10): 33 bins.
* FPFH(p) = per-sub-histogram renormalisation to 100 of sum_k SPFH(k) / |p - p_k|^2 over the
  same neighbours (pairs at distance 0 skipped), plus SPFH(p) for Open3D (sub-histograms sum to
  200) and without it for PCL (sum 100). Points without neighbours get zeros (PCL gives NaN).

`fpfh_bag` is the VP-tree pipeline of Atanasov et al. (their `vtree_user.cpp`): normals at 4 cm,
keypoints by uniform sampling at 2 cm, FPFH at 6.3 cm at the keypoints over the full cloud,
histogram values rectified to [0, 100] with values below 0.005 set to 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

NUM_BINS = 11
FPFH_DIM = 3 * NUM_BINS

# Atanasov et al. (vision_module/src/vtree_user.cpp)
NORMAL_RADIUS = 0.04
FEATURE_RADIUS = 0.063
KEYPOINT_LEAF = 0.02
RECTIFY_MAX = 100.0
RECTIFY_MIN = 0.005


def _check_cloud(points, normals=None):
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"fpfh: points must be [P, 3], got shape {points.shape}")
    if normals is None:
        return points
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != points.shape:
        raise ValueError(f"fpfh: normals {normals.shape} must match points {points.shape}")
    return points, normals


def _neighbour_pairs(tree: cKDTree, points, query_ids, radius: float, max_nn):
    """Directed pairs (row into query_ids, neighbour index, squared distance), self excluded.

    max_nn None: all points within radius (Open3D KDTreeSearchParamRadius); otherwise the
    max_nn nearest within radius, self included in the count (KDTreeSearchParamHybrid).
    """
    q = points[query_ids]
    if max_nn is None:
        lists = tree.query_ball_point(q, radius)
        lens = np.fromiter((len(l) for l in lists), dtype=np.int64, count=len(lists))
        rows = np.repeat(np.arange(len(query_ids)), lens)
        cols = np.fromiter((j for l in lists for j in l), dtype=np.int64, count=int(lens.sum()))
    else:
        dist, idx = tree.query(q, k=int(max_nn), distance_upper_bound=radius)
        dist, idx = dist.reshape(len(q), -1), idx.reshape(len(q), -1)
        ok = np.isfinite(dist)
        rows = np.nonzero(ok)[0]
        cols = idx[ok]
    not_self = cols != query_ids[rows]
    rows, cols = rows[not_self], cols[not_self]
    d2 = np.sum((points[cols] - q[rows]) ** 2, axis=-1)
    return rows, cols, d2


def estimate_normals(points, radius: float = NORMAL_RADIUS, camera_position=None, max_nn=None) -> np.ndarray:
    """Unit normals [P, 3] by PCA of the neighbours within `radius` (the point included).

    The normal is the covariance eigenvector of the smallest eigenvalue, oriented towards
    `camera_position` [3] (or towards +z when None). Points with fewer than 3 points in their
    neighbourhood get the unit vector towards the camera (+z when None).
    """
    points = _check_cloud(points)
    P = len(points)
    if P == 0:
        return np.zeros((0, 3))
    tree = cKDTree(points)
    ids = np.arange(P)
    if max_nn is None:
        i, j, _ = _undirected_pairs(tree, points, radius)
        rows, cols = np.concatenate([i, j]), np.concatenate([j, i])
    else:
        rows, cols, _ = _neighbour_pairs(tree, points, ids, radius, max_nn)
    rows = np.concatenate([rows, ids])   # the point itself belongs to its own neighbourhood
    cols = np.concatenate([cols, ids])
    count = np.bincount(rows, minlength=P).astype(np.float64)
    # Neighbour offsets from the centre point keep the covariance well conditioned.
    rel = points[cols] - points[rows]
    mean = np.stack([np.bincount(rows, rel[:, a], minlength=P) for a in range(3)], -1) / count[:, None]
    cov = np.empty((P, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s = np.bincount(rows, rel[:, a] * rel[:, b], minlength=P) / count - mean[:, a] * mean[:, b]
            cov[:, a, b] = cov[:, b, a] = s
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    view = (np.asarray(camera_position, dtype=np.float64) - points) if camera_position is not None \
        else np.broadcast_to(np.array([0.0, 0.0, 1.0]), points.shape)
    flip = np.sum(normals * view, axis=-1) < 0
    normals[flip] *= -1.0
    degenerate = count < 3
    if degenerate.any():
        v = view[degenerate]
        normals[degenerate] = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    return normals


def pair_features(p_s, n_s, p_t, n_t, return_tie: bool = False):
    """Open3D/PCL pair features (f1, f2, f3, f4) for pairs [E, 3] each -> [E, 4].

    With return_tie, also a mask [E] of pairs with |n_s.d| == |n_t.d|: only for those does the
    feature of the reversed pair (t, s) differ (no swap either way, so the source differs);
    for all others pair_features(t, s) == pair_features(s, t) exactly.
    """
    # Component-wise ([3, E] rows) arithmetic: no [E, 3] temporaries or np.cross overhead.
    d = (np.asarray(p_t, np.float64) - np.asarray(p_s, np.float64)).T
    ns = np.asarray(n_s, np.float64).T
    nt = np.asarray(n_t, np.float64).T
    dist = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    safe = np.where(dist > 0, dist, 1.0)
    a1 = (ns[0] * d[0] + ns[1] * d[1] + ns[2] * d[2]) / safe
    a2 = (nt[0] * d[0] + nt[1] * d[1] + nt[2] * d[2]) / safe
    # acos|a1| > acos|a2|  <=>  |a1| < |a2|  (acos is decreasing on [0, 1]).
    swap = np.abs(a1) < np.abs(a2)
    u = np.where(swap, nt, ns)                       # [3, E]
    n2 = np.where(swap, ns, nt)
    dd = np.where(swap, -d, d)
    f3 = np.where(swap, -a2, a1)
    # v = dd x u
    vx = dd[1] * u[2] - dd[2] * u[1]
    vy = dd[2] * u[0] - dd[0] * u[2]
    vz = dd[0] * u[1] - dd[1] * u[0]
    vn = np.sqrt(vx * vx + vy * vy + vz * vz)
    valid = (dist > 0) & (vn > 0)
    inv = 1.0 / np.where(vn > 0, vn, 1.0)
    vx, vy, vz = vx * inv, vy * inv, vz * inv
    # w = u x v
    wx = u[1] * vz - u[2] * vy
    wy = u[2] * vx - u[0] * vz
    wz = u[0] * vy - u[1] * vx
    f2 = vx * n2[0] + vy * n2[1] + vz * n2[2]
    f1 = np.arctan2(wx * n2[0] + wy * n2[1] + wz * n2[2], u[0] * n2[0] + u[1] * n2[1] + u[2] * n2[2])
    out = np.stack([f1, f2, f3, dist], axis=-1)
    out[~valid] = 0.0
    if return_tie:
        return out, np.abs(a1) == np.abs(a2)
    return out


def _undirected_pairs(tree: cKDTree, points, radius: float):
    """All pairs i < j within radius ([E] each) and their squared distances."""
    pairs = tree.query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    d = points[j] - points[i]
    return i, j, np.einsum("ij,ij->i", d, d)


def _spfh_from_pairs(points, normals, i, j, num_points: int) -> np.ndarray:
    """SPFH [P, 33] of every point from the undirected neighbour pairs (i < j)."""
    f_ij, tie = pair_features(points[i], normals[i], points[j], normals[j], return_tie=True)
    b_ij = _bins(f_ij)                                                   # [E, 3]
    b_ji = b_ij
    if tie.any():   # only ties differ when the pair is reversed
        b_ji = b_ij.copy()
        b_ji[tie] = _bins(pair_features(points[j[tie]], normals[j[tie]], points[i[tie]], normals[i[tie]]))
    k = (np.bincount(i, minlength=num_points) + np.bincount(j, minlength=num_points)).astype(np.float64)
    incr = 100.0 / np.where(k > 0, k, 1.0)
    flat = np.concatenate([(i[:, None] * FPFH_DIM + b_ij).ravel(), (j[:, None] * FPFH_DIM + b_ji).ravel()])
    weights = np.concatenate([np.repeat(incr[i], 3), np.repeat(incr[j], 3)])
    hist = np.bincount(flat, weights=weights, minlength=num_points * FPFH_DIM)
    return hist.reshape(num_points, FPFH_DIM)


def _bins(features) -> np.ndarray:
    """Bin indices [E, 3] (into the 33-vector) of pair features [E, >=3]."""
    b1 = np.floor(NUM_BINS * (features[:, 0] + np.pi) / (2.0 * np.pi))
    b2 = np.floor(NUM_BINS * (features[:, 1] + 1.0) * 0.5)
    b3 = np.floor(NUM_BINS * (features[:, 2] + 1.0) * 0.5)
    b = np.clip(np.stack([b1, b2, b3], axis=-1), 0, NUM_BINS - 1).astype(np.int64)
    return b + np.array([0, NUM_BINS, 2 * NUM_BINS])


def spfh(points, normals, radius: float, ids=None, max_nn=None, tree=None) -> np.ndarray:
    """Simplified PFH of points `ids` (default all) over neighbours within radius. -> [len(ids), 33]."""
    points, normals = _check_cloud(points, normals)
    ids = np.arange(len(points)) if ids is None else np.asarray(ids, dtype=np.int64)
    tree = cKDTree(points) if tree is None else tree
    rows, cols, _ = _neighbour_pairs(tree, points, ids, radius, max_nn)
    src = ids[rows]
    feats = pair_features(points[src], normals[src], points[cols], normals[cols])
    k = np.bincount(rows, minlength=len(ids)).astype(np.float64)
    incr = 100.0 / np.where(k > 0, k, 1.0)
    flat = rows[:, None] * FPFH_DIM + _bins(feats)                      # [E, 3]
    hist = np.bincount(flat.ravel(), weights=np.repeat(incr[rows], 3), minlength=len(ids) * FPFH_DIM)
    return hist.reshape(len(ids), FPFH_DIM)


def fpfh(points, normals, radius: float = FEATURE_RADIUS, query_indices=None, max_nn=None,
         convention: str = "open3d") -> np.ndarray:
    """FPFH descriptors [Q, 33] of the points `query_indices` (default: all) over the whole cloud.

    points, normals [P, 3]; neighbours within `radius` (and the max_nn nearest, when given, as
    Open3D's KDTreeSearchParamHybrid). convention "open3d" adds SPFH(p) (sub-histograms sum to
    200), "pcl" does not (sum 100).
    """
    if convention not in ("open3d", "pcl"):
        raise ValueError(f"fpfh: convention must be 'open3d' or 'pcl', got {convention!r}")
    points, normals = _check_cloud(points, normals)
    P = len(points)
    query = np.arange(P) if query_indices is None else np.asarray(query_indices, dtype=np.int64)
    if query.size and (query.min() < 0 or query.max() >= P):
        raise ValueError(f"fpfh: query_indices out of range [0, {P})")
    if P == 0 or query.size == 0:
        return np.zeros((query.size, FPFH_DIM))
    tree = cKDTree(points)
    if max_nn is None:
        # Radius neighbourhoods are symmetric: one pass over the undirected pairs gives every
        # SPFH and the FPFH weights.
        i, j, d2_all = _undirected_pairs(tree, points, radius)
        spfh_all = _spfh_from_pairs(points, normals, i, j, P)
        is_query = np.full(P, -1, dtype=np.int64)
        is_query[query] = np.arange(len(query))
        a = np.concatenate([i, j])
        b = np.concatenate([j, i])
        d2 = np.concatenate([d2_all, d2_all])
        sel = is_query[a] >= 0
        rows, cols, d2 = is_query[a[sel]], b[sel], d2[sel]
        needed = np.arange(P)
        spfh_needed = spfh_all
    else:
        rows, cols, d2 = _neighbour_pairs(tree, points, query, radius, max_nn)
        # SPFH is needed for the queries and every neighbour of a query.
        needed = np.unique(np.concatenate([query, cols]))
        spfh_needed = spfh(points, normals, radius, ids=needed, max_nn=max_nn, tree=tree)   # [U, 33]
    pos = np.searchsorted(needed, cols)
    keep = d2 > 0
    weights = sparse.csr_matrix((1.0 / d2[keep], (rows[keep], pos[keep])), shape=(len(query), len(needed)))
    acc = np.asarray(weights @ spfh_needed)                                             # [Q, 33]
    sums = acc.reshape(len(query), 3, NUM_BINS).sum(-1)                                 # [Q, 3]
    scale = np.where(sums != 0, 100.0 / np.where(sums != 0, sums, 1.0), 0.0)
    out = (acc.reshape(len(query), 3, NUM_BINS) * scale[:, :, None]).reshape(len(query), FPFH_DIM)
    if convention == "open3d":
        out = out + spfh_needed[np.searchsorted(needed, query)]
    # Open3D and PCL compute nothing for a point without neighbours (zeros here).
    has_nb = np.bincount(rows, minlength=len(query)) > 0
    out[~has_nb] = 0.0
    return out


def uniform_keypoints(points, leaf: float = KEYPOINT_LEAF) -> np.ndarray:
    """PCL UniformSampling: in each voxel of side `leaf`, the point nearest the voxel centre.

    -> indices [K] into points, sorted.
    """
    points = _check_cloud(points)
    if leaf <= 0:
        raise ValueError(f"uniform_keypoints: leaf must be > 0, got {leaf}")
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    ijk = np.floor(points / leaf).astype(np.int64)
    dist = np.sum((points - (ijk + 0.5) * leaf) ** 2, axis=-1)
    _, voxel = np.unique(ijk, axis=0, return_inverse=True)
    voxel = voxel.ravel()
    order = np.lexsort((dist, voxel))                 # by voxel, then by distance to the centre
    first = np.ones(len(order), dtype=bool)
    first[1:] = voxel[order[1:]] != voxel[order[:-1]]
    return np.sort(order[first])


def rectify(hist) -> np.ndarray:
    """Atanasov et al.'s rectification: clip to [0, 100], values below 0.005 set to 0."""
    hist = np.clip(np.asarray(hist, dtype=np.float64), 0.0, RECTIFY_MAX)
    hist[hist < RECTIFY_MIN] = 0.0
    return hist


def fpfh_bag(points, camera_position=None, normal_radius: float = NORMAL_RADIUS,
             feature_radius: float = FEATURE_RADIUS, keypoint_leaf: float = KEYPOINT_LEAF,
             convention: str = "pcl", rectified: bool = True, max_nn=None) -> np.ndarray:
    """Bag of FPFH descriptors of one segmented object cloud (the VP-tree front end). -> [K, 33].

    Normals by PCA (oriented towards camera_position), keypoints by uniform sampling, FPFH at
    the keypoints with the full cloud as search surface. Defaults reproduce Atanasov et al.
    (PCL FPFHEstimation, i.e. convention "pcl", rectified).
    """
    points = _check_cloud(points)
    if len(points) == 0:
        return np.zeros((0, FPFH_DIM))
    normals = estimate_normals(points, normal_radius, camera_position, max_nn=max_nn)
    keys = uniform_keypoints(points, keypoint_leaf)
    feats = fpfh(points, normals, feature_radius, query_indices=keys, max_nn=max_nn, convention=convention)
    return rectify(feats) if rectified else feats


@dataclass(frozen=True)
class FeatureParams:
    """The FPFH front end (fpfh.fpfh_bag arguments) a database was built with."""
    normal_radius: float = NORMAL_RADIUS
    feature_radius: float = FEATURE_RADIUS
    keypoint_leaf: float = KEYPOINT_LEAF
    convention: str = "pcl"
    rectified: bool = True

    def bag(self, points, camera_position=None) -> np.ndarray:
        return fpfh_bag(points, camera_position, self.normal_radius, self.feature_radius,
                        self.keypoint_leaf, self.convention, self.rectified)
