"""``robot="iiwa"``: a simulated KUKA LBR iiwa 7 R800 holds the probe on the patient.

Per commanded pose (one action)::

    commanded probe pose (position on the skin, from the task)
      -> mink IK from the current joints            (sono_mj.robot.ik, daqp)
      -> feasibility: reach, IK convergence, joint limits, arm collisions
      -> minimum-jerk trajectory q_ref(t) from the current joints to the IK solution
         (IK knots if the arm reconfigures), and a Cartesian reference sliding along the
         skin (z = surface(x, y))
      -> MuJoCo physics (2 ms steps): joint trajectory servo with inertia and damping
         feedforward, its reference floating along the skin normal, + Cartesian
         impedance on the probe face pressing 5 N along the normal (sono_mj.robot.control)
      -> settle until the probe face is still, then the achieved pose = forward
         kinematics of the site probe_face (and info: joints, contact force, errors)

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
* ``"joint_limit"``: the IK did not converge and a joint sits at its range limit, or the
  settled arm is outside a range;
* ``"ik_not_converged"``: the IK did not converge within ``ik_iterations`` for another
  reason (singularity, a tilt the wrist cannot make);
* ``"self_collision"``: an arm link touches another link, the bed or the patient at the
  IK solution or during the move;
* ``"unstable"``: the simulation produced a non-finite state, joint speeds above
  ``max_joint_speed`` or a MuJoCo bad-acceleration warning; the last valid state is restored.

The episode continues after a failed move (the task decides what to do with the status).
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # headless offscreen rendering (must precede importing mujoco)

from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from sono_mj.backends.base import MoveResult
from sono_mj.exceptions import ConfigurationError, PoseError, ReachabilityError
from sono_mj.pose import ProbePose, orientation_error, rotation_about
from sono_mj.robot.control import FastSurface, ImpedanceController, mat2quat, min_jerk, robot_contacts, rotvec
from sono_mj.robot.control import expmap as _expmap
from sono_mj.robot.ik import IKResult, ProbeIK
from sono_mj.robot.kinematics import DH_D, JOINT_NAMES, JOINT_SPEEDS, SHOULDER_TO_WRIST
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
#: Joint-7 room (rad) below which the reachability check does not require 30 deg tilts.
J7_ROOM = 0.25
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
        max_joint_speed: joint speed (rad/s) above which the simulation counts as unstable.
        cache_size: compiled scenes kept (per volume).
        chunk: physics steps between two samples of the tip contact.
        ref_every: physics steps between two updates of the references.
        settle_speed: settling continues while the probe face moves faster than this (m/s)
            or turns faster than 10 x this (rad/s).
        knot_spacing: largest joint change (rad) between two IK knots of a move's path.
        speed_fraction: peak joint speed of a move as a fraction of the published speeds.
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
        max_joint_speed: float = 10.0,
        cache_size: int = 4,
        chunk: int = 1,
        ref_every: int = 4,
        settle_speed: float = 1e-3,
        knot_spacing: float = 0.1,
        speed_fraction: float = 0.25,
    ) -> None:
        if move_time <= 0 or settle_time < 0 or max_settle_time < 0 or chunk < 1:
            raise ConfigurationError(
                f"iiwa timing must be positive: move_time={move_time}, settle_time={settle_time}, "
                f"max_settle_time={max_settle_time}, chunk={chunk}"
            )
        self.dynamics = bool(dynamics)
        self.name = "iiwa" if self.dynamics else "iiwa-kinematic"
        self.options = scene_options or SceneOptions()
        self.move_time, self.min_move_time = float(move_time), float(min_move_time)
        self.settle_time, self.max_settle_time = float(settle_time), float(max_settle_time)
        self.reset_settle_time = float(reset_settle_time)
        self.ik_iterations = int(ik_iterations)
        self.check_reachability = bool(check_reachability)
        self.max_joint_speed = float(max_joint_speed)
        self.chunk = int(chunk)
        self.ref_every = max(self.chunk, int(ref_every) // self.chunk * self.chunk)
        self.settle_speed = float(settle_speed)
        self.knot_spacing = float(knot_spacing)
        self.speed_fraction = float(speed_fraction)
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
        self._goal = volume.goal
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
        """Solve IK for ``start``, write it to the joints, then settle in contact (physics)."""
        self._require_loaded()
        start = self._check_pose(start)
        best = None
        seed = self._seed(start)
        target = self._ik_target(start)
        for q0 in (seed, self.home):
            res = self.ik.solve(target, q0, q_posture=q0, max_iters=300, dt=0.1)
            if best is None or (res.converged and not best.converged) or res.position_error < best.position_error:
                best = res
            if res.converged and not self._collides(res.q):
                best = res
                break
        if best.converged:
            best = self._wrist_for_goal(target, start, best)
        status = self._failure_status(start, best)
        d = self.data
        mujoco.mj_resetDataKeyframe(self.model, d, self.model.key("home").id)
        d.qpos[self.ctrl.qadr] = best.q
        d.qvel[:] = 0.0
        self.ctrl.set_target(start.position, start.rotation)
        self.ctrl.set_joint_reference(best.q)
        mujoco.mj_forward(self.model, d)
        lost = 0.0
        if self.dynamics and status == "ok":
            unstable, lost = self._run(int(round(self.reset_settle_time / self.model.opt.timestep)))
            if unstable:
                status = "unstable"
        self._commanded = start
        if status == "ok":
            self._save_valid()
        return self._result(start, status, best, lost)

    def _q7_to_goal(self, q7: float, start: ProbePose) -> float:
        """Joint 7 after turning the probe from ``start``'s heading to the goal's the short way."""
        goal = getattr(self, "_goal", None)
        if goal is None:
            return q7
        hs = np.arctan2(start.x_axis[1], start.x_axis[0])
        hg = np.arctan2(goal.x_axis[1], goal.x_axis[0])
        return q7 + float(np.angle(np.exp(1j * (hg - hs)))) * self._heading_sign

    def _wrist_for_goal(self, target: ProbePose, start: ProbePose, res: IKResult) -> IKResult:
        """Pick the wrist configuration from which the goal's heading is reachable.

        Joint 7 turns +-175 deg: from some start headings the short way to the goal's
        heading passes its stop. The wrist-flipped configuration (q5 + pi, -q6, q7 + pi,
        reached with the elbow turned) gives the same probe pose with joint 7 half a turn
        away; it is used when it keeps joint 7 clear of its stop on the way to the goal and
        the normal one does not.
        """
        hi = self.model.jnt_range[6, 1] - 0.15
        if abs(self._q7_to_goal(res.q[6], start)) <= hi:
            return res
        best, best_margin = res, -np.inf
        lo_r, hi_r = self.model.jnt_range[:7, 0], self.model.jnt_range[:7, 1]
        for q3, q5 in ((0.9, 2.6), (-0.9, -2.6), (0.9, -2.6), (-0.9, 2.6), (2.0, 1.6), (-2.0, -1.6)):
            for dq7 in (np.pi, -np.pi):
                q0 = res.q.copy()
                q0[2], q0[4], q0[5] = q3, q5, -res.q[5]
                q0[6] = np.clip(res.q[6] + dq7, lo_r[6] + 0.05, hi_r[6] - 0.05)
                alt = self.ik.solve(target, q0, q_posture=q0, max_iters=300, dt=0.1)
                if not alt.converged or self._collides(alt.q) or abs(self._q7_to_goal(alt.q[6], start)) > hi:
                    continue
                margin = float(np.min(np.minimum(alt.q - lo_r, hi_r - alt.q)))
                if margin > best_margin:
                    best, best_margin = alt, margin
        return best

    def move(self, commanded: ProbePose) -> MoveResult:
        """Move the probe to ``commanded`` (on the skin) through IK and physics; see the module rules."""
        self._require_loaded()
        commanded = self._check_pose(commanded)
        if self._valid is None:
            return self.reset(commanded)
        q_start = self.ctrl.q
        current = self.ctrl.site_pose()
        res = self.ik.solve(self._ik_target(commanded), q_start, max_iters=self.ik_iterations)
        status = self._failure_status(commanded, res)
        if status != "ok":
            self._restore_valid()
            return self._result(commanded, status, res, 0.0)
        lost = 0.0
        if not self.dynamics:
            self.data.qpos[self.ctrl.qadr] = res.q
            self.data.qvel[:] = 0.0
            self.ctrl.set_target(commanded.position, commanded.rotation)
            self.ctrl.set_joint_reference(res.q)
            mujoco.mj_kinematics(self.model, self.data)
        else:
            knots = self._joint_knots(current, commanded, q_start, res.q)
            unstable, lost = self._trajectory(current, commanded, knots)
            if unstable:
                self._restore_valid()
                return self._result(commanded, "unstable", res, lost)
            q = self.ctrl.q
            rng = self.model.jnt_range[: len(JOINT_NAMES)]
            if np.any(q < rng[:, 0] - 1e-3) or np.any(q > rng[:, 1] + 1e-3):
                self._restore_valid()
                return self._result(commanded, "joint_limit", res, lost)
            if self.ctrl.robot_contacts():
                self._restore_valid()
                return self._result(commanded, "self_collision", res, lost)
        self._commanded = commanded
        self._save_valid()
        return self._result(commanded, "ok", res, lost)

    # ------------------------------------------------------------------ internals -----
    @staticmethod
    def _check_pose(pose: ProbePose) -> ProbePose:
        if not isinstance(pose, ProbePose):
            raise PoseError(f"the iiwa backend needs a ProbePose, got {type(pose).__name__}")
        return pose

    def _ik_target(self, pose: ProbePose) -> ProbePose:
        """Where the face centre rests when the tip sphere touches the skin at the commanded point.

        A sphere of radius r whose lowest point (along z_P) is the face centre touches the
        tangent plane with normal n when the centre sits ``r (1 + <z_P, n>)`` above it.
        """
        n = self.fast.normal(float(pose.position[0]), float(pose.position[1]))
        lift = self.tip_radius * (1.0 + float(pose.z_axis @ n))
        return pose.with_position(pose.position + lift * n) if lift > 0 else pose

    def _failure_status(self, target: ProbePose, res: IKResult) -> str:
        wrist = target.position - FACE_TO_WRIST * target.z_axis
        if np.linalg.norm(wrist - self.shoulder) > SHOULDER_TO_WRIST - 1e-3:
            return "unreachable"
        if not res.converged:
            return "joint_limit" if res.at_limit else "ik_not_converged"
        if self._collides(res.q):
            return "self_collision"
        return "ok"

    def _unstable(self) -> bool:
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return True
        if np.max(np.abs(d.qvel)) > self.max_joint_speed:
            return True
        w = d.warning
        return bool(w[mujoco.mjtWarning.mjWARN_BADQACC].number or w[mujoco.mjtWarning.mjWARN_BADQVEL].number
                    or w[mujoco.mjtWarning.mjWARN_BADQPOS].number)

    def _run(self, steps: int) -> tuple[bool, float]:
        """Step the physics ``steps`` times watching the tip contact.

        Returns (unstable, longest contact loss in s); contact is sampled every ``chunk`` steps.
        """
        run, longest = self._step_watching_contact(steps, 0, 0)
        return self._unstable(), longest * self.chunk * self.model.opt.timestep

    def _step_watching_contact(self, steps: int, run: int, longest: int) -> tuple[int, int]:
        """``steps`` physics steps in chunks; (current, longest) runs of chunks without tip contact."""
        m, d, ch, touch = self.model, self.data, self.chunk, self.ctrl.touch
        for _ in range(0, steps, ch):
            mujoco.mj_step(m, d, nstep=ch)
            if d.sensordata[touch] <= 0.0:
                run += 1
                longest = max(longest, run)
            else:
                run = 0
        return run, longest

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

    def _joint_knots(self, start: ProbePose, goal: ProbePose, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
        """Joint path knots ``(K + 1, 7)`` from ``qa`` to ``qb``.

        ``K = ceil(max |qb - qa| / knot_spacing)``: a move that reconfigures the arm (e.g.
        joint 7 at its limit, the other joints take over) gets intermediate IK solutions
        on the Cartesian path, so the linear joint interpolation keeps the probe on it.
        """
        count = int(np.ceil(np.max(np.abs(qb - qa)) / self.knot_spacing))
        if count <= 1:
            return np.stack([qa, qb])
        knots = [qa]
        w = rotvec(start.rotation.T @ goal.rotation)
        for k in range(1, count):
            s = k / count
            p = start.position + s * (goal.position - start.position)
            p[2] = self.fast.height(p[0], p[1])
            pose = ProbePose(p, start.rotation @ _expmap(s * w))
            knots.append(self.ik.solve(self._ik_target(pose), knots[-1], max_iters=self.ik_iterations).q)
        knots.append(qb)
        return np.stack(knots)

    def _trajectory(self, start: ProbePose, goal: ProbePose, knots: np.ndarray) -> tuple[bool, float]:
        """Minimum-jerk joint and Cartesian references from ``start`` to ``goal``, then settle.

        ``s(t)`` is the minimum-jerk profile over ``T`` (from the step size). References,
        refreshed every ``ref_every`` steps:

        * joints: ``q_ref = q(s) + e_n J^+ n`` with ``q(s)`` piecewise linear through the
          knots (:meth:`_joint_knots`), ``qdot_ref = s' q'(s) / T``, feedforward
          ``M(q) s'' q'(s) / T^2 + D s' q'(s) / T`` (inertia and the damping of
          :meth:`_damping_matrix`). The last term of ``q_ref`` lets the joint reference float
          with the probe along the skin normal ``n`` (``e_n = <n, x - x_ref>``, ``x_ref``
          the face centre on the path): the stiff joint servo holds the tangents and the
          orientation, the normal is force controlled (hybrid position/force control), so
          the contact force does not depend on the height field's 0.1 mm facets;
        * Cartesian: the skin point ``p(s)`` on the straight line between the positions with
          ``z = surface(x, y)``, the surface frame interpolated (nlerp) between the two ends,
          the orientation ``R_a exp(s w)`` with ``w = log(R_a^T R_b)``.
        """
        m, d, ctrl, ch = self.model, self.data, self.ctrl, self.chunk
        dt = m.opt.timestep
        dist = float(np.linalg.norm(goal.position - start.position))
        angle = float(orientation_error(start, goal))
        frac = max(dist / 5e-3, angle / np.deg2rad(5.0), 1e-6)
        duration = max(self.min_move_time, self.move_time * np.sqrt(min(frac, 4.0)))
        # a reconfiguring move goes slower: peak joint speed 1.875 |dq| / T <= speed_fraction v_max
        travel = np.max(np.abs(knots[-1] - knots[0]) / JOINT_SPEEDS)
        duration = max(duration, 1.875 * travel / self.speed_fraction)
        every = self.ref_every
        n_move = max(every, int(round(duration / dt / every)) * every)
        n_settle = int(round(self.settle_time / dt / every)) * every
        n_extra = int(round(self.max_settle_time / dt / every)) * every
        duration = n_move * dt
        w = rotvec(start.rotation.T @ goal.rotation)
        qa_quat = mat2quat(start.rotation)
        goal_quat = mat2quat(goal.rotation)
        p0, frame0 = self.fast.frame(float(start.position[0]), float(start.position[1]))
        p1, frame1 = self.fast.frame(float(goal.position[0]), float(goal.position[1]))
        f0, f1 = mat2quat(frame0), mat2quat(frame1)
        if f0 @ f1 < 0:
            f1 = -f1
        normal = frame1[:, 2]
        lift0 = self.tip_radius * (1.0 + float(start.z_axis @ frame0[:, 2]))
        lift1 = self.tip_radius * (1.0 + float(goal.z_axis @ normal))
        qb = knots[-1]
        segments = len(knots) - 1
        jac = self._site_jacobian(qb)
        dq_n = np.linalg.pinv(jac) @ np.r_[normal, 0.0, 0.0, 0.0]  # J^+ [n; 0]
        slopes = segments * np.diff(knots, axis=0)  # dq/ds per segment
        damp = self._damping_matrix(jac)
        dp = goal.position - start.position
        quat = np.empty(4)
        site_pos = d.site_xpos[ctrl.site]
        run = longest = 0
        k = 0
        while k < n_move + n_settle + n_extra:
            if k < n_move:
                s, sd, sdd = min_jerk((k + 0.5 * every) / n_move)
                p = start.position + s * dp
                p[2] = self.fast.height(p[0], p[1])
                fq = f0 + s * (f1 - f0)
                quat[:] = qa_quat
                mujoco.mju_quatIntegrate(quat, w, s)
                ctrl.set_reference_fast(p, fq / np.sqrt(fq @ fq), quat)
                e_n = min(max(float(normal @ (site_pos - p)) - (lift0 + s * (lift1 - lift0)), -FLOAT_DOWN), FLOAT_UP)
                i = min(int(s * segments), segments - 1)
                slope = slopes[i]
                q_path = knots[i] + (s * segments - i) / segments * slope
                ctrl.set_joint_reference(
                    q_path + e_n * dq_n, (sd / duration) * slope, (sdd / duration**2) * slope, (sd / duration) * (damp @ slope)
                )
            else:
                if k == n_move:
                    ctrl.set_reference_fast(goal.position, f1 / np.sqrt(f1 @ f1), goal_quat)
                elif k >= n_move + n_settle and self._probe_still():
                    break
                e_n = min(max(float(normal @ (site_pos - goal.position)) - lift1, -FLOAT_DOWN), FLOAT_UP)
                ctrl.set_joint_reference(qb + e_n * dq_n)
            run, longest = self._step_watching_contact(every, run, longest)
            k += every
        return self._unstable(), longest * ch * dt

    def _result(self, commanded: ProbePose, status: str, res: IKResult, lost: float) -> MoveResult:
        mujoco.mj_forward(self.model, self.data)  # site pose, contacts and sensors of the final qpos
        achieved = self.ctrl.site_pose()
        dp = achieved.position - commanded.position
        n = self.fast.normal(float(commanded.position[0]), float(commanded.position[1]))
        normal = float(dp @ n)
        force = self.ctrl.contact_force() if self.dynamics else self.options.press_force
        info = {
            "joint_positions": self.ctrl.q,
            "contact_force": float(force),
            "tracking_error_mm": float(np.linalg.norm(dp) * 1e3),
            "tracking_error_deg": float(np.rad2deg(orientation_error(achieved, commanded))),
            "tangential_error_mm": float(np.linalg.norm(dp - normal * n) * 1e3),
            "normal_offset_mm": normal * 1e3,
            "skin_slope_deg": float(np.rad2deg(np.arccos(np.clip(n[2], -1.0, 1.0)))),
            "ik_converged": bool(res.converged),
            "ik_iterations": int(res.iterations),
            "contact_lost_ms": float(lost * 1e3),
            "robot_status": status,
            "dynamics": self.dynamics,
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
