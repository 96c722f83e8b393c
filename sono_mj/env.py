"""``SonoMJ/ProbeNav-v0``: the paper's probe-navigation task as a gymnasium environment.

Each step: the task turns the action into a commanded pose, the backend (``robot``)
realises it, the image is sampled at the *achieved* pose (with the tissue compression and
contact loss the backend reports, :mod:`sono_mj.compression`), the confidence term is
computed if enabled, and the task scores the step. See :mod:`sono_mj.task` for the
rules and :mod:`sono_mj.backends` for the backends.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sono_mj.backends import MoveResult, make_backend
from sono_mj.compression import probe_image
from sono_mj.exceptions import ConfigurationError, GoalError
from sono_mj.imaging import IMAGE_SHAPE, make_probe
from sono_mj.pose import ProbePose
from sono_mj.surface import SurfaceMap, extract_surface
from sono_mj.task import NUM_ACTIONS, NavigationTask, TaskConfig
from sono_mj.volume import Volume, load_volume

ENV_ID = "SonoMJ/ProbeNav-v0"


def default_volumes(setting: str = "intra", split: str = "train", voxel_mm: float = 0.5, seed: int = 0,
                    extra_patients: int = 0, extra_scans: int = 0) -> list[Volume]:
    """The built-in data: the synthetic cohort's split; ``extra_patients`` fresh generated
    patients and ``extra_scans`` further scans of each training subject join a training
    split. A cohort that cannot be imported is an error naming what to install (never
    another data set in its place: pass ``volumes`` for other data)."""
    try:
        from sono_mj.cohort import load_extra_patients, load_extra_scans, load_split
    except ImportError as err:
        raise ImportError(
            f"the built-in cohort (sono_mj.cohort) cannot be imported: {err}. Install sono-mj with its "
            f"dependencies (pip install -e . in the repository, which installs {err.name or 'the missing module'}), "
            "or pass volumes=[...] files"
        ) from err
    volumes = load_split(setting=setting, part=split, seed=seed, voxel_mm=voxel_mm)
    if (extra_patients or extra_scans) and split != "train":
        raise ConfigurationError(f"extra patients and extra scans are training data; split is {split!r}")
    if extra_patients:
        volumes += load_extra_patients(extra_patients, seed=seed, voxel_mm=voxel_mm)
    if extra_scans:
        volumes += load_extra_scans(setting, extra_scans, seed=seed, voxel_mm=voxel_mm)
    return volumes


class ProbeNavEnv(gym.Env):
    """Navigate a virtual ultrasound probe to the standard plane, seeing only images.

    Args:
        volumes: the virtual patients: :class:`~sono_mj.volume.Volume` objects or file
            paths (each needs a goal). ``None``: the built-in synthetic cohort split
            ``setting``/``split`` at ``voxel_mm``.
        extra_patients, extra_scans: training data beside the split (``split="train"``
            only): fresh generated patients, and further scans of each training subject
            (:func:`sono_mj.cohort.load_extra_scans`).
        robot: ``"none"`` (pose realised exactly, the paper's simulator), ``"iiwa"``
            (KUKA iiwa 7 with mink IK and MuJoCo contact) or ``"iiwa-kinematic"``.
        robot_options: keyword arguments of the backend.
        confidence: add the confidence-aware term ``delta_c`` to the reward (the
            paper's *SonoRL w/ conf*) and report ``info["confidence"]``.
        mode: ``"train"`` or ``"test"`` termination rules.
        probe: ``"linear"`` (the paper's rectangular image) or ``"convex"``.
        image_shape: (rows, columns) of each frame.
        frame_stack: frames stacked in the observation (the paper: 4).
        action_code: each frame gets one extra top row that carries the action which
            produced it (see :func:`coded_frame`), so the observation holds the agent's
            last ``frame_stack`` actions beside the images. Off in the paper. Why: the
            patient's back is nearly mirror-symmetric, and mirrored poses give the same
            image while probe-centric moves mirror (``+x'`` <-> ``-x'``, ``+rz`` <-> ``-rz``),
            so images alone cannot say which way an out-of-plane move or a turn goes
            (docs/training.md); the images *and* the move that changed them can.
        max_steps: episode length limit (the paper: 120).
        task_options: overrides of :class:`~sono_mj.task.TaskConfig` fields.
        render_mode: ``"rgb_array"``: the ultrasound image, beside the 3-D scene when the
            backend renders one.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        volumes: Sequence[Volume | str | Path] | None = None,
        setting: str = "intra",
        split: str = "train",
        voxel_mm: float = 0.5,
        cohort_seed: int = 0,
        extra_patients: int = 0,
        extra_scans: int = 0,
        robot: str = "none",
        robot_options: dict[str, Any] | None = None,
        confidence: bool = False,
        confidence_options: dict[str, Any] | None = None,
        mode: str = "train",
        probe: str = "linear",
        probe_options: dict[str, Any] | None = None,
        image_shape: tuple[int, int] = IMAGE_SHAPE,
        frame_stack: int = 4,
        action_code: bool = False,
        max_steps: int = 120,
        task_options: dict[str, Any] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigurationError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if frame_stack < 1:
            raise ConfigurationError(f"frame_stack must be >= 1, got {frame_stack}")
        self.render_mode = render_mode
        self.task_config = TaskConfig(mode=mode, max_steps=max_steps, **(task_options or {}))
        self.probe = make_probe(probe, shape=tuple(image_shape), **(probe_options or {}))
        self.frame_stack = int(frame_stack)
        self.action_code = bool(action_code)

        self._sources = list(volumes) if volumes is not None else default_volumes(setting, split, voxel_mm, cohort_seed, extra_patients, extra_scans)
        if not self._sources:
            raise ConfigurationError("the environment needs at least one volume")
        self._volumes: dict[int, Volume] = {}
        self._surfaces: dict[int, SurfaceMap] = {}
        self.backend = make_backend(robot, **(robot_options or {}))
        self.robot = robot
        self._loaded_index: int | None = None

        self.confidence = bool(confidence)
        self._confidence_solver = None
        if self.confidence:
            try:
                from sono_mj.confidence import ConfidenceMapSolver
            except ImportError as err:
                raise ConfigurationError(f"confidence=True needs sono_mj.confidence, which is not available: {err}") from None
            self._confidence_solver = ConfidenceMapSolver(**(confidence_options or {}))

        h, w = self.probe.shape
        if self.action_code and w < NUM_ACTIONS:
            raise ConfigurationError(f"action_code needs images at least {NUM_ACTIONS} pixels wide, got image_shape {tuple(image_shape)}")
        self.observation_space = spaces.Box(0, 255, shape=(self.frame_stack, h + int(self.action_code), w), dtype=np.uint8)
        self.action_space = spaces.Discrete(NUM_ACTIONS)

        self.volume: Volume | None = None
        self.task: NavigationTask | None = None
        self._frames: deque[np.ndarray] = deque(maxlen=self.frame_stack)
        self._image: np.ndarray | None = None
        self._confidence_value: float | None = None
        self._last_move: MoveResult | None = None
        self.volume_index = -1

    # -- data -----------------------------------------------------------------------
    @property
    def num_volumes(self) -> int:
        return len(self._sources)

    def get_volume(self, index: int) -> Volume:
        """Volume ``index`` (loaded on first use) with its goal checked."""
        if index not in self._volumes:
            source = self._sources[index]
            volume = source if isinstance(source, Volume) else load_volume(source)
            if volume.goal is None:
                where = volume.metadata.get("source", volume.name)
                raise GoalError(f"{where}: volume has no goal pose (give one in its .goal.json sidecar)")
            self._volumes[index] = volume
        return self._volumes[index]

    def get_surface(self, index: int) -> SurfaceMap:
        if index not in self._surfaces:
            self._surfaces[index] = extract_surface(self.get_volume(index))
        return self._surfaces[index]

    def _checked_probabilities(self, probabilities: Any) -> np.ndarray:
        p = np.asarray(probabilities, dtype=np.float64)
        if p.shape != (self.num_volumes,) or not np.all(np.isfinite(p)) or np.any(p < 0) or abs(float(p.sum()) - 1.0) > 1e-6:
            raise ConfigurationError(f"options['volume_probabilities'] must be {self.num_volumes} non-negative numbers summing to 1, "
                                     f"got shape {p.shape}, sum {float(np.nansum(p)):.6g}, min {float(np.nanmin(p)) if p.size else float('nan'):.6g}")
        return p

    # -- gymnasium API ----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options``: ``volume_index`` (the volume; default a uniform
        draw), ``volume_probabilities`` (draw it from these instead, one per volume:
        ``train.volume_priority``), ``start_pose`` (a :class:`ProbePose` or 4x4 matrix;
        default the task's random start)."""
        super().reset(seed=seed)
        options = options or {}
        index = options.get("volume_index")
        probabilities = options.get("volume_probabilities")
        if index is None and probabilities is not None:
            index = int(self.np_random.choice(self.num_volumes, p=self._checked_probabilities(probabilities)))
        if index is None:
            index = int(self.np_random.integers(self.num_volumes))
        if not 0 <= int(index) < self.num_volumes:
            raise ConfigurationError(f"volume_index must be in 0..{self.num_volumes - 1}, got {index}")
        self.volume_index = int(index)
        self.volume = self.get_volume(self.volume_index)
        surface = self.get_surface(self.volume_index)
        if self._loaded_index != self.volume_index:
            self.backend.load(self.volume, surface)
            self._loaded_index = self.volume_index
        self.task = NavigationTask(surface, self.volume.goal, self.task_config)  # type: ignore[arg-type]
        start = options.get("start_pose")
        if start is None:
            start = self.task.sample_start(self.np_random, self.volume.lower, self.volume.size)
        elif not isinstance(start, ProbePose):
            start = ProbePose.from_matrix(np.asarray(start))
        result = self.backend.reset(start, self.np_random)
        self._last_move = result
        self.task.reset(start, result.achieved)
        self._image, _ = probe_image(self.volume, result.achieved, self.probe, result.info)
        self._confidence_value = self._confidence(self._image)
        self._frames.clear()
        for _ in range(self.frame_stack):
            self._frames.append(self._frame(self._image, None))
        return self._observation(), self._info(result, event="reset", terms=(0.0, 0.0, 0.0))

    def step(self, action):
        if self.task is None:
            raise ConfigurationError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ConfigurationError(f"action must be an integer in 0..{NUM_ACTIONS - 1}, got {action!r}")
        task = self.task
        proposal = task.propose(int(action))
        if proposal.tilt_violated and self._last_move is not None and self._last_move.ok:
            result = MoveResult(task.achieved, "ok", dict(self._last_move.info))  # the probe does not move
        else:
            result = self.backend.move(proposal.commanded)
        self._last_move = result
        # tissue compression and contact loss (sono_mj.compression); nonzero: the tissue's
        image, nonzero = probe_image(self.volume, result.achieved, self.probe, result.info)  # type: ignore[arg-type]
        confidence = self._confidence(image)
        delta_c = 0.0
        if self.confidence and confidence is not None and self._confidence_value is not None:
            delta_c = confidence - self._confidence_value
        outcome = task.complete(proposal, result.achieved, result.ok, nonzero, delta_c)
        if result.info.get("contact_lost") and outcome.event == "move":
            outcome.event = "contact_lost"  # blank image, the episode goes on
        self._image, self._confidence_value = image, confidence
        self._frames.append(self._frame(image, int(action)))
        info = self._info(result, outcome.event, (outcome.delta_d, outcome.delta_theta, outcome.delta_c))
        info["nonzero_fraction"] = nonzero
        info["step_reduced"] = outcome.step_reduced
        return self._observation(), outcome.reward, outcome.terminated, outcome.truncated, info

    def render(self):
        if self.render_mode != "rgb_array" or self._image is None:
            return None
        us = np.repeat(self._image[:, :, None], 3, axis=2)
        scene = self.backend.render(self.task.commanded if self.task else None, self.volume.goal if self.volume else None, 480, 360)
        if scene is None:
            return us
        from skimage.transform import resize

        h = scene.shape[0]
        w = int(round(us.shape[1] * h / us.shape[0]))
        us_big = (resize(us, (h, w), order=0, preserve_range=True, anti_aliasing=False)).astype(np.uint8)
        return np.concatenate([scene, us_big], axis=1)

    def close(self) -> None:
        self.backend.close()

    # -- helpers ----------------------------------------------------------------------
    def expert_action(self, turn_round_deg: float = 0.0) -> int:
        """The oracle that knows the goal: argmax of the one-step delta_d + delta_theta
        (``turn_round_deg > 0``: far turns in one sense, :func:`sono_mj.task.turn_round`)."""
        if self.task is None:
            raise ConfigurationError("call reset() before expert_action()")
        return self.task.expert_action(turn_round_deg)

    def expert_scores(self) -> np.ndarray:
        """The expert's one-step score of every action (see
        :meth:`sono_mj.task.NavigationTask.action_scores`); its argmax is :meth:`expert_action`."""
        if self.task is None:
            raise ConfigurationError("call reset() before expert_scores()")
        return self.task.action_scores()

    @property
    def image(self) -> np.ndarray | None:
        """The current ultrasound image (uint8, (h, w))."""
        return self._image

    def goal_image(self) -> np.ndarray:
        """The image at the goal pose of the current volume."""
        # under the robot's nominal press the goal's tissue is compressed as the probe's is
        nominal = getattr(self.backend, "nominal_contact", None)
        return probe_image(self.volume, self.volume.goal, self.probe, nominal() if nominal else {})[0]  # type: ignore[arg-type]

    def _confidence(self, image: np.ndarray) -> float | None:
        if self._confidence_solver is None:
            return None
        return float(self._confidence_solver.roi_mean(image))

    def _frame(self, image: np.ndarray, action: int | None) -> np.ndarray:
        return coded_frame(image, action) if self.action_code else image

    def _observation(self) -> np.ndarray:
        return np.stack(self._frames, axis=0)

    def _info(self, result: MoveResult, event: str, terms: tuple[float, float, float]) -> dict[str, Any]:
        task = self.task
        achieved = result.achieved
        d, theta = task.errors(achieved)  # type: ignore[union-attr]
        info: dict[str, Any] = {
            "probe_pose": achieved.matrix,
            "commanded_pose": task.commanded.matrix,  # type: ignore[union-attr]
            "goal_pose": task.goal.matrix,  # type: ignore[union-attr]
            "position_error_mm": d * 1e3,
            "orientation_error_deg": float(np.rad2deg(theta)),
            "tilt_deg": float(np.rad2deg(achieved.tilt)),
            "step_size_mm": task.d_step * 1e3,  # type: ignore[union-attr]
            "step_size_deg": float(np.rad2deg(task.theta_step)),  # type: ignore[union-attr]
            "confidence": self._confidence_value if self.confidence else None,
            "is_success": task.config.succeeded(d * 1e3, float(np.rad2deg(theta))),  # type: ignore[union-attr]
            "event": event,
            "move_status": result.status,
            "delta_d": terms[0],
            "delta_theta": terms[1],
            "delta_c": terms[2],
            "step": task.steps,  # type: ignore[union-attr]
            "volume_index": self.volume_index,
            "volume_name": self.volume.name if self.volume else "",
        }
        info.update(result.info)
        return info


def coded_frame(image: np.ndarray, action: int | None) -> np.ndarray:
    """``image`` (h, w) under one code row: ``(h + 1, w)`` uint8 whose row 0 is zero except
    255 at column ``action`` (the move that produced the image; all zero after a reset).
    ``SonoNet16(action_code=True)`` (train/sononet.py) reads it back."""
    code = np.zeros((1, image.shape[1]), dtype=np.uint8)
    if action is not None:
        code[0, int(action)] = 255
    return np.concatenate([code, image], axis=0)
