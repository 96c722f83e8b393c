"""KUKA LBR iiwa 7 R800: published constants and DH forward kinematics in numpy.

This is the independent reference the MJCF model (``assets/iiwa7.xml``) is tested
against. Standard Denavit-Hartenberg convention, every ``a_i = 0``::

    T_{i-1,i}(q_i) = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)
    T_{0,7}(q)     = T_{0,1}(q_1) ... T_{6,7}(q_7)        (base -> flange)

with ``d = [0.340, 0, 0.400, 0, 0.400, 0, 0.126]`` m and
``alpha = [-pi/2, pi/2, -pi/2, pi/2, -pi/2, pi/2, 0]``; at ``q = 0`` the flange is
1.266 m above the base. Units: metres, radians, seconds, newton metres.
"""

from __future__ import annotations

import numpy as np

from sono_mj.exceptions import ConfigurationError

#: Number of joints.
NJ = 7
#: DH link offsets d_i (m).
DH_D = np.array([0.340, 0.0, 0.400, 0.0, 0.400, 0.0, 0.126])
#: DH link lengths a_i (m).
DH_A = np.zeros(7)
#: DH twists alpha_i (rad).
DH_ALPHA = np.array([-np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, 0.0])
#: Joint ranges (rad): +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg.
JOINT_LIMITS = np.deg2rad(np.array([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]))
#: Maximum joint speeds (rad/s): 98, 98, 100, 130, 140, 180, 180 deg/s.
JOINT_SPEEDS = np.deg2rad(np.array([98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0]))
#: Maximum joint torques (N m).
JOINT_TORQUES = np.array([176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0])
#: Link masses base, link1 .. link7 (kg).
LINK_MASSES = np.array([4.86, 3.40, 3.43, 4.00, 3.43, 2.13, 2.31, 0.34])
#: Joint names in the MJCF model.
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, NJ + 1))
#: Distance from the shoulder (joint 2 axis) to the wrist centre (joints 5-6-7), m: d3 + d5.
SHOULDER_TO_WRIST = DH_D[2] + DH_D[4]


def dh_transform(q: float, d: float, a: float, alpha: float) -> np.ndarray:
    """``Rz(q) Tz(d) Tx(a) Rx(alpha)`` as a 4x4 homogeneous matrix."""
    cq, sq = np.cos(q), np.sin(q)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [cq, -sq * ca, sq * sa, a * cq],
            [sq, cq * ca, -cq * sa, a * sq],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward_kinematics(q: np.ndarray, tool: np.ndarray | None = None) -> np.ndarray:
    """Base-to-flange transform ``T_07(q)`` (4x4); ``T_07 @ tool`` if a tool transform is given.

    Raises:
        ConfigurationError: if ``q`` is not 7 finite joint angles.
    """
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.shape != (NJ,) or not np.all(np.isfinite(q)):
        raise ConfigurationError(f"iiwa joint vector must be 7 finite angles (rad), got {q!r}")
    t = np.eye(4)
    for i in range(NJ):
        t = t @ dh_transform(q[i], DH_D[i], DH_A[i], DH_ALPHA[i])
    return t @ tool if tool is not None else t


def joint_frames(q: np.ndarray) -> list[np.ndarray]:
    """The DH frames ``T_00, T_01, ..., T_07`` (eight 4x4 matrices) in the base frame."""
    q = np.asarray(q, dtype=float).reshape(-1)
    frames = [np.eye(4)]
    for i in range(NJ):
        frames.append(frames[-1] @ dh_transform(q[i], DH_D[i], DH_A[i], DH_ALPHA[i]))
    return frames


def within_limits(q: np.ndarray, margin: float = 0.0) -> bool:
    """Whether every ``|q_i| <= limit_i - margin``."""
    return bool(np.all(np.abs(np.asarray(q, dtype=float)) <= JOINT_LIMITS - margin))
