"""3D segmentation of a tabletop scan: table-plane removal + Euclidean clustering (paper 2, Sec. III).

`segment_scene(points)` returns one `Cluster` (points, centroid) per object. The plane is either
known (the table frame has the table at z = 0) or fitted by RANSAC; clusters are the connected
components of the graph linking points closer than `radius` (cKDTree.query_pairs).

Choosing `radius`: it must exceed the spacing of neighbouring points on a surface, about
depth / fx per pixel (4.8 mm at 0.6 m with the 160 x 120 D415 intrinsics, 12 mm at 64 x 48) and
more on slanted surfaces, and stay below the gap between objects. `default_cluster_radius`
gives 3 pixel footprints, at least 1 cm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

# Points within this distance of the table plane are table (D415-like noise is ~2 mm at 0.6 m,
# so 3-sigma plus a margin; objects' lowest visible surfaces start at z = 0 but their bases are
# hidden, so only a thin sliver of each object is lost).
PLANE_THRESHOLD = 0.008


@dataclass(frozen=True, eq=False)
class Cluster:
    """One segmented object."""
    indices: np.ndarray   # [P_i] indices into the input cloud
    points: np.ndarray    # [P_i, 3]
    centroid: np.ndarray  # [3] mean of the points

    @property
    def size(self) -> int:
        return len(self.indices)


def _check_points(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"segmentation: points must be [P, 3], got shape {points.shape}")
    return points


def default_cluster_radius(fx: float, distance: float) -> float:
    """3 pixel footprints at `distance` (m) for focal length fx (px), at least 1 cm."""
    return max(0.01, 3.0 * distance / fx)


def ransac_plane(points, rng=None, threshold: float = PLANE_THRESHOLD, iterations: int = 200):
    """Dominant plane by RANSAC (vectorised over hypotheses), refined by least squares on inliers.

    -> (normal [3] unit with normal_z >= 0, offset d with normal . x + d = 0, inlier mask [P]).
    """
    points = _check_points(points)
    if len(points) < 3:
        raise ValueError(f"ransac_plane: need at least 3 points, got {len(points)}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    tri = points[rng.integers(0, len(points), size=(iterations, 3))]      # [I, 3, 3]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=-1)
    good = norm > 1e-12
    normals = normals[good] / norm[good, None]
    offsets = -np.sum(normals * tri[good, 0], axis=-1)
    if len(normals) == 0:
        raise ValueError("ransac_plane: all sampled triples are degenerate (collinear points)")
    # Count inliers in chunks to bound memory at [chunk, P].
    counts = np.concatenate([(np.abs(points @ normals[i:i + 32].T + offsets[i:i + 32]) < threshold).sum(0)
                             for i in range(0, len(normals), 32)])
    best = int(np.argmax(counts))
    inliers = np.abs(points @ normals[best] + offsets[best]) < threshold
    # Least-squares refit: the normal is the smallest principal axis of the inliers.
    sel = points[inliers]
    centre = sel.mean(0)
    _, _, vt = np.linalg.svd(sel - centre, full_matrices=False)
    normal = vt[-1]
    if normal[2] < 0:
        normal = -normal
    offset = -float(normal @ centre)
    inliers = np.abs(points @ normal + offset) < threshold
    return normal, offset, inliers


def remove_table(points, plane="known", threshold: float = PLANE_THRESHOLD, rng=None) -> np.ndarray:
    """Mask [P] of points that are NOT table: above the plane by more than `threshold`.

    plane: "known" (z = 0 of the table frame), "ransac", or (normal [3], offset) explicitly.
    Points below the plane (under the table) are dropped too.
    """
    points = _check_points(points)
    if isinstance(plane, str):
        if plane == "known":
            normal, offset = np.array([0.0, 0.0, 1.0]), 0.0
        elif plane == "ransac":
            normal, offset, _ = ransac_plane(points, rng=rng, threshold=threshold)
        else:
            raise ValueError(f"remove_table: plane must be 'known', 'ransac' or (normal, offset), got {plane!r}")
    else:
        normal, offset = np.asarray(plane[0], dtype=np.float64), float(plane[1])
    return points @ normal + offset > threshold


def euclidean_clusters(points, radius: float = 0.015, min_points: int = 20) -> list[Cluster]:
    """Connected components of the graph joining points closer than `radius`.

    Clusters smaller than `min_points` are discarded; the rest are returned largest first.
    """
    points = _check_points(points)
    if radius <= 0:
        raise ValueError(f"euclidean_clusters: radius must be > 0, got {radius}")
    if len(points) == 0:
        return []
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")   # [E, 2]
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    clusters = []
    for lab in np.argsort(-sizes, kind="stable"):
        if sizes[lab] < min_points:
            break
        idx = np.nonzero(labels == lab)[0]
        clusters.append(Cluster(idx, points[idx], points[idx].mean(0)))
    return clusters


def segment_scene(points, plane="known", threshold: float = PLANE_THRESHOLD, radius: float = 0.015,
                  min_points: int = 20, rng=None) -> list[Cluster]:
    """Table removal then Euclidean clustering. Cluster indices refer to the input `points`."""
    points = _check_points(points)
    keep = np.nonzero(remove_table(points, plane=plane, threshold=threshold, rng=rng))[0]
    clusters = euclidean_clusters(points[keep], radius=radius, min_points=min_points)
    return [Cluster(keep[c.indices], c.points, c.centroid) for c in clusters]
