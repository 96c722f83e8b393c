"""One sense for the far turns (``sono_mj.task.turn_round``): the expert of mirror-image
views turns the shorter way, opposite ways, and the rule makes both ``+rz``; train.dqn's
demonstrations and agent-transition labels follow the rule when asked."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import sono_mj  # noqa: F401  (registers the environment)
from sono_mj.phantom import phantom_volumes
from sono_mj.policies import ExpertPolicy
from sono_mj.pose import rotation_about
from sono_mj.task import TURNS, turn_round

PLUS_RZ, MINUS_RZ = TURNS


@pytest.fixture(scope="module")
def volumes():
    return phantom_volumes(1, voxel_mm=2.0)


def _make(volumes):
    return gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, image_shape=(32, 32), max_steps=20)


def _turned(env, degrees: float):
    """The goal pose turned by ``degrees`` about world z (same place, same tilt)."""
    env.reset(seed=0)
    goal = env.unwrapped.volume.goal
    return goal.with_rotation(rotation_about("z", np.deg2rad(degrees)) @ goal.rotation)


def test_rule_on_hand_made_labels() -> None:
    actions = np.array([PLUS_RZ, MINUS_RZ, MINUS_RZ, 2, MINUS_RZ, 1])
    headings = np.array([170.0, -175.0, 100.0, 179.0, -151.0, 160.0])
    np.testing.assert_array_equal(turn_round(actions, headings, 150.0), [PLUS_RZ, PLUS_RZ, MINUS_RZ, 2, PLUS_RZ, 1])
    np.testing.assert_array_equal(turn_round(actions, headings, 90.0), [PLUS_RZ, PLUS_RZ, PLUS_RZ, 2, PLUS_RZ, 1])
    np.testing.assert_array_equal(turn_round(actions, headings, 0.0), actions)  # off


def test_mirror_views_get_opposite_shorter_turns_and_one_sense_under_the_rule(volumes) -> None:
    env = _make(volumes)
    plain, ruled, headings = {}, {}, {}
    for degrees in (170.0, -170.0):
        env.reset(seed=0, options={"start_pose": _turned(env, degrees)})
        base = env.unwrapped
        headings[degrees] = base.task.heading_deg()
        plain[degrees] = base.expert_action()
        ruled[degrees] = base.expert_action(turn_round_deg=150.0)
        assert base.expert_action(turn_round_deg=175.0) == plain[degrees]  # within the threshold: unchanged
    assert headings[170.0] == pytest.approx(170.0, abs=1e-6) and headings[-170.0] == pytest.approx(-170.0, abs=1e-6)
    assert {plain[170.0], plain[-170.0]} == {PLUS_RZ, MINUS_RZ}  # the shorter turns go opposite ways
    assert ruled == {170.0: PLUS_RZ, -170.0: PLUS_RZ}
    env.close()


def test_dqn_labels_and_demonstrations_follow_the_rule(volumes) -> None:
    from train.dqn import Config, Rollout, collect_step
    from train.replay import ReplayMemory

    envs = SyncVectorEnv([lambda: _make(volumes)], autoreset_mode=AutoresetMode.DISABLED)
    base = envs.envs[0].unwrapped
    cfg = replace(Config(), expert_labels=True, image_shape=(32, 32), progress=False)
    stored = {}
    for threshold in (0.0, 150.0):
        for mode in ("agent", "demo"):
            replay = ReplayMemory(50, (32, 32), 4, 1, seed=0)
            rollout = Rollout(envs, seed=0, replay=replay)
            rollout.reset()
            # the mirror view whose shorter turn is -rz
            for degrees in (170.0, -170.0):
                envs.call("reset", seed=0, options={"start_pose": _turned(base, degrees)})
                if base.expert_action() == MINUS_RZ:
                    break
            rollout.obs = base._observation()[None]
            run_cfg = replace(cfg, turn_round_deg=threshold)
            if mode == "agent":
                collect_step(rollout, np.random.default_rng(0), run_cfg, epsilon=1.0, policy=lambda obs: np.zeros(1, np.int64))
            else:
                collect_step(rollout, np.random.default_rng(0), run_cfg, expert=ExpertPolicy(threshold))
            j = int(np.flatnonzero(replay.has_transition[0])[0])
            stored[threshold, mode] = (int(replay.expert_actions[0, j]), int(replay.actions[0, j]))
    envs.close()
    assert stored[0.0, "agent"][0] == MINUS_RZ and stored[150.0, "agent"][0] == PLUS_RZ  # the label
    assert stored[0.0, "demo"] == (MINUS_RZ, MINUS_RZ) and stored[150.0, "demo"] == (PLUS_RZ, PLUS_RZ)  # label and move
