"""Convex-probe scan conversion against analytic images, and the recording it makes possible."""

from __future__ import annotations

import numpy as np
import pytest

from sono_mj.acquire import SweepPlan, acquire, compare, image_to_probe_mm, make_robot, write_acquisition
from sono_mj.exceptions import ImagingError
from sono_mj.imaging import ConvexProbe, LinearProbe, sample_plane
from sono_mj.plus import ReconstructionConfig, read_device_set, read_sequence
from sono_mj.pose import ProbePose
from sono_mj.reconstruct import fan_mask, reconstruct
from sono_mj.scan_conversion import ScanConversion
from sono_mj.volume import Volume

PROBE = ConvexProbe(shape=(90, 70))  # C5-1B class: R 50 mm, 70 deg, 90 mm deep; 1 mm depth step, 1 deg beams


def test_bilinear_beam_image_converts_exactly():
    """B = 7 + 900 s + 40 phi is bilinear in (s, phi): the conversion is exact at every pixel
    whose beam-space position lies between sample centres (the rest are within half a sample of the fan's edge)."""
    conv = ScanConversion(PROBE)
    h, w = PROBE.shape
    s = (np.arange(h) + 0.5) / h * PROBE.depth
    phi = ((np.arange(w) + 0.5) / w - 0.5) * PROBE.angle
    beam = 7.0 + 900.0 * s[:, None] + 40.0 * phi[None, :]
    out = conv.convert(beam)
    y, z = conv.plane_points[..., 0], conv.plane_points[..., 1] + PROBE.radius
    s_px, phi_px = np.hypot(y, z) - PROBE.radius, np.arctan2(y, z)
    interior = (s_px >= s[0]) & (s_px <= s[-1]) & (np.abs(phi_px) <= phi[-1])
    assert interior.sum() > 0.8 * conv.inside.sum() and not (interior & ~conv.inside).any()
    np.testing.assert_allclose(out[interior], (7.0 + 900.0 * s_px + 40.0 * phi_px)[interior], rtol=0, atol=1e-4)
    assert (out[~conv.inside] == 0).all()
    # the fan, analytically: inside iff |phi| <= 35 deg and 0 <= s <= 90 mm
    np.testing.assert_array_equal(conv.inside, (np.abs(phi_px) <= PROBE.angle / 2) & (s_px >= 0) & (s_px <= PROBE.depth))


def test_geometry_of_the_cartesian_image():
    conv = ScanConversion(PROBE)
    assert conv.pixel == pytest.approx(1e-3)
    # width 2 (R + D) sin 35 deg = 160.6 mm -> 161 px; height D - (R cos 35 - R) = 99.04 mm -> 100 px
    assert conv.shape == (100, 161)
    matrix = image_to_probe_mm(conv)
    for row, col in [(0, 0), (99, 160), (40, 17)]:
        np.testing.assert_allclose(matrix @ [col, row, 0, 1], [0.0, *(conv.plane_points[row, col] * 1e3), 1.0], atol=1e-9)
    np.testing.assert_allclose(image_to_probe_mm(LinearProbe(shape=(4, 8), width=0.08, depth=0.04)),
                               [[0, 0, 1, 0], [10, 0, 0, -35], [0, 10, 0, 5], [0, 0, 0, 1]], atol=1e-9)
    with pytest.raises(ImagingError, match="no affine ImageToProbe"):
        image_to_probe_mm(PROBE)
    with pytest.raises(ImagingError, match="needs a ConvexProbe"):
        ScanConversion(LinearProbe())
    with pytest.raises(ImagingError, match="probe's shape"):
        conv.convert(np.zeros((3, 3)))


def test_plus_fan_attributes_clip_the_same_pixels():
    conv = ScanConversion(PROBE)
    fan = conv.plus_fan()
    config = ReconstructionConfig(
        (1.0,) * 3,
        fan_angles_deg=tuple(float(v) for v in fan["FanAnglesDeg"].split()),
        fan_origin=tuple(float(v) for v in fan["FanOriginPixel"].split()),
        fan_radii=(float(fan["FanRadiusStartPixel"]), float(fan["FanRadiusStopPixel"])),
    )
    np.testing.assert_array_equal(fan_mask(config, conv.shape).astype(bool), conv.inside)


def test_converted_volume_image_matches_direct_cartesian_sampling():
    """A volume linear in the world: scan-converting the beam-space image = sampling the Cartesian pixels directly."""
    xs = (np.arange(101) - 50) * 2e-3  # 2 mm voxels: trilinear sampling of a linear field is exact anyway
    gx, gy, gz = np.meshgrid(xs, xs, xs, indexing="ij")
    volume = Volume(100.0 + 300.0 * gx + 200.0 * gy - 400.0 * gz, np.full(3, 2e-3), origin=np.full(3, -0.1))
    pose = ProbePose(np.array([0.004, -0.003, 0.06]), np.diag([1.0, -1.0, -1.0]))  # looking down -z
    conv = ScanConversion(PROBE)
    direct = sample_plane(volume, pose, conv)  # the Cartesian image is itself a probe geometry
    converted = conv.convert(sample_plane(volume, pose, PROBE))
    y, z = conv.plane_points[..., 0], conv.plane_points[..., 1] + PROBE.radius
    s_px, phi_px = np.hypot(y, z) - PROBE.radius, np.abs(np.arctan2(y, z))
    interior = (s_px >= 0.5e-3) & (s_px <= PROBE.depth - 0.5e-3) & (phi_px <= PROBE.angle / 2 - PROBE.angle / 140)
    np.testing.assert_allclose(converted[interior], direct[interior], atol=0.02)  # bilinear in (s, phi) of a linear field


def test_convex_sweep_records_and_reconstructs(phantom, tmp_path):
    probe = ConvexProbe(shape=(60, 48), depth=0.06)
    acq = acquire(phantom, make_robot("none"), SweepPlan(passes=1, margin_mm=70.0, speed_mm_s=20.0), probe=probe)
    assert isinstance(acq.probe, ScanConversion) and acq.images.shape[1:] == acq.probe.shape
    seq, config = write_acquisition(acq, tmp_path, spacing_mm=1.0, grid=phantom)
    device_set = read_device_set(config)
    assert device_set.reconstruction.fan_angles_deg == pytest.approx((-35.0, 35.0))
    rec = reconstruct(read_sequence(seq), device_set, method="plus")
    agreement = compare(rec.to_volume("+z"), phantom, bone_gray=200.0)
    assert agreement["ncc"] >= 0.9  # 48 beams over 70 deg: ~2.8 mm apart at depth, coarser than the 1 mm texture
