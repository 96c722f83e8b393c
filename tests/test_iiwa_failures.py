"""Reachability over the start region, and the documented failure rule of a move:
unreachable, joint-limit and unstable commands leave the probe at its last valid pose."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sono_mj.backends import make_backend
from sono_mj.backends.base import MOVE_STATUSES
from sono_mj.exceptions import ConfigurationError, PoseError, ReachabilityError
from sono_mj.pose import ProbePose
from sono_mj.robot.kinematics import JOINT_LIMITS, forward_kinematics
from sono_mj.robot.scene import SceneOptions
from sono_mj.surface import extract_surface
from sono_mj.task import apply_action
from sono_mj.volume import Volume
from tests.test_iiwa_kinematics import curved_back
from tests.test_iiwa_tracking import TOOL, check_move, load


@pytest.fixture(scope="module")
def back():
    volume = curved_back()
    surface = extract_surface(volume)
    backend = make_backend("iiwa")
    backend.load(volume, surface)
    yield volume, surface, backend
    backend.close()


def centre_pose(volume, surface, yaw=0.3) -> ProbePose:
    x, y = volume.lower[:2] + 0.5 * volume.size[:2]
    return ProbePose.upright(np.array([x, y, surface.height(x, y)]), yaw)


def assert_stayed(result, before: ProbePose, q_before: np.ndarray):
    assert result.status in MOVE_STATUSES and result.status != "ok"
    np.testing.assert_allclose(result.achieved.position, before.position, atol=1e-9)
    np.testing.assert_allclose(result.achieved.rotation, before.rotation, atol=1e-9)
    np.testing.assert_allclose(result.info["joint_positions"], q_before, atol=1e-9)
    assert result.info["robot_status"] == result.status


@pytest.mark.parametrize("name", ["curved-back", "plus"])
def test_start_region_is_reachable_at_all_yaws_and_30_deg_tilts(name):
    volume, surface = load(name)
    backend = make_backend("iiwa")
    backend.load(volume, surface)
    report = backend.reach_report
    assert report["ok"] and report["failed"] == 0
    skipped = report["tilts_skipped_near_joint7_stop"]
    assert report["poses"] == 9 * 8 + 4 * (9 * 8 - skipped)  # 3 x 3 positions x 8 yaws, 4 tilts each
    assert skipped <= 9 * 8 // 4  # the yaw band next to joint 7's stop only
    # and the scene is cached: loading the same volume again keeps the compiled model
    model = backend.model
    backend.load(volume, surface)
    assert backend.model is model
    backend.close()


def test_a_patient_too_large_to_reach_raises():
    shape = (60, 60, 4)
    data = np.full(shape, 100, dtype=np.uint8)
    volume = Volume(data, spacing=np.array([0.04, 0.04, 0.01]), origin=np.zeros(3), name="wide")  # 2.4 m x 2.4 m
    with pytest.raises(ReachabilityError, match="wide: the iiwa cannot reach"):
        make_backend("iiwa").load(volume, extract_surface(volume))


def test_unreachable_target_leaves_the_probe_in_place(back):
    volume, surface, backend = back
    start = centre_pose(volume, surface)
    backend.reset(start, np.random.default_rng(0))
    before = backend.move(start)
    far = start.with_position(start.position + np.array([1.5, 0.0, 0.0]))
    result = backend.move(far)
    assert result.status == "unreachable"
    assert_stayed(result, before.achieved, before.info["joint_positions"])
    check_move(backend, surface, start, backend.move(start))  # the robot goes on normally


def test_turning_past_the_joint_range_is_a_joint_limit(back):
    volume, surface, backend = back
    commanded = centre_pose(volume, surface)
    backend.reset(commanded, np.random.default_rng(1))
    statuses = []
    last = None
    for _ in range(90):  # keep turning about z_P by 5 deg: joint 7 spans 350 deg only
        new, _ = apply_action(commanded, 8, 5e-3, np.deg2rad(5.0), surface)
        result = backend.move(new)
        statuses.append(result.status)
        if result.status != "ok":
            assert_stayed(result, last.achieved, last.info["joint_positions"])
            break
        assert np.all(np.abs(result.info["joint_positions"]) <= JOINT_LIMITS + 1e-6)
        commanded, last = new, result
    assert statuses[-1] == "joint_limit", statuses
    assert len(statuses) > 20  # it got far before the limit
    back_cmd, _ = apply_action(commanded, 9, 5e-3, np.deg2rad(5.0), surface)
    check_move(backend, surface, back_cmd, backend.move(back_cmd))  # turning back works


def test_a_probe_pointing_up_is_not_executed(back):
    volume, surface, backend = back
    start = centre_pose(volume, surface)
    backend.reset(start, np.random.default_rng(2))
    before = backend.move(start)
    flipped = ProbePose(start.position, start.rotation @ np.diag([1.0, -1.0, -1.0]))
    result = backend.move(flipped)
    assert result.status in ("ik_not_converged", "joint_limit", "self_collision", "unreachable")
    assert not result.info["ik_converged"] or result.status == "self_collision"
    assert_stayed(result, before.achieved, before.info["joint_positions"])


def test_a_blown_up_simulation_is_unstable_and_restored(back):
    volume, surface, backend = back
    start = centre_pose(volume, surface)
    backend.reset(start, np.random.default_rng(3))
    before = backend.move(start)
    backend.data.qvel[:] = np.nan  # what an explosion leaves behind
    step, _ = apply_action(start, 0, 5e-3, np.deg2rad(5.0), surface)
    result = backend.move(step)
    assert result.status == "unstable"
    assert_stayed(result, before.achieved, before.info["joint_positions"])
    check_move(backend, surface, step, backend.move(step))


def test_diverging_gains_are_reported_unstable_not_raised():
    volume = curved_back()
    surface = extract_surface(volume)
    # a 20 ms step with a 1e6 N m/rad joint servo: explicit position gains diverge
    options = SceneOptions(timestep=0.02, k_joint=1e6)
    backend = make_backend("iiwa", scene_options=options, check_reachability=False)
    backend.load(volume, surface)
    result = backend.reset(centre_pose(volume, surface), np.random.default_rng(4))
    assert result.status == "unstable"
    assert isinstance(result.achieved, ProbePose) and np.all(np.isfinite(result.achieved.position))
    result = backend.move(centre_pose(volume, surface))
    assert result.status in MOVE_STATUSES
    backend.close()


def test_bad_calls_raise_clear_errors(back):
    volume, surface, backend = back
    with pytest.raises(PoseError, match="ProbePose"):
        backend.move(np.eye(4))
    with pytest.raises(ConfigurationError, match="load"):
        make_backend("iiwa").move(centre_pose(volume, surface))
    with pytest.raises(ConfigurationError, match="move_time"):
        make_backend("iiwa", move_time=0.0)


def test_a_pose_that_drives_the_wrist_into_the_patient_is_a_collision(back):
    volume, surface, backend = back
    start = centre_pose(volume, surface)
    backend.reset(start, np.random.default_rng(5))
    before = backend.move(start)
    q = backend.home + np.array([0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0])  # shoulder pitched down
    assert backend._collides(q)
    t = forward_kinematics(q, TOOL)
    deep = ProbePose(backend.base_pos + t[:3, 3], t[:3, :3])
    assert deep.position[2] < surface.height(*deep.position[:2]) - 0.02  # the face deep inside
    result = backend.move(deep)
    assert result.status == "self_collision", result.status
    assert_stayed(result, before.achieved, before.info["joint_positions"])
