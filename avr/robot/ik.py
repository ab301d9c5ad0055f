"""Batched inverse kinematics of the camera pose with pytorch-kinematics, choosing among restarts.

The kinematic chain for pytorch-kinematics is a URDF written here from the same modified-DH table
as the MJCF (avr.robot.mjcf), so pk's FK / Jacobian are an independent implementation of the same
arm (the tests compare them with MJX). The Panda is redundant: for each target every restart
(and, optionally, every roll about the optical axis) that converges is a candidate; the MJX arm
terms of all candidates are computed in one batched call and the one with the lowest
J_M + lam * J_E (lam = 0: best manipulability) is kept. The kept solution is verified with MJX's
forward kinematics: position error <= POS_TOL and rotation error <= ROT_TOL, else the target is
flagged unreachable (its q is NaN).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from avr.robot import mjcf
from avr.robot.arm import Arm, arm_terms, cost_terms_from

POS_TOL = 1e-3                 # m, acceptance of the final FK check
ROT_TOL = np.radians(0.5)      # rad, acceptance of the final FK check
# pk's own convergence test is stricter, so that the float32 MJX check passes with margin.
PK_POS_TOL = 2e-4
PK_ROT_TOL = np.radians(0.1)


def _rpy(r: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    pitch = np.arcsin(-np.clip(r[2, 0], -1.0, 1.0))
    roll = np.arctan2(r[2, 1], r[2, 2])
    yaw = np.arctan2(r[1, 0], r[0, 0])
    return float(roll), float(pitch), float(yaw)


def panda_urdf() -> str:
    """Kinematic URDF (no inertias) of the arm up to the `camera` optical frame, from the DH table.

    Modified DH row i: origin xyz = (a, -d sin(alpha), d cos(alpha)), rpy = (alpha, 0, 0), joint
    axis z; then the fixed flange (z = FLANGE_D) and the camera mount of mjcf.camera_site_in_flange.
    """
    links = ['  <link name="link0"/>']
    joints = []
    for i, (a, d, alpha) in enumerate(mjcf.DH):
        xyz = (a, -d * np.sin(alpha), d * np.cos(alpha))
        links.append(f'  <link name="link{i + 1}"/>')
        joints.append(
            f'  <joint name="joint{i + 1}" type="revolute">\n'
            f'    <parent link="link{i}"/><child link="link{i + 1}"/>\n'
            f'    <origin xyz="{xyz[0]:.12g} {xyz[1]:.12g} {xyz[2]:.12g}" '
            f'rpy="{alpha:.12g} 0 0"/>\n'
            f'    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{mjcf.Q_MIN[i]:.12g}" upper="{mjcf.Q_MAX[i]:.12g}" effort="'
            f'{mjcf.TAU_MAX[i]:.12g}" velocity="2.6"/>\n'
            f'  </joint>')
    cam_pos, cam_rot = mjcf.camera_site_in_flange()
    r, p, y = _rpy(cam_rot)
    links.append('  <link name="camera"/>')
    joints.append(
        f'  <joint name="camera_mount" type="fixed">\n'
        f'    <parent link="link7"/><child link="camera"/>\n'
        f'    <origin xyz="{cam_pos[0]:.12g} {cam_pos[1]:.12g} {cam_pos[2]:.12g}" '
        f'rpy="{r:.12g} {p:.12g} {y:.12g}"/>\n'
        f'  </joint>')
    return ('<?xml version="1.0"?>\n<robot name="panda_avr">\n' + "\n".join(links) + "\n"
            + "\n".join(joints) + "\n</robot>\n")


def pk_chain(dtype=None):
    """pytorch-kinematics SerialChain link0 -> camera (float64, CPU)."""
    import pytorch_kinematics as pk
    import torch
    chain = pk.build_serial_chain_from_urdf(panda_urdf().encode(), "camera")
    return chain.to(dtype=dtype or torch.float64, device="cpu")


def rotation_error(r_a, r_b) -> np.ndarray:
    """Angle (rad) of r_a^T r_b for [..., 3, 3] pairs, accurate near 0 (atan2 of sin and cos)."""
    rel = np.swapaxes(r_a, -1, -2) @ r_b
    w = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                  rel[..., 1, 0] - rel[..., 0, 1]], axis=-1)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arctan2(np.linalg.norm(w, axis=-1) / 2.0, cos)


@dataclasses.dataclass(frozen=True)
class IKResult:
    """Per target (V of them): the chosen configuration and its terms (NaN where unreachable)."""
    q: np.ndarray               # [V, 7]
    reachable: np.ndarray       # [V] bool: a candidate passed the FK check within the limits
    pos_err: np.ndarray         # [V] m, MJX FK of q vs target
    rot_err: np.ndarray         # [V] rad
    roll: np.ndarray            # [V] rad, roll about the optical axis that was used
    manipulability: np.ndarray  # [V]
    j_m: np.ndarray             # [V] 1 / man(q)
    j_e: np.ndarray             # [V] ||g(q)||^2
    gravity: np.ndarray         # [V, 7]
    candidates: np.ndarray      # [V] number of candidates that passed the FK check


def _as_poses(targets) -> np.ndarray:
    poses = getattr(targets, "poses", targets)
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"solve_ik: targets have shape {poses.shape}, expected [V, 4, 4] poses "
                         f"or a Viewpoints")
    if not np.all(np.isfinite(poses)):
        v = int(np.argwhere(~np.isfinite(poses))[0, 0])
        raise ValueError(f"solve_ik: target pose {v} is not finite")
    ortho = np.abs(np.swapaxes(poses[:, :3, :3], 1, 2) @ poses[:, :3, :3] - np.eye(3)).max((1, 2))
    if (ortho > 1e-6).any():
        v = int(np.argmax(ortho))
        raise ValueError(f"solve_ik: target pose {v} has a non-orthonormal rotation "
                         f"(|R^T R - I| = {ortho[v]:.2g})")
    return poses


def solve_ik(arm: Arm, targets, *, restarts: int = 16, roll_samples: int = 1, lam: float = 0.0,
             seed: int = 0, max_iterations: int = 60, pos_tol: float = POS_TOL,
             rot_tol: float = ROT_TOL) -> IKResult:
    """IK of camera poses targets [V, 4, 4] (or a Viewpoints) for `arm`.

    restarts: random initial configurations (uniform within the limits, seeded), shared by all
    targets; roll_samples: rolls about the optical axis tried per target (1 = the pose as given;
    k > 1 adds rolls 2 pi j / k, since the recognition task does not care about image roll);
    lam: selection cost J_M + lam * J_E among the candidates that pass the FK check.
    """
    import pytorch_kinematics as pk
    import torch
    from avr.robot.viewpoints import roll_about_optical_axis

    poses = _as_poses(targets)
    if restarts < 1 or roll_samples < 1 or lam < 0:
        raise ValueError(f"solve_ik: restarts={restarts}, roll_samples={roll_samples}, lam={lam}:"
                         f" need restarts >= 1, roll_samples >= 1, lam >= 0")
    v_count = len(poses)
    rolls = 2.0 * np.pi * np.arange(roll_samples) / roll_samples               # [L]
    expanded = np.repeat(poses[:, None], roll_samples, axis=1).copy()          # [V, L, 4, 4]
    expanded[:, :, :3, :3] = roll_about_optical_axis(poses[:, None, :3, :3], rolls[None, :])
    flat = expanded.reshape(-1, 4, 4)                                          # [V L, 4, 4]

    chain = pk_chain()
    rng = np.random.default_rng(seed)
    init = rng.uniform(arm.q_min, arm.q_max, size=(restarts, 7))
    init[0] = 0.5 * (arm.q_min + arm.q_max)             # mid-range first: a well-conditioned start
    limits = torch.tensor(np.stack([arm.q_min, arm.q_max], axis=1), dtype=torch.float64)
    solver = pk.PseudoInverseIK(
        chain, pos_tolerance=PK_POS_TOL, rot_tolerance=PK_ROT_TOL,
        retry_configs=torch.tensor(init, dtype=torch.float64), joint_limits=limits,
        max_iterations=max_iterations, early_stopping_any_converged=False,
        early_stopping_no_improvement=None, lr=0.5)
    sol = solver.solve(pk.Transform3d(matrix=torch.tensor(flat, dtype=torch.float64)))
    cand = sol.solutions.detach().cpu().numpy().reshape(v_count, roll_samples, restarts, 7)
    conv = sol.converged.detach().cpu().numpy().reshape(v_count, roll_samples, restarts)
    within = np.all((cand >= arm.q_min - 1e-9) & (cand <= arm.q_max + 1e-9), axis=-1)
    keep = conv & within & np.all(np.isfinite(cand), axis=-1)                  # [V, L, R]

    out_q = np.full((v_count, 7), np.nan)
    out = dict(pos_err=np.full(v_count, np.nan), rot_err=np.full(v_count, np.nan),
               roll=np.full(v_count, np.nan), manipulability=np.full(v_count, np.nan),
               j_m=np.full(v_count, np.nan), j_e=np.full(v_count, np.nan))
    gravity = np.full((v_count, 7), np.nan)
    n_pass = np.zeros(v_count, int)
    idx = np.argwhere(keep)                                                    # [C, 3]
    if len(idx):
        qs = cand[idx[:, 0], idx[:, 1], idx[:, 2]]                             # [C, 7]
        terms = arm_terms(arm, np.clip(qs, arm.q_min, arm.q_max))
        tgt = expanded[idx[:, 0], idx[:, 1]]                                   # [C, 4, 4]
        pos_err = np.linalg.norm(terms.site_pos - tgt[:, :3, 3], axis=-1)
        rot_err = rotation_error(terms.site_rot.astype(np.float64), tgt[:, :3, :3])
        ok = (pos_err <= pos_tol) & (rot_err <= rot_tol)
        j_m, j_e = cost_terms_from(terms)
        cost = np.where(ok, j_m + lam * j_e, np.inf)
        for c in np.argsort(cost)[::-1]:      # best last, so it overwrites: one pass, no loop nest
            v = idx[c, 0]
            if not ok[c]:
                continue
            n_pass[v] += 1
            out_q[v] = np.clip(qs[c], arm.q_min, arm.q_max)
            gravity[v] = terms.gravity[c]
            for key, val in (("pos_err", pos_err), ("rot_err", rot_err),
                             ("manipulability", terms.manipulability), ("j_m", j_m),
                             ("j_e", j_e)):
                out[key][v] = val[c]
            out["roll"][v] = rolls[idx[c, 1]]
    return IKResult(q=out_q, reachable=n_pass > 0, gravity=gravity, candidates=n_pass, **out)
