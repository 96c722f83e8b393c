"""Compliant probe control realised with native MuJoCo actuators.

Control law (every term is a MuJoCo actuator or passive force; Python only refreshes the
set points every few steps)::

    tau = J^T [ K (x* - x) - D xdot ]                        Cartesian impedance at probe_face
        + K_q (q_ref - q) + D_q (qdot_ref - qdot)            joint trajectory servo
        + M(q) qddot_ref                                     inertial feedforward
        + g(q)                                               gravity compensation (body gravcomp)

* Cartesian translation in the *surface frame* at the commanded skin point, axes
  ``(t1, t2, n)``: ``t1`` = world x projected on the tangent plane, ``n`` the outward
  skin normal; stiffness ``k_t`` along t1, t2 and ``k_n`` (50 N/m, the paper's) along n
  with the set point ``press_force / k_n`` *below* the skin, so the probe presses with
  ``press_force`` (5 N) along -n (not world z). Rotation: stiffness ``k_r`` about the
  axes of the commanded probe frame. Each is a position actuator with a site
  transmission on ``probe_face`` and a ``refsite`` on a mocap body (``surface_target``,
  ``probe_target``): its length is the site's displacement (or rotation vector) in the
  reference frame along the gear axis.
* The joint servo (``posture<i>`` position, ``velocity<i>`` velocity and
  ``feedforward<i>`` motor actuators of ``assets/iiwa7.xml``) tracks the IK path. The
  backend lets its position reference float along the skin normal (hybrid
  position/force control, see :meth:`sono_mj.backends.iiwa.IiwaBackend._trajectory`).
* The joints' ``actuatorfrcrange`` clamps the summed torque of all actuators to the
  published joint torques.

:class:`FastSurface` evaluates ``SurfaceMap.height`` / ``.normal`` with the same
formulas (bilinear, clamped; central differences at half the grid spacing) in plain
numpy for one point, about 20x faster than the scipy path.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sono_mj.pose import ProbePose
from sono_mj.robot.kinematics import JOINT_NAMES
from sono_mj.surface import SurfaceMap


class FastSurface:
    """Scalar bilinear ``height(x, y)`` and ``normal(x, y)`` identical to :class:`SurfaceMap`'s."""

    def __init__(self, surface: SurfaceMap) -> None:
        self.surface = surface
        self.h = np.asarray(surface.heights, dtype=float)
        self.x0, self.y0, self.dx, self.dy = surface.x0, surface.y0, surface.dx, surface.dy
        self.nx, self.ny = self.h.shape

    def height(self, x: float, y: float) -> float:
        u = min(max((x - self.x0) / self.dx, 0.0), self.nx - 1.0)
        v = min(max((y - self.y0) / self.dy, 0.0), self.ny - 1.0)
        i, j = min(int(u), self.nx - 2), min(int(v), self.ny - 2)
        fu, fv = u - i, v - j
        h = self.h
        return float(
            (1 - fu) * ((1 - fv) * h[i, j] + fv * h[i, j + 1]) + fu * ((1 - fv) * h[i + 1, j] + fv * h[i + 1, j + 1])
        )

    def heights(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``height`` at arrays of points (the same bilinear formula, vectorised)."""
        u = np.clip((np.asarray(x, dtype=float) - self.x0) / self.dx, 0.0, self.nx - 1.0)
        v = np.clip((np.asarray(y, dtype=float) - self.y0) / self.dy, 0.0, self.ny - 1.0)
        i, j = np.minimum(u.astype(int), self.nx - 2), np.minimum(v.astype(int), self.ny - 2)
        fu, fv = u - i, v - j
        h = self.h
        return (1 - fu) * ((1 - fv) * h[i, j] + fv * h[i, j + 1]) + fu * ((1 - fv) * h[i + 1, j] + fv * h[i + 1, j + 1])

    def clearance(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Distance (m) of spheres of ``radius`` centred at ``points`` (k, 3) from the skin, along
        each point's local skin normal (``(z - height) n_z - radius``; negative: penetration)."""
        x, y = points[:, 0], points[:, 1]
        hx, hy = 0.5 * self.dx, 0.5 * self.dy
        h = self.heights(np.concatenate([x, x + hx, x - hx, x, x]), np.concatenate([y, y, y, y + hy, y - hy])).reshape(5, -1)
        gx = (h[1] - h[2]) / (2 * hx)
        gy = (h[3] - h[4]) / (2 * hy)
        return (points[:, 2] - h[0]) / np.sqrt(1.0 + gx * gx + gy * gy) - radius

    def normal(self, x: float, y: float) -> np.ndarray:
        hx, hy = 0.5 * self.dx, 0.5 * self.dy
        gx = (self.height(x + hx, y) - self.height(x - hx, y)) / (2 * hx)
        gy = (self.height(x, y + hy) - self.height(x, y - hy)) / (2 * hy)
        n = np.array([-gx, -gy, 1.0])
        return n / np.linalg.norm(n)

    def frame(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        """Skin point ``(x, y, h)`` and rotation with columns ``(t1, t2, n)``.

        ``t1 = (e_x - n_x n) / |.|`` (world x on the tangent plane), ``t2 = n x t1``.
        """
        n = self.normal(x, y)
        t1 = np.array([1.0 - n[0] * n[0], -n[0] * n[1], -n[0] * n[2]])
        t1 /= np.sqrt(t1 @ t1)
        t2 = np.array([n[1] * t1[2] - n[2] * t1[1], n[2] * t1[0] - n[0] * t1[2], n[0] * t1[1] - n[1] * t1[0]])
        return np.array([x, y, self.height(x, y)]), np.column_stack([t1, t2, n])


def mat2quat(r: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=float).reshape(-1))
    return q


class ImpedanceController:
    """Handles of one compiled scene: targets, posture set points, state readout."""

    CART = ("cart_t1", "cart_t2", "cart_n", "cart_rx", "cart_ry", "cart_rz")

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, surface: FastSurface, press_force: float, k_normal: float):
        self.model, self.data, self.surface = model, data, surface
        self.press_depth = press_force / k_normal
        self.site = model.site("probe_face").id
        self.cart = np.array([model.actuator(n).id for n in self.CART])
        self.posture = np.array([model.actuator(f"posture{i}").id for i in range(1, 8)])
        self.velocity = np.array([model.actuator(f"velocity{i}").id for i in range(1, 8)])
        self.feedforward = np.array([model.actuator(f"feedforward{i}").id for i in range(1, 8)])
        self.qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES])
        self.vadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in JOINT_NAMES])
        self.mocap_surface = model.body("surface_target").mocapid[0]
        self.mocap_probe = model.body("probe_target").mocapid[0]
        self.touch = model.sensor_adr[model.sensor("probe_touch").id]
        self.tip = model.geom("probe_tip").id
        self.patient = model.geom("patient").id
        self.robot_geoms = np.flatnonzero(model.geom_contype == 2)
        self.normal = np.array([0.0, 0.0, 1.0])
        self.data.ctrl[self.cart] = 0.0
        self.data.ctrl[self.cart[2]] = -self.press_depth

    # -- targets ----------------------------------------------------------------------
    def set_target(self, position: np.ndarray, rotation: np.ndarray, q_posture: np.ndarray | None = None) -> None:
        """Commanded probe pose: skin frame at ``position[:2]`` and the orientation ``rotation``.

        Also re-arms the press: ``ctrl`` of the normal axis = ``-press_force / k_n``.
        """
        p, frame = self.surface.frame(float(position[0]), float(position[1]))
        p[2] = position[2]
        d = self.data
        d.mocap_pos[self.mocap_surface] = p
        d.mocap_quat[self.mocap_surface] = mat2quat(frame)
        d.mocap_pos[self.mocap_probe] = p
        d.mocap_quat[self.mocap_probe] = mat2quat(rotation)
        self.normal = frame[:, 2]
        d.ctrl[self.cart] = 0.0
        d.ctrl[self.cart[2]] = -self.press_depth
        if q_posture is not None:
            d.ctrl[self.posture] = q_posture

    def set_reference_fast(self, position: np.ndarray, frame_quat: np.ndarray, quat: np.ndarray) -> None:
        """Set the mocap targets directly (skin point, surface-frame quaternion, probe quaternion)."""
        d = self.data
        d.mocap_pos[self.mocap_surface] = position
        d.mocap_quat[self.mocap_surface] = frame_quat
        d.mocap_pos[self.mocap_probe] = position
        d.mocap_quat[self.mocap_probe] = quat

    def set_joint_reference(
        self,
        q: np.ndarray,
        qd: np.ndarray | None = None,
        qdd: np.ndarray | None = None,
        torque: np.ndarray | None = None,
    ) -> None:
        """Joint trajectory servo set points; feedforward ``M(q) qdd + torque`` (current mass matrix)."""
        d = self.data
        d.ctrl[self.posture] = q
        d.ctrl[self.velocity] = 0.0 if qd is None else qd
        if qdd is None:
            d.ctrl[self.feedforward] = 0.0
        else:
            full = np.zeros(self.model.nv)
            full[self.vadr] = qdd
            out = np.zeros(self.model.nv)
            mujoco.mj_mulM(self.model, d, out, full)
            d.ctrl[self.feedforward] = out[self.vadr] if torque is None else out[self.vadr] + torque

    # -- readout ------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    def site_pose(self) -> ProbePose:
        d = self.data
        r = d.site_xmat[self.site].reshape(3, 3)
        # re-orthonormalise (site_xmat is float64 already orthonormal to ~1e-15)
        u, _, vt = np.linalg.svd(r)
        return ProbePose(d.site_xpos[self.site].copy(), u @ vt)

    def contact_force(self) -> float:
        """Normal force (N) of the tip on the skin, from the touch sensor."""
        return float(self.data.sensordata[self.touch])

    def robot_contacts(self) -> list[tuple[str, str]]:
        """Name pairs of contacts that involve an arm link (self or environment collision)."""
        return robot_contacts(self.model, self.data)


def robot_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[str, str]]:
    """Name pairs of the active contacts that involve an arm link (geoms of contype 2)."""
    if data.ncon == 0:
        return []
    pairs = np.asarray(data.contact.geom[: data.ncon]).reshape(-1, 2)
    hit = (model.geom_contype[pairs] == 2).any(axis=1)
    return [(model.geom(int(a)).name, model.geom(int(b)).name) for a, b in pairs[hit]]


def robot_contact_status(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[str, str] | None:
    """``("collision", detail)`` when an arm geom touches the patient, its body, the bed or an
    obstacle (first: touching the patient is the graver event), else ``("self_collision",
    detail)`` when two arm geoms touch, None without arm contacts (``detail`` names the
    geoms, e.g. ``"link5_geom touches bed"``)."""
    pairs = robot_contacts(model, data)
    if not pairs:
        return None
    robot = {model.geom(int(g)).name for g in np.flatnonzero(model.geom_contype == 2)}
    outside = [p for p in pairs if not (p[0] in robot and p[1] in robot)]
    status, (a, b) = ("collision", outside[0]) if outside else ("self_collision", pairs[0])
    if b in robot and a not in robot:
        a, b = b, a
    return status, f"{a} touches {b}"


def min_jerk(t: float) -> tuple[float, float, float]:
    """Minimum-jerk profile ``s = 10 t^3 - 15 t^4 + 6 t^5`` and its first two derivatives (t in [0, 1])."""
    t = min(max(t, 0.0), 1.0)
    s = t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
    sd = 30.0 * t * t * (1.0 - t) ** 2
    sdd = 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    return s, sd, sdd


def rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix."""
    q = mat2quat(r)
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def expmap(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * (kx @ kx)
