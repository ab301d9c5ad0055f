"""The Franka Emika Panda for paper 2: MJCF from published facts, MJX arm terms (g, J, man,
J_M, J_E), hemisphere viewpoints, batched IK (pytorch-kinematics), the per-viewpoint table and the
eq. 9 trajectory energy. Knows no POMDP. Importing does no JAX work. See docs/robot.md."""
from avr.robot.arm import (Arm, ArmTerms, JointError, arm_terms, arm_terms_single, camera_pose,
                           cost_terms, cost_terms_from, gravity_torque, in_limits, jacobian,
                           load_panda, manipulability, validate_q)
from avr.robot.energy import energy_cost, pairwise_trajectory_energy, trajectory_energy
from avr.robot.ik import IKResult, panda_urdf, pk_chain, solve_ik
from avr.robot.mjcf import PAYLOADS, Q_MAX, Q_MIN, panda_mjcf
from avr.robot.table import ViewpointTable, viewpoint_table
from avr.robot.viewpoints import DEFAULT_CENTRE, Viewpoints, hemisphere_viewpoints

__all__ = [
    "Arm", "ArmTerms", "JointError", "arm_terms", "arm_terms_single", "camera_pose", "cost_terms",
    "cost_terms_from", "gravity_torque", "in_limits", "jacobian", "load_panda", "manipulability",
    "validate_q", "energy_cost", "pairwise_trajectory_energy", "trajectory_energy", "IKResult",
    "panda_urdf", "pk_chain",
    "solve_ik", "PAYLOADS", "Q_MAX", "Q_MIN", "panda_mjcf", "ViewpointTable", "viewpoint_table",
    "DEFAULT_CENTRE", "Viewpoints", "hemisphere_viewpoints",
]
