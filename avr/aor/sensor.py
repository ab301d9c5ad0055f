"""Simulated eye-in-hand depth camera: an exact, vectorised NumPy ray caster against the analytic
primitives of `avr.aor.objects`, with a RealSense-D415-like noise model.

Camera convention (OpenCV): in the camera frame x points right, y down and z along the optical
axis. A camera pose is T_table_camera [4, 4] (camera -> table frame), or a pair
(position [3], rotation [3, 3] or quaternion (w, x, y, z) [4]); `geometry.look_at` builds one.
Pixel (u, v) (column, row) looks along ((u - cx) / fx, (v - cy) / fy, 1) in the camera frame,
so the ray parameter of a hit is its depth z. Clouds are returned in the table frame
(z up, table plane z = 0).

Noise model (`DepthNoise`): depth z gets Gaussian noise of standard deviation
sigma0 + k z^2 (stereo depth error grows with z^2), pixels return nothing with probability
`dropout`, when the surface is seen at an incidence angle beyond `max_incidence_deg`, or outside
[min_range, max_range].
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from avr.aor import geometry, objects

# Hits closer than this along a ray (in the ray's own parameter) are ignored, so a ray never
# re-hits the surface it starts on.
T_MIN = 1e-9
# A torus root is real when |imag| < this (torus local units, major radius 1): eigenvalues of
# the companion matrix carry ~1e-8 relative error, real double roots split by up to ~1e-4.
_TORUS_IMAG_TOL = 1e-3
# Accept a polished torus root only if the point is this close to the surface (local units:
# x major radius, i.e. < 0.1 micrometre for a 3 cm handle).
_TORUS_SURFACE_TOL = 3e-6

LABEL_TABLE = -1
LABEL_NONE = -2


# ----------------------------------------------------------------------------------------------
# Camera model

@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (pixels)."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def d415(cls, width: int = 160, height: int = 120, hfov_deg: float = 65.0) -> "Intrinsics":
        """RealSense D415 depth stream scaled down: 65 deg horizontal field of view, square pixels.

        (The D415 depth camera has HFOV 65 deg, VFOV 40 deg at 1280 x 720; at 4:3 and square pixels
        the vertical field becomes 2 atan(0.75 tan 32.5 deg) = 51 deg.)
        """
        if width < 2 or height < 2:
            raise ValueError(f"Intrinsics.d415: resolution {width}x{height} too small")
        f = 0.5 * width / np.tan(0.5 * np.deg2rad(hfov_deg))
        return cls(int(width), int(height), float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def num_pixels(self) -> int:
        return self.width * self.height


@dataclass(frozen=True)
class DepthNoise:
    """Depth noise and dropout of a stereo depth camera (defaults: D415-like at 0.3-1 m)."""
    sigma0: float = 0.0005            # m, constant part of the depth standard deviation
    k: float = 0.004                  # 1/m: sigma = sigma0 + k z^2 (1.9 mm at 0.6 m, 1.6 cm at 2 m)
    dropout: float = 0.01             # probability that a valid pixel returns nothing
    max_incidence_deg: float = 80.0   # steeper than this from the surface normal: no return
    min_range: float = 0.16           # m (D415 minimum depth at reduced resolution)
    max_range: float = 3.0            # m

    @classmethod
    def none(cls) -> "DepthNoise":
        """Exact depth: no noise, no dropout, no incidence limit, ranges unbounded."""
        return cls(0.0, 0.0, 0.0, 90.0, 0.0, np.inf)


def as_pose(camera_pose) -> np.ndarray:
    """A camera pose as [4, 4]: accepts [4, 4] or (position [3], rotation [3, 3] / quaternion [4])."""
    if isinstance(camera_pose, (tuple, list)) and len(camera_pose) == 2:
        return geometry.pose_matrix(camera_pose[1], camera_pose[0])
    pose = np.asarray(camera_pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"camera pose must be [4, 4] or (position, rotation), got shape {pose.shape}")
    rot = pose[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError("camera pose: the rotation block is not a proper rotation matrix")
    return pose


@functools.lru_cache(maxsize=16)
def _camera_rays_cached(intrinsics: Intrinsics) -> np.ndarray:
    u, v = np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height))
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                     np.ones(u.shape)], axis=-1).reshape(-1, 3)
    rays.setflags(write=False)
    return rays


def camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions with z = 1, row-major over (v, u). -> [H*W, 3]."""
    return _camera_rays_cached(intrinsics)


def hemisphere_viewpoints(num: int, radius: float = 0.6, target=(0.0, 0.0, 0.0),
                          min_elevation_deg: float = 15.0, max_elevation_deg: float = 75.0,
                          azimuth_offset_deg: float = 0.0) -> np.ndarray:
    """`num` camera poses [V, 4, 4] spread evenly (golden-angle spiral) over a spherical cap band of
    the hemisphere of `radius` around `target`, each looking at `target` (paper 2, V(rho))."""
    if num < 1:
        raise ValueError(f"hemisphere_viewpoints: num must be >= 1, got {num}")
    target = np.asarray(target, dtype=np.float64)
    lo, hi = np.sin(np.deg2rad(min_elevation_deg)), np.sin(np.deg2rad(max_elevation_deg))
    # Equal-area sampling in z = sin(elevation) between the two bounds.
    zs = lo + (hi - lo) * (np.arange(num) + 0.5) / num
    azimuths = np.deg2rad(azimuth_offset_deg) + np.arange(num) * np.pi * (3.0 - np.sqrt(5.0))
    poses = []
    for z, az in zip(zs, azimuths):
        ring = np.sqrt(1.0 - z * z)
        eye = target + radius * np.array([ring * np.cos(az), ring * np.sin(az), z])
        poses.append(geometry.look_at(eye, target))
    return np.stack(poses)


def viewpoint_pose(azimuth: float, elevation: float, radius: float = 0.6, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera pose [4, 4] on a sphere around `target` (angles in radians) looking at it."""
    target = np.asarray(target, dtype=np.float64)
    eye = target + radius * np.array([np.cos(elevation) * np.cos(azimuth),
                                      np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return geometry.look_at(eye, target)


# ----------------------------------------------------------------------------------------------
# Ray-primitive intersection (local frames; t in units of the given direction, inf = miss)

def _quadratic_roots(a, b, c):
    """Both roots of a t^2 + b t + c (stable form); NaN where none is real; linear when a = 0."""
    disc = b * b - 4.0 * a * c
    sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
    q = -0.5 * (b + np.copysign(sq, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        linear = np.abs(a) < 1e-14
        t1 = np.where(linear, -c / b, q / a)
        t2 = np.where(linear, np.nan, c / q)
    return t1, t2


def _first_valid(candidates):
    """Smallest candidate t > T_MIN that passed its validity mask. [(t, ok)] -> t (inf if none)."""
    best = None
    for t, ok in candidates:
        t = np.where(ok & (t > T_MIN), t, np.inf)
        best = t if best is None else np.minimum(best, t)
    return best


def _hit_cone(o, d, params):
    r0, r1 = params[:, 0][:, None], params[:, 1][:, None]
    k = r1 - r0
    ox, oy, oz = o[..., 0], o[..., 1], o[..., 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    rz = r0 + k * oz
    a = dx * dx + dy * dy - (k * dz) ** 2
    b = 2.0 * (ox * dx + oy * dy - rz * k * dz)
    c = ox * ox + oy * oy - rz * rz
    t1, t2 = _quadratic_roots(a, b, c)
    out = []
    for t in (t1, t2):
        z = oz + t * dz
        out.append((t, (z >= 0.0) & (z <= 1.0) & (r0 + k * z >= 0.0)))
    return _first_valid(out)


def _hit_disk(o, d, params):
    rin, rout = params[:, 0][:, None], params[:, 1][:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[..., 2] / d[..., 2]
    x = o[..., 0] + t * d[..., 0]
    y = o[..., 1] + t * d[..., 1]
    r2 = x * x + y * y
    ok = np.isfinite(t) & (r2 >= rin * rin) & (r2 <= rout * rout)
    return _first_valid([(t, ok)])


def _hit_sphere(o, d, params):
    zmin, zmax = params[:, 0][:, None], params[:, 1][:, None]
    a = np.sum(d * d, axis=-1)
    b = 2.0 * np.sum(o * d, axis=-1)
    c = np.sum(o * o, axis=-1) - 1.0
    t1, t2 = _quadratic_roots(a, b, c)
    out = []
    for t in (t1, t2):
        z = o[..., 2] + t * d[..., 2]
        out.append((t, (z >= zmin) & (z <= zmax)))
    return _first_valid(out)


def _hit_box(o, d, params):
    d_safe = np.where(np.abs(d) < 1e-300, 1e-300, d)
    inv = 1.0 / d_safe
    t0 = (-1.0 - o) * inv
    t1 = (1.0 - o) * inv
    t_near = np.minimum(t0, t1).max(axis=-1)
    t_far = np.maximum(t0, t1).min(axis=-1)
    t = np.where(t_near > T_MIN, t_near, t_far)   # t_far when the origin is inside the box
    return _first_valid([(t, t_far >= t_near)])


def _hit_torus(o, d, params):
    """Exact ray-torus hits: the quartic's roots as companion-matrix eigenvalues, Newton-polished."""
    M, N = o.shape[:2]
    result = np.full((M, N), np.inf)
    for m in range(M):
        minor, x_min = params[m, 0], params[m, 1]
        dn = np.linalg.norm(d[m], axis=-1)
        du = d[m] / dn[:, None]
        om = o[m]
        # Cull against the bounding sphere |p| <= 1 + minor.
        bound = 1.0 + minor
        proj = np.sum(om * du, axis=-1)
        closest2 = np.sum(om * om, axis=-1) - proj * proj
        sel = np.nonzero((closest2 <= bound * bound) & (bound - proj > 0))[0]
        if sel.size == 0:
            continue
        # Start each ray where it enters the bounding sphere: roots become O(1) numbers.
        shift = np.maximum(0.0, -proj[sel] - np.sqrt(np.maximum(bound * bound - closest2[sel], 0.0)))
        p0 = om[sel] + shift[:, None] * du[sel]
        ds = du[sel]
        B = 2.0 * np.sum(p0 * ds, axis=-1)
        C = np.sum(p0 * p0, axis=-1) + 1.0 - minor * minor
        dxy2 = ds[:, 0] ** 2 + ds[:, 1] ** 2
        oxy_dxy = p0[:, 0] * ds[:, 0] + p0[:, 1] * ds[:, 1]
        oxy2 = p0[:, 0] ** 2 + p0[:, 1] ** 2
        c3 = 2.0 * B
        c2 = B * B + 2.0 * C - 4.0 * dxy2
        c1 = 2.0 * B * C - 8.0 * oxy_dxy
        c0 = C * C - 4.0 * oxy2
        K = sel.size
        comp = np.zeros((K, 4, 4))
        comp[:, 0, 0], comp[:, 0, 1], comp[:, 0, 2], comp[:, 0, 3] = -c3, -c2, -c1, -c0
        comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
        roots = np.linalg.eigvals(comp)                                  # [K, 4]
        s = roots.real
        real = np.abs(roots.imag) < _TORUS_IMAG_TOL
        for _ in range(3):  # Newton polish on the monic quartic
            f = (((s + c3[:, None]) * s + c2[:, None]) * s + c1[:, None]) * s + c0[:, None]
            df = ((4.0 * s + 3.0 * c3[:, None]) * s + 2.0 * c2[:, None]) * s + c1[:, None]
            s = s - np.where(np.abs(df) > 1e-30, f / np.where(np.abs(df) > 1e-30, df, 1.0), 0.0)
        pts = p0[:, None, :] + s[..., None] * ds[:, None, :]              # [K, 4, 3]
        sdf = np.hypot(np.hypot(pts[..., 0], pts[..., 1]) - 1.0, pts[..., 2]) - minor
        ok = real & (np.abs(sdf) < _TORUS_SURFACE_TOL) & (pts[..., 0] >= x_min)
        t = (s + shift[:, None]) / dn[sel][:, None]
        t = np.where(ok & (t > T_MIN), t, np.inf).min(axis=1)
        result[m, sel] = t
    return result


_HIT = {"cone": _hit_cone, "disk": _hit_disk, "sphere": _hit_sphere, "box": _hit_box, "torus": _hit_torus}


def _local_gradient(kind, p, params):
    """Gradient of the implicit surface at local points p [K, 3] (params [K, 2]) -> [K, 3]."""
    if kind == "cone":
        k = params[:, 1] - params[:, 0]
        return np.stack([p[:, 0], p[:, 1], -k * (params[:, 0] + k * p[:, 2])], axis=-1)
    if kind == "disk":
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), p.shape)
    if kind == "sphere":
        return p
    if kind == "box":
        axis = np.argmax(np.abs(p), axis=-1)
        g = np.zeros_like(p)
        g[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis])
        return g
    minor = params[:, 0]
    g = p * (np.sum(p * p, axis=-1) + 1.0 - minor * minor)[:, None]
    g[:, :2] -= 2.0 * p[:, :2]
    return g


@dataclass(frozen=True, eq=False)
class _KindArrays:
    inv: np.ndarray      # [M, 3, 3] local <- object linear part
    offset: np.ndarray   # [M, 3]    translation of the primitive (object frame)
    params: np.ndarray   # [M, 2]


@dataclass(frozen=True, eq=False)
class _CompiledClass:
    kinds: dict                   # kind -> _KindArrays
    sphere_center: np.ndarray     # [3] bounding sphere (object frame)
    sphere_radius: float


def _compile_primitives(prims) -> _CompiledClass:
    prims = tuple(prims)
    if not prims:
        raise ValueError("ray caster: an object needs at least one primitive")
    kinds = {}
    for kind in objects.KINDS:
        group = [p for p in prims if p.kind == kind]
        if not group:
            continue
        params = np.zeros((len(group), 2))
        for i, p in enumerate(group):
            params[i, :len(p.params)] = p.params
        kinds[kind] = _KindArrays(np.stack([np.linalg.inv(p.affine[:, :3]) for p in group]),
                                  np.stack([p.affine[:, 3] for p in group]), params)
    b = np.stack([p.object_bounds() for p in prims])
    lo, hi = b[:, 0].min(0), b[:, 1].max(0)
    # 1 mm margin: the bounding box is exact, the margin absorbs rounding at grazing rays.
    return _CompiledClass(kinds, 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)) + 1e-3)


@functools.lru_cache(maxsize=None)
def _compiled(class_idx: int) -> _CompiledClass:
    return _compile_primitives(objects.catalogue()[class_idx].primitives)


def raycast_primitives(primitives, origins, directions):
    """First hits of rays [N, 3] with a union of primitives (all in one frame).

    -> t [N] (inf: miss), normals [N, 3] (unit, facing the ray origin; 0 on a miss).
    """
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    t, n = _cast_object(_compile_primitives(primitives), origins, directions)
    flip = np.sum(n * directions, axis=-1) > 0
    n[flip] *= -1.0
    return t, n


def _cast_object(comp: _CompiledClass, origins, directions):
    """First hits of rays (object frame, [N, 3]) with one object. -> t [N], normal (object) [N, 3]."""
    N = len(origins)
    t_best = np.full(N, np.inf)
    normal = np.zeros((N, 3))
    # Bounding-sphere cull.
    oc = origins - comp.sphere_center
    a = np.sum(directions * directions, axis=-1)
    b = np.sum(oc * directions, axis=-1)
    c = np.sum(oc * oc, axis=-1) - comp.sphere_radius ** 2
    disc = b * b - a * c
    sel = np.nonzero((disc >= 0) & (-b + np.sqrt(np.maximum(disc, 0)) > 0))[0]
    if sel.size == 0:
        return t_best, normal
    o, d = origins[sel], directions[sel]
    t_sel = np.full(sel.size, np.inf)
    winners = {}
    for kind, arr in comp.kinds.items():
        # local = inv @ (x - offset): [M, K, 3]
        ol = np.einsum("mij,mkj->mki", arr.inv, o[None, :, :] - arr.offset[:, None, :])
        dl = np.einsum("mij,kj->mki", arr.inv, d)
        t = _HIT[kind](ol, dl, arr.params)                      # [M, K]
        idx = np.argmin(t, axis=0)
        tk = t[idx, np.arange(sel.size)]
        better = tk < t_sel
        t_sel = np.where(better, tk, t_sel)
        winners[kind] = (idx, better)
        for other in winners:
            if other != kind:
                winners[other] = (winners[other][0], winners[other][1] & ~better)
    n_sel = np.zeros((sel.size, 3))
    for kind, (idx, mask) in winners.items():
        rows = np.nonzero(mask & np.isfinite(t_sel))[0]
        if rows.size == 0:
            continue
        arr = comp.kinds[kind]
        m = idx[rows]
        p_obj = o[rows] + t_sel[rows, None] * d[rows]
        p_loc = np.einsum("kij,kj->ki", arr.inv[m], p_obj - arr.offset[m])
        g = _local_gradient(kind, p_loc, arr.params[m])
        n_sel[rows] = np.einsum("kj,kji->ki", g, arr.inv[m])     # inv^T g
    norm = np.linalg.norm(n_sel, axis=-1, keepdims=True)
    n_sel = np.where(norm > 0, n_sel / np.where(norm > 0, norm, 1.0), 0.0)
    t_best[sel] = t_sel
    normal[sel] = n_sel
    return t_best, normal


@dataclass(frozen=True, eq=False)
class RayHits:
    """First hits of N rays."""
    t: np.ndarray        # [N] ray parameter of the hit (inf: no hit)
    normals: np.ndarray  # [N, 3] unit surface normal (table frame), facing the ray origin
    labels: np.ndarray   # [N] int: object index in the scene, LABEL_TABLE, or LABEL_NONE


def raycast(scene: objects.Scene, origins, directions, include_table: bool = True) -> RayHits:
    """Exact first hits of rays (table frame) with the scene's objects and table top.

    origins, directions [N, 3] (directions need not be unit; t is in their units).
    """
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if origins.shape != directions.shape or origins.ndim != 2 or origins.shape[1] != 3:
        raise ValueError(f"raycast: origins {origins.shape} and directions {directions.shape} must both be [N, 3]")
    N = len(origins)
    t_best = np.full(N, np.inf)
    normals = np.zeros((N, 3))
    labels = np.full(N, LABEL_NONE, dtype=np.int64)
    if include_table:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origins[:, 2] / directions[:, 2]
        x = origins[:, 0] + t * directions[:, 0]
        y = origins[:, 1] + t * directions[:, 1]
        hx, hy = scene.table_half_extents
        ok = np.isfinite(t) & (t > T_MIN) & (np.abs(x) <= hx) & (np.abs(y) <= hy)
        t_best = np.where(ok, t, np.inf)
        normals[ok] = (0.0, 0.0, 1.0)
        labels[ok] = LABEL_TABLE
    for i, po in enumerate(scene.objects):
        # x_table = R S x_object + p (S: instance scale): rays map to the object frame by
        # S^-1 R^T with the same ray parameter t; normals map back by R S^-1 (inverse transpose).
        rot = geometry.rot_z(po.yaw)
        inv_scale = 1.0 / np.array([po.radial_scale, po.radial_scale, po.height_scale])
        o_obj = ((origins - np.array([po.x, po.y, 0.0])) @ rot) * inv_scale   # S^-1 R^T (o - p)
        d_obj = (directions @ rot) * inv_scale
        t, n = _cast_object(_compiled(po.class_idx), o_obj, d_obj)
        better = t < t_best
        t_best = np.where(better, t, t_best)
        n_tab = (n[better] * inv_scale) @ rot.T
        normals[better] = n_tab / np.maximum(np.linalg.norm(n_tab, axis=-1, keepdims=True), 1e-300)
        labels[better] = i
    # Normals face the ray origin.
    flip = np.sum(normals * directions, axis=-1) > 0
    normals[flip] *= -1.0
    return RayHits(t_best, normals, labels)


# ----------------------------------------------------------------------------------------------
# Depth images and point clouds

@dataclass(frozen=True, eq=False)
class DepthImage:
    """A noiseless rendered depth image."""
    depth: np.ndarray    # [H, W] metres along the optical axis (0: no return)
    normals: np.ndarray  # [H, W, 3] table-frame normals facing the camera (0 where no return)
    labels: np.ndarray   # [H, W] object index / LABEL_TABLE / LABEL_NONE


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A (noisy) scan: one point per returning pixel, in the table frame."""
    points: np.ndarray       # [P, 3] table frame
    labels: np.ndarray       # [P] ground-truth object index / LABEL_TABLE (for tests and oracles)
    pixels: np.ndarray       # [P] flat pixel index v * W + u
    camera_pose: np.ndarray  # [4, 4] T_table_camera

    @property
    def camera_position(self) -> np.ndarray:
        return self.camera_pose[:3, 3]


def render(scene: objects.Scene, camera_pose, intrinsics: Intrinsics | None = None,
           include_table: bool = True) -> DepthImage:
    """Noiseless depth image of the scene from a camera pose."""
    intrinsics = intrinsics or Intrinsics.d415()
    pose = as_pose(camera_pose)
    rays_cam = camera_rays(intrinsics)
    dirs = rays_cam @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], dirs.shape)
    hits = raycast(scene, origins, dirs, include_table=include_table)
    hit = np.isfinite(hits.t)
    shape = (intrinsics.height, intrinsics.width)
    return DepthImage(np.where(hit, hits.t, 0.0).reshape(shape),
                      np.where(hit[:, None], hits.normals, 0.0).reshape(shape + (3,)),
                      hits.labels.reshape(shape))


def _as_rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def scan(scene: objects.Scene, camera_pose, rng=None, noise: DepthNoise | None = None,
         intrinsics: Intrinsics | None = None, include_table: bool = True) -> PointCloud:
    """Point cloud of the whole scene seen from `camera_pose` (table frame).

    rng: np.random.Generator or seed (None: fresh entropy). noise: DepthNoise() by default;
    DepthNoise.none() for exact points.
    """
    intrinsics = intrinsics or Intrinsics.d415()
    noise = DepthNoise() if noise is None else noise
    rng = _as_rng(rng)
    pose = as_pose(camera_pose)
    rays_cam = camera_rays(intrinsics)
    dirs = rays_cam @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], dirs.shape)
    hits = raycast(scene, origins, dirs, include_table=include_table)
    depth = hits.t
    keep = np.isfinite(depth) & (depth >= noise.min_range) & (depth <= noise.max_range)
    if noise.max_incidence_deg < 90.0:
        cos_inc = np.abs(np.sum(hits.normals * dirs, axis=-1)) / np.linalg.norm(dirs, axis=-1)
        keep &= cos_inc >= np.cos(np.deg2rad(noise.max_incidence_deg))
    if noise.dropout > 0:
        keep &= rng.random(len(depth)) >= noise.dropout
    idx = np.nonzero(keep)[0]
    z = depth[idx]
    if noise.sigma0 > 0 or noise.k > 0:
        z = z + rng.standard_normal(z.shape) * (noise.sigma0 + noise.k * z * z)
    points = pose[:3, 3] + (rays_cam[idx] * z[:, None]) @ pose[:3, :3].T
    return PointCloud(points, hits.labels[idx], idx, pose)


def scan_object(obj_class, yaw: float, camera_pose, rng=None, noise: DepthNoise | None = None,
                intrinsics: Intrinsics | None = None, position=(0.0, 0.0),
                include_table: bool = False) -> np.ndarray:
    """Fast path for observation models: points [P, 3] (table frame) of one object of class
    `obj_class` (name or index) standing at `position` with `yaw` (radians), seen from
    `camera_pose`. Without the table (include_table=False) the cloud is the object's segment."""
    scene = objects.Scene((objects.PlacedObject(objects.class_index(obj_class), float(position[0]),
                                                float(position[1]), float(yaw)),))
    cloud = scan(scene, camera_pose, rng=rng, noise=noise, intrinsics=intrinsics, include_table=include_table)
    return cloud.points
