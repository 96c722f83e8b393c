"""The arm without privileged knowledge: the backend never reads the goal; the start
configuration comes from the start pose alone (most joint-7 room both ways); a rotation
past joint 7's stop is executed by a reconfiguration (lift, wrist flip, back down)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sono_mj.backends.iiwa import IiwaBackend
from sono_mj.phantom import curved_back
from sono_mj.pose import ProbePose
from sono_mj.robot.kinematics import JOINT_LIMITS
from sono_mj.surface import extract_surface
from sono_mj.task import apply_action
from tests.test_iiwa_tracking import check_move


class GoalHidden:
    """A volume whose ``goal`` cannot be read: any access fails the test."""

    def __init__(self, volume) -> None:
        self._volume = volume

    def __getattr__(self, name):
        if name == "goal":
            raise AssertionError("the backend read the goal")
        return getattr(self._volume, name)


@pytest.fixture(scope="module")
def back():
    volume = curved_back()
    surface = extract_surface(volume)
    backend = IiwaBackend()
    backend.load(GoalHidden(volume), surface)  # the whole module runs without the goal
    yield volume, surface, backend
    backend.close()


def centre(volume, surface) -> np.ndarray:
    x, y = volume.lower[:2] + 0.5 * volume.size[:2]
    return np.array([x, y, surface.height(x, y)])


def room_deg(q: np.ndarray) -> float:
    """Joint 7's room both ways from the published range (+-175 deg), not the model's."""
    return float(np.rad2deg(JOINT_LIMITS[6] - abs(q[6])))


def test_the_backend_works_without_reading_the_goal(back):
    volume, surface, backend = back
    start = ProbePose.upright(centre(volume, surface), 0.5)
    assert backend.reset(start, np.random.default_rng(0)).ok
    pose = start
    for action in (0, 4, 8, 2):
        pose, _ = apply_action(pose, action, 5e-3, np.deg2rad(5.0), surface)
        check_move(backend, surface, pose, backend.move(pose))


def test_reset_takes_the_configuration_with_the_most_joint7_room(back):
    volume, surface, backend = back
    p = centre(volume, surface)
    rooms, plain_rooms = [], []
    for yaw in np.linspace(0.0, 2 * np.pi, 16, endpoint=False):
        start = ProbePose.upright(p, yaw)
        result = backend.reset(start, np.random.default_rng(0))
        check_move(backend, surface, start, result, moving=False)  # DH chain: q realises the start pose
        rooms.append(room_deg(result.info["joint_positions"]))
        # the plain solution from the home posture with joint 7 turned (no wrist flip)
        seed = backend._seed(start)
        plain = backend.ik.solve(backend._ik_target(start), seed, q_posture=seed, max_iters=300, dt=0.1)
        assert plain.converged
        plain_rooms.append(room_deg(plain.q))
    rooms, plain_rooms = np.array(rooms), np.array(plain_rooms)
    # one of the two wrist families keeps joint 7 within 90 deg of mid-range: the flip turns it by
    # half a turn, so the chosen configuration always has most of a half turn left both ways
    assert rooms.min() >= 75.0, np.round(rooms, 1)
    assert np.all(rooms >= plain_rooms - 1e-6)  # never less room than the plain solution
    assert np.sum(plain_rooms < 75.0) >= 2  # start headings where the plain solution is cramped ...
    assert np.all(rooms[plain_rooms < 75.0] > plain_rooms[plain_rooms < 75.0] + 30.0)  # ... and the flip helps


def test_turning_past_joint7_stop_reconfigures_the_arm(back):
    volume, surface, backend = back
    commanded = ProbePose.upright(centre(volume, surface), 0.3)
    assert backend.reset(commanded, np.random.default_rng(1)).ok
    reconfigured = []
    for step in range(60):  # 300 deg about z_P: more than joint 7 alone can turn from any start
        new, _ = apply_action(commanded, 8, 5e-3, np.deg2rad(5.0), surface)
        q_before = backend.ctrl.q
        result = backend.move(new)
        check_move(backend, surface, new, result)  # every move is executed, within the tolerances
        if result.info["reconfigured"]:
            plan = result.info["reconfiguration"]
            path = np.array(plan["path"])
            assert path.shape == (4, 7)
            np.testing.assert_allclose(path[0], q_before, atol=1e-12)
            np.testing.assert_allclose(path[-1], result.info["joint_positions"], atol=0.02)
            before, after = plan["joint7_room_deg"]
            assert before == pytest.approx(room_deg(q_before), abs=1e-3) and before < 45.0
            assert after >= before + np.rad2deg(0.5)
            assert plan["lift_mm"] in (30.0, 60.0, 100.0) and plan["time_s"] > 0.5
            reconfigured.append(step)
        assert result.info["reconfigurations"] == len(reconfigured)
        commanded = new
    assert len(reconfigured) >= 1
    # a reset starts the count again
    assert backend.reset(commanded, np.random.default_rng(2)).info["reconfigurations"] == 0


def test_without_reconfiguration_the_same_turn_is_refused():
    volume = curved_back()
    surface = extract_surface(volume)
    backend = IiwaBackend(reconfigure=False, check_reachability=False)
    backend.load(volume, surface)
    commanded = ProbePose.upright(centre(volume, surface), 0.3)
    backend.reset(commanded, np.random.default_rng(1))
    statuses = []
    for _ in range(60):
        commanded, _ = apply_action(commanded, 8, 5e-3, np.deg2rad(5.0), surface)
        result = backend.move(commanded)
        statuses.append(result.status)
        assert not result.info["reconfigured"]
        if not result.ok:
            break
    assert statuses[-1] == "joint_limit" and len(statuses) < 60
    backend.close()
