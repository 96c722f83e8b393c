"""The environment with robot="iiwa": same episode as robot="none" within the tracking tolerance."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest

import sono_mj  # noqa: F401  (registers SonoMJ/ProbeNav-v0)
from sono_mj.phantom import make_phantom
from sono_mj.pose import pose_errors


def run_episode(robot: str, volume, seed: int, actions: list[int]):
    env = gym.make("SonoMJ/ProbeNav-v0", volumes=[volume], robot=robot, max_steps=len(actions) + 5)
    env.reset(seed=seed)
    infos = []
    for action in actions:
        _, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        if terminated or truncated:
            break
    final = env.unwrapped.task.achieved
    env.close()
    return final, infos


def test_iiwa_episode_ends_where_the_exact_one_does():
    volume = make_phantom(voxel_mm=1.0, seed=0)
    actions = [int(a) for a in np.random.default_rng(11).integers(0, 10, 25)]
    exact, _ = run_episode("none", volume, seed=3, actions=actions)
    robot, infos = run_episode("iiwa", volume, seed=3, actions=actions)
    assert len(infos) > 5
    for info in infos:
        assert info["robot_status"] == "ok"
        assert info["joint_positions"].shape == (7,)
        assert info["ik_converged"]
        assert info["contact_force"] == pytest.approx(5.0, abs=1.0)
        assert info["tracking_error_mm"] < 1.0 and info["tracking_error_deg"] < 0.5
    d, theta = pose_errors(exact, robot)
    assert d < 1e-3 and np.rad2deg(theta) < 0.5
