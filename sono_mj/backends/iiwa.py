"""``robot="iiwa"``: a simulated KUKA LBR iiwa 7 R800 holds the probe on the patient.

Per commanded pose (one action)::

    commanded probe pose (position on the skin, from the task)
      -> mink IK from the current joints            (sono_mj.robot.ik, daqp)
      -> feasibility: reach, IK convergence, joint limits, arm collisions at the solution
         (a joint at its stop: reconfigure, see below)
      -> minimum-jerk trajectory q_ref(t) from the current joints to the IK solution
         (IK knots for large joint changes), and a Cartesian reference sliding along the
         skin (z = surface(x, y))
      -> MuJoCo physics (2 ms steps): joint trajectory servo with inertia and damping
         feedforward, its reference floating along the skin normal, + Cartesian
         impedance on the probe face pressing 5 N along the normal (sono_mj.robot.control);
         after every physics step: arm contacts, joint torques, joint speeds (the move
         stops at the first step that fails one)
      -> settle until the probe face is still, then the achieved pose = forward
         kinematics of the site probe_face (and info: joints, contact force, errors)

Continuous paths (:meth:`IiwaBackend.move_along`, the acquisition sweep): the probe runs
through via points on the skin at a stated speed without stopping (IK knots 2 mm apart,
the same references and motion checks as a move, timed by :func:`cruise_profile`), and
is sampled at a stated rate: time, the achieved probe-face pose (forward kinematics,
:meth:`IiwaBackend.face_pose`), the contact force, the joints. A path the arm cannot run
raises (``ReachabilityError``, ``SimulationError``) with the probe back where it was.

The backend never sees the goal: ``load`` reads the volume's geometry (name, grid,
bounds) and the skin surface only. The arm configuration at a reset comes from the start
pose alone (the one with the most joint-7 room both ways, :meth:`IiwaBackend.reset`);
when a command needs a joint past its stop the arm reconfigures as a real scanning robot
would: it lifts off along the probe axis, flips the wrist in the air and comes back down
under force control (:meth:`IiwaBackend._reconfigure`, ``info["reconfigured"]``).

The scene is composed per volume with ``mujoco.MjSpec`` (sono_mj.robot.scene; why MjSpec
and not dm_control.mjcf: see there) and cached per volume.

``dynamics=False`` (``robot="iiwa-kinematic"``) is the faster kinematic option: the IK
solution is written to the joints (no physics, no contact dynamics) and
``contact_force`` reports the nominal pressing force.

Failure rule: when a command cannot be executed the move returns ``status`` and the
probe stays at (or returns to) its last valid pose, i.e. the robot state before the move
(``achieved`` is that pose). Checks, in order:

* ``"unreachable"``: the wrist centre the pose needs lies beyond the arm's reach
  (``|wrist - shoulder| > d3 + d5 - 1 mm``);
* ``"joint_limit"``: the IK did not converge and a joint sits at its range limit and no
  reconfiguration is possible (or ``reconfigure=False``), or the settled arm is outside a range;
* ``"ik_not_converged"``: the IK did not converge within ``ik_iterations`` for another
  reason (singularity, a tilt the wrist cannot make);
* ``"collision"``: an arm geom touches the patient, its body, the bed or an obstacle, and
  (when none does) ``"self_collision"``: two arm geoms (links, probe holder and handle)
  touch -- at the IK solution, at any physics step of the move or at the settled state;
* ``"torque_limit"``: at a physics step a joint's actuators (servo, feedforward,
  Cartesian impedance and gravity compensation together) reach the published torque,
  where MuJoCo clamps them (``actuatorfrcrange``): the motors saturate;
* ``"joint_speed"``: at a physics step a joint is faster than ``joint_speed_limits``
  (default the published speeds);
* ``"unstable"``: the simulation produced a non-finite state or a MuJoCo bad-state
  warning.

The motion checks run after every physics step; the first that fails stops the move there
and ``info["failure"]`` says which (``status``, ``detail`` naming the joint or the geoms,
``step`` of the move counted from 0, ``time_s``). Then the saved state of the last valid
pose is restored (the documented roll-back; nothing else is teleported). The episode
continues after a failed move (the task decides what to do with the status).

A reconfiguring move's ``contact_lost_ms`` counts from the landing (the lift is planned).

Contact and tissue (``info``): ``contact_force`` (N, normal), ``indentation_mm`` (the tissue
model's ``F / k``, :class:`sono_mj.compression.TissueModel`), ``compression_depth_mm`` (its
layer), ``contact_lost`` (settled force below ``tissue.min_force``: the image is blank, a
move is still ``"ok"`` and the episode goes on) and a safe-RL cost ``info["cost"]`` =
``max(0, F - force_limit) / 1 N + 1[contact lost] + max(0, tilt - tilt_limit_deg) / 1 deg``
(tilt: the probe axis against the inward skin normal), its terms in ``info["cost_terms"]``.
The pressing force is the ``press_force`` option (default 5 N; :meth:`IiwaBackend.set_press_force`
changes it between moves, 0 lifts the press off).
Headless rendering needs ``MUJOCO_GL=egl`` (or ``osmesa``) set before mujoco is first
imported: :func:`sono_mj.backends.use_headless_gl` at the entry points does that.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Callable, Mapping, NamedTuple, Sequence

import mujoco
import numpy as np

from sono_mj.backends.base import MoveResult
from sono_mj.compression import TissueModel
from sono_mj.exceptions import ConfigurationError, PoseError, ReachabilityError, SimulationError, SonoMJError
from sono_mj.pose import ProbePose, orientation_error, rotation_about
from sono_mj.robot.control import (
    FastSurface, ImpedanceController, mat2quat, min_jerk, robot_contact_status, robot_contacts, rotvec,
)
from sono_mj.robot.control import expmap as _expmap
from sono_mj.robot.ik import IKResult, ProbeIK
from sono_mj.robot.kinematics import DH_D, JOINT_NAMES, JOINT_SPEEDS, SHOULDER_TO_WRIST
from sono_mj.robot.reconfigure import joint7_room, joint_margin, linear_path, wrist_seeds
from sono_mj.robot.scene import SceneOptions, build_scene, default_base_pose

if TYPE_CHECKING:
    from sono_mj.surface import SurfaceMap
    from sono_mj.volume import Volume

#: Distance from the probe face to the wrist centre (joints 6/7 axes), m: probe 0.160 + d7.
FACE_TO_WRIST = 0.160 + DH_D[6]
#: The joint reference floats with the probe along the normal within [-FLOAT_DOWN, FLOAT_UP] (m)
#: of the path: below it the contact force is the spring's alone; a probe lifted further
#: (arm dynamics) is pulled back by the joint servo.
FLOAT_DOWN, FLOAT_UP = 2e-3, 1e-4
#: FLOAT_UP of the face model (m): its soft contact and the rest height predicted on the skin
#: under 21 spheres leave a few tenths of a millimetre to the force control.
FLOAT_UP_FACE = 1e-3
#: Face model: a settled beam entry this far (m) off the commanded skin point (tangentially) is
#: re-aimed: the move's target shifted by the miss, a short move and settle from where it stands
#: (the face's friction and its rest on a curved skin leave up to ~1 mm after tilts of 30 deg) ...
REAIM_TOLERANCE = 0.3e-3
#: ... at most this many times per move, each by this fraction of the miss (a full step
#: overshoots where the face breaks loose of its friction; on the tilt-and-slide moves of
#: tests/test_iiwa_face_contact.py gain 1 with 2 tries left 0.78 mm, 0.7 with 3 tries 0.29 mm).
REAIM_TRIES = 3
REAIM_GAIN = 0.7
#: Joint-7 room (rad) below which the reachability check does not require 30 deg tilts.
J7_ROOM = 0.25
#: A reset looks at the wrist-flipped configurations when joint 7 has less room than this (rad)
#: either way; one of the two families always has more (the flip moves joint 7 by half a turn).
START_ROOM = np.pi / 2
#: A reconfiguration is worth it when it gains at least this much joint-7 room (rad).
RECONFIGURE_GAIN = 0.5
#: Joints 1-6 of a chosen configuration keep at least this distance (rad) from their ranges.
JOINT_MARGIN = 0.1
#: Lifts off the skin along the probe axis (m) tried, in order, for a reconfiguration.
LIFT_HEIGHTS = (0.03, 0.06, 0.10)
#: The probe face stays this far (m) above the skin along a reconfiguration's air path ...
AIR_CLEARANCE = 0.01
#: ... checked at joint-path samples this far apart (rad, largest joint change).
AIR_SAMPLE = 0.05
#: Peak speed (m/s) of the probe face in a reconfiguration's phases.
AIR_FACE_SPEED = 0.1
#: A reconfiguration's descent aims this far (m) into the skin along the probe axis.
LANDING_DEPTH = 1e-3
#: Points of the probe face in the probe frame (m): the centre and both ends of the array.
FACE_POINTS = (np.zeros(3), np.array([0.0, 0.02868, -0.00904]), np.array([0.0, -0.02868, -0.00904]))
#: Candidate base placements (offset from the region centre along -x, height below its skin), m.
BASE_CANDIDATES = (
    (0.55, 0.27), (0.575, 0.23), (0.55, 0.29), (0.525, 0.27), (0.575, 0.25),
    (0.55, 0.25), (0.60, 0.22), (0.50, 0.27), (0.60, 0.30), (0.525, 0.24),
)


@dataclass
class _Scene:
    model: mujoco.MjModel
    base_pos: np.ndarray
    reach: dict[str, Any]


class PathSample(NamedTuple):
    """One sample of a continuous path (:meth:`IiwaBackend.move_along`)."""

    #: simulated time (s) since the path began
    time_s: float
    #: the achieved probe-face pose: forward kinematics of ``joints`` (:meth:`IiwaBackend.face_pose`)
    pose: ProbePose
    #: normal contact force (N) of the tip on the skin, mean over the steps since the previous sample
    #: (the nominal press in the kinematic option)
    contact_force: float
    #: joint positions (rad, 7)
    joints: np.ndarray
    #: the commanded pose of that instant: the path's skin point and orientation
    reference: ProbePose


@dataclass
class _Path:
    """Knots of a path on the skin and the references between them (:meth:`IiwaBackend._follow_path`).

    Knot ``i`` at the path parameter ``s[i]`` (``0 = s_0 < ... < s_K = 1``): joints ``q[i]``,
    position ``positions[i]`` (its z is replaced by the skin height where used), probe
    orientation ``quats[i]``, surface frame ``frames[i]`` (quaternions on one hemisphere),
    the tip sphere's lift ``lifts[i]`` above the skin point. Segment ``i`` (knot ``i`` to
    ``i + 1``): its turn ``turns[i] = log(R_i^T R_{i+1})`` and, at its end knot, the skin
    normal ``normals[i]``, ``dq_n[i] = J^+(q_{i+1}) [n; 0]`` and the joint damping matrix
    ``damp[i]`` (:meth:`IiwaBackend._damping_matrix`).
    """

    s: np.ndarray
    q: np.ndarray
    positions: np.ndarray
    quats: np.ndarray
    turns: np.ndarray
    frames: np.ndarray
    lifts: np.ndarray
    normals: np.ndarray
    dq_n: np.ndarray
    damp: np.ndarray

    def locate(self, s: float) -> tuple[int, float]:
        """Segment ``i`` of the path parameter ``s`` and the fraction ``u`` in it."""
        i = min(max(int(np.searchsorted(self.s, s, side="right")) - 1, 0), len(self.s) - 2)
        return i, (s - self.s[i]) / (self.s[i + 1] - self.s[i])

    def reference(self, s: float, surface: FastSurface, quat: np.ndarray) -> tuple[int, float, np.ndarray, np.ndarray]:
        """Cartesian reference at ``s``: ``(i, u, p, frame_quat)``, ``quat`` filled with the
        probe orientation ``R_i exp(u w_i)``; ``p`` on the straight line between the knots
        with ``z = surface(x, y)``, the frame nlerped between the knots' frames."""
        i, u = self.locate(s)
        p = self.positions[i] + u * (self.positions[i + 1] - self.positions[i])
        p[2] = surface.height(p[0], p[1])
        fq = self.frames[i] + u * (self.frames[i + 1] - self.frames[i])
        quat[:] = self.quats[i]
        mujoco.mju_quatIntegrate(quat, self.turns[i], u)
        return i, u, p, fq / np.sqrt(fq @ fq)


def cruise_profile(t: float, length: float, speed: float, ramp: float) -> tuple[float, float, float]:
    """Fraction ``s(t)`` of a path of ``length`` (m) run at ``speed`` (m/s) between two ramps of
    ``ramp`` (s), with ``ds/dt`` and ``d2s/dt2``.

    Speed ``v(t) = V sigma(t / T_r)`` on the ramp up, ``V`` after it, ``V sigma((T - t) / T_r)``
    on the ramp down, ``sigma`` the minimum-jerk profile (:func:`min_jerk`, so speed and
    acceleration have no jumps) and ``T = L / V + T_r`` (needs ``L >= V T_r``). Distance on
    the ramp up ``x = V T_r Sigma(t / T_r)``, ``Sigma(u) = u^4 (5/2 - 3 u + u^2)`` (the integral
    of ``sigma``; ``Sigma(1) = 1/2``), then ``x = V (t - T_r / 2)``, and ``L - x`` mirrored on
    the ramp down. ``t`` is clipped to ``[0, T]``.
    """
    total = length / speed + ramp
    t = min(max(t, 0.0), total)
    if t < ramp or t > total - ramp:
        down = t > total - ramp
        u = (total - t) / ramp if down else t / ramp
        sigma, dsigma, _ = min_jerk(u)
        x = speed * ramp * u**4 * (2.5 + u * (-3.0 + u))
        x, v, a = (length - x, speed * sigma, -speed / ramp * dsigma) if down else (x, speed * sigma, speed / ramp * dsigma)
    else:
        x, v, a = speed * (t - 0.5 * ramp), speed, 0.0
    return x / length, v / length, a / length


class IiwaBackend:
    """KUKA iiwa 7 with a C5-1B probe, mink IK and compliant MuJoCo contact.

    Args:
        dynamics: True (default) moves through the physics; False writes the IK solution.
        scene_options: contact, impedance and servo parameters (:class:`SceneOptions`).
        move_time: duration (s) of the minimum-jerk move for a 5 mm / 5 deg step; smaller
            steps take ``move_time * sqrt(step / 5 mm)`` (bounded accelerations), at least
            ``min_move_time``.
        settle_time: physics time (s) after the move before the pose is read.
        max_settle_time: further settling (s) while the probe still moves.
        reset_settle_time: settling (s) after a reset.
        ik_iterations: IK iterations per move.
        check_reachability: verify the start region when a volume is loaded.
        joint_speed_limits: joint speeds (rad/s, 7) a move must not exceed at any physics step
            (default the published speeds, ``JOINT_SPEEDS``); a lower one is a reduced-speed mode.
        cache_size: compiled scenes kept (per volume).
        chunk: physics steps between two samples of the tip contact.
        ref_every: physics steps between two updates of the references.
        settle_speed: settling continues while the probe face moves faster than this (m/s)
            or turns faster than 10 x this (rad/s).
        knot_spacing: largest joint change (rad) between two IK knots of a move's path.
        path_knot_spacing: largest distance (m) between two IK knots of a continuous path
            (:meth:`move_along`; the joint path is linear between knots, its chord error
            about ``spacing^2 / (8 R)`` for a radius ``R`` of the arm's motion, microns at 2 mm).
        speed_fraction: peak joint speed of a move as a fraction of the published speeds.
        reconfigure: when a command needs a joint past its stop, lift off, flip the wrist
            and come back down (:meth:`_reconfigure`); False: such a command is refused
            (``"joint_limit"``).
        air_speed_fraction: peak joint speed of a reconfiguration's phases (fraction of the
            published speeds).
        config_iterations: IK iterations per candidate configuration (reset, reconfiguration).
        press_force: pressing force (N) along the inward skin normal; None: the scene
            options' (5 N).
        tissue: the tissue model under the probe (indentation, compression depth, the force
            below which contact is lost), :class:`sono_mj.compression.TissueModel` or a mapping
            of its fields (``--robot-option 'tissue={"stiffness": 3000}'``).
        force_limit: contact force (N) above which ``info["cost"]`` counts the excess.
        tilt_limit_deg: probe tilt against the skin normal (deg) above which the cost counts
            the excess (the task's 30 deg).
        probe_contact: the probe's contact model on the skin, ``"tip"`` or ``"face"``
            (``SceneOptions.probe_contact``; None: the scene options'); e.g.
            ``gym.make("SonoMJ/ProbeNav-v0", robot="iiwa", robot_options={"probe_contact": "face"})``.
    """

    name = "iiwa"

    def __init__(
        self,
        dynamics: bool = True,
        scene_options: SceneOptions | None = None,
        move_time: float = 0.25,
        min_move_time: float = 0.1,
        settle_time: float = 0.03,
        max_settle_time: float = 0.3,
        reset_settle_time: float = 0.2,
        ik_iterations: int = 20,
        check_reachability: bool = True,
        joint_speed_limits: np.ndarray | None = None,
        cache_size: int = 4,
        chunk: int = 1,
        ref_every: int = 4,
        settle_speed: float = 1e-3,
        knot_spacing: float = 0.1,
        path_knot_spacing: float = 2e-3,
        speed_fraction: float = 0.25,
        reconfigure: bool = True,
        air_speed_fraction: float = 0.5,
        config_iterations: int = 100,
        press_force: float | None = None,
        tissue: TissueModel | Mapping[str, float] | None = None,
        force_limit: float = 10.0,
        tilt_limit_deg: float = 30.0,
        probe_contact: str | None = None,
    ) -> None:
        if move_time <= 0 or settle_time < 0 or max_settle_time < 0 or chunk < 1:
            raise ConfigurationError(
                f"iiwa timing must be positive: move_time={move_time}, settle_time={settle_time}, "
                f"max_settle_time={max_settle_time}, chunk={chunk}"
            )
        self.dynamics = bool(dynamics)
        self.name = "iiwa" if self.dynamics else "iiwa-kinematic"
        self.options = scene_options or SceneOptions()
        if press_force is not None:
            self.options = replace(self.options, press_force=self._check_force(press_force))
        if probe_contact is not None:  # SceneOptions checks the value
            self.options = replace(self.options, probe_contact=probe_contact)
        self.tissue = TissueModel.from_options(tissue)
        if not (force_limit > 0 and 0 < tilt_limit_deg < 180):
            raise ConfigurationError(f"force_limit (N) and tilt_limit_deg must be positive, got {force_limit}, {tilt_limit_deg}")
        self.force_limit, self.tilt_limit_deg = float(force_limit), float(tilt_limit_deg)
        self.move_time, self.min_move_time = float(move_time), float(min_move_time)
        self.settle_time, self.max_settle_time = float(settle_time), float(max_settle_time)
        self.reset_settle_time = float(reset_settle_time)
        self.ik_iterations = int(ik_iterations)
        self.check_reachability = bool(check_reachability)
        limits = JOINT_SPEEDS if joint_speed_limits is None else np.asarray(joint_speed_limits, dtype=float)
        if limits.shape != (len(JOINT_NAMES),) or not np.all(limits > 0):
            raise ConfigurationError(f"joint_speed_limits must be 7 positive speeds (rad/s), got {joint_speed_limits!r}")
        self._speed_limits = limits.copy()
        self._speed_weight = np.diag(1.0 / limits**2)
        self._recording: dict[str, list] | None = None
        self._violation: dict[str, Any] | None = None
        self._steps = 0
        self._touch_sum = 0.0  # touch sensor summed over the physics steps (move_along's mean force per sample)
        self.chunk = int(chunk)
        self.ref_every = max(self.chunk, int(ref_every) // self.chunk * self.chunk)
        self.settle_speed = float(settle_speed)
        self.knot_spacing = float(knot_spacing)
        if not (np.isfinite(path_knot_spacing) and path_knot_spacing > 0):
            raise ConfigurationError(f"path_knot_spacing must be a positive distance (m), got {path_knot_spacing!r}")
        self.path_knot_spacing = float(path_knot_spacing)
        self.speed_fraction = float(speed_fraction)
        self.reconfigure = bool(reconfigure)
        self.air_speed_fraction = float(air_speed_fraction)
        self.config_iterations = int(config_iterations)
        self._reconfigurations = 0
        self._cache: OrderedDict[tuple, _Scene] = OrderedDict()
        self._cache_size = int(cache_size)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        #: free camera: distance (m), azimuth offset from the image-plane normal (deg), elevation (deg)
        self.camera_view = (0.9, 30.0, -22.0)
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.surface: SurfaceMap | None = None
        self._valid: dict[str, np.ndarray] | None = None
        self._commanded: ProbePose | None = None

    @staticmethod
    def _check_force(force: float) -> float:
        if not (np.isfinite(force) and force >= 0):
            raise ConfigurationError(f"press_force must be a finite force >= 0 (N), got {force!r}")
        return float(force)

    @property
    def press_force(self) -> float:
        """The pressing force (N) along the inward skin normal."""
        return float(self.options.press_force)

    def set_press_force(self, force: float) -> None:
        """Press with ``force`` (N) from the next physics step on (0: the press is lifted off).

        The normal axis of the Cartesian impedance gets the set point ``force / k_n`` below
        the skin (:class:`sono_mj.robot.control.ImpedanceController`).
        """
        self.options = replace(self.options, press_force=self._check_force(force))
        if self.model is not None:
            self.ctrl.press_depth = self.options.press_force / self.options.k_normal
            self._update_sink()
            self.data.ctrl[self.ctrl.cart[2]] = -self.ctrl.press_depth

    def nominal_contact(self) -> dict[str, float]:
        """The tissue's state under the nominal press (``indentation_mm``, ``compression_depth_mm``):
        the environment's goal image is compressed by it, as the probe's images are."""
        return {"indentation_mm": self.tissue.indentation(self.press_force) * 1e3,
                "compression_depth_mm": self.tissue.layer_depth * 1e3}

    # ------------------------------------------------------------------ loading --------
    @staticmethod
    def _key(volume: "Volume", surface: "SurfaceMap") -> tuple:
        return (
            volume.name,
            volume.shape,
            tuple(np.round(volume.origin, 9)),
            tuple(np.round(volume.spacing, 9)),
            hash(np.ascontiguousarray(surface.heights).tobytes()),
        )

    def load(self, volume: "Volume", surface: "SurfaceMap") -> None:
        """Compose (or fetch from the cache) the scene for ``volume`` and check reachability.

        Raises:
            ReachabilityError: no base placement reaches the whole start region.
        """
        key = self._key(volume, surface)
        fast = FastSurface(surface)
        scene = self._cache.get(key)
        if scene is None:
            failures = []
            for offset, height in BASE_CANDIDATES:
                base_pos, yaw = default_base_pose(surface, offset, height)
                model = build_scene(surface, base_pos, yaw, self.options)
                reach = {"checked": False}
                if self.check_reachability:
                    reach = self._check_reach(model, fast, volume)
                    if not reach["ok"]:
                        failures.append((offset, height, reach))
                        continue
                scene = _Scene(model, base_pos, reach)
                break
            if scene is None:
                worst = failures[0][2]
                raise ReachabilityError(
                    f"{volume.name}: the iiwa cannot reach the whole start region (x in [0.3, 0.7] W, "
                    f"y in [0.2, 0.8] L, tilt <= 30 deg, any yaw) from any of {len(BASE_CANDIDATES)} base "
                    f"placements; e.g. with the base {failures[0][0]} m beside the patient the IK failed "
                    f"after {worst['poses']} poses, at "
                    f"{np.round(np.asarray(worst['first_failure']) * 1e3, 1).tolist()} mm "
                    f"(volume size {np.round(volume.size * 1e3, 1).tolist()} mm)"
                )
            self._cache[key] = scene
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        self._activate(scene, fast)

    def _activate(self, scene: _Scene, fast: FastSurface) -> None:
        self._close_renderers()
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self._check_data = mujoco.MjData(self.model)
        self.surface = fast.surface
        self.fast = fast
        self.base_pos = scene.base_pos
        self.reach_report = scene.reach
        self.ik = ProbeIK(self.model)
        self.ctrl = ImpedanceController(self.model, self.data, fast, self.options.press_force, self.options.k_normal)
        self.home = self.model.key("home").qpos[self.ctrl.qadr].copy()
        self.shoulder = self.base_pos + np.array([0.0, 0.0, DH_D[0]])
        self.tip_radius = float(self.model.geom_size[self.model.geom("probe_tip").id, 0])
        self._contact_geometry()
        self._limits = self.model.jnt_range[: len(JOINT_NAMES)].copy()
        if self.model.nv != len(JOINT_NAMES) or not np.array_equal(self.ctrl.vadr, np.arange(len(JOINT_NAMES))):
            raise ConfigurationError(f"the scan scene must have the 7 arm joints as its only dofs, got nv={self.model.nv}")
        self._arm_counter = self.model.sensor_adr[self.model.sensor("arm_contacts").id]
        self._tip_counter = self.model.sensor_adr[self.model.sensor("tip_contacts").id]
        self._heading_sign = self._yaw_sign()
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key("home").id)
        self.ctrl.set_joint_reference(self.home)
        mujoco.mj_forward(self.model, self.data)
        self._valid = None
        self._commanded = None

    def _yaw_sign(self) -> float:
        """d(heading of x_P)/d(q7) at home: +1 or -1 (the probe axis is parallel to joint 7)."""
        d = self._check_data
        headings = []
        for dq in (0.0, 0.1):
            d.qpos[self.ctrl.qadr] = self.home + np.r_[np.zeros(6), dq]
            mujoco.mj_kinematics(self.model, d)
            x = d.site_xmat[self.ctrl.site].reshape(3, 3)[:, 0]
            headings.append(np.arctan2(x[1], x[0]))
        self._home_heading = headings[0]
        return float(np.sign(np.angle(np.exp(1j * (headings[1] - headings[0])))))

    def _seed(self, pose: ProbePose) -> np.ndarray:
        """Home posture with joint 7 turned to the pose's heading (wrapped into its range)."""
        x = pose.x_axis
        heading = np.arctan2(x[1], x[0]) if np.hypot(x[0], x[1]) > 1e-6 else self._home_heading
        dq7 = np.angle(np.exp(1j * (heading - self._home_heading))) * self._heading_sign
        q = self.home.copy()
        q[6] = np.clip(np.angle(np.exp(1j * (self.home[6] + dq7))), -3.0, 3.0)
        return q

    def _check_reach(
        self, model: mujoco.MjModel, fast: FastSurface, volume: "Volume", stop_at_first: bool = True
    ) -> dict[str, Any]:
        """IK over the start region with ``model``'s base placement.

        Poses: 3 x 3 positions (x at 0.3, 0.5, 0.7 W; y at 0.2, 0.5, 0.8 L) on the skin,
        8 yaws (45 deg apart) upright and, at each, the 30 deg tilts about +-x_P and
        +-y_P, reached from the upright solution as an episode would. A pose passes if the
        IK converges and no arm link collides. Tilts are not required where the upright
        solution has joint 7 within ``J7_ROOM`` of a stop (its range is 350 deg, so one
        yaw band of about 30 deg has it there): the tilts that need joint 7 past its stop
        return ``"joint_limit"`` by the failure rule.
        """
        saved = {k: getattr(self, k, None) for k in ("model", "ik", "_check_data", "ctrl", "home", "_heading_sign", "_home_heading")}
        self.model, self.ik, self._check_data = model, ProbeIK(model), mujoco.MjData(model)
        self.ctrl = ImpedanceController(model, mujoco.MjData(model), fast, self.options.press_force, self.options.k_normal)
        self.home = model.key("home").qpos[self.ctrl.qadr].copy()
        self._heading_sign = self._yaw_sign()
        limits = model.jnt_range[: len(JOINT_NAMES)]
        lo, size = volume.lower, volume.size
        poses = failed = skipped = 0
        first = None
        margin = np.inf
        try:
            for fx, fy in ((fx, fy) for fx in (0.3, 0.5, 0.7) for fy in (0.2, 0.5, 0.8)):
                x, y = lo[0] + fx * size[0], lo[1] + fy * size[1]
                p = np.array([x, y, fast.height(x, y)])
                for yaw in np.deg2rad(np.arange(0.0, 360.0, 45.0)):
                    upright = ProbePose.upright(p, yaw)
                    res = self.ik.solve(upright, self._seed(upright), max_iters=300, dt=0.1)
                    trials = [(upright, res)]
                    room = float(min(res.q[6] - limits[6, 0], limits[6, 1] - res.q[6]))
                    if res.converged and room < J7_ROOM:
                        skipped += 1
                    elif res.converged:
                        for axis, sign in (("x", -1.0), ("x", 1.0), ("y", -1.0), ("y", 1.0)):
                            t = np.eye(4)
                            t[:3, :3] = rotation_about(axis, sign * np.deg2rad(30.0))
                            tilted = upright.compose(t)
                            trials.append((tilted, self.ik.solve(tilted, res.q, max_iters=100, dt=0.1)))
                    for pose, r in trials:
                        poses += 1
                        if r.converged and not self._collides(r.q):
                            margin = min(margin, float(np.min(np.minimum(r.q - limits[:, 0], limits[:, 1] - r.q))))
                            continue
                        failed += 1
                        first = pose.position if first is None else first
                    if failed and stop_at_first:
                        break
                if failed and stop_at_first:
                    break
        finally:
            for k, v in saved.items():
                setattr(self, k, v)
        return {"checked": True, "ok": failed == 0, "poses": poses, "failed": failed,
                "first_failure": first, "min_joint_margin_rad": margin, "tilts_skipped_near_joint7_stop": skipped}

    def _collides(self, q: np.ndarray) -> bool:
        """Whether an arm link touches another link or the environment at ``q``."""
        d = self._check_data
        d.qpos[self.ctrl.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)
        return bool(robot_contacts(self.model, d))

    # ------------------------------------------------------------------ episodes ------
    def _require_loaded(self) -> None:
        if self.model is None:
            raise ConfigurationError("IiwaBackend: call load(volume, surface) before reset/move/render")

    def _save_valid(self) -> None:
        d = self.data
        self._valid = {
            "qpos": d.qpos.copy(),
            "qvel": d.qvel.copy(),
            "ctrl": d.ctrl.copy(),
            "mocap_pos": d.mocap_pos.copy(),
            "mocap_quat": d.mocap_quat.copy(),
            "qacc_warmstart": d.qacc_warmstart.copy(),
            "act": d.act.copy(),
        }

    def _restore_valid(self) -> None:
        d, v = self.data, self._valid
        if v is None:
            mujoco.mj_resetDataKeyframe(self.model, d, self.model.key("home").id)
        else:
            d.qpos[:], d.qvel[:], d.ctrl[:] = v["qpos"], v["qvel"], v["ctrl"]
            d.mocap_pos[:], d.mocap_quat[:] = v["mocap_pos"], v["mocap_quat"]
            d.qacc_warmstart[:], d.act[:] = v["qacc_warmstart"], v["act"]
        d.qacc[:] = 0.0
        d.warning.number[:] = 0
        mujoco.mj_forward(self.model, d)

    def reset(self, start: ProbePose, rng: np.random.Generator | None = None) -> MoveResult:
        """Solve IK for ``start``, write it to the joints, then settle in contact (physics).

        The configuration is chosen from the start pose alone: the IK solution from the
        heading-turned home posture, and when its joint 7 has less than ``START_ROOM``
        left either way the wrist-flipped family too (:mod:`sono_mj.robot.reconfigure`);
        the converged, collision-free one with the most joint-7 room both ways wins.
        """
        self._require_loaded()
        start = self._check_pose(start)
        self._violation, self._steps, self._reaims = None, 0, 0
        best = None
        seed = self._seed(start)
        foot = self._foot(start)
        target = self._ik_target(foot)
        for q0 in (seed, self.home):
            res = self.ik.solve(target, q0, q_posture=q0, max_iters=300, dt=0.1)
            if best is None or (res.converged and not best.converged) or res.position_error < best.position_error:
                best = res
            if res.converged and not self._collides(res.q):
                best = res
                break
        if best.converged and joint7_room(best.q, self._limits) < START_ROOM:
            best = self._roomiest([best, *self._configurations(target, best.q)]) or best
        status = self._failure_status(foot, best)
        d = self.data
        mujoco.mj_resetDataKeyframe(self.model, d, self.model.key("home").id)
        d.qpos[self.ctrl.qadr] = best.q
        d.qvel[:] = 0.0
        self.ctrl.set_target(foot.position, foot.rotation)
        self.ctrl.set_joint_reference(best.q)
        mujoco.mj_forward(self.model, d)
        lost = 0.0
        if self.dynamics and status == "ok":
            stopped, lost = self._run(int(round(self.reset_settle_time / self.model.opt.timestep)))
            if stopped:
                status = self._violation["status"] if self._violation else "unstable"
        self._commanded = start
        self._reconfigurations = 0
        if status == "ok":
            self._save_valid()
        return self._result(start, status, best, lost)

    def _configurations(self, target: ProbePose, q: np.ndarray) -> list[IKResult]:
        """Converged, collision-free IK solutions of ``target`` from the wrist-flipped seeds of ``q``."""
        found = []
        for seed in wrist_seeds(q, self._limits):
            alt = self.ik.solve(target, seed, q_posture=seed, max_iters=self.config_iterations, dt=0.1)
            if alt.converged and not self._collides(alt.q):
                found.append(alt)
        return found

    def _roomiest(self, candidates: list[IKResult]) -> IKResult | None:
        """The candidate with the most joint-7 room both ways among those whose joints 1-6
        keep ``JOINT_MARGIN`` from their ranges (None if there is none)."""
        usable = [c for c in candidates if c.converged and joint_margin(c.q, self._limits) >= JOINT_MARGIN]
        return max(usable, key=lambda c: joint7_room(c.q, self._limits), default=None)

    def move(self, commanded: ProbePose) -> MoveResult:
        """Move the probe to ``commanded`` (on the skin) through IK and physics; see the module rules."""
        self._require_loaded()
        commanded = self._check_pose(commanded)
        if self._valid is None:
            return self.reset(commanded)
        self._violation, self._steps, self._reaims = None, 0, 0
        q_start = self.ctrl.q
        site = self.ctrl.site_pose()
        current, goal = self._site_foot(site), self._foot(commanded)
        res = self.ik.solve(self._ik_target(goal), q_start, max_iters=self.ik_iterations)
        status = self._failure_status(goal, res)
        if status == "joint_limit" and self.reconfigure:
            return self._reconfigure(site, commanded, q_start, res)
        if status != "ok":
            self._restore_valid()
            return self._result(commanded, status, res, 0.0)
        lost = 0.0
        if not self.dynamics:
            self._write_joints(res.q, commanded)
        else:
            knots, poses = self._joint_knots(current, goal, q_start, res.q)
            unstable, lost = self._trajectory(current, goal, knots, poses)
            failure = self._settled_failure(unstable)
            if failure:
                self._restore_valid()
                return self._result(commanded, failure, res, lost)
            res, lost, failure = self._reaim(commanded, goal, res, lost)
            if failure:
                self._restore_valid()
                return self._result(commanded, failure, res, lost)
        self._commanded = commanded
        self._save_valid()
        return self._result(commanded, "ok", res, lost)

    def _achieved(self, site: ProbePose) -> ProbePose:
        """The pose the image and the task's errors are defined at: the probe frame ``site``,
        for the face model moved to where its central beam enters the skin (the coupling point)."""
        if self.options.probe_contact != "face":
            return site
        return site.with_position(self._beam_entry(site.position, site.z_axis))

    def _skin_offset(self, commanded: ProbePose, achieved: ProbePose) -> tuple[np.ndarray, float, np.ndarray]:
        """``achieved - commanded`` split at the commanded skin point: its part in the tangent
        plane (m, vector), its signed part along the outward normal ``n`` (m), and ``n``."""
        dp = achieved.position - commanded.position
        n = self.fast.normal(float(commanded.position[0]), float(commanded.position[1]))
        normal = float(dp @ n)
        return dp - normal * n, normal, n

    def _reaim(self, commanded: ProbePose, goal: ProbePose, res: IKResult, lost: float) -> tuple[IKResult, float, str]:
        """Face model: while the settled beam enters the skin more than ``REAIM_TOLERANCE``
        off ``commanded`` (tangentially), aim the foot ``goal`` by the miss ``m``
        (``goal <- goal + REAIM_GAIN m`` on the skin: a damped fixed-point step on the physics' own error) and
        make the short move there, at most ``REAIM_TRIES`` times. Stops at an aim the IK
        cannot reach cleanly (the arm stays where it settled). Returns the last IK result,
        the longest contact loss so far and a failure status ("" when valid); the count is
        ``self._reaims``."""
        if self.options.probe_contact != "face":
            return res, lost, ""
        for _ in range(REAIM_TRIES):
            # the settled state's kinematics are current: _settled_failure ran mj_forward
            offset, _, _ = self._skin_offset(commanded, self._achieved(self.ctrl.site_pose()))
            miss = -offset
            if float(np.linalg.norm(miss)) <= REAIM_TOLERANCE:
                break
            p = goal.position + REAIM_GAIN * miss
            p[2] = self.fast.height(float(p[0]), float(p[1]))
            aim = goal.with_position(p)
            q_now = self.ctrl.q
            again = self.ik.solve(self._ik_target(aim), q_now, max_iters=self.ik_iterations)
            if self._failure_status(aim, again) != "ok":
                break
            here = self._site_foot(self.ctrl.site_pose())
            unstable, lost_again = self._trajectory(here, aim, np.stack([q_now, again.q]))
            lost = max(lost, lost_again)
            self._reaims += 1
            failure = self._settled_failure(unstable)
            if failure:
                return again, lost, failure
            goal, res = aim, again
        return res, lost, ""

    def _write_joints(self, q: np.ndarray, commanded: ProbePose) -> None:
        """Kinematic option: the joints are set to ``q`` (no physics)."""
        self.data.qpos[self.ctrl.qadr] = q
        self.data.qvel[:] = 0.0
        self.ctrl.set_target(commanded.position, commanded.rotation)
        self.ctrl.set_joint_reference(q)
        mujoco.mj_kinematics(self.model, self.data)

    def _settled_failure(self, stopped: bool) -> str:
        """Status after a physics move: the failed motion check, ``"unstable"``, a joint
        outside its range or an arm contact at the settled state; "" when it is valid."""
        if self._violation is not None:
            return self._violation["status"]
        if stopped:
            return "unstable"
        q = self.ctrl.q
        if np.any(q < self._limits[:, 0] - 1e-3) or np.any(q > self._limits[:, 1] + 1e-3):
            return "joint_limit"
        mujoco.mj_forward(self.model, self.data)
        contact = robot_contact_status(self.model, self.data)
        return contact[0] if contact is not None else ""

    # ------------------------------------------------------------ reconfiguration -----
    def _reconfigure(self, current: ProbePose, commanded: ProbePose, q_start: np.ndarray, res: IKResult) -> MoveResult:
        """The command needs a joint past its stop: lift, turn the wrist, come back down.

        Plan: among the wrist-flipped IK solutions of the commanded pose
        (:meth:`_configurations`) with at least ``RECONFIGURE_GAIN`` more joint-7 room than
        now, the roomiest first; for lifts ``LIFT_HEIGHTS`` along ``-z_P`` (off the skin
        along the probe axis): IK of the lifted current and commanded poses, and a straight
        joint path between them in the air whose samples keep every arm link collision-free
        and the probe face ``AIR_CLEARANCE`` above the skin. Execution (physics): lift
        (press ramped off), turn (joint path, Cartesian references on the path's forward
        kinematics), descend onto the skin (press ramped on), then settle in contact under
        the force control of an ordinary move. ``info["reconfigured"]`` is True and
        ``info["reconfiguration"]`` holds the lift, the simulated time and the joint path.
        No plan: ``"joint_limit"`` as without reconfiguration.
        """
        goal = self._foot(commanded)
        target = self._ik_target(goal)
        room_now = joint7_room(q_start, self._limits)
        candidates = [c for c in self._configurations(target, q_start) if joint7_room(c.q, self._limits) >= room_now + RECONFIGURE_GAIN]
        candidates = [c for c in candidates if joint_margin(c.q, self._limits) >= JOINT_MARGIN]
        candidates.sort(key=lambda c: -joint7_room(c.q, self._limits))
        plan = None
        for cand in candidates:
            for lift in LIFT_HEIGHTS:
                up_a = self.ik.solve(current.with_position(current.position - lift * current.z_axis), q_start,
                                     max_iters=self.config_iterations, dt=0.1)
                up_b = self.ik.solve(target.with_position(target.position - lift * target.z_axis), cand.q,
                                     max_iters=self.config_iterations, dt=0.1)
                if up_a.converged and up_b.converged and self._air_path_clear(up_a.q, up_b.q):
                    plan = (lift, np.stack([q_start, up_a.q, up_b.q, cand.q]), cand)
                    break
            if plan is not None:
                break
        if plan is None:
            self._restore_valid()
            out = self._result(commanded, "joint_limit", res, 0.0)
            out.info["reconfiguration"] = {"planned": False, "candidates": len(candidates)}
            return out
        lift, path, cand = plan
        lost = 0.0
        t0 = self.data.time
        if not self.dynamics:
            self._write_joints(cand.q, commanded)
        else:
            frame_quat = mat2quat(self.fast.frame(float(goal.position[0]), float(goal.position[1]))[1])
            # the descent aims LANDING_DEPTH into the skin, so contact is made before the settle
            down = self.ik.solve(target.with_position(target.position + LANDING_DEPTH * target.z_axis), cand.q,
                                 max_iters=self.config_iterations, dt=0.1)
            legs = (path[0], path[1]), (path[1], path[2]), (path[2], down.q if down.converged else cand.q)
            unstable = False
            for (qa, qb), (p0, p1) in zip(legs, ((1.0, 0.0), (0.0, 0.0), (0.0, 1.0))):
                unstable = self._follow(np.stack([qa, qb]), p0, p1, frame_quat)
                if unstable:
                    break
            if not unstable:
                unstable, lost = self._trajectory(goal, goal, np.stack([cand.q, cand.q]))
            failure = self._settled_failure(unstable)
            if failure:
                self._restore_valid()
                out = self._result(commanded, failure, cand, lost)
                out.info["reconfiguration"] = {"planned": True, "failed": failure}
                return out
        self._commanded = commanded
        self._reconfigurations += 1
        self._save_valid()
        out = self._result(commanded, "ok", cand, lost)
        out.info["reconfigured"] = True
        out.info["reconfiguration"] = {
            "planned": True,
            "lift_mm": lift * 1e3,
            "time_s": float(self.data.time - t0),
            "path": path.tolist(),
            "joint7_room_deg": (float(np.rad2deg(room_now)), float(np.rad2deg(joint7_room(cand.q, self._limits)))),
        }
        return out

    def _air_path_clear(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        """Whether the straight joint path ``qa -> qb`` keeps the arm collision-free and the
        probe face (centre and both ends of the array) ``AIR_CLEARANCE`` above the skin,
        sampled every ``AIR_SAMPLE`` rad of the largest joint change."""
        for q in linear_path(qa, qb, AIR_SAMPLE):
            if self._collides(q):
                return False
            d = self._check_data
            p = d.site_xpos[self.ctrl.site]
            r = d.site_xmat[self.ctrl.site].reshape(3, 3)
            for point in FACE_POINTS:
                x = p + r @ point
                if x[2] - self.fast.height(float(x[0]), float(x[1])) < AIR_CLEARANCE:
                    return False
        return True

    def _follow(self, knots: np.ndarray, press_from: float, press_to: float, frame_quat: np.ndarray) -> bool:
        """Follow the straight joint path ``knots[0] -> knots[-1]`` (minimum jerk) off the skin.

        Joint servo references as in :meth:`_trajectory`; the Cartesian references sit on the
        forward kinematics of the joint reference (so they only damp deviations from the
        path), the surface frame ``frame_quat`` orients the normal axis, whose press is
        ramped from ``press_from`` to ``press_to`` times ``press_force``. Duration: the
        peak joint speed ``1.875 |dq| / T`` is ``air_speed_fraction`` of the published speed.
        and the probe face's peak speed at most ``AIR_FACE_SPEED``; the damping feedforward
        uses the Jacobian along the path. Returns whether the simulation became unstable.
        """
        m, d, ctrl, every = self.model, self.data, self.ctrl, self.ref_every
        dt = m.opt.timestep
        qa, qb = knots[0], knots[-1]
        slope = qb - qa
        check, site = self._check_data, ctrl.site
        self._site_jacobian(qb)
        travel = float(np.linalg.norm(check.site_xpos[site] - d.site_xpos[site]))
        duration = max(
            self.min_move_time,
            1.875 * float(np.max(np.abs(slope) / JOINT_SPEEDS)) / self.air_speed_fraction,
            1.875 * travel / AIR_FACE_SPEED,
        )
        n_move = max(every, int(round(duration / dt / every)) * every)
        duration = n_move * dt
        quat = np.empty(4)
        run = longest = 0
        for k in range(0, n_move, every):
            s, sd, sdd = min_jerk((k + 0.5 * every) / n_move)
            q_path = qa + s * slope
            damp = self._damping_matrix(self._site_jacobian(q_path))  # also the path's kinematics in check
            mujoco.mju_mat2Quat(quat, check.site_xmat[site])
            ctrl.set_reference_fast(check.site_xpos[site].copy(), frame_quat, quat)
            d.ctrl[ctrl.cart[2]] = -(press_from + s * (press_to - press_from)) * ctrl.press_depth
            ctrl.set_joint_reference(q_path, (sd / duration) * slope, (sdd / duration**2) * slope, (sd / duration) * (damp @ slope))
            run, longest = self._step_watching_contact(every, run, longest)
            if self._violation is not None or self._unstable():
                return True
        return False

    # ------------------------------------------------------------------ internals -----
    @staticmethod
    def _check_pose(pose: ProbePose) -> ProbePose:
        if not isinstance(pose, ProbePose):
            raise PoseError(f"the iiwa backend needs a ProbePose, got {type(pose).__name__}")
        return pose

    @property
    def probe_contact(self) -> str:
        """The probe's contact model on the skin: ``"tip"`` or ``"face"`` (``SceneOptions.probe_contact``)."""
        return self.options.probe_contact

    def _contact_geometry(self) -> None:
        """The probe's colliding spheres in the probe frame P (centres ``(k, 3)``, one radius) and
        the face's nominal sink into the skin under the press (m; 0 for the stiff tip contact)."""
        m = self.model
        site = m.site("probe_face")
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == site.bodyid[0] and m.geom_contype[g]]
        if not geoms or any(m.geom_type[g] != mujoco.mjtGeom.mjGEOM_SPHERE for g in geoms):
            raise ConfigurationError("the probe's contact geoms must be spheres (SceneOptions.probe_contact)")
        # the site probe_face has the body's orientation: P = body frame shifted to the face centre
        self._contact_centres = np.array([m.geom_pos[g] - site.pos for g in geoms])
        self._contact_radius = float(m.geom_size[geoms[0], 0])
        self._contact_geoms = np.array(geoms)
        self._rest_cache: dict[tuple, float] = {}
        self._update_sink()

    def _update_sink(self) -> None:
        """The face's sink (m) on one sphere under the press (0 for the stiff tip contact)."""
        face = self.options.probe_contact == "face"
        self._sink = self.options.face_sink_per_newton * self.options.press_force if face else 0.0

    def contact_lift(self, rotation: np.ndarray, normal: np.ndarray) -> float:
        """Height (m) of the face centre above the skin's tangent plane (outward normal ``normal``)
        when the probe, turned by ``rotation`` (columns x_P, y_P, z_P), rests on it under the press.

        The lowest of the contact spheres (centres ``c_k`` in P, radius ``r``) touches the plane
        when the face centre sits ``r - min_k <R c_k, n>`` above it; less the contact's nominal
        sink (``face_sink_per_newton`` x press, face model). The tip (one sphere, ``c = -r z_P``):
        ``r (1 + <z_P, n>)``, 0.27 mm at 30 deg; the face: ``R (1 - cos beta)`` rolled in-plane on
        the arc (6.7 mm at 30 deg; up to 0.25 mm less between two spheres' angles), the edge row's
        ``9 mm sin beta + r (1 - cos beta)`` tilted out of plane (4.8 mm at 30 deg), less the sink.
        """
        heights = self._contact_centres @ (np.asarray(rotation).T @ normal)
        return self._contact_radius - float(heights.min()) - self._sink

    def _rest_lift(self, pose: ProbePose, n: np.ndarray | None = None) -> float:
        """Height (m) along the skin normal ``n`` at ``pose.position`` (a skin point) at which the face
        centre rests on the skin with the probe turned as ``pose``.

        Tip: :meth:`contact_lift` on the tangent plane. Face: on the skin itself (the 57 mm face
        spans the back's curvature, the spine's groove): the face centre at ``p + lam n`` puts the
        spheres at ``p + lam n + R c_k``; ``lam`` (three Newton steps) makes the smallest sphere
        clearance (:meth:`FastSurface.clearance`) equal to minus the contact's nominal sink.
        ``n``: the skin normal there when the caller has it (None: evaluated here).
        """
        if n is None:
            n = self.fast.normal(float(pose.position[0]), float(pose.position[1]))
        if self.options.probe_contact != "face":
            return self.contact_lift(pose.rotation, n)
        key = (pose.position.tobytes(), pose.rotation.tobytes(), self._sink)
        cached = self._rest_cache.get(key)
        if cached is None:
            cached = self._rest_cache[key] = self._face_rest(pose, n)
            if len(self._rest_cache) > 64:
                self._rest_cache.pop(next(iter(self._rest_cache)))
        return cached

    def _face_rest(self, pose: ProbePose, n: np.ndarray) -> float:
        lam = self.contact_lift(pose.rotation, n) + self._sink
        offsets = self._contact_centres @ pose.rotation.T
        for _ in range(3):
            gap = self.fast.clearance(pose.position + lam * n + offsets, self._contact_radius)
            lam -= float(gap.min())
        return lam - self._shared_sink(np.sort(gap - gap.min()))

    def _shared_sink(self, gaps: np.ndarray) -> float:
        """How far (m) the face sinks below first touch: each sphere is a spring of compliance
        ``face_sink_per_newton`` (m/N), the ``m`` closest (clearances ``gaps``, sorted, the first 0)
        share the press ``F``: ``d = (F c + sum_{i<m} g_i) / m`` with ``g_{m-1} < d <= g_m``."""
        budget = self.options.press_force * self.options.face_sink_per_newton
        total = 0.0
        for m, g in enumerate(gaps, start=1):
            total += g
            d = (budget + total) / m
            if m == len(gaps) or d <= gaps[m]:
                return d
        return 0.0

    def _ik_target(self, pose: ProbePose) -> ProbePose:
        """Where the face centre rests when the probe's contact touches the skin at ``pose``'s skin
        point (:meth:`_rest_lift` along the skin normal there)."""
        n = self.fast.normal(float(pose.position[0]), float(pose.position[1]))
        lift = self._rest_lift(pose, n)
        return pose.with_position(pose.position + lift * n) if lift != 0 else pose

    def _beam_entry(self, centre: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
        """Where the beam from the face centre ``centre`` along ``z_axis`` meets the skin (three
        Newton steps on ``z - height(x, y)``)."""
        t = 0.0
        for _ in range(4):
            p = centre + t * z_axis
            n = self.fast.normal(float(p[0]), float(p[1]))
            gap = float(p[2] - self.fast.height(float(p[0]), float(p[1]))) * float(n[2])
            t += gap / max(-float(z_axis @ n), 0.2)
        return centre + t * z_axis

    def _foot(self, commanded: ProbePose) -> ProbePose:
        """The skin point (under the face centre along the normal) the physics aims at for
        ``commanded``. Tip: the commanded point itself. Face: the point whose resting face centre
        (:meth:`_rest_lift`) has its beam enter the skin at the commanded point (the coupling
        point, where the image and the task's errors are defined): the face rolled on its arc
        rides up to ~6 mm above the skin, so its centre sits that far back along ``-z_P``
        (from the tangent plane's answer, fixed-point steps by the miss, halved after a step that
        made it worse: where the skin under the rolled face is curved the rest height changes
        with the foot fast enough for full steps to oscillate; until the beam misses the commanded point by < 0.05 mm, at most 12 steps,
        the best foot kept)."""
        if self.options.probe_contact != "face":
            return commanded
        # first guess on the tangent plane: the face centre h above it, h / |<z_P, n>| back along the beam
        n = self.fast.normal(float(commanded.position[0]), float(commanded.position[1]))
        h = self.contact_lift(commanded.rotation, n)
        p = commanded.position - h / max(-float(commanded.z_axis @ n), 0.2) * commanded.z_axis - h * n
        p[2] = self.fast.height(float(p[0]), float(p[1]))
        foot = commanded.with_position(p)
        best, best_miss, best_vec, gain = foot, np.inf, np.zeros(3), 1.0
        for _ in range(12):
            centre = self._ik_target(foot).position
            miss = commanded.position - self._beam_entry(centre, commanded.z_axis)
            size = float(miss @ miss)
            if size < best_miss:
                best, best_miss, best_vec = foot, size, miss
            else:  # the step overshot: halve the gain, step again from the best foot
                gain *= 0.5
            if best_miss < 2.5e-9:
                break
            p = best.position + gain * best_vec
            p[2] = self.fast.height(float(p[0]), float(p[1]))
            foot = commanded.with_position(p)
        return best

    def _site_foot(self, site: ProbePose) -> ProbePose:
        """The skin point under the face centre ``site`` along the normal (face model; the tip's
        site pose as it is), the start of a move's skin path."""
        if self.options.probe_contact != "face":
            return site
        p = site.position.copy()
        for _ in range(2):
            n = self.fast.normal(float(p[0]), float(p[1]))
            h = float(p[2] - self.fast.height(float(p[0]), float(p[1]))) * float(n[2])
            p = p - h * n
        p[2] = self.fast.height(float(p[0]), float(p[1]))
        return site.with_position(p)

    def _failure_status(self, target: ProbePose, res: IKResult) -> str:
        wrist = target.position - FACE_TO_WRIST * target.z_axis
        if np.linalg.norm(wrist - self.shoulder) > SHOULDER_TO_WRIST - 1e-3:
            return "unreachable"
        if not res.converged:
            return "joint_limit" if res.at_limit else "ik_not_converged"
        contact = self._contact_at(res.q)
        if contact is not None:
            return contact[0]
        return "ok"

    def _unstable(self) -> bool:
        """Non-finite state or a MuJoCo bad-acceleration / velocity / position warning."""
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return True
        w = d.warning
        return bool(w[mujoco.mjtWarning.mjWARN_BADQACC].number or w[mujoco.mjtWarning.mjWARN_BADQVEL].number
                    or w[mujoco.mjtWarning.mjWARN_BADQPOS].number)

    def _run(self, steps: int) -> tuple[bool, float]:
        """Step the physics ``steps`` times watching the tip contact and the motion checks.

        Returns (stopped, longest contact loss in s): stopped when the state is unstable or
        a check failed (``self._violation``); contact is sampled every ``chunk`` steps.
        """
        run, longest = self._step_watching_contact(steps, 0, 0)
        return self._violation is not None or self._unstable(), longest * self.chunk * self.model.opt.timestep

    def _step_watching_contact(self, steps: int, run: int, longest: int) -> tuple[int, int]:
        """``steps`` physics steps in chunks, the motion checks after each; (current, longest)
        runs of chunks without tip contact.

        After every ``mj_step`` (``chunk`` = 1: every physics step): arm contacts (the
        ``arm_contacts`` counter above ``tip_contacts``), the joint torques the actuators
        produce, gravity included (``qfrc_actuator`` reaching a joint's ``actuatorfrcrange``
        means the motors saturate), and the joint speeds against ``joint_speed_limits``
        (a non-finite speed fails it too). The first failed check stops the stepping and
        sets ``self._violation`` (:meth:`_classify_violation`). A cheap screen runs first:
        ``sum_i (v_i / v_max,i)^2 >= 1`` and ``sum_i (tau_i / tau_max,i)^2 >= 1`` hold whenever
        one joint is at or beyond its limit (two C calls, ``mju_mulVecMatVec``); only then
        are the per-joint limits compared.
        """
        m, d, ch = self.model, self.data, self.chunk
        sd, touch, arm, tip = d.sensordata, self.ctrl.touch, self._arm_counter, self._tip_counter
        qv, qf, vlim, tlim = d.qvel, d.qfrc_actuator, self._speed_limits, m.jnt_actfrcrange[:, 1]
        quad, wv, wt = mujoco.mju_mulVecMatVec, self._speed_weight, np.diag(1.0 / tlim**2)
        rec = self._recording
        for _ in range(0, steps, ch):
            if rec is not None:
                rec["time"].append(d.time)
                rec["qpos"].append(d.qpos.copy())
                rec["qvel"].append(qv.copy())
            mujoco.mj_step(m, d, nstep=ch)
            self._steps += ch
            if rec is not None:
                rec["qvel_next"].append(qv.copy())
                rec["qfrc_actuator"].append(qf.copy())
            if (sd[arm] > sd[tip] or not quad(qf, wt, qf) < 1.0 or not quad(qv, wv, qv) < 1.0) and (
                sd[arm] > sd[tip] or (np.abs(qf) >= tlim).any() or not (np.abs(qv) <= vlim).all()
            ):
                self._violation = self._classify_violation()
                break
            self._touch_sum += sd[touch]
            if sd[touch] <= 0.0:
                run += 1
                longest = max(longest, run)
            else:
                run = 0
        return run, longest

    def _classify_violation(self) -> dict[str, Any]:
        """The failed motion check after the last physics step: status, detail, step, time.

        In order: a non-finite state or a MuJoCo bad-state warning (MuJoCo then resets the
        state itself; ``"unstable"``), an arm contact (``"self_collision"``
        between two arm geoms, ``"collision"`` with the patient or the bed), a saturated
        joint torque (``"torque_limit"``), a joint faster than its limit (``"joint_speed"``).
        Contacts and torques are those of the state the step started from, speeds those it
        ended with; ``step`` counts the move's physics steps from 0.
        """
        m, d = self.model, self.data
        qv, qf = d.qvel, d.qfrc_actuator
        tlim = m.jnt_actfrcrange[:, 1]
        contact = robot_contact_status(m, d)
        if self._unstable():  # non-finite, or MuJoCo reset a bad state (its warning is set)
            status, detail = "unstable", "non-finite state or a MuJoCo bad-state warning"
        elif contact is not None:
            status, detail = contact
        elif (np.abs(qf) >= tlim).any():
            j = int(np.argmax(np.abs(qf) / tlim))
            status, detail = "torque_limit", f"joint{j + 1} saturates at {abs(qf[j]):.1f} N m (limit {tlim[j]:.1f} N m)"
        else:
            j = int(np.argmax(np.abs(qv) / self._speed_limits))
            status = "joint_speed"
            detail = f"joint{j + 1} at {abs(qv[j]):.3f} rad/s (limit {self._speed_limits[j]:.3f} rad/s)"
        return {"status": status, "detail": detail, "step": self._steps - self.chunk, "time_s": float(d.time)}

    def _contact_at(self, q: np.ndarray) -> tuple[str, str] | None:
        """Arm contact status (:func:`robot_contact_status`) at joints ``q`` (kinematics only)."""
        d = self._check_data
        d.qpos[self.ctrl.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)
        return robot_contact_status(self.model, d)

    # ------------------------------------------------------------------ recording -----
    def start_recording(self) -> None:
        """Record every physics step of the following reset/move calls (see :meth:`recorded`)."""
        self._recording = {k: [] for k in ("time", "qpos", "qvel", "qvel_next", "qfrc_actuator")}

    def recorded(self) -> dict[str, np.ndarray]:
        """The physics steps recorded since :meth:`start_recording`, as arrays: ``time`` (s),
        ``qpos``, ``qvel`` (the state a step started from), ``qvel_next`` (the velocity it
        ended with) and ``qfrc_actuator`` (the joint torques the actuators produced during
        it, gravity compensation included, after the joints' torque clamp), and
        ``face_pose``: the probe-face pose (4 x 4, m) of each ``qpos``, the forward kinematics
        of :meth:`face_pose` (the tracking pose of that step)."""
        if self._recording is None:
            raise ConfigurationError("IiwaBackend.recorded: call start_recording() first")
        out = {k: np.array(v) for k, v in self._recording.items()}
        out["face_pose"] = np.array([self.face_pose(q[self.ctrl.qadr]).matrix for q in out["qpos"]]).reshape(-1, 4, 4)
        return out

    def stop_recording(self) -> None:
        self._recording = None

    def _probe_still(self) -> bool:
        """Probe face slower than ``settle_speed`` (m/s) and ``10 settle_speed`` (rad/s)."""
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.ctrl.site, vel, 0)
        return bool(vel[3:] @ vel[3:] < self.settle_speed**2 and vel[:3] @ vel[:3] < (10 * self.settle_speed) ** 2)

    def _site_jacobian(self, q: np.ndarray) -> np.ndarray:
        """6 x 7 Jacobian (linear; angular, world frame) of ``probe_face`` at ``q``."""
        m, d = self.model, self._check_data
        d.qpos[self.ctrl.qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jac = np.zeros((6, m.nv))
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self.ctrl.site)
        return jac[:, self.ctrl.vadr]

    def _damping_matrix(self, jac: np.ndarray) -> np.ndarray:
        """Joint-space damping the references must overcome: ``J_p^T c_t J_p + J_r^T c_r J_r + D_joint``.

        ``c_t``, ``c_r`` are the Cartesian actuators' damping (equal on the three axes of
        each kind), ``D_joint`` the joints' passive damping; ``D qdot_ref`` is fed forward
        so the damping acts on the tracking error only, not on the commanded motion.
        """
        m, c = self.model, self.ctrl
        c_t = -float(m.actuator_biasprm[c.cart[0], 2])
        c_r = -float(m.actuator_biasprm[c.cart[3], 2])
        return c_t * jac[:3].T @ jac[:3] + c_r * jac[3:].T @ jac[3:] + np.diag(m.dof_damping[c.vadr])

    def _pose_between(self, start: ProbePose, goal: ProbePose, s: float) -> ProbePose:
        """The pose at ``s`` in [0, 1] of the skin path ``start -> goal``: the position on the
        straight line with ``z = surface(x, y)``, the orientation ``R_a exp(s w)`` with
        ``w = log(R_a^T R_b)`` (the path of a move and of a path's knots)."""
        p = start.position + s * (goal.position - start.position)
        p[2] = self.fast.height(p[0], p[1])
        return ProbePose(p, start.rotation @ _expmap(s * rotvec(start.rotation.T @ goal.rotation)))

    def _joint_knots(self, start: ProbePose, goal: ProbePose, qa: np.ndarray, qb: np.ndarray) -> tuple[np.ndarray, list[ProbePose]]:
        """Joint path knots ``(K + 1, 7)`` from ``qa`` to ``qb`` and their poses (K + 1).

        ``K = ceil(max |qb - qa| / knot_spacing)``: a move that reconfigures the arm (e.g.
        joint 7 at its limit, the other joints take over) gets intermediate IK solutions
        of the poses at ``s = k / K`` on the Cartesian path (:meth:`_pose_between`), so the
        linear joint interpolation keeps the probe on it.
        """
        count = int(np.ceil(np.max(np.abs(qb - qa)) / self.knot_spacing))
        if count <= 1:
            return np.stack([qa, qb]), [start, goal]
        knots, poses = [qa], [start]
        for k in range(1, count):
            pose = self._pose_between(start, goal, k / count)
            knots.append(self.ik.solve(self._ik_target(pose), knots[-1], max_iters=self.ik_iterations).q)
            poses.append(pose)
        knots.append(qb)
        poses.append(goal)
        return np.stack(knots), poses

    def _path(self, poses: list[ProbePose], knots: np.ndarray, s: np.ndarray) -> _Path:
        """The references of the knots ``poses`` / ``knots`` at path parameters ``s`` (:class:`_Path`)."""
        frames, normals, lifts = [], [], []
        for pose in poses:
            _, frame = self.fast.frame(float(pose.position[0]), float(pose.position[1]))
            f = mat2quat(frame)
            if frames and f @ frames[-1] < 0:
                f = -f
            frames.append(f)
            normals.append(frame[:, 2])
            lifts.append(self._rest_lift(pose, frame[:, 2]))
        dq_n, damp = [], []
        for i in range(1, len(poses)):
            jac = self._site_jacobian(knots[i])
            dq_n.append(np.linalg.pinv(jac) @ np.r_[normals[i], 0.0, 0.0, 0.0])  # J^+ [n; 0]
            damp.append(self._damping_matrix(jac))
        return _Path(
            s=np.asarray(s, dtype=float), q=np.asarray(knots, dtype=float), positions=np.array([p.position for p in poses]),
            quats=np.array([mat2quat(p.rotation) for p in poses]),
            turns=np.array([rotvec(a.rotation.T @ b.rotation) for a, b in zip(poses, poses[1:])]),
            frames=np.array(frames), lifts=np.array(lifts), normals=np.array(normals[1:]), dq_n=np.array(dq_n), damp=np.array(damp),
        )

    def _trajectory(self, start: ProbePose, goal: ProbePose, knots: np.ndarray, poses: list[ProbePose] | None = None) -> tuple[bool, float]:
        """A move: minimum-jerk timing of the path ``start -> goal`` through ``knots``
        (their ``poses`` at ``s = k / K``, :meth:`_joint_knots`; default the two ends), then settle.

        ``s(t)`` is the minimum-jerk profile over ``T`` (from the step size; a reconfiguring
        move goes slower: peak joint speed ``1.875 |dq| / T <= speed_fraction v_max``), the
        references those of :meth:`_follow_path`.
        """
        dt = self.model.opt.timestep
        dist = float(np.linalg.norm(goal.position - start.position))
        angle = float(orientation_error(start, goal))
        frac = max(dist / 5e-3, angle / np.deg2rad(5.0), 1e-6)
        duration = max(self.min_move_time, self.move_time * np.sqrt(min(frac, 4.0)))
        travel = np.max(np.abs(knots[-1] - knots[0]) / JOINT_SPEEDS)
        duration = max(duration, 1.875 * travel / self.speed_fraction)
        every = self.ref_every
        n_move = max(every, int(round(duration / dt / every)) * every)
        duration = n_move * dt
        poses = poses if poses is not None else [start, goal]
        path = self._path(poses, knots, np.linspace(0.0, 1.0, len(knots)))

        def profile(k: float) -> tuple[float, float, float]:
            s, sd, sdd = min_jerk(k / n_move)
            return s, sd / duration, sdd / duration**2

        return self._follow_path(path, n_move, profile)

    def _follow_path(
        self,
        path: _Path,
        n_move: int,
        profile: Callable[[float], tuple[float, float, float]],
        sample_steps: Sequence[int] = (),
        on_sample: Callable[[int], None] | None = None,
    ) -> tuple[bool, float]:
        """Follow ``path`` for ``n_move`` physics steps with the timing ``profile``, then settle.

        ``profile(k) -> (s, ds/dt, d2s/dt2)`` at physics step ``k`` of the path (the
        references of the ``ref_every`` steps from ``k`` are taken at their middle step).
        References, refreshed every ``ref_every`` steps, with ``(i, u)`` the segment of ``s``
        and the fraction in it (:meth:`_Path.reference`):

        * joints: ``q_ref = q(s) + e_n J^+ n`` with ``q(s) = q_i + u (q_{i+1} - q_i)``
          piecewise linear through the knots, ``qdot_ref = s' q'(s)``, feedforward
          ``M(q) s'' q'(s) + D s' q'(s)`` (inertia and the damping of
          :meth:`_damping_matrix`). The last term of ``q_ref`` lets the joint reference float
          with the probe along the skin normal ``n`` (``e_n = <n, x - x_ref>`` less the tip
          lift, ``x_ref`` the face centre on the path, clipped to ``[-FLOAT_DOWN,
          FLOAT_UP]``, ``FLOAT_UP_FACE`` with the face model): the stiff joint servo holds the tangents and the orientation, the
          normal is force controlled (hybrid position/force control), so the contact force
          does not depend on the height field's 0.1 mm facets; ``n``, ``J^+ n`` and ``D``
          are those of the segment's end knot;
        * Cartesian: the skin point ``p(s)`` on the straight line between the knots'
          positions with ``z = surface(x, y)``, the surface frame interpolated (nlerp)
          between the knots' frames, the orientation ``R_i exp(u w_i)``.

        After ``n_move`` steps the references sit on the last knot; settling runs
        ``settle_time``, then up to ``max_settle_time`` more while the probe face moves.
        ``on_sample(k)`` is called after physics step ``k`` of the path for each ``k`` of
        ``sample_steps`` (sorted; ``0``: before the first step). Returns (stopped, longest
        contact loss in s) as :meth:`_run`.
        """
        m, d, ctrl, ch = self.model, self.data, self.ctrl, self.chunk
        dt = m.opt.timestep
        every = self.ref_every
        n_settle = int(round(self.settle_time / dt / every)) * every
        n_extra = int(round(self.max_settle_time / dt / every)) * every
        slopes = np.diff(path.q, axis=0) / np.diff(path.s)[:, None]  # dq/ds per segment
        up = FLOAT_UP_FACE if self.options.probe_contact == "face" else FLOAT_UP
        end_frame = path.frames[-1] / np.sqrt(path.frames[-1] @ path.frames[-1])
        quat = np.empty(4)
        site_pos = d.site_xpos[ctrl.site]
        due = list(sample_steps)
        done = 0  # physics steps of the path so far
        run = longest = 0

        def advance(steps: int) -> None:
            nonlocal done, run, longest
            target = done + steps
            while due and due[0] <= target:
                run, longest = self._step_watching_contact(due[0] - done, run, longest)
                if self._violation is not None:
                    return
                done = due.pop(0)
                on_sample(done)
            run, longest = self._step_watching_contact(target - done, run, longest)
            done = target

        k = 0
        while k < n_move + n_settle + n_extra:
            if k < n_move:
                s, s_dot, s_ddot = profile(k + 0.5 * every)
                i, u, p, frame_quat = path.reference(s, self.fast, quat)
                ctrl.set_reference_fast(p, frame_quat, quat)
                lift = path.lifts[i] + u * (path.lifts[i + 1] - path.lifts[i])
                e_n = min(max(float(path.normals[i] @ (site_pos - p)) - lift, -FLOAT_DOWN), up)
                slope = slopes[i]
                ctrl.set_joint_reference(
                    path.q[i] + u * (path.q[i + 1] - path.q[i]) + e_n * path.dq_n[i],
                    s_dot * slope, s_ddot * slope, s_dot * (path.damp[i] @ slope),
                )
            else:
                if k == n_move:
                    ctrl.set_reference_fast(path.positions[-1], end_frame, path.quats[-1])
                elif k >= n_move + n_settle and self._probe_still():
                    break
                e_n = min(max(float(path.normals[-1] @ (site_pos - path.positions[-1])) - path.lifts[-1], -FLOAT_DOWN), up)
                ctrl.set_joint_reference(path.q[-1] + e_n * path.dq_n[-1])
            if due:
                if k == 0 and due[0] == 0:
                    on_sample(due.pop(0))
                advance(every)
            else:
                run, longest = self._step_watching_contact(every, run, longest)
            if self._violation is not None:
                break
            k += every
        return self._violation is not None or self._unstable(), longest * ch * dt

    # ------------------------------------------------------------ continuous paths -----
    def face_pose(self, q: np.ndarray) -> ProbePose:
        """The probe-face pose (site ``probe_face``, world frame) at joints ``q`` (rad, 7):
        MuJoCo's forward kinematics of the loaded scene (its base placement and the tool),
        computed on a scratch copy, so the simulation is not touched. The tracking pose of
        a recorded step: ``face_pose(recorded()["qpos"][k])``."""
        self._require_loaded()
        q = np.asarray(q, dtype=float)
        if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)):
            raise PoseError(f"face_pose needs 7 finite joint positions (rad), got {q!r}")
        d = self._check_data
        d.qpos[self.ctrl.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        u, _, vt = np.linalg.svd(d.site_xmat[self.ctrl.site].reshape(3, 3))
        return ProbePose(d.site_xpos[self.ctrl.site].copy(), u @ vt)

    def move_along(
        self, poses: Sequence[ProbePose], speed_m_s: float, sample_rate_hz: float, ramp_time: float = 0.25
    ) -> list[PathSample]:
        """Sweep the probe from its current pose through ``poses`` (on the skin) without
        stopping, at ``speed_m_s``, and sample it every ``1 / sample_rate_hz`` s.

        Path: the current (achieved) probe pose, then ``poses`` in order. Each segment is cut
        into knots at most ``path_knot_spacing`` (m) and 2 deg apart on the segment's skin
        path (:meth:`_pose_between`, a move's rule; more knots where the joints change by more
        than ``knot_spacing``, :meth:`_joint_knots`), the IK chained from knot to knot (so
        the arm keeps its configuration; there is no reconfiguration on a path) and checked
        as a move's target is (reach, IK, joint limits, arm collisions). Timing: the arc
        length of the knots' skin points runs at the constant ``speed_m_s`` between two
        ramps of ``ramp_time`` (:func:`cruise_profile`: no jump in speed or acceleration),
        ``T = L / V + T_r``. The physics follows it as a move does (:meth:`_follow_path`:
        joint servo on the knots' joint path with the probe floating along the normal,
        Cartesian impedance pressing ``press_force``), every motion check after every
        physics step, then it settles at the last pose.

        Samples: at the physics steps nearest ``k / sample_rate_hz`` for ``k = 0, 1, ...``
        up to ``T`` (``k = 0``: the state at the start), :class:`PathSample` with the
        simulated time since the start, the achieved probe-face pose (forward kinematics
        of the joints, :meth:`face_pose`), the contact force (the touch sensor's mean over
        the physics steps since the previous sample, as a force sensor read at the sample
        rate: the single-step value flickers by several N where the tip slides with
        friction over the height field's facets), the joints and the commanded skin pose of that instant. Kinematic
        option (``dynamics=False``): at each sample the joints are set on the knots' joint
        path (no physics; force the nominal press).

        Raises:
            ConfigurationError: no pose set yet (call ``reset``); a speed, rate or ramp that is
                not a positive finite number, or a rate above the physics rate.
            PoseError: an entry of ``poses`` is not a ProbePose, or repeats the previous
                position with another orientation (no path length to run at a speed).
            ReachabilityError: a knot the arm cannot take (its status, via point and
                position), or a motion check that fails on the way (collision, torque, joint
                speed: the time); the probe is back at its pose before the call.
            SimulationError: the simulation went unstable on the way (restored likewise).
        """
        self._require_loaded()
        if self._valid is None:
            raise ConfigurationError("IiwaBackend.move_along: call reset(start) first (the path starts at the current pose)")
        dt = self.model.opt.timestep
        for name, value in (("speed_m_s", speed_m_s), ("sample_rate_hz", sample_rate_hz), ("ramp_time", ramp_time)):
            if not (isinstance(value, (int, float, np.floating, np.integer)) and np.isfinite(value) and value > 0):
                raise ConfigurationError(f"IiwaBackend.move_along: {name} must be a positive finite number, got {value!r}")
        if sample_rate_hz > 1.0 / dt:
            raise ConfigurationError(f"IiwaBackend.move_along: sample_rate_hz={sample_rate_hz} is above the physics rate {1.0 / dt:g} Hz")
        vias = [self._check_pose(p) for p in poses]
        if not vias:
            raise PoseError("IiwaBackend.move_along: poses is empty")
        self._violation, self._steps, self._reaims = None, 0, 0
        knots, knot_poses = self._path_knots(vias)
        skin = np.array([[p.position[0], p.position[1], self.fast.height(p.position[0], p.position[1])] for p in knot_poses])
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(skin, axis=0), axis=1))]
        length = float(arc[-1])
        path = self._path(knot_poses, knots, arc / length)
        ramp = min(float(ramp_time), length / float(speed_m_s))
        duration = length / float(speed_m_s) + ramp
        every = self.ref_every
        n_move = max(every, int(np.ceil(duration / dt / every - 1e-9)) * every)
        period = 1.0 / float(sample_rate_hz)
        steps = sorted({int(round(k * period / dt)) for k in range(int(np.floor(duration / period + 1e-9)) + 1)})

        def profile(k: float) -> tuple[float, float, float]:
            return cruise_profile(k * dt, length, float(speed_m_s), ramp)

        samples: list[PathSample] = []
        rotation = np.empty(9)

        last = {"k": 0, "sum": self._touch_sum}

        def record(k: int) -> None:
            s = profile(k)[0]
            quat = np.empty(4)
            _, _, p, _ = path.reference(s, self.fast, quat)
            mujoco.mju_quat2Mat(rotation, quat)
            q = self.ctrl.q
            if not self.dynamics:
                force = self.press_force
            elif k == 0:
                force = self.ctrl.contact_force()
            else:  # mean over the physics steps since the previous sample
                force = (self._touch_sum - last["sum"]) / (k - last["k"])
            last["k"], last["sum"] = k, self._touch_sum
            samples.append(PathSample(k * dt, self.face_pose(q), float(force), q, ProbePose(p, rotation.reshape(3, 3).copy())))

        if not self.dynamics:
            for k in steps:
                i, u = path.locate(profile(k)[0])
                self._write_joints(path.q[i] + u * (path.q[i + 1] - path.q[i]), vias[-1])
                record(k)
            self._write_joints(path.q[-1], vias[-1])
        else:
            t0 = float(self.data.time)
            unstable, _ = self._follow_path(path, n_move, profile, steps, record)
            failure = self._settled_failure(unstable)
            if failure:
                raise self._path_failure(failure, t0)
        self._commanded = vias[-1]
        self._save_valid()
        return samples

    def _path_knots(self, vias: list[ProbePose]) -> tuple[np.ndarray, list[ProbePose]]:
        """Knots (joints, poses) of :meth:`move_along`'s path from the current pose through ``vias``."""
        q = self.ctrl.q
        knots, poses = [q], [self.ctrl.site_pose()]
        for v, via in enumerate(vias):
            a = poses[-1]
            dist = float(np.linalg.norm(via.position[:2] - a.position[:2]))
            angle = float(orientation_error(a, via))
            if dist < 1e-6:
                if angle < 1e-6:
                    continue
                raise PoseError(f"IiwaBackend.move_along: via point {v} at {np.round(via.position * 1e3, 3).tolist()} mm turns "
                                f"the probe {np.rad2deg(angle):.3f} deg in place; a path at speed needs distinct positions")
            count = max(1, int(np.ceil(dist / self.path_knot_spacing)), int(np.ceil(angle / np.deg2rad(2.0))))
            for k in range(1, count + 1):
                pose = via if k == count else self._pose_between(a, via, k / count)
                res = self.ik.solve(self._ik_target(pose), knots[-1], max_iters=self.ik_iterations)
                status = self._failure_status(pose, res)
                if status != "ok":
                    self._restore_valid()
                    raise ReachabilityError(
                        f"IiwaBackend.move_along: the path cannot pass {np.round(pose.position * 1e3, 2).tolist()} mm "
                        f"(on the way to via point {v} of {len(vias)}): {status}"
                        + (f", IK position error {res.position_error * 1e3:.2f} mm" if not res.converged else "")
                    )
                more, more_poses = self._joint_knots(poses[-1], pose, knots[-1], res.q)
                knots.extend(more[1:])
                poses.extend(more_poses[1:])
        if len(poses) < 2:
            raise PoseError("IiwaBackend.move_along: every via point repeats the current pose; the path has no length")
        return np.stack(knots), poses

    def _path_failure(self, status: str, t0: float) -> SonoMJError:
        """The exception of a path stopped by ``status`` (the probe restored to its pose before
        the path, which began at simulated time ``t0``)."""
        failure = self._violation or {}
        self._restore_valid()
        detail = failure.get("detail", "non-finite state" if status == "unstable" else "at the settled end of the path")
        when = f" {failure['time_s'] - t0:.3f} s into the path" if "time_s" in failure else ""
        cls = SimulationError if status == "unstable" else ReachabilityError
        return cls(f"IiwaBackend.move_along: the sweep stopped{when}: {status} ({detail}); the probe is back at its start pose")

    def _result(self, commanded: ProbePose, status: str, res: IKResult, lost: float) -> MoveResult:
        mujoco.mj_forward(self.model, self.data)  # site pose, contacts and sensors of the final qpos
        site = self.ctrl.site_pose()
        achieved = self._achieved(site)
        tangential, normal, n = self._skin_offset(commanded, achieved)
        dp = achieved.position - commanded.position
        force = self.ctrl.contact_force() if self.dynamics else self.options.press_force
        uncoupled = bool(force < self.tissue.min_force)
        n_here = self.fast.normal(float(achieved.position[0]), float(achieved.position[1]))
        tilt = float(np.rad2deg(np.arccos(np.clip(-float(achieved.z_axis @ n_here), -1.0, 1.0))))
        terms = {
            "excess_force_n": max(0.0, float(force) - self.force_limit),
            "contact_lost": float(uncoupled),
            "tilt_excess_deg": max(0.0, tilt - self.tilt_limit_deg),
        }
        info = {
            "joint_positions": self.ctrl.q,
            "contact_force": float(force),
            "tracking_error_mm": float(np.linalg.norm(dp) * 1e3),
            "tracking_error_deg": float(np.rad2deg(orientation_error(achieved, commanded))),
            "tangential_error_mm": float(np.linalg.norm(tangential) * 1e3),
            "normal_offset_mm": normal * 1e3,
            "skin_slope_deg": float(np.rad2deg(np.arccos(np.clip(n[2], -1.0, 1.0)))),
            "ik_converged": bool(res.converged),
            "ik_iterations": int(res.iterations),
            "contact_lost_ms": float(lost * 1e3),
            "robot_status": status,
            "dynamics": self.dynamics,
            "reconfigured": False,
            "reaims": self._reaims,
            "reconfigurations": self._reconfigurations,
            "failure": dict(self._violation) if self._violation is not None and status != "ok" else None,
            "physics_steps": self._steps,
            "press_force": self.press_force,
            "indentation_mm": 0.0 if uncoupled else self.tissue.indentation(float(force)) * 1e3,
            "compression_depth_mm": self.tissue.layer_depth * 1e3,
            "contact_lost": uncoupled,
            "tilt_to_normal_deg": tilt,
            "face_height_mm": float(site.position[2] - self.fast.height(float(site.position[0]), float(site.position[1])))
            * float(self.fast.normal(float(site.position[0]), float(site.position[1]))[2]) * 1e3,
            "cost": float(sum(terms.values())),
            "cost_terms": terms,
        }
        return MoveResult(achieved, status, info)

    # ------------------------------------------------------------------ rendering -----
    def render(
        self, commanded: ProbePose | None, goal: ProbePose | None, width: int = 640, height: int = 480
    ) -> np.ndarray:
        """Offscreen RGB view (h, w, 3) uint8: arm, probe, patient, image plane (cyan), goal plane (green).

        Headless rendering needs ``MUJOCO_GL=egl`` (or ``osmesa``) set before mujoco is imported.
        """
        self._require_loaded()
        key = (int(width), int(height))
        if key not in self._renderers:
            offw, offh = self.options.offscreen
            if width > offw or height > offh:
                raise ConfigurationError(f"render size {width}x{height} exceeds the offscreen buffer {offw}x{offh}")
            try:
                self._renderers[key] = mujoco.Renderer(self.model, height=int(height), width=int(width))
            except Exception as err:  # noqa: BLE001 - MuJoCo raises FatalError or RuntimeError
                raise ConfigurationError(
                    f"offscreen rendering failed ({err}); without a display set MUJOCO_GL=egl (or osmesa, "
                    f"apt-get install libosmesa6) before mujoco is first imported, now {os.environ.get('MUJOCO_GL')!r}"
                ) from None
        renderer = self._renderers[key]
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        pose = self.ctrl.site_pose()
        cam.lookat[:] = 0.75 * pose.position + 0.25 * (self.base_pos + np.array([0.0, 0.0, 0.45]))
        # look across the image plane (along +-x_P, from the side away from the robot), 30 deg off
        toward_robot = self.base_pos[:2] - pose.position[:2]
        view = pose.x_axis[:2] if pose.x_axis[:2] @ toward_robot < 0 else -pose.x_axis[:2]
        distance, azimuth_offset, elevation = self.camera_view
        cam.distance, cam.elevation = distance, elevation
        cam.azimuth = float(np.rad2deg(np.arctan2(view[1], view[0]))) + azimuth_offset
        renderer.update_scene(self.data, camera=cam)
        scene = renderer.scene
        self._add_plane(scene, self.ctrl.site_pose(), (0.0, 0.55, 1.0, 0.8))
        if goal is not None:
            self._add_plane(scene, goal, (0.1, 0.95, 0.2, 0.6))
        if commanded is not None:
            self._add_marker(scene, commanded.position, (1.0, 0.2, 0.8, 0.9))
        return renderer.render().copy()

    @staticmethod
    def _add_plane(scene: mujoco.MjvScene, pose: ProbePose, rgba: tuple[float, ...]) -> None:
        """The image plane (y_P z_P plane, 90 mm deep, the convex fan's mean width) as a thin box."""
        if scene.ngeom >= scene.maxgeom:
            return
        depth, half_width = 0.090, (0.050 + 0.045) * np.sin(np.deg2rad(35.0))
        centre = pose.position + pose.rotation @ np.array([0.0, 0.0, depth / 2])
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_BOX, np.array([0.0008, half_width, depth / 2]),
            centre, pose.rotation.reshape(-1), np.asarray(rgba, dtype=np.float32),
        )
        scene.ngeom += 1

    @staticmethod
    def _add_marker(scene: mujoco.MjvScene, position: np.ndarray, rgba: tuple[float, ...]) -> None:
        if scene.ngeom >= scene.maxgeom:
            return
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.004, 0, 0]),
            np.asarray(position, dtype=float), np.eye(3).reshape(-1), np.asarray(rgba, dtype=np.float32),
        )
        scene.ngeom += 1

    def _close_renderers(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers = {}

    def close(self) -> None:
        """Release renderers and the simulation."""
        self._close_renderers()
        self.model = self.data = None
        self._valid = None


__all__ = ["IiwaBackend", "SceneOptions"]
