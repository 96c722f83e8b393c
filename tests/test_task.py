"""The paper's task rules (Sec. III-A), checked against independent computations."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sono_mj.pose import ProbePose, orientation_error
from sono_mj.surface import extract_surface
from sono_mj.task import NUM_ACTIONS, NavigationTask, TaskConfig, apply_action, count_close_pairs


@pytest.fixture(scope="module")
def surface(phantom):
    return extract_surface(phantom)


def random_pose(rng, surface, max_tilt_deg=25.0):
    x, y = rng.uniform(0.04, 0.08), rng.uniform(0.05, 0.11)
    tilt_axis = rng.normal(size=2)
    tilt = Rotation.from_rotvec(np.deg2rad(rng.uniform(0, max_tilt_deg)) * np.r_[tilt_axis / np.linalg.norm(tilt_axis), 0])
    base = ProbePose.upright([x, y, surface.height(x, y)], rng.uniform(0, 2 * np.pi))
    return ProbePose(base.position, tilt.as_matrix() @ base.rotation)


@pytest.mark.parametrize("level", [5, 4, 3, 2, 1])
def test_every_action_moves_as_the_paper_says(surface, level):
    rng = np.random.default_rng(level)
    d, theta = level * 1e-3, np.deg2rad(level)
    for _ in range(4):
        pose = random_pose(rng, surface)
        for action in range(NUM_ACTIONS):
            new, tilt_violated = apply_action(pose, action, d, theta, surface)
            sign = 1 if action % 2 == 0 else -1
            if action < 4:
                axis = pose.rotation[:, 0 if action < 2 else 1]
                direction = axis[:2] / np.linalg.norm(axis[:2])
                np.testing.assert_allclose(new.position[:2], pose.position[:2] + sign * d * direction, atol=1e-12)
                assert np.linalg.norm(new.position[:2] - pose.position[:2]) == pytest.approx(d, abs=1e-12)
                np.testing.assert_allclose(new.rotation, pose.rotation, atol=1e-12)
            else:
                axis = np.eye(3)[(action - 4) // 2]
                expected = pose.rotation @ Rotation.from_rotvec(sign * theta * axis).as_matrix()
                if np.degrees(np.arccos(-expected[2, 2])) > 30:
                    assert tilt_violated
                    np.testing.assert_allclose(new.rotation, pose.rotation)
                else:
                    assert not tilt_violated
                    np.testing.assert_allclose(new.rotation, expected, atol=1e-12)
                    assert orientation_error(pose, new) == pytest.approx(theta, abs=1e-9)
                np.testing.assert_allclose(new.position[:2], pose.position[:2], atol=1e-15)
            assert new.position[2] == pytest.approx(surface.height(new.position[0], new.position[1]), abs=1e-12)


def test_tilt_limit_keeps_orientation_and_penalises(surface):
    base = ProbePose.upright([0.06, 0.08, surface.height(0.06, 0.08)])
    tilted = ProbePose(base.position, base.rotation @ Rotation.from_euler("x", 28, degrees=True).as_matrix())
    task = NavigationTask(surface, base)
    task.reset(tilted, tilted)
    prop = task.propose(4)  # +rx by 5 deg -> 33 deg
    assert prop.tilt_violated
    np.testing.assert_allclose(prop.commanded.rotation, tilted.rotation)
    out = task.complete(prop, prop.commanded, True, 1.0)
    assert out.event == "tilt_limit" and out.reward == -0.5 and not out.terminated
    assert not task.propose(5).tilt_violated  # -rx back towards upright is allowed


def test_reward_is_normalised_pose_improvement(surface, phantom):
    goal = phantom.goal
    task = NavigationTask(surface, goal)
    start = ProbePose.upright(goal.position + [0.02, 0.0, 0.0], yaw=np.pi)
    start = start.with_position([start.position[0], start.position[1], surface.height(*start.position[:2])])
    task.reset(start, start)
    prop = task.propose(1)  # -x' : with yaw pi, x_P = -x_W, so -x' moves +x (away)
    d0, t0 = task.errors(start)
    d1, t1 = task.errors(prop.commanded)
    out = task.complete(prop, prop.commanded, True, 1.0)
    assert out.reward == pytest.approx(np.clip((d0 - d1) / 5e-3, -1, 1) + np.clip((t0 - t1) / np.deg2rad(5), -1, 1))
    assert out.reward < 0 and out.event == "move"
    out = task.complete(task.propose(0), task.propose(0).commanded, True, 1.0, delta_c=0.05)
    assert out.delta_c == 0.05 and out.reward == pytest.approx(out.delta_d + out.delta_theta + 0.05)


def test_out_of_patient_and_goal(surface, phantom):
    goal = phantom.goal
    task = NavigationTask(surface, goal)
    task.reset(goal, goal)
    out = task.complete(task.propose(0), goal, True, 0.29)
    assert (out.reward, out.terminated, out.event) == (-1.0, True, "out_of_patient")
    task.reset(goal, goal)
    out = task.complete(task.propose(8), goal, True, 1.0)  # achieved within 1 mm / 1 deg
    assert (out.reward, out.terminated, out.event) == (10.0, True, "goal")
    test_task = NavigationTask(surface, goal, TaskConfig(mode="test"))
    test_task.reset(goal, goal)
    out = test_task.complete(test_task.propose(8), goal, True, 1.0)
    assert not out.terminated and out.event == "move"


def test_convergence_reduces_step_and_zero_ends(surface, phantom):
    start = ProbePose.upright([0.05, 0.07, surface.height(0.05, 0.07)])
    task = NavigationTask(surface, phantom.goal, TaskConfig(mode="test"))
    task.reset(start, start)
    levels, events = [], []
    for step in range(40):
        prop = task.propose(step % 2)  # +x', -x', +x', ... : A, B, A, B, ...
        out = task.complete(prop, prop.commanded, True, 1.0)
        levels.append(task.level)
        events.append(out.event)
        if out.terminated:
            break
    # Buffer A,B,A,B,A holds 4 close pairs (>= 3) after the 4th step: 5 -> 4, and so on.
    assert levels[:4] == [5, 5, 5, 4]
    assert levels[-1] == 0 and out.terminated and events[-1] == "step_size_zero"
    assert len(levels) == 4 * 5


def test_max_steps_truncates(surface, phantom):
    start = ProbePose.upright([0.05, 0.07, surface.height(0.05, 0.07)])
    task = NavigationTask(surface, phantom.goal, TaskConfig(max_steps=3))
    task.reset(start, start)
    for _ in range(3):
        p = task.propose(2)
        out = task.complete(p, p.commanded, True, 1.0)
    assert out.truncated and not out.terminated and out.event == "max_steps"


def test_count_close_pairs_is_sign_invariant():
    a = ProbePose.upright([0.0, 0.0, 0.0])
    assert count_close_pairs([a, a, a], 0.01) == 3
    b = ProbePose.upright([0.0, 0.0, 1e-5])  # 0.01 mm apart: not the same pose
    assert count_close_pairs([a, b], 0.01) == 0
