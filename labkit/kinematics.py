"""The UR5's kinematics from its published Denavit–Hartenberg parameters.

One table (:data:`UR5_DH`) drives both the URDF that :mod:`labkit.assets` writes
and the inverse kinematics the simulator uses, so the two can never disagree.
The IK is damped least squares in plain numpy: deterministic, a few
milliseconds, and it reports how close it got instead of hanging on an
unreachable pose. Its products, norms, solves and angles go through
:mod:`labkit.geometry`, so the same target gives the same joints, bit for bit,
on every CPU (no BLAS kernel or SIMD dispatch in the loop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labkit import geometry

#: Universal Robots' DH table for the UR5 (metres, radians): per joint d, a, alpha.
UR5_DH: tuple[tuple[float, float, float], ...] = (
    (0.089159, 0.0, np.pi / 2),
    (0.0, -0.425, 0.0),
    (0.0, -0.39225, 0.0),
    (0.10915, 0.0, np.pi / 2),
    (0.09465, 0.0, -np.pi / 2),
    (0.0823, 0.0, 0.0),
)
#: Flange to the suction tip's contact point, along the flange's z axis.
SUCTION_TOOL_LENGTH_M = 0.08
#: Joint ranges the IK may use. The UR5 turns every joint ±2π; these narrower
#: ranges keep one branch (shoulder above the base, elbow up, wrist down), so
#: nearby targets get nearby joints and no move sweeps the arm through the table.
JOINT_LIMITS_RAD = np.array(
    [[-np.pi, np.pi], [-np.pi, 0.0], [0.0, np.pi], [-1.5 * np.pi, 0.5 * np.pi], [-np.pi, 0.0], [-2 * np.pi, 2 * np.pi]]
)
#: Largest joint change of one IK iteration: small steps stay in one basin.
IK_MAX_STEP_RAD = 0.2
#: The rest configuration: elbow up, the tip pointing straight down at (0.2, 0, 0.45) m,
#: just behind the top camera's view so the arm hides little of the scene at reset.
HOME_JOINTS_RAD = np.array([-0.184, -0.717, 0.553, -0.336, -0.5, -0.684]) * np.pi
#: The base sits at the world origin turned half a turn, so that the UR's
#: DH frame (which reaches along -x) reaches over the table along +x.
ROBOT_BASE_POSE = np.array(
    [[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def _dh_matrix(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _joint_frames(joints: np.ndarray) -> list[np.ndarray]:
    """Poses of the base, of each DH frame 1..6 and of the tip (8 matrices)."""
    frames = [ROBOT_BASE_POSE.copy()]
    for theta, (d, a, alpha) in zip(joints, UR5_DH):
        frames.append(geometry.matmul(frames[-1], _dh_matrix(theta, d, a, alpha)))
    tool = np.eye(4)
    tool[2, 3] = SUCTION_TOOL_LENGTH_M
    frames.append(geometry.matmul(frames[-1], tool))
    return frames


def forward_kinematics(joints: np.ndarray) -> np.ndarray:
    """4×4 world pose of the suction tip for 6 joint angles."""
    return _joint_frames(joints)[-1]


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """3×3 rotation of a quaternion in PyBullet's (x, y, z, w) order."""
    quat = np.asarray(quat_xyzw, dtype=float)
    x, y, z, w = (float(q) for q in quat / geometry.norm(quat))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector that rotates ``current`` onto ``target`` (both 3×3)."""
    delta = geometry.matmul(target, current.T)
    trace = float(delta[0, 0]) + float(delta[1, 1]) + float(delta[2, 2])
    angle = math.acos(min(1.0, max(-1.0, (trace - 1.0) / 2.0)))
    axis = np.array([delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0], delta[1, 0] - delta[0, 1]])
    norm = geometry.norm(axis)
    if norm < 1e-9:
        if angle < 1e-6:
            return np.zeros(3)
        # A half turn: delta = 2 a a^T - I, so (delta + I) / 2 = a a^T; its largest column is a multiple of a.
        outer = (delta + delta.T) / 4.0 + np.eye(3) / 2.0
        column = outer[:, int(np.argmax(np.diag(outer)))]
        return math.pi * column / geometry.norm(column)
    return axis / norm * angle


def _jacobian(joints: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (linear rows first) of the tip for revolute joints."""
    frames = _joint_frames(joints)
    tip = frames[-1][:3, 3]
    jacobian = np.empty((6, 6))
    for j in range(6):
        axis, origin = frames[j][:3, 2], frames[j][:3, 3]
        jacobian[:3, j] = geometry.cross(axis, tip - origin)
        jacobian[3:, j] = axis
    return jacobian


@dataclass(frozen=True)
class IKResult:
    """Joint angles found for a tip pose and how far they miss it."""

    joints: np.ndarray
    pos_error_m: float
    rot_error_rad: float
    iterations: int


def _solve(pos, target_rot, start, iteration_budget, pos_tolerance_m, rot_tolerance_rad, damping) -> IKResult:
    joints = np.clip(np.array(start, dtype=float), JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1])
    for iteration in range(1, iteration_budget + 1):
        pose = forward_kinematics(joints)
        error = np.concatenate([pos - pose[:3, 3], _rotation_error(target_rot, pose[:3, :3])])
        if geometry.norm(error[:3]) < pos_tolerance_m and geometry.norm(error[3:]) < rot_tolerance_rad:
            break
        jacobian = _jacobian(joints)
        damped = geometry.matmul(jacobian, jacobian.T) + damping**2 * np.eye(6)
        step = geometry.matmul(jacobian.T, geometry.solve(damped, error))
        step *= min(1.0, IK_MAX_STEP_RAD / max(np.max(np.abs(step)), 1e-12))
        joints = np.clip(joints + step, JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1])
    pose = forward_kinematics(joints)
    return IKResult(
        joints=joints,
        pos_error_m=geometry.norm(pos - pose[:3, 3]),
        rot_error_rad=geometry.norm(_rotation_error(target_rot, pose[:3, :3])),
        iterations=iteration,
    )


def facing_seed(pos: np.ndarray) -> np.ndarray:
    """An elbow-up, tool-down configuration whose shoulder faces ``pos``: a good IK start."""
    seed = np.array([0.0, -0.5, 0.5, -0.5, -0.5, 0.0]) * np.pi
    seed[0] = math.atan2(float(pos[1]), float(pos[0]))
    return seed


def inverse_kinematics(
    pos: np.ndarray,
    quat_xyzw: np.ndarray,
    start: np.ndarray = HOME_JOINTS_RAD,
    iteration_budget: int = 100,
    pos_tolerance_m: float = 1e-5,
    rot_tolerance_rad: float = 1e-4,
    damping: float = 0.05,
) -> IKResult:
    """Damped-least-squares IK for the world tip pose ``(pos, quat)``.

    Starts from ``start`` (the current joints keep motions short); if that does
    not reach the tolerances within ``iteration_budget`` iterations it starts
    again from :func:`facing_seed`. Returns the better of the two: an
    unreachable pose gives the closest joints found and a non-zero error,
    never a hang.
    """
    pos = np.asarray(pos, dtype=float)
    target_rot = quat_to_matrix(quat_xyzw)
    args = (iteration_budget, pos_tolerance_m, rot_tolerance_rad, damping)
    best = _solve(pos, target_rot, start, *args)
    if best.pos_error_m >= pos_tolerance_m or best.rot_error_rad >= rot_tolerance_rad:
        retry = _solve(pos, target_rot, facing_seed(pos), *args)
        if retry.pos_error_m + 0.1 * retry.rot_error_rad < best.pos_error_m + 0.1 * best.rot_error_rad:
            best = retry
    return best
