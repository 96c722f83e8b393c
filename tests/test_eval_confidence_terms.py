"""eval.confidence_terms: the per-action delta_c it predicts is the environment's own reward term."""

import numpy as np
import pytest

from eval.confidence_terms import action_confidence_changes, report, state_records, summarise
from eval.evaluate import make_env
from sono_mj.confidence import ConfidenceMapSolver
from sono_mj.phantom import phantom_volumes


@pytest.fixture(scope="module")
def volumes():
    return phantom_volumes(1, voxel_mm=1.0)


def test_predicted_delta_c_is_the_rewards_term(volumes):
    env = make_env("intra", "none", volumes=volumes, voxel_mm=1.0, confidence=True, image_shape=(48, 48), frame_stack=1)
    solver = ConfidenceMapSolver()
    env.reset(seed=3, options={"volume_index": 0})
    for _ in range(3):  # a few expert moves in, off the start
        env.step(env.unwrapped.expert_action())
    predicted = action_confidence_changes(env.unwrapped, solver)
    assert np.abs(predicted).max() > 1e-4  # the moves change the image
    realised = []
    for action in range(10):
        env.reset(seed=3, options={"volume_index": 0})
        for _ in range(3):
            env.step(env.unwrapped.expert_action())
        _, _, _, _, info = env.step(action)
        realised.append(info["delta_c"])
    np.testing.assert_allclose(predicted, realised, atol=1e-9)
    env.close()


def test_summaries_count_flips_and_split_near_the_goal():
    states = [dict(d_mm=1.0, theta_deg=1.0, best_score=0.2, mean_abs_delta_c=0.01, delta_c_expert=0.0, flip=1.0),
              dict(d_mm=20.0, theta_deg=1.0, best_score=1.0, mean_abs_delta_c=0.03, delta_c_expert=0.02, flip=0.0),
              dict(d_mm=2.0, theta_deg=9.0, best_score=0.6, mean_abs_delta_c=0.02, delta_c_expert=-0.01, flip=0.0)]
    result = report(states, [dict(c_start=0.5, c_goal=0.6), dict(c_start=0.7, c_goal=0.6)])
    assert result["all"]["flip_fraction"] == pytest.approx(1 / 3)
    assert result["near_goal"]["states"] == 1 and result["near_goal"]["flip_fraction"] == 1.0
    assert result["far"]["states"] == 2 and result["far"]["mean_best_score"] == pytest.approx(0.8)
    assert result["c_goal"] == pytest.approx(0.6) and result["goal_darker_than_start"] == 0.5
    assert summarise([]) == {"states": 0}


def test_expert_episodes_end_near_the_goal(volumes):
    states, episodes = state_records(volumes=volumes, image_shape=(32, 32), max_volumes=1, progress=False)
    assert len(episodes) == 3 and states
    assert states[-1]["d_mm"] < 5.0  # the expert converges: the last states are near the goal
    assert all(0.0 <= s["flip"] <= 1.0 for s in states)
