"""A tiny navigation task with a known optimal policy, for testing the DQN code (test code:
the trainer never imports it; a run opts in with ``--env-id tests.toy:SonoMJTrain/ToyNav-v0``,
gymnasium's ``module:id`` form, which imports this module in every worker process).

``SonoMJTrain/ToyNav-v0`` (registered on import) mimics ``SonoMJ/ProbeNav-v0``'s
interface: uint8 observations ``(frame_stack, H, W)``, ``Discrete(10)`` actions, the
paper-style reward (normalised distance improvement in [-1, 1], +10 at the goal),
``expert_action()`` and the same ``info`` keys the trainer reads.

The "probe" sits on a 1-D track of ``length`` cells; the image of cell ``i`` is a
checkerboard whose brightness grows with ``i`` (a global property of the image, as SonoNet's
global pooling sees it, not a position inside the image); the goal is the middle cell. Action 0 moves left, 1 moves right, 2..9 do nothing. The optimal
policy is "move towards the goal": its Q-values beat every other action in every
non-goal state, so a correct DQN's greedy policy reaches the goal in ``|start - goal|``
steps from every start.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

REGISTERED_ID = "SonoMJTrain/ToyNav-v0"
#: What a test passes as ``env_id``: gymnasium imports ``tests.toy`` before making it.
ENV_ID = f"tests.toy:{REGISTERED_ID}"


class ToyNavEnv(gym.Env):
    """See the module docstring.

    Args:
        image_shape: ``(H, W)``.
        frame_stack: frames per observation.
        max_steps: step limit (truncation).
        mode: ``"train"`` ends at the goal; ``"test"`` only at the step limit.
        length: number of cells (of volume 0).
        num_volumes: tracks of ``length + 2 v`` cells, ``v = 0 .. num_volumes - 1``, drawn at
            reset like ProbeNav-v0's volumes (``volume_index`` / ``volume_probabilities``
            options); the longer a track, the more steps its far starts need.
        padding: ``"reset"`` repeats the first frame in the first stack, ``"zero"`` pads with zeros.
        **_: the ProbeNav-v0 keywords the toy does not use (robot, setting, ...).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        image_shape: tuple[int, int] = (16, 16),
        frame_stack: int = 4,
        max_steps: int = 20,
        mode: str = "train",
        length: int = 7,
        padding: str = "reset",
        num_volumes: int = 1,
        **_: Any,
    ) -> None:
        self.h, self.w = int(image_shape[0]), int(image_shape[1])
        self.k = int(frame_stack)
        self.max_steps = int(max_steps)
        self.mode = mode
        self.base_length = self.length = int(length)
        self.goal = self.length // 2
        self.padding = padding
        self.observation_space = spaces.Box(0, 255, (self.k, self.h, self.w), np.uint8)
        self.action_space = spaces.Discrete(10)
        self.num_volumes = int(num_volumes)
        self.volume_index = 0
        self._pos = 0
        self._t = 0
        self._stack = np.zeros((self.k, self.h, self.w), np.uint8)

    def _frame(self) -> np.ndarray:
        level = 30 + int(200 * self._pos / max(self.length - 1, 1))
        checker = (np.indices((self.h, self.w)).sum(axis=0) % 2).astype(np.int64)
        return np.clip(level + 20 * checker, 0, 255).astype(np.uint8)

    def _info(self, event: str) -> dict[str, Any]:
        d = abs(self._pos - self.goal)
        return {
            "position_error_mm": float(d),
            "orientation_error_deg": 0.0,
            "is_success": d == 0,
            "event": event,
            "confidence": None,
            "step": self._t,
            "volume_name": f"toy{self.volume_index}",
            "volume_index": self.volume_index,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = options or {}
        if "volume_index" in options:
            self.volume_index = int(options["volume_index"])
        elif "volume_probabilities" in options:
            self.volume_index = int(self.np_random.choice(self.num_volumes, p=np.asarray(options["volume_probabilities"])))
        elif self.num_volumes > 1:  # (one track draws nothing: the single-track runs stay as they were)
            self.volume_index = int(self.np_random.integers(self.num_volumes))
        self.length = self.base_length + 2 * self.volume_index
        self.goal = self.length // 2
        starts = [i for i in range(self.length) if i != self.goal]
        self._pos = int(self.np_random.choice(starts))
        if "start" in options:
            self._pos = int(options["start"])
        self._t = 0
        f = self._frame()
        pad = f if self.padding == "reset" else np.zeros_like(f)
        self._stack = np.stack([pad] * (self.k - 1) + [f])
        return self._stack.copy(), self._info("reset")

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        d0 = abs(self._pos - self.goal)
        a = int(action)
        if a == 0:
            self._pos = max(0, self._pos - 1)
        elif a == 1:
            self._pos = min(self.length - 1, self._pos + 1)
        self._t += 1
        d1 = abs(self._pos - self.goal)
        self._stack = np.concatenate([self._stack[1:], self._frame()[None]])
        event = "move"
        terminated = False
        reward = float(d0 - d1)
        if d1 == 0 and self.mode == "train":
            reward, terminated, event = 10.0, True, "goal"
        truncated = not terminated and self._t >= self.max_steps
        if truncated:
            event = "max_steps"
        return self._stack.copy(), reward, terminated, truncated, self._info(event)

    def expert_action(self) -> int:
        """The action that reduces the distance to the goal (0 when at the goal)."""
        return 1 if self._pos < self.goal else 0

    def optimal_actions(self) -> set[int]:
        """The optimal actions in the current state."""
        if self._pos == self.goal:
            return set(range(10))
        return {self.expert_action()}


#: Three tracks (7, 9 and 11 cells), for the volume priority's tests.
THREE_TRACKS_ID = f"tests.toy:{REGISTERED_ID.replace('-v0', 'Tracks-v0')}"

if REGISTERED_ID not in gym.registry:
    gym.register(id=REGISTERED_ID, entry_point=ToyNavEnv)
    gym.register(id=THREE_TRACKS_ID.split(":")[1], entry_point=ToyNavEnv, kwargs={"num_volumes": 3})
