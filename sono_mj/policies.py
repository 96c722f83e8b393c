"""Baseline policies for ``SonoMJ/ProbeNav-v0``: the paper's expert and a uniform random policy.

Every policy maps a *batch* of observations from a vector environment to one action per
sub-environment: ``policy(obs, envs) -> np.ndarray[int] (num_envs,)``. A single
(non-vector) environment is accepted too; then ``obs`` is one observation and the result
a 0-d array.

* :class:`ExpertPolicy` is the oracle of SonoRL (Sec. III.D): it knows the goal and picks
  the action with the largest one-step pose improvement ``delta d + delta theta``; the
  environment computes it (``env.unwrapped.expert_action()``; for vector environments
  ``envs.call("expert_action")``, which runs in the worker processes).
* :class:`RandomPolicy` draws uniformly from the action space with its own generator.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


def _is_vector(env: Any) -> bool:
    return hasattr(env, "num_envs") and hasattr(env, "single_action_space")


class Policy(Protocol):
    """``policy(obs, env) -> actions``."""

    def __call__(self, obs: np.ndarray, env: Any) -> np.ndarray: ...


class ExpertPolicy:
    """The oracle: argmax over actions of the one-step ``delta d + delta theta``;
    ``turn_round_deg > 0`` turns far from the goal's heading in one sense
    (:func:`sono_mj.task.turn_round`, the labels an image-only agent can follow)."""

    def __init__(self, turn_round_deg: float = 0.0) -> None:
        self.turn_round_deg = float(turn_round_deg)

    def __call__(self, obs: np.ndarray, env: Any) -> np.ndarray:
        # without the rule the call stays ``expert_action()``: other environments (a toy
        # task, a user's) need not know it
        args = (self.turn_round_deg,) if self.turn_round_deg > 0 else ()
        if _is_vector(env):
            return np.asarray(env.call("expert_action", *args), dtype=np.int64)
        return np.asarray(env.unwrapped.expert_action(*args), dtype=np.int64)


class RandomPolicy:
    """Uniform random actions from ``num_actions`` choices, seeded by ``seed``."""

    def __init__(self, num_actions: int = 10, seed: int | None = None) -> None:
        self.num_actions = int(num_actions)
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray, env: Any) -> np.ndarray:
        n = env.num_envs if _is_vector(env) else None
        return np.asarray(self.rng.integers(0, self.num_actions, size=n), dtype=np.int64)
