"""The paper's probe-navigation task, independent of how a pose is realised.

State: the chain of *commanded* probe poses, the step-size level and the convergence
buffer. The images, rewards and errors use the *achieved* pose that the backend
reports (identical to the commanded one with ``robot="none"``).

Actions (probe-centric, Sec. III-A.2 of the paper), with ``d = d_step`` and
``a = theta_step``:

====  ========  ==============================================================
index  name      pose update
====  ========  ==============================================================
0     ``+x'``   p_xy += d * x'   (x' = horizontal projection of x_P, normalised)
1     ``-x'``   p_xy -= d * x'
2     ``+y'``   p_xy += d * y'
3     ``-y'``   p_xy -= d * y'
4-9   ``±rx``,  R <- R @ Rot(axis, ±a): rotation about the probe's own x, y, z
      ``±ry``,  axis through the probe origin (position unchanged)
      ``±rz``
====  ========  ==============================================================

after which ``p_z <- surface(p_x, p_y)`` (surface tracking). If the new orientation
tilts the probe by ``beta = arccos(-R[2, 2]) > 30 deg`` the orientation is not updated
and the step is penalised.

Step-size hierarchy: levels 5, 4, 3, 2, 1 give 5 mm / 5 deg down to 1 mm / 1 deg; level
0 ends the episode. The level drops by one when the agent has converged:

*Reading of "3 pairwise Euclidean distances between the historical poses are less than
a threshold 0.01".* Each pose in the 30-pose buffer is the vector
``(p in mm, q)`` (q a unit quaternion, sign-invariant distance). The agent has
converged when at least 3 pairs of buffered poses lie closer than 0.01 -- i.e. it has
revisited the same pose: an oscillation such as A, B, A, B, A gives 4 such pairs. With
positions in mm, 0.01 means "the same pose" (1e-2 mm, 6e-3 deg); in metres it would
merge any two poses within 10 mm, which cannot be the intent for 1-5 mm steps. After
a reduction the buffer restarts from the current pose.

Reward (eq. 5 and 9 of the paper), in this order of precedence:

* ``-1`` if the image has fewer than 30 % non-zero pixels (out of the patient; ends);
* ``-0.5`` if the action would exceed the tilt limit;
* ``+10`` if ``d <= 1 mm`` and ``theta <= 1 deg`` (training only; ends the episode);
* otherwise ``delta_d + delta_theta (+ delta_c)`` with
  ``delta_d = (d_t - d_{t+1}) / d_step`` and ``delta_theta = (theta_t - theta_{t+1}) /
  theta_step``, each clipped to [-1, 1] (surface tracking or robot tracking error can
  push the raw ratio marginally past 1), and ``delta_c = c_{t+1} - c_t``.

Termination: training ends on goal, step size 0 or out of patient; testing on step
size 0 or out of patient only. Reaching ``max_steps`` (120) *truncates* the episode
(gymnasium's time limit: the state is not terminal for bootstrapping).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sono_mj.exceptions import ConfigurationError
from sono_mj.pose import ProbePose, pose_errors, rotation_about

if TYPE_CHECKING:
    from sono_mj.surface import SurfaceMap

ACTION_NAMES = ("+x'", "-x'", "+y'", "-y'", "+rx", "-rx", "+ry", "-ry", "+rz", "-rz")
NUM_ACTIONS = len(ACTION_NAMES)

#: The turns about the probe axis, ``+rz`` first.
TURNS = (ACTION_NAMES.index("+rz"), ACTION_NAMES.index("-rz"))


def heading_deg(probe: np.ndarray, goal: np.ndarray) -> float:
    """Signed angle (deg, (-180, 180]) about world z from the goal's array axis y_P to the
    probe's (rotation matrices ``probe``, ``goal``), both projected on the horizontal
    plane: 0 = the goal's heading, 180 = the same plane seen from the other end, +-90 = a
    transverse view."""
    a, b = probe[:2, 1], goal[:2, 1]
    return float(np.degrees(np.arctan2(b[0] * a[1] - b[1] * a[0], b @ a)))


def turn_round(actions: np.ndarray, headings_deg: np.ndarray, threshold_deg: float) -> np.ndarray:
    """The expert's ``actions`` with one sense for the far turns: where the probe is turned
    by more than ``threshold_deg`` from the goal's heading and the expert turns about the
    probe axis, ``+rz`` whichever way is shorter (``threshold_deg <= 0``: unchanged).

    A prone back is nearly mirror-symmetric: the view at heading ``+h`` and its mirror image
    at ``-h`` look the same while the shorter turns go opposite ways, so an image-only agent
    taught the shorter turn gets contradicting labels and turns back and forth until the
    convergence rule ends the episode. One fixed sense costs at most
    ``2 * (180 - threshold_deg)`` degrees more turning; the expert that follows it still
    reaches every intra-patient test goal (docs/training.md, "One sense for the far turns")."""
    actions = np.array(actions, copy=True)
    if threshold_deg > 0:
        turned = (np.abs(np.asarray(headings_deg)) > threshold_deg) & np.isin(actions, TURNS)
        actions[turned] = TURNS[0]
    return actions

#: Events reported in ``info["event"]``.
EVENTS = ("move", "tilt_limit", "out_of_patient", "goal", "robot_failure", "step_size_zero", "max_steps")


@dataclass(frozen=True)
class TaskConfig:
    """Every rule parameter of the paper (Sec. III-A, IV-B), in the paper's units."""

    step_levels: int = 5  # initial level; step = level * unit
    unit_mm: float = 1.0
    unit_deg: float = 1.0
    buffer_size: int = 30
    convergence_pairs: int = 3
    convergence_threshold: float = 0.01  # on (p in mm, q), see the module docstring
    max_tilt_deg: float = 30.0
    min_nonzero_fraction: float = 0.30
    goal_mm: float = 1.0
    goal_deg: float = 1.0
    goal_reward: float = 10.0
    tilt_penalty: float = -0.5
    out_of_patient_penalty: float = -1.0
    success_mm: float = 10.0
    success_deg: float = 10.0
    max_steps: int = 120
    mode: str = "train"  # "train" | "test"
    start_x: tuple[float, float] = (0.3, 0.7)  # fractions of the volume's x extent (W)
    start_y: tuple[float, float] = (0.2, 0.8)  # fractions of the y extent (L)

    def succeeded(self, position_error_mm: float, orientation_error_deg: float) -> bool:
        """The paper's success criterion: final error < 10 mm and < 10 deg."""
        return bool(position_error_mm < self.success_mm and orientation_error_deg < self.success_deg)

    def success_rule(self) -> str:
        """:meth:`succeeded` in words, for tables and panels: ``"< 10 mm and < 10 deg"``."""
        return f"< {self.success_mm:g} mm and < {self.success_deg:g} deg"

    def __post_init__(self) -> None:
        if self.mode not in ("train", "test"):
            raise ConfigurationError(f"task mode must be 'train' or 'test', got {self.mode!r}")
        if self.step_levels < 1 or self.max_steps < 1 or self.buffer_size < 2:
            raise ConfigurationError(
                f"step_levels, max_steps must be >= 1 and buffer_size >= 2, got "
                f"{self.step_levels}, {self.max_steps}, {self.buffer_size}"
            )


def horizontal_direction(axis: np.ndarray) -> np.ndarray:
    """Unit horizontal projection (x', y') of a probe axis; exact for tilt < 90 deg."""
    h = np.array([axis[0], axis[1], 0.0])
    norm = np.linalg.norm(h)
    if norm < 1e-9:
        raise ConfigurationError("probe axis is vertical; its horizontal projection is undefined")
    return h / norm


def apply_action(
    pose: ProbePose,
    action: int,
    d_step: float,
    theta_step: float,
    surface: "SurfaceMap",
    max_tilt: float = np.deg2rad(30.0),
) -> tuple[ProbePose, bool]:
    """The pose update under restrictions: ``(new commanded pose, tilt_violated)``.

    ``d_step`` in metres, ``theta_step`` and ``max_tilt`` in radians. This is the only
    place the task's pose update is computed (the task, the expert and the tests use it).
    """
    if not 0 <= int(action) < NUM_ACTIONS:
        raise ConfigurationError(f"action must be in 0..{NUM_ACTIONS - 1}, got {action!r}")
    action = int(action)
    sign = 1.0 if action % 2 == 0 else -1.0
    position, rotation = pose.position.copy(), pose.rotation
    tilt_violated = False
    if action < 4:
        axis = pose.x_axis if action < 2 else pose.y_axis
        position = position + sign * d_step * horizontal_direction(axis)
    else:
        new_rotation = rotation @ rotation_about("xyz"[(action - 4) // 2], sign * theta_step)
        if np.arccos(np.clip(-new_rotation[2, 2], -1.0, 1.0)) > max_tilt + 1e-12:
            tilt_violated = True
        else:
            rotation = new_rotation
    position[2] = surface.height(position[0], position[1])
    return ProbePose(position, rotation), tilt_violated


def _pose_vector(pose: ProbePose) -> np.ndarray:
    return np.concatenate([pose.position * 1e3, pose.quaternion])


def count_close_pairs(poses: list[ProbePose], threshold: float) -> int:
    """Number of pairs (i < j) of poses whose (p in mm, q) distance is below ``threshold``."""
    if len(poses) < 2:
        return 0
    return _count_close_vectors(np.stack([_pose_vector(p) for p in poses]), threshold)


def _count_close_vectors(v: np.ndarray, threshold: float) -> int:
    dp = np.sum((v[:, None, :3] - v[None, :, :3]) ** 2, axis=-1)
    qa, qb = v[:, None, 3:], v[None, :, 3:]
    dq = np.minimum(np.sum((qa - qb) ** 2, axis=-1), np.sum((qa + qb) ** 2, axis=-1))
    dist = np.sqrt(dp + dq)
    iu = np.triu_indices(len(v), k=1)
    return int(np.sum(dist[iu] < threshold))


@dataclass
class Proposal:
    """A commanded move, before the backend realises it."""

    action: int
    commanded: ProbePose
    tilt_violated: bool


@dataclass
class StepOutcome:
    reward: float
    terminated: bool
    truncated: bool
    event: str
    delta_d: float
    delta_theta: float
    delta_c: float
    step_reduced: bool


@dataclass
class NavigationTask:
    """Rules of one episode on one volume: pose chain, step sizes, reward, termination."""

    surface: "SurfaceMap"
    goal: ProbePose
    config: TaskConfig = field(default_factory=TaskConfig)

    def __post_init__(self) -> None:
        self.level = self.config.step_levels
        self.steps = 0
        self.commanded: ProbePose | None = None
        self.achieved: ProbePose | None = None
        self._buffer: list[np.ndarray] = []  # pose vectors (p in mm, q) of commanded poses

    # -- step sizes -------------------------------------------------------------------
    @property
    def d_step(self) -> float:
        """Current translation step (m)."""
        return self.level * self.config.unit_mm * 1e-3

    @property
    def theta_step(self) -> float:
        """Current rotation step (rad)."""
        return np.deg2rad(self.level * self.config.unit_deg)

    @property
    def max_tilt(self) -> float:
        return np.deg2rad(self.config.max_tilt_deg)

    # -- episode ----------------------------------------------------------------------
    def sample_start(self, rng: np.random.Generator, lower: np.ndarray, size: np.ndarray) -> ProbePose:
        """The paper's start pose: x ~ U(0.3 W, 0.7 W), y ~ U(0.2 L, 0.8 L), on the
        surface, upright, yaw ~ U(0, 360 deg). ``lower``/``size``: the volume's bounds."""
        x = lower[0] + size[0] * rng.uniform(*self.config.start_x)
        y = lower[1] + size[1] * rng.uniform(*self.config.start_y)
        yaw = rng.uniform(0.0, 2 * np.pi)
        return ProbePose.upright([x, y, self.surface.height(x, y)], yaw)

    def reset(self, commanded: ProbePose, achieved: ProbePose) -> None:
        self.level = self.config.step_levels
        self.steps = 0
        self.commanded = commanded
        self.achieved = achieved
        self._buffer = [_pose_vector(commanded)]

    def propose(self, action: int) -> Proposal:
        """The commanded pose of ``action`` from the current commanded pose (no state change)."""
        if self.commanded is None:
            raise ConfigurationError("task.reset must be called before propose")
        pose, tilt = apply_action(self.commanded, action, self.d_step, self.theta_step, self.surface, self.max_tilt)
        return Proposal(int(action), pose, tilt)

    def errors(self, pose: ProbePose) -> tuple[float, float]:
        """(position error m, orientation error rad) of ``pose`` to the goal."""
        return pose_errors(pose, self.goal)

    def pose_improvement(self, before: ProbePose, after: ProbePose) -> tuple[float, float]:
        """(delta_d, delta_theta) of a move, normalised by the step sizes, clipped to [-1, 1]."""
        d0, t0 = self.errors(before)
        d1, t1 = self.errors(after)
        return (
            float(np.clip((d0 - d1) / self.d_step, -1.0, 1.0)),
            float(np.clip((t0 - t1) / self.theta_step, -1.0, 1.0)),
        )

    def action_scores(self) -> np.ndarray:
        """The expert's score of each action from the current commanded pose: the one-step
        ``delta_d + delta_theta`` of the commanded pose, or the tilt penalty for an action
        that would exceed the tilt limit. Shape ``(NUM_ACTIONS,)``."""
        scores = np.empty(NUM_ACTIONS)
        for action in range(NUM_ACTIONS):
            proposal = self.propose(action)
            if proposal.tilt_violated:
                scores[action] = self.config.tilt_penalty
            else:
                scores[action] = sum(self.pose_improvement(self.commanded, proposal.commanded))  # type: ignore[arg-type]
        return scores

    def heading_deg(self) -> float:
        """:func:`heading_deg` of the commanded pose (the one the expert's scores start from)."""
        return heading_deg(self.commanded.matrix[:3, :3], self.goal.matrix[:3, :3])  # type: ignore[union-attr]

    def expert_action(self, turn_round_deg: float = 0.0) -> int:
        """The paper's expert: the argmax of :meth:`action_scores`; ties go to the lowest
        index. ``turn_round_deg > 0``: far turns in one sense (:func:`turn_round`)."""
        action = int(np.argmax(self.action_scores()))
        if turn_round_deg > 0 and action in TURNS:
            action = int(turn_round(np.array([action]), np.array([self.heading_deg()]), turn_round_deg)[0])
        return action

    def is_success(self, pose: ProbePose) -> bool:
        d, t = self.errors(pose)
        return self.config.succeeded(d * 1e3, float(np.rad2deg(t)))

    def complete(
        self,
        proposal: Proposal,
        achieved: ProbePose,
        move_ok: bool,
        nonzero_fraction: float,
        delta_c: float = 0.0,
    ) -> StepOutcome:
        """Account for a realised move: reward, termination, step-size hierarchy.

        ``move_ok`` False means the backend could not execute the command; the probe
        stayed where it was and the commanded chain does not advance.
        """
        cfg = self.config
        before = self.achieved
        if move_ok:
            self.commanded = proposal.commanded
        self.achieved = achieved
        self.steps += 1
        delta_d, delta_theta = self.pose_improvement(before, achieved)  # type: ignore[arg-type]
        d, theta = self.errors(achieved)
        terminated = False
        if nonzero_fraction < cfg.min_nonzero_fraction:
            event, reward, terminated = "out_of_patient", cfg.out_of_patient_penalty, True
        elif proposal.tilt_violated:
            event, reward = "tilt_limit", cfg.tilt_penalty
        elif cfg.mode == "train" and d * 1e3 <= cfg.goal_mm and np.rad2deg(theta) <= cfg.goal_deg:
            event, reward, terminated = "goal", cfg.goal_reward, True
        else:
            event = "move" if move_ok else "robot_failure"
            reward = delta_d + delta_theta + delta_c

        self._buffer.append(_pose_vector(self.commanded))  # type: ignore[arg-type]
        self._buffer = self._buffer[-cfg.buffer_size :]
        step_reduced = False
        if _count_close_vectors(np.stack(self._buffer), cfg.convergence_threshold) >= cfg.convergence_pairs:
            self.level -= 1
            step_reduced = True
            self._buffer = [self._buffer[-1]]
            if self.level <= 0:
                terminated = True
                if event in ("move", "robot_failure"):
                    event = "step_size_zero"
        truncated = not terminated and self.steps >= cfg.max_steps
        if truncated and event == "move":
            event = "max_steps"
        return StepOutcome(float(reward), terminated, truncated, event, delta_d, delta_theta, float(delta_c), step_reduced)
