"""Reachability over the start region, and the documented failure rule of a move:
unreachable, joint-limit, collision, joint-speed, torque and unstable commands leave the
probe at its last valid pose; the motion checks run at every physics step and stop the
move at the step that fails."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sono_mj.backends import make_backend
from sono_mj.backends.base import MOVE_STATUSES
from sono_mj.exceptions import ConfigurationError, PoseError, ReachabilityError
from sono_mj.pose import ProbePose
from sono_mj.robot.kinematics import JOINT_LIMITS, JOINT_SPEEDS, forward_kinematics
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


def test_turning_past_the_joint_range_is_a_joint_limit():
    """Without reconfiguration (tests/test_iiwa_wrist.py has the reconfiguring arm)."""
    volume = curved_back()
    surface = extract_surface(volume)
    backend = make_backend("iiwa", reconfigure=False, check_reachability=False)
    backend.load(volume, surface)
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
    backend.close()


def test_a_probe_pointing_up_is_not_executed(back):
    volume, surface, backend = back
    start = centre_pose(volume, surface)
    backend.reset(start, np.random.default_rng(2))
    before = backend.move(start)
    flipped = ProbePose(start.position, start.rotation @ np.diag([1.0, -1.0, -1.0]))
    result = backend.move(flipped)
    # the wrist centre is within reach (0.66 m < d3 + d5), but the IK runs into the joint
    # ranges trying to turn the probe over, and no wrist-flipped configuration reaches it either
    wrist = flipped.position - 0.286 * flipped.z_axis
    assert np.linalg.norm(wrist - backend.shoulder) < 0.8 - 1e-3
    assert result.status == "joint_limit"
    assert not result.info["ik_converged"]
    assert result.info["reconfiguration"]["planned"] is False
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


def test_a_servo_the_motors_cannot_deliver_is_a_torque_limit_not_an_exception():
    volume = curved_back()
    surface = extract_surface(volume)
    # a 20 ms step with a 1e6 N m/rad joint servo: the servo asks for more than the motors
    # have (it would diverge); the saturated torque is caught at the step it happens
    options = SceneOptions(timestep=0.02, k_joint=1e6)
    backend = make_backend("iiwa", scene_options=options, check_reachability=False)
    backend.load(volume, surface)
    result = backend.reset(centre_pose(volume, surface), np.random.default_rng(4))
    assert result.status == "torque_limit"
    assert result.info["failure"]["step"] < 10 and "saturates" in result.info["failure"]["detail"]
    assert isinstance(result.achieved, ProbePose) and np.all(np.isfinite(result.achieved.position))
    result = backend.move(centre_pose(volume, surface))  # no valid state yet: the move is a reset
    assert result.status == "torque_limit"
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
    assert result.status == "collision", result.status  # an arm link in the patient, not link on link
    assert_stayed(result, before.achieved, before.info["joint_positions"])


def first_step(flags: np.ndarray) -> int:
    hits = np.flatnonzero(flags)
    assert hits.size, "the recorded motion never crosses the limit"
    return int(hits[0])


def test_an_obstacle_on_the_path_stops_the_move_at_the_step_it_is_hit():
    """A box on the bed beside the path of link 7's housing, clear of it at both ends of a
    30 mm slide: the IK solution and the start are collision-free, the motion is not."""
    volume = curved_back()
    surface = extract_surface(volume)
    start = centre_pose(volume, surface)
    free = make_backend("iiwa", check_reachability=False)
    free.load(volume, surface)
    free.reset(start, np.random.default_rng(0))
    command, _ = apply_action(start, 0, 0.03, 0.0, surface)
    free.start_recording()
    assert free.move(command).ok
    path = free.recorded()["qpos"]
    model, data = free.model, mujoco.MjData(free.model)
    link7 = model.geom("link7_geom").id
    data.qpos[:] = path[len(path) // 2]
    mujoco.mj_kinematics(model, data)
    axis = data.xmat[model.body("link7").id].reshape(3, 3)[:, 2]  # joint 7's axis
    side = np.cross(axis, command.position - start.position)
    side /= np.linalg.norm(side)
    # the collision polytope's outermost vertex towards that side, at mid-path
    mesh = int(model.geom_dataid[link7])
    verts = model.mesh_vert[model.mesh_vertadr[mesh] : model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
    world = data.geom_xpos[link7] + verts @ data.geom_xmat[link7].reshape(3, 3).T
    outer = world[np.argmax(world @ side)]
    half = 1.5e-3  # a 3 mm cube overlapping the housing's side by 1 mm at mid-path
    centre = outer + (half - 1e-3) * side
    free.close()

    backend = make_backend("iiwa", check_reachability=False,
                           scene_options=SceneOptions(obstacles=((tuple(centre), (half, half, half)),)))
    backend.load(volume, surface)
    before = backend.reset(start, np.random.default_rng(0))
    assert before.ok
    backend.start_recording()
    result = backend.move(command)
    assert result.status == "collision"
    failure = result.info["failure"]
    assert failure["detail"] == "link7_geom touches obstacle0"
    # independent: collide every recorded state in a fresh MjData; the move stopped at the first contact
    model, data = backend.model, mujoco.MjData(backend.model)
    obstacle = model.geom("obstacle0").id
    recorded = backend.recorded()["qpos"]
    hits = []
    for q in recorded:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        hits.append(any(obstacle in tuple(pair) for pair in data.contact.geom[: data.ncon]))
    assert failure["step"] == first_step(np.array(hits)) == len(recorded) - 1
    assert 0 < failure["step"] < len(path) - 1  # mid-path, not at either end
    assert_stayed(result, before.achieved, before.info["joint_positions"])
    backend.close()


@pytest.mark.parametrize("fraction", [0.9, 1.1])
def test_a_reduced_speed_limit_stops_the_move_at_the_step_it_is_passed(fraction):
    """Speed limits at 0.9 (1.1) of the peak joint speeds a 5 deg turn about z_P reaches:
    the move fails with "joint_speed" at the first step beyond a limit (is executed)."""
    volume = curved_back()
    surface = extract_surface(volume)
    start = centre_pose(volume, surface)
    command, _ = apply_action(start, 8, 5e-3, np.deg2rad(5.0), surface)
    runs = []
    for limits in (None, "reduced"):
        if limits == "reduced":
            limits = fraction * np.abs(runs[0]["qvel_next"]).max(axis=0)
            assert np.all(limits < JOINT_SPEEDS)  # stricter than the published speeds
        backend = make_backend("iiwa", check_reachability=False, joint_speed_limits=limits)
        backend.load(volume, surface)
        before = backend.reset(start, np.random.default_rng(0))
        backend.start_recording()
        result = backend.move(command)
        runs.append(backend.recorded())
        backend.close()
    if fraction > 1.0:
        assert result.ok
        return
    assert result.status == "joint_speed"
    crossing = first_step((np.abs(runs[0]["qvel_next"]) > limits).any(axis=1))
    assert result.info["failure"]["step"] == crossing == len(runs[1]["qvel_next"]) - 1
    joint = int(np.argmax(np.abs(runs[0]["qvel_next"][crossing]) / limits))
    assert result.info["failure"]["detail"].startswith(f"joint{joint + 1} at ")
    assert_stayed(result, before.achieved, before.info["joint_positions"])
