"""Probe poses: rigid transforms of the probe frame P in the world frame W.

Conventions (the paper's Sec. III-A where it fixes them, ours otherwise):

* units are metres and radians;
* the probe frame has its origin at the centre of the probe face, ``z_P`` along the
  beam into the patient, ``y_P`` along the transducer array and ``x_P`` normal to the
  image plane; the image plane is the ``y_P z_P`` plane;
* quaternions are **scalar-first (w, x, y, z)**, MuJoCo's convention. The paper writes
  (x, y, z, w); convert only at the boundary with :meth:`ProbePose.quaternion_xyzw`.

Pose errors follow the paper: ``d = ||p - p_g||`` and ``theta = 2 arccos |<q, q_g>|``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from sono_mj.exceptions import PoseError

#: Orientation of an upright probe with zero yaw: x_P = x_W, y_P = -y_W, z_P = -z_W.
UPRIGHT = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class ProbePose:
    """Pose of the probe frame in the world: ``p_W = R @ p_P + position``."""

    position: np.ndarray  # (3,) metres
    rotation: np.ndarray  # (3, 3) columns are x_P, y_P, z_P in world coordinates

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=float).reshape(-1)
        r = np.asarray(self.rotation, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise PoseError(f"probe position must be 3 finite numbers, got {self.position!r}")
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise PoseError(f"probe rotation must be a finite 3x3 matrix, got shape {r.shape}")
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
            raise PoseError("probe rotation is not a proper rotation matrix (R^T R != I or det < 0)")
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "rotation", r)

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> "ProbePose":
        """From a 4x4 homogeneous transform ``T_WP``."""
        m = np.asarray(matrix, dtype=float)
        if m.shape != (4, 4):
            raise PoseError(f"a pose matrix must be 4x4, got shape {m.shape}")
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise PoseError(f"the last row of a pose matrix must be [0 0 0 1], got {m[3]}")
        return cls(m[:3, 3], m[:3, :3])

    @classmethod
    def from_quaternion(cls, position: np.ndarray, quaternion_wxyz: np.ndarray) -> "ProbePose":
        """From a position (m) and a scalar-first unit quaternion (w, x, y, z)."""
        q = np.asarray(quaternion_wxyz, dtype=float).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise PoseError(f"quaternion must be 4 finite numbers (w, x, y, z), got {quaternion_wxyz!r}")
        rot = Rotation.from_quat(q / np.linalg.norm(q), scalar_first=True).as_matrix()
        return cls(np.asarray(position, dtype=float), rot)

    @classmethod
    def upright(cls, position: np.ndarray, yaw: float = 0.0) -> "ProbePose":
        """Probe pointing straight down (z_P = -z_W), rotated by ``yaw`` about z_P."""
        return cls(np.asarray(position, dtype=float), UPRIGHT @ rotation_about("z", yaw))

    # -- views ----------------------------------------------------------------------
    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform ``T_WP``."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    @cached_property
    def quaternion(self) -> np.ndarray:
        """Scalar-first unit quaternion (w, x, y, z) with w >= 0."""
        return matrix_to_quaternion(self.rotation)

    def quaternion_xyzw(self) -> np.ndarray:
        """The quaternion in the paper's (x, y, z, w) order."""
        w, x, y, z = self.quaternion
        return np.array([x, y, z, w])

    @property
    def x_axis(self) -> np.ndarray:
        return self.rotation[:, 0]

    @property
    def y_axis(self) -> np.ndarray:
        return self.rotation[:, 1]

    @property
    def z_axis(self) -> np.ndarray:
        return self.rotation[:, 2]

    @property
    def tilt(self) -> float:
        """Tilt angle ``beta = arccos(<z_P, -z_W>) = arccos(-R[2, 2])`` in radians."""
        return float(np.arccos(np.clip(-self.rotation[2, 2], -1.0, 1.0)))

    # -- operations -----------------------------------------------------------------
    def compose(self, local: np.ndarray) -> "ProbePose":
        """``T_WP @ local``: apply a 4x4 transform expressed in the probe frame."""
        return ProbePose.from_matrix(self.matrix @ local)

    def with_position(self, position: np.ndarray) -> "ProbePose":
        return ProbePose(np.asarray(position, dtype=float), self.rotation)

    def with_rotation(self, rotation: np.ndarray) -> "ProbePose":
        return ProbePose(self.position, np.asarray(rotation, dtype=float))

    def to_dict(self) -> dict:
        """JSON-friendly form (see the README's goal-file format)."""
        return {"position_m": self.position.tolist(), "quaternion_wxyz": self.quaternion.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> "ProbePose":
        try:
            return cls.from_quaternion(data["position_m"], data["quaternion_wxyz"])
        except KeyError as err:
            raise PoseError(f"pose dict lacks field {err.args[0]!r} (needs position_m, quaternion_wxyz)") from None


def rotation_about(axis: str, angle: float) -> np.ndarray:
    """3x3 rotation matrix of ``angle`` radians about the unit axis ``'x'``, ``'y'`` or ``'z'``."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise PoseError(f"rotation axis must be 'x', 'y' or 'z', got {axis!r}")


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method:
    the largest of the four squared components is taken from the diagonal, the others
    from off-diagonal sums, which keeps every branch well conditioned)."""
    m = rotation
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def position_error(a: ProbePose, b: ProbePose) -> float:
    """``d = ||p_a - p_b||`` in metres."""
    return float(np.linalg.norm(a.position - b.position))


def orientation_error(a: ProbePose, b: ProbePose) -> float:
    """``theta = 2 arccos |<q_a, q_b>|`` in radians: the smallest rotation from a to b.

    Evaluated as ``2 atan2(|v|, |w|)`` of the relative quaternion ``(w, v)`` of
    ``R_a^T R_b``, which equals the paper's formula and stays accurate near zero.
    """
    q = matrix_to_quaternion(a.rotation.T @ b.rotation)
    return float(2.0 * np.arctan2(np.linalg.norm(q[1:]), abs(q[0])))


def pose_errors(a: ProbePose, b: ProbePose) -> tuple[float, float]:
    """(position error in m, orientation error in rad) between two poses."""
    return position_error(a, b), orientation_error(a, b)
