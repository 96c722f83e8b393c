import numpy as np
import pytest

from sono_mj.exceptions import ImagingError
from sono_mj.imaging import ConvexProbe, LinearProbe, pixel_positions, sample_image, sample_plane
from sono_mj.pose import ProbePose, rotation_about
from tests.conftest import linear_volume

COEFFS, OFFSET = np.array([1000.0, 500.0, 2000.0]), 20.0


def truth(points):
    return OFFSET + points @ COEFFS


def inside(vol, points, margin=0.0):
    idx = vol.index_from_world(points)
    return np.all((idx >= margin) & (idx <= np.array(vol.shape) - 1 - margin), axis=-1)


POSES = [
    ProbePose.upright([0.03, 0.005, 0.03], yaw=0.0),
    ProbePose.upright([0.03, 0.005, 0.03], yaw=0.7),
    ProbePose([0.028, 0.004, 0.032], ProbePose.upright([0, 0, 0], 1.1).rotation @ rotation_about("x", np.deg2rad(25)) @ rotation_about("y", np.deg2rad(-15))),
]


@pytest.mark.parametrize("probe", [LinearProbe(width=0.02, depth=0.02, shape=(40, 30)), ConvexProbe(radius=0.01, angle=np.deg2rad(60), depth=0.015, shape=(30, 40))])
@pytest.mark.parametrize("pose", POSES)
def test_sampling_equals_analytic_volume(probe, pose):
    vol = linear_volume()
    image = sample_plane(vol, pose, probe)
    points = pixel_positions(pose, probe)
    ok = inside(vol, points)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(image[ok], truth(points[ok]), rtol=1e-5, atol=1e-3)


def test_pixels_lie_in_the_image_plane_at_the_documented_places():
    pose = POSES[2]
    lin = LinearProbe(width=0.04, depth=0.05, shape=(10, 8))
    pts = pixel_positions(pose, lin) - pose.position
    np.testing.assert_allclose(pts @ pose.x_axis, 0, atol=1e-15)  # image plane = y_P z_P
    np.testing.assert_allclose(pts[:, :, :] @ pose.z_axis, ((np.arange(10) + 0.5) / 10 * 0.05)[:, None] * np.ones(8), atol=1e-15)
    np.testing.assert_allclose(pts[0] @ pose.y_axis, ((np.arange(8) + 0.5) / 8 - 0.5) * 0.04, atol=1e-15)
    cvx = ConvexProbe(radius=0.05, angle=np.deg2rad(70), depth=0.09, shape=(20, 16))
    apex = pose.position - 0.05 * pose.z_axis
    dist = np.linalg.norm(pixel_positions(pose, cvx) - apex, axis=-1)
    np.testing.assert_allclose(dist, (0.05 + (np.arange(20) + 0.5) / 20 * 0.09)[:, None] * np.ones(16), atol=1e-12)


def test_zero_outside_volume_and_uint8():
    vol = linear_volume()
    far = ProbePose.upright([1.0, 1.0, 1.0])
    assert np.all(sample_plane(vol, far) == 0)
    img = sample_image(vol, POSES[0], LinearProbe(width=0.02, depth=0.02, shape=(20, 20)))
    assert img.dtype == np.uint8 and img.shape == (20, 20)


def test_default_geometry_is_the_papers_image():
    assert LinearProbe().shape == (150, 150)
    with pytest.raises(ImagingError, match="shape"):
        LinearProbe(shape=(1, 150))
    with pytest.raises(ImagingError, match="angle"):
        ConvexProbe(angle=4.0)
