"""Differential inverse kinematics of the probe frame with mink.

Each iteration solves the QP (mink, daqp)::

    min_dq  ||J_f dq + k_f e_f||^2_{W_f} + ||dq + k_p (q - q_post)||^2_{W_p} + mu ||dq||^2
    s.t.    q_min <= q + dq <= q_max             (ConfigurationLimit)
            |dq_i| <= v_max,i * dt               (VelocityLimit, published speeds)

with ``q_min, q_max`` the published ranges narrowed by ``limit_margin`` (0.01 rad), so
the physics never presses a joint into its (soft) limit. After ``posture_iters``
iterations the posture reference follows the iterate (``q_post = q``: damping only), so
a small posture weight cannot leave a residual where a joint limit binds.

where ``e_f`` is the SE(3) error of the site ``probe_face`` to the target (FrameTask,
position in m, orientation in rad) and the PostureTask keeps the redundancy (the
7th DoF) near ``q_post`` with a small weight. ``q <- q + dq`` until the position error
is below ``pos_tol`` and the orientation error below ``rot_tol``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from sono_mj.pose import ProbePose, pose_errors
from sono_mj.robot.kinematics import JOINT_NAMES, JOINT_SPEEDS

SITE = "probe_face"


@dataclass
class IKResult:
    """Outcome of one IK solve.

    Attributes:
        q: joint angles (rad, (7,)) of the last iterate.
        converged: position and orientation errors below tolerance.
        position_error: ||p(q) - p*|| (m).
        orientation_error: angle of R(q)^T R* (rad).
        iterations: QP solves used.
        at_limit: indices of joints within ``limit_margin + 2e-3`` rad of their range.
    """

    q: np.ndarray
    converged: bool
    position_error: float
    orientation_error: float
    iterations: int
    at_limit: tuple[int, ...]


class ProbeIK:
    """mink IK for the probe site of a compiled scene (its own MjData)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        dt: float = 0.05,
        orientation_cost: float = 0.5,
        posture_cost: float = 1e-3,
        damping: float = 1e-6,
        pos_tol: float = 2e-5,
        rot_tol: float = 2e-4,
        limit_margin: float = 0.01,
        posture_iters: int = 5,
    ) -> None:
        self.model = model
        self.configuration = mink.Configuration(model)
        self.frame_task = mink.FrameTask(SITE, "site", position_cost=1.0, orientation_cost=orientation_cost)
        self.posture_task = mink.PostureTask(model, cost=posture_cost)
        self.limits = [
            mink.ConfigurationLimit(model, gain=0.95, min_distance_from_limits=limit_margin),
            mink.VelocityLimit(model, dict(zip(JOINT_NAMES, JOINT_SPEEDS))),
        ]
        self.dt, self.damping, self.limit_margin = dt, damping, limit_margin
        self.posture_iters = int(posture_iters)
        self.pos_tol, self.rot_tol = pos_tol, rot_tol
        self._site = model.site(SITE).id
        self._qpos_adr = np.array([model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES])
        self._range = model.jnt_range[[model.joint(n).id for n in JOINT_NAMES]]

    def site_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.configuration.data
        return d.site_xpos[self._site].copy(), d.site_xmat[self._site].reshape(3, 3).copy()

    def errors(self, target: ProbePose) -> tuple[float, float]:
        p, r = self.site_pose()
        return pose_errors(ProbePose(p, r), target)

    def solve(
        self,
        target: ProbePose,
        q0: np.ndarray,
        q_posture: np.ndarray | None = None,
        max_iters: int = 20,
        dt: float | None = None,
    ) -> IKResult:
        """Iterate from ``q0`` towards ``target`` (posture reference ``q_posture``, default q0)."""
        cfg = self.configuration
        q = np.array(cfg.q)
        q[self._qpos_adr] = q0
        cfg.update(q)
        posture = np.array(q)
        posture[self._qpos_adr] = q0 if q_posture is None else q_posture
        self.posture_task.set_target(posture)
        self.frame_task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(target.rotation), target.position))
        tasks = [self.frame_task, self.posture_task]
        step = self.dt if dt is None else dt
        pos_err, rot_err = self.errors(target)
        it = 0
        while it < max_iters and not (pos_err < self.pos_tol and rot_err < self.rot_tol):
            if it >= self.posture_iters:
                # later iterations: the posture reference follows q (damping only), so the
                # posture term cannot bias the fixed point when a joint limit binds
                self.posture_task.set_target(cfg.q)
            vel = mink.solve_ik(cfg, tasks, step, solver="daqp", damping=self.damping, limits=self.limits)
            cfg.integrate_inplace(vel, step)
            pos_err, rot_err = self.errors(target)
            it += 1
        qs = np.array(cfg.q[self._qpos_adr])
        near = self.limit_margin + 2e-3
        at_limit = tuple(int(i) for i in np.flatnonzero((qs <= self._range[:, 0] + near) | (qs >= self._range[:, 1] - near)))
        return IKResult(qs, bool(pos_err < self.pos_tol and rot_err < self.rot_tol), pos_err, rot_err, it, at_limit)
