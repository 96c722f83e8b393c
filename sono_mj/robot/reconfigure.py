"""Arm configurations of one probe pose, and the joint-7 room that decides between them.

Joint 7 (the probe's own axis) turns +-175 deg: a probe that keeps turning the same way
about z_P reaches its stop. The iiwa's wrist has a second family of solutions for the same
flange pose: turning joint 5 by half a turn and mirroring joint 6 (``q5 + pi, -q6``)
leaves the wrist axes where they were with joint 7 half a turn away (``q7 + pi``); with
joint 5's own range (+-170 deg) the half turn is only reachable with the elbow (joint 3)
turned too, so the seeds below turn joint 3 and 5 together and the IK settles the rest.

* :func:`joint7_room` -- ``min(q7 - q7_min, q7_max - q7)``: how far joint 7 can still
  turn both ways; the start configuration and a reconfiguration take the candidate
  with the most (the goal never enters: the rule sees the pose and the joints only).
* :func:`wrist_seeds` -- IK seeds of the wrist-flipped family from a configuration.
* :func:`linear_path` -- joint-space samples of the straight joint path between two
  configurations (the path a reconfiguration's air phase follows).
"""

from __future__ import annotations

import numpy as np

#: (q3, q5) of the wrist-flipped seeds: elbow turned by +-0.9 rad with joint 5 near +-2.6 rad,
#: or by +-2.0 rad with joint 5 near +-1.6 rad (rad).
WRIST_SEED_ANGLES = ((0.9, 2.6), (-0.9, -2.6), (0.9, -2.6), (-0.9, 2.6), (2.0, 1.6), (-2.0, -1.6))


def joint7_room(q: np.ndarray, limits: np.ndarray) -> float:
    """``min(q7 - lo7, hi7 - q7)`` (rad) for joint ranges ``limits`` of shape (7, 2)."""
    return float(min(q[6] - limits[6, 0], limits[6, 1] - q[6]))


def joint_margin(q: np.ndarray, limits: np.ndarray, joints: slice = slice(0, 6)) -> float:
    """Smallest distance (rad) of ``q[joints]`` to its range limits."""
    lo, hi = limits[joints, 0], limits[joints, 1]
    return float(np.min(np.minimum(q[joints] - lo, hi - q[joints])))


def wrist_seeds(q: np.ndarray, limits: np.ndarray, inset: float = 0.05) -> list[np.ndarray]:
    """Seeds of the wrist-flipped family of ``q``: ``q3, q5`` from :data:`WRIST_SEED_ANGLES`,
    ``-q6`` and ``q7 +- pi`` (clipped ``inset`` rad inside joint 7's range); 12 seeds."""
    seeds = []
    for q3, q5 in WRIST_SEED_ANGLES:
        for turn in (np.pi, -np.pi):
            seed = np.array(q, dtype=float)
            seed[2], seed[4], seed[5] = q3, q5, -q[5]
            seed[6] = np.clip(q[6] + turn, limits[6, 0] + inset, limits[6, 1] - inset)
            seeds.append(seed)
    return seeds


def linear_path(qa: np.ndarray, qb: np.ndarray, spacing: float) -> np.ndarray:
    """``(K + 1, 7)`` samples of ``qa + s (qb - qa)``, ``s`` in [0, 1], no joint moving more
    than ``spacing`` rad between two samples."""
    count = max(1, int(np.ceil(np.max(np.abs(qb - qa)) / spacing)))
    s = np.linspace(0.0, 1.0, count + 1)[:, None]
    return qa[None, :] + s * (qb - qa)[None, :]
