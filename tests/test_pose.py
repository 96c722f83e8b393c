import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sono_mj.exceptions import PoseError
from sono_mj.pose import UPRIGHT, ProbePose, orientation_error, position_error, rotation_about


def test_upright_axes_and_tilt():
    pose = ProbePose.upright([0.1, 0.2, 0.3], yaw=0.0)
    np.testing.assert_allclose(pose.z_axis, [0, 0, -1])
    np.testing.assert_allclose(pose.x_axis, [1, 0, 0])
    assert pose.tilt == pytest.approx(0.0)
    tilted = pose.compose(np.block([[rotation_about("x", np.deg2rad(20)), np.zeros((3, 1))], [np.zeros((1, 3)), 1]]))
    assert np.rad2deg(tilted.tilt) == pytest.approx(20.0)


def test_quaternion_round_trip_and_conventions():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        pose = ProbePose.from_quaternion([0, 0, 0], q)
        q_back = pose.quaternion
        assert min(np.linalg.norm(q_back - q), np.linalg.norm(q_back + q)) < 1e-9
        w, x, y, z = q_back
        np.testing.assert_allclose(pose.quaternion_xyzw(), [x, y, z, w])
        np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), pose.rotation, atol=1e-12)


def test_orientation_error_matches_paper_formula():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = ProbePose(np.zeros(3), Rotation.random(random_state=rng).as_matrix())
        b = ProbePose(np.ones(3), Rotation.random(random_state=rng).as_matrix())
        paper = 2 * np.arccos(min(1.0, abs(float(np.dot(a.quaternion, b.quaternion)))))
        assert orientation_error(a, b) == pytest.approx(paper, abs=1e-7)
        assert position_error(a, b) == pytest.approx(np.sqrt(3))


def test_invalid_poses_raise():
    with pytest.raises(PoseError, match="rotation"):
        ProbePose(np.zeros(3), np.eye(3) * 2)
    with pytest.raises(PoseError, match="position"):
        ProbePose([np.nan, 0, 0], np.eye(3))
    with pytest.raises(PoseError, match="4x4"):
        ProbePose.from_matrix(np.eye(3))
    with pytest.raises(PoseError, match="position_m"):
        ProbePose.from_dict({"quaternion_wxyz": [1, 0, 0, 0]})
    assert np.allclose(UPRIGHT @ UPRIGHT.T, np.eye(3))
