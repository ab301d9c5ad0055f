"""The Franka Emika Panda as an MJCF string, generated from published facts.

Kinematics: Franka's modified (Craig) DH table; each row is T = Rx(alpha) Tx(a) Rz(theta) Tz(d).
Since Rz(theta) and Tz(d) commute, T = [Rx(alpha) Tx(a) Tz(d)] Rz(theta): body i sits in body i-1
at pos = (a, -d sin(alpha), d cos(alpha)) with quat Rx(alpha), and rotates about its own z. So every
MuJoCo body frame *is* the DH link frame, and the published CoMs / inertias (link-frame axes, about
the CoM) go in unchanged.

Dynamics: Gaz et al., RA-L 2019 (identical to franka_ros inertial.yaml and MuJoCo Menagerie).
Payloads: "none" (flange only), "hand" (Franka Hand 0.73 kg + two 0.015 kg fingers, closed and
welded), "hand+camera" (plus a RealSense D415, 72 g). The camera *site* is present for every
payload at the same mount pose, so viewpoint kinematics do not depend on the payload and only
the dynamics (g, J_E) do. Every value here is in /work/shared/reference/panda.md except the camera
mount (our choice, see CAMERA_IN_HAND).
"""
from __future__ import annotations

import numpy as np

PAYLOADS = ("none", "hand", "hand+camera")

# Modified DH rows (a [m], d [m], alpha [rad]) for joints 1..7, then the flange (theta = 0).
DH = np.array([
    [0.0, 0.333, 0.0],
    [0.0, 0.0, -np.pi / 2],
    [0.0, 0.316, np.pi / 2],
    [0.0825, 0.0, np.pi / 2],
    [-0.0825, 0.384, -np.pi / 2],
    [0.0, 0.0, np.pi / 2],
    [0.088, 0.0, np.pi / 2],
])  # [7, 3]
FLANGE_D = 0.107

# libfranka soft limits as in the URDF / Menagerie (panda.md: use the URDF value for joint 4).
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
GRAVITY = 9.80665  # g0 of Gaz et al.

# Gaz et al. 2019: mass [kg], CoM in the link frame [m], inertia about the CoM in link axes
# (Ixx, Iyy, Izz, Ixy, Ixz, Iyz) [kg m^2]. Row 0 is the fixed base (link 0).
LINK_MASS = np.array([0.629769, 4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555,
                      0.735522])
LINK_COM = np.array([
    [-0.041018, -0.00014, 0.049974],
    [0.003875, 0.002081, -0.04762],
    [-0.003141, -0.02872, 0.003495],
    [0.027518, 0.039252, -0.066502],
    [-0.05317, 0.104419, 0.027454],
    [-0.011953, 0.041065, -0.038437],
    [0.060149, -0.014117, -0.010517],
    [0.010517, -0.004252, 0.061597],
])
LINK_INERTIA = np.array([
    [0.00315, 0.00388, 0.004285, 8.2904e-7, 0.00015, 8.2299e-6],
    [0.70337, 0.70661, 0.009117, -1.39e-4, 6.772e-3, 0.019169],
    [7.962e-3, 2.8110e-2, 2.5995e-2, -3.925e-3, 1.0254e-2, 7.04e-4],
    [3.7242e-2, 3.6155e-2, 1.083e-2, -4.761e-3, -1.1396e-2, -1.2805e-2],
    [2.5853e-2, 1.9552e-2, 2.8323e-2, 7.796e-3, -1.332e-3, 8.641e-3],
    [3.5549e-2, 2.9474e-2, 8.627e-3, -2.117e-3, -4.037e-3, 2.29e-4],
    [1.964e-3, 4.354e-3, 5.433e-3, 1.09e-4, -1.158e-3, 3.41e-4],
    [1.2516e-2, 1.0027e-2, 4.815e-3, -4.28e-4, -1.196e-3, -7.41e-4],
])

# Franka Hand at the flange, rotated -45 deg about z (Menagerie); fingers at z = 0.0584.
HAND_YAW = -np.pi / 4
HAND_MASS = 0.73
HAND_COM = np.array([-0.01, 0.0, 0.03])
HAND_INERTIA = np.array([0.001, 0.0025, 0.0017])  # diagonal
FINGER_MASS = 0.015
FINGER_Z = 0.0584
FINGER_INERTIA = np.array([2.375e-6, 2.375e-6, 7.5e-7])

# RealSense D415: 72 g, 99 x 23 x 20 mm (width x height x depth). Our mount (not a published fact):
# the body centre sits on the back of the hand, 65 mm along hand x, 35 mm up hand z; the optical
# axis is parallel to the flange z (the paper: "optical axis approximately aligned with the last
# link"); the stereo baseline (image x) runs along hand y. The optical centre is the front face.
CAMERA_MASS = 0.072
CAMERA_HALF = np.array([0.0115, 0.0495, 0.010])  # half sizes along hand x, y, z
CAMERA_IN_HAND = np.array([0.065, 0.0, 0.035])   # body centre in the hand frame
CAMERA_FOVY_DEG = 40.0                           # D415 depth field of view is ~65 x 40 deg


def _rx(alpha: float) -> np.ndarray:
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion (w, x, y, z)."""
    import mujoco  # local: keep module import cheap
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).reshape(9))
    return q


def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in np.atleast_1d(v))


def camera_site_in_flange() -> tuple[np.ndarray, np.ndarray]:
    """Pose of the camera optical frame in the link-7 (flange) frame: (pos [3], rot [3, 3]).

    Optical frame (OpenCV): z forward along the optical axis, x right along the baseline, y down.
    """
    r_hand = _rz(HAND_YAW)
    centre = np.array([0.0, 0.0, FLANGE_D]) + r_hand @ CAMERA_IN_HAND
    pos = centre + r_hand @ np.array([0.0, 0.0, CAMERA_HALF[2]])
    # x_opt = hand y, z_opt = hand z, y_opt = z x x = -hand x: Rz(+90 deg) in the hand frame.
    rot = r_hand @ _rz(np.pi / 2)
    return pos, rot


def _capsule_to_next(i: int) -> str:
    """A capsule from link i's origin to link i+1's origin (in link i's frame), radius by size."""
    if i < 7:
        a, d, alpha = DH[i]
        end = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
    else:
        end = np.array([0.0, 0.0, FLANGE_D])
    radius = 0.06 if i < 4 else 0.045
    if np.linalg.norm(end) < 1e-9:  # coincident origins (joints 2 and 6): a short joint housing
        return (f'<geom type="cylinder" size="{radius} 0.06" rgba="0.9 0.9 0.9 1" '
                f'contype="0" conaffinity="0"/>')
    return (f'<geom type="capsule" fromto="0 0 0 {_fmt(end)}" size="{radius}" '
            f'rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>')


def _inertial(mass, com, inertia6) -> str:
    return f'<inertial pos="{_fmt(com)}" mass="{mass:.10g}" fullinertia="{_fmt(inertia6)}"/>'


def panda_mjcf(payload: str = "none") -> str:
    """The MJCF text of the arm with `payload` in PAYLOADS. 7 hinge joints, no contacts.

    Site `flange` is the DH flange frame; site `camera` the optical frame (z along the optical
    axis); camera `camera` (MuJoCo convention, looks along -z) is for rendering.
    """
    if payload not in PAYLOADS:
        raise ValueError(f"payload={payload!r}: expected one of {PAYLOADS}")
    cam_pos, cam_rot = camera_site_in_flange()
    cam_render_rot = cam_rot @ _rx(np.pi)  # MuJoCo cameras look along -z, image y up
    lines = [
        '<mujoco model="panda_avr">',
        '  <compiler angle="radian" autolimits="true"/>',
        # Contacts and joint-limit constraints off: the arm terms are rigid-body quantities only.
        f'  <option gravity="0 0 {-GRAVITY:.10g}" timestep="0.002">',
        '    <flag contact="disable" constraint="disable"/>',
        '  </option>',
        '  <visual><global offwidth="640" offheight="480"/></visual>',
        '  <worldbody>',
        '    <light pos="0 0 3" dir="0 0 -1" directional="true"/>',
        '    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.8 0.8 0.75 1" '
        'contype="0" conaffinity="0"/>',
        '    <body name="link0">',
        f'      {_inertial(LINK_MASS[0], LINK_COM[0], LINK_INERTIA[0])}',
        '      <geom type="cylinder" fromto="0 0 0 0 0 0.2" size="0.09" rgba="0.9 0.9 0.9 1" '
        'contype="0" conaffinity="0"/>',
    ]
    indent = "      "
    for i in range(7):
        a, d, alpha = DH[i]
        pos = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
        lines += [
            f'{indent}<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(_quat(_rx(alpha)))}">',
            f'{indent}  <joint name="joint{i + 1}" type="hinge" axis="0 0 1" '
            f'range="{Q_MIN[i]:.10g} {Q_MAX[i]:.10g}"/>',
            f'{indent}  {_inertial(LINK_MASS[i + 1], LINK_COM[i + 1], LINK_INERTIA[i + 1])}',
            f'{indent}  {_capsule_to_next(i + 1)}',
        ]
        indent += "  "
    lines += [
        f'{indent}<site name="flange" pos="0 0 {FLANGE_D:.10g}" size="0.01" rgba="1 0 0 1"/>',
        f'{indent}<site name="camera" pos="{_fmt(cam_pos)}" quat="{_fmt(_quat(cam_rot))}" '
        f'size="0.008" rgba="0 0 1 1"/>',
        f'{indent}<camera name="camera" pos="{_fmt(cam_pos)}" '
        f'quat="{_fmt(_quat(cam_render_rot))}" fovy="{CAMERA_FOVY_DEG:.10g}"/>',
    ]
    if payload in ("hand", "hand+camera"):
        hand_quat = _quat(_rz(HAND_YAW))
        lines += [
            f'{indent}<body name="hand" pos="0 0 {FLANGE_D:.10g}" quat="{_fmt(hand_quat)}">',
            f'{indent}  <inertial pos="{_fmt(HAND_COM)}" mass="{HAND_MASS:.10g}" '
            f'diaginertia="{_fmt(HAND_INERTIA)}"/>',
            f'{indent}  <geom type="box" pos="0 0 0.03" size="0.03 0.1 0.03" '
            f'rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>',
        ]
        for side, y in (("left", 0.01), ("right", -0.01)):
            lines += [
                f'{indent}  <body name="{side}_finger" pos="0 0 {FINGER_Z:.10g}">',
                f'{indent}    <inertial pos="0 0 0" mass="{FINGER_MASS:.10g}" '
                f'diaginertia="{_fmt(FINGER_INERTIA)}"/>',
                f'{indent}    <geom type="box" pos="0 {y:.10g} 0.025" size="0.01 0.01 0.025" '
                f'rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>',
                f'{indent}  </body>',
            ]
        if payload == "hand+camera":
            h = CAMERA_HALF
            box_inertia = CAMERA_MASS / 3.0 * np.array(
                [h[1] ** 2 + h[2] ** 2, h[0] ** 2 + h[2] ** 2, h[0] ** 2 + h[1] ** 2])
            lines += [
                f'{indent}  <body name="d415" pos="{_fmt(CAMERA_IN_HAND)}">',
                f'{indent}    <inertial pos="0 0 0" mass="{CAMERA_MASS:.10g}" '
                f'diaginertia="{_fmt(box_inertia)}"/>',
                f'{indent}    <geom type="box" size="{_fmt(CAMERA_HALF)}" rgba="0.15 0.15 0.15 1" '
                f'contype="0" conaffinity="0"/>',
                f'{indent}  </body>',
            ]
        lines.append(f'{indent}</body>')
    for _ in range(8):
        indent = indent[:-2]
        lines.append(f'{indent}</body>')
    lines += ['  </worldbody>', '</mujoco>']
    return "\n".join(lines) + "\n"
