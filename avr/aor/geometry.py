"""Rotations, quaternions and rigid poses for the tabletop task (NumPy, host side).

Conventions
-----------
* Quaternions are unit quaternions in (w, x, y, z) order (scalar first). The distance of paper 2,
  eq. (3), K(r_hat, r) = 2 arccos |<p, p_hat>|, does not depend on the order as long as both
  quaternions use the same one.
* Poses are 4x4 homogeneous matrices T_a_b mapping coordinates in frame b to frame a:
  x_a = T_a_b @ [x_b, 1].
* The table frame has z up and the table plane at z = 0. Yaw is a rotation about +z.
* Cameras follow OpenCV: x right, y down, z along the optical axis (see `look_at`).
"""
from __future__ import annotations

import numpy as np

def yaw_to_quaternion(yaw) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `yaw` radians about +z. yaw [...] -> [..., 4]."""
    yaw = np.asarray(yaw, dtype=np.float64)
    half = 0.5 * yaw
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def quaternion_multiply(p, q) -> np.ndarray:
    """Hamilton product p * q of quaternions (w, x, y, z). [..., 4] x [..., 4] -> [..., 4]."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def quaternion_conjugate(q) -> np.ndarray:
    """Conjugate (w, -x, -y, -z). [..., 4] -> [..., 4]."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_distance(p, q) -> np.ndarray:
    """Paper 2 eq. (3): K = 2 arccos |<p, q>|, the angle of the rotation p q* in [0, pi].

    p, q [..., 4] unit quaternions (broadcast) -> [...] radians. Evaluated as
    2 atan2(|vec(p q*)|, |<p, q>|) (the scalar part of p q* is <p, q>), which equals the arccos
    form but stays accurate near 0, where arccos of 1 - 1e-16 would give 1.5e-8 rad.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    s = quaternion_multiply(p, quaternion_conjugate(q))
    return 2.0 * np.arctan2(np.linalg.norm(s[..., 1:], axis=-1), np.abs(s[..., 0]))


def yaw_distance(yaw_hat, yaw, period: float | None = 2.0 * np.pi) -> np.ndarray:
    """Orientation cost K between two yaws of an object with the given symmetry period.

    period = 2 pi: no symmetry (K of eq. (3) between the yaw quaternions); pi: 2-fold symmetric
    (a box); None or 0: rotationally symmetric, K = 0 (yaw undefined). Radians in, radians out.
    """
    yaw_hat = np.asarray(yaw_hat, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    if period is None or period == 0:
        return np.zeros(np.broadcast(yaw_hat, yaw).shape)
    if period <= 0 or not np.isclose((2.0 * np.pi / period), round(2.0 * np.pi / period)):
        raise ValueError(f"yaw_distance: period {period!r} must divide 2*pi (or be None for symmetric)")
    copies = int(round(2.0 * np.pi / period))
    shifts = period * np.arange(copies)                                      # [C]
    p = yaw_to_quaternion(yaw_hat[..., None] + shifts)                       # [..., C, 4]
    q = yaw_to_quaternion(yaw)[..., None, :]
    return quaternion_distance(p, q).min(axis=-1)


def quaternion_to_matrix(q) -> np.ndarray:
    """Rotation matrix of unit quaternion(s) (w, x, y, z). [..., 4] -> [..., 3, 3]."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def matrix_to_quaternion(rot) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of rotation matrix [3, 3] (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"matrix_to_quaternion: expected a [3, 3] matrix, got shape {m.shape}")
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rot_z(yaw) -> np.ndarray:
    """Rotation about +z by yaw radians. [] -> [3, 3]."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle) -> np.ndarray:
    """Rotation about +x. [] -> [3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle) -> np.ndarray:
    """Rotation about +y. [] -> [3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pose_matrix(rotation, translation) -> np.ndarray:
    """4x4 pose from rotation [3, 3] (or quaternion [4], w first) and translation [3]."""
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape == (4,):
        rotation = quaternion_to_matrix(rotation)
    if rotation.shape != (3, 3):
        raise ValueError(f"pose_matrix: rotation must be [3, 3] or a quaternion [4], got {rotation.shape}")
    translation = np.asarray(translation, dtype=np.float64)
    if translation.shape != (3,):
        raise ValueError(f"pose_matrix: translation must be [3], got {translation.shape}")
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def invert_pose(pose) -> np.ndarray:
    """Inverse of a rigid 4x4 pose."""
    pose = np.asarray(pose, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose T_world_camera (OpenCV axes) at `eye` with its optical axis (+z) towards `target`.

    Camera x points right and y down in the image; `up` (world) appears upwards in the image.
    When the optical axis is parallel to `up` (looking straight down), world +x is used as the
    image's "up" direction instead, so the pose is always well defined.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise ValueError(f"look_at: eye {eye.tolist()} and target {target.tolist()} coincide")
    forward = forward / norm
    up = np.asarray(up, dtype=np.float64)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking along `up`: choose world +x as image-up
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    return pose_matrix(np.stack([right, down, forward], axis=1), eye)


def transform_points(pose, points) -> np.ndarray:
    """Apply a 4x4 pose to points [P, 3] -> [P, 3]."""
    pose = np.asarray(pose, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]
