"""Reconstruction: known planes through known volumes, PLUS's own result, the CLI, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.ndimage import map_coordinates

from sono_mj import load_volume
from sono_mj.exceptions import SequenceError
from sono_mj.plus import DeviceSet, ReconstructionConfig, StickFilling, TrackedSequence, read_device_set, read_sequence, write_sequence
from sono_mj.reconstruct import STICKS, _fill_sticks, fan_mask, fill_sticks, main, reconstruct

DATA = Path(__file__).resolve().parents[1] / "data" / "plus_spine_phantom"
RECORDING = DATA / "SpinePhantomFreehand.igs.mha"
DEVICE_SET = DATA / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"
PLUS_VOLUME = DATA / "SpinePhantomFreehandReconstructed.mha"

PIXEL_MM = 0.2
#: image (col, row, 0) -> probe (x lateral, y across the plane, z depth), mm
IMAGE_TO_PROBE = np.array([[PIXEL_MM, 0, 0, -4.0], [0, 0, 1.0, 0], [0, PIXEL_MM, 0, 0], [0, 0, 0, 1]])
REFERENCE_TO_TRACKER = np.array([[0, -1.0, 0, 30], [1.0, 0, 0, -20], [0, 0, 1.0, 5], [0, 0, 0, 1]])


def linear_truth(points: np.ndarray) -> np.ndarray:
    """Gray = 40 + 2 x + 1.5 y + 3 z (reference mm): every weighted mean of a symmetric sample is exact."""
    return 40.0 + 2.0 * points[..., 0] + 1.5 * points[..., 1] + 3.0 * points[..., 2]


def sweep(n_frames: int, step_mm: float, rows: int, cols: int, tilt_deg: float = 0.0) -> np.ndarray:
    """ProbeToTracker of a sweep along the reference y axis, the probe tilted about its x axis."""
    mats = []
    t = np.deg2rad(tilt_deg)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    for n in range(n_frames):
        probe_to_reference = np.eye(4)
        probe_to_reference[:3, :3] = tilt
        probe_to_reference[:3, 3] = [0.0, n * step_mm, 0.0]
        mats.append(REFERENCE_TO_TRACKER @ probe_to_reference)
    return np.array(mats)


def pixel_positions(probe_to_tracker: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Reference-frame positions (rows, cols, 3) of a frame's pixels, computed here independently."""
    j, i = np.mgrid[0:rows, 0:cols]
    pix = np.stack([i, j, np.zeros_like(i), np.ones_like(i)], axis=-1).astype(float)
    image_to_reference = np.linalg.inv(REFERENCE_TO_TRACKER) @ probe_to_tracker @ IMAGE_TO_PROBE
    return (pix @ image_to_reference.T)[..., :3]


def make_sequence(images: np.ndarray, probe_to_tracker: np.ndarray) -> TrackedSequence:
    n = len(images)
    transforms = {"ProbeToTracker": probe_to_tracker, "ReferenceToTracker": np.tile(REFERENCE_TO_TRACKER, (n, 1, 1))}
    valid = {k: np.ones(n, dtype=bool) for k in transforms}
    return TrackedSequence("synthetic", images, transforms, valid, np.arange(n, dtype=float), np.ones(n, dtype=bool))


def device_set(spacing: float = 1.0, interpolation: str = "linear", fill: bool = False) -> DeviceSet:
    config = ReconstructionConfig((spacing,) * 3, interpolation=interpolation, hole_filling=(StickFilling(),) if fill else ())
    return DeviceSet("synthetic.xml", {"ImageToProbe": IMAGE_TO_PROBE}, config)


def linear_sequence(n_frames=26, rows=31, cols=41) -> TrackedSequence:
    mats = sweep(n_frames, PIXEL_MM, rows, cols)
    images = np.array([linear_truth(pixel_positions(m, rows, cols)) for m in mats])
    return make_sequence(images, mats)


def voxel_centres(rec) -> np.ndarray:
    idx = np.stack(np.indices(rec.data.shape), axis=-1).astype(float)
    return rec.grid.origin + idx * rec.grid.spacing


@pytest.mark.parametrize("method, interpolation", [("plus", "linear"), ("plus", "nearest"), ("sdw", "linear")])
def test_planes_through_a_linear_volume_reconstruct_it_exactly(method, interpolation):
    """Pixels on a 0.2 mm lattice through 1 mm voxels: every interior voxel's sample is symmetric."""
    # sdw radius 0.9 mm: no lattice point at exactly that distance (0.04 (a^2 + b^2 + c^2) != 0.81)
    rec = reconstruct(linear_sequence(), device_set(1.0, interpolation), method=method, radius_mm=0.9)
    assert rec.grid.shape == (9, 6, 7)  # 8 x 5 x 6 mm of planes
    np.testing.assert_allclose(rec.grid.origin, [-4.0, 0.0, 0.0], atol=1e-9)
    interior = (slice(1, -1),) * 3
    np.testing.assert_allclose(rec.data[interior], linear_truth(voxel_centres(rec))[interior], atol=1e-3)  # float32 sums


def blob_volume(shape=(40, 46, 34), seed=3) -> np.ndarray:
    """Smooth random gray values on a 0.5 mm grid (the ground truth, index = reference mm / 0.5)."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    vol = gaussian_filter(rng.normal(size=shape), 2.5)
    return 20 + 200 * (vol - vol.min()) / (vol.max() - vol.min())


@pytest.mark.parametrize("method", ["plus", "sdw"])
def test_tilted_planes_through_a_known_volume_reconstruct_it(tmp_path, method):
    """Oblique frames sampled (trilinearly) from a known volume, through the files, back to it."""
    truth = blob_volume()
    rows, cols, n = 60, 40, 40
    mats = sweep(n, 0.3, rows, cols, tilt_deg=20.0)
    offset = np.array([5.0, 6.0, 2.0])  # truth index 0 at reference (-5, -6, -2) mm
    images = np.array([map_coordinates(truth, ((pixel_positions(m, rows, cols) + offset) / 0.5).transpose(2, 0, 1), order=1) for m in mats])
    frames = np.clip(np.rint(images), 0, 255).astype(np.uint8)
    seq_path = write_sequence(tmp_path / "s.igs.mha", frames, {"ProbeToTracker": mats, "ReferenceToTracker": np.tile(REFERENCE_TO_TRACKER, (n, 1, 1))})
    matrix = " ".join(f"{v:.9g}" for v in IMAGE_TO_PROBE.reshape(-1))
    (tmp_path / "d.xml").write_text(
        f'<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Probe" Matrix="{matrix}"/></CoordinateDefinitions>'
        '<VolumeReconstruction OutputSpacing="0.5 0.5 0.5" Interpolation="LINEAR" CompoundingMode="MEAN" FillHoles="ON">'
        '<HoleFilling><HoleFillingElement Type="STICK" StickLengthLimit="9" NumberOfSticksToUse="1"/></HoleFilling>'
        "</VolumeReconstruction></PlusConfiguration>"
    )
    rec = reconstruct(read_sequence(seq_path), read_device_set(tmp_path / "d.xml"), method=method)
    filled = rec.weight > (1.0 if method == "plus" else 0.0)
    assert filled.mean() > 0.75

    def mean_error(shift_mm: float) -> float:
        where = (voxel_centres(rec) + offset + [0.0, shift_mm, 0.0]) / 0.5
        expected = map_coordinates(truth, where.transpose(3, 0, 1, 2), order=1)
        return float(np.abs(rec.data[filled] - expected[filled]).mean())

    # gray range 20-220; the splat (plus) and the 1 mm radius (sdw) smooth a little,
    # yet the volume sits closer to the truth than to the truth moved by half a voxel
    assert mean_error(0.0) < {"plus": 1.0, "sdw": 2.1}[method]
    assert mean_error(0.0) < 0.85 * mean_error(0.25)


def test_invalid_frames_are_skipped_and_counted():
    good = linear_sequence()
    broken = linear_sequence()
    broken.images[[3, 7]] = 255.0  # garbage that must not reach the volume
    broken.transforms["ProbeToTracker"][3, :3, 3] += 50.0
    broken.transform_valid["ProbeToTracker"][3] = False
    broken.image_valid[7] = False
    keep = np.setdiff1d(np.arange(good.n_frames), [3, 7])
    expected = make_sequence(good.images[keep], good.transforms["ProbeToTracker"][keep])
    rec = reconstruct(broken, device_set())
    ref = reconstruct(expected, device_set())
    assert rec.stats["frames_used"] == good.n_frames - 2 and rec.stats["frames_skipped"] == 2
    assert rec.stats["frames_skipped_image_status"] == 1
    np.testing.assert_array_equal(rec.data, ref.data)


def test_nearest_matches_a_numpy_reference():
    rng = np.random.default_rng(5)
    seq = linear_sequence()
    mats = seq.transforms["ProbeToTracker"].copy()
    mats[:, :3, 3] += rng.normal(scale=0.3, size=(len(mats), 3))  # off the lattice
    seq = make_sequence(rng.integers(0, 255, size=seq.images.shape).astype(np.uint8), mats)
    rec = reconstruct(seq, device_set(0.7, "nearest"))
    vsum = np.zeros(rec.data.size)
    count = np.zeros(rec.data.size)
    for image, m in zip(seq.images, mats):
        idx = np.floor((pixel_positions(m, *seq.frame_shape) - rec.grid.origin) / rec.grid.spacing + 0.5).astype(int).reshape(-1, 3)
        inside = np.all((idx >= 0) & (idx < rec.data.shape), axis=1)
        flat = np.ravel_multi_index(idx[inside].T, rec.data.shape)
        vsum += np.bincount(flat, image.reshape(-1)[inside].astype(float), minlength=vsum.size)
        count += np.bincount(flat, minlength=vsum.size)
    expected = np.rint(np.divide(vsum, count, out=np.zeros_like(vsum), where=count > 0)).reshape(rec.data.shape)
    np.testing.assert_array_equal(rec.data, expected)
    np.testing.assert_array_equal(rec.weight.reshape(-1), count)


def test_stick_filling_hand_computed():
    values = np.zeros((7, 3, 3))
    acc = np.zeros_like(values)
    values[0, 1, 1], values[3, 1, 1] = 10.0, 40.0  # a row along x with a 2-voxel hole between
    acc[0, 1, 1] = acc[3, 1, 1] = 256.0
    values[5, 1, 1], acc[5, 1, 1] = 99.0, 100.0  # weight < 1: itself a hole, its neighbours span it
    out = fill_sticks(values, acc, 9, 1)
    # PLUS's stick weights: w_fwd = (rvs + 1) / (fwd + rvs + 1), truncated to the voxel type
    assert out[1, 1, 1] == 25.0  # fwd 2 (40), rvs 1 (10): w_fwd = 2/4
    assert out[2, 1, 1] == 32.0  # fwd 1 (40), rvs 2 (10): w_fwd = 3/4 -> 32.5
    assert out[0, 1, 1] == 10.0 and out[3, 1, 1] == 40.0  # filled voxels keep their value
    assert out[4, 1, 1] == 79.0  # spanned by (3) and the weak (5): 99 * 2/3 + 40 / 3
    assert out[5, 1, 1] == 0.0  # weight < 1 and nothing beyond it along any stick
    short = fill_sticks(values, acc, 3, 1)  # a 4-voxel stick is over the limit
    assert short[1, 1, 1] == 0.0


def test_stick_filling_skips_only_holes_no_stick_reaches():
    """Skipping the holes far from data changes nothing: the full search over every hole agrees."""
    rng = np.random.default_rng(3)
    acc = np.where(rng.random((30, 24, 20)) < 0.003, rng.choice([100.0, 256.0, 700.0], size=(30, 24, 20)), 0.0)
    acc[2, 2, 2] = acc[2, 2, 10] = 256.0  # 8 steps apart: the middle hole, 4 from both, is spanned at limit 9
    acc[2, 2, 3:10] = 0.0
    values = np.where(acc > 0, rng.integers(1, 255, size=acc.shape), 0).astype(np.float64)
    assert fill_sticks(values, acc, 9, 1)[2, 2, 6] > 0
    for limit, use in [(9, 1), (4, 3)]:
        everywhere = np.zeros_like(values)
        _fill_sticks(values, acc, np.ones(acc.shape, dtype=bool), STICKS, limit, use, everywhere)
        np.testing.assert_array_equal(fill_sticks(values, acc, limit, use), everywhere)
        assert 0 < (everywhere[acc == 0] > 0).mean() < 1  # some holes filled, some not


def test_lands_on_plus_own_reconstruction():
    """The issue's check: same grid, NCC >= 0.95 where both fill, filled fraction within 2 points."""
    rec = reconstruct(read_sequence(RECORDING), read_device_set(DEVICE_SET), method="plus")
    image = sitk.ReadImage(str(PLUS_VOLUME))
    plus = np.transpose(sitk.GetArrayFromImage(image), (2, 1, 0)).astype(float)
    assert rec.data.shape == plus.shape
    np.testing.assert_allclose(rec.grid.origin, image.GetOrigin(), atol=1e-3)
    np.testing.assert_allclose(rec.grid.spacing, image.GetSpacing())
    ours = rec.data.astype(float)
    both = (ours > 0) & (plus > 0)
    a, b = ours[both] - ours[both].mean(), plus[both] - plus[both].mean()
    assert (a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()) >= 0.95
    assert abs((ours > 0).mean() - (plus > 0).mean()) <= 0.02
    assert rec.default_up == "-z"  # the phantom's probe looked along +z of Reference
    vol = rec.to_volume()
    assert vol.shape == load_volume(PLUS_VOLUME, up="-z").shape


def test_cli_writes_volume_sidecar_and_preview(tmp_path, capsys):
    seq = linear_sequence()
    frames = np.clip(np.rint(seq.images), 0, 255).astype(np.uint8)
    write_sequence(tmp_path / "s.igs.mha", frames, seq.transforms)
    matrix = " ".join(f"{v:.9g}" for v in IMAGE_TO_PROBE.reshape(-1))
    (tmp_path / "d.xml").write_text(
        f'<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Probe" Matrix="{matrix}"/></CoordinateDefinitions>'
        '<VolumeReconstruction OutputSpacing="1 1 1"/></PlusConfiguration>'
    )
    out = tmp_path / "v.mha"
    assert main([str(tmp_path / "s.igs.mha"), "--config", str(tmp_path / "d.xml"), "--out", str(out), "--spacing", "0.5",
                 "--preview", str(tmp_path / "p.png"), "--up", "+z", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["grid_shape"] == [17, 11, 13] and summary["frames_used"] == 26
    sidecar = json.loads((tmp_path / "v.goal.json").read_text())
    assert sidecar["up"] == "+z" and sidecar["goal_template"] == {"position_m": None, "quaternion_wxyz": None}
    vol = load_volume(out)
    assert vol.goal is None and vol.shape == (17, 11, 13)
    np.testing.assert_allclose(vol.spacing, 0.5e-3)
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_bad_reconstruction_requests():
    seq = linear_sequence()
    with pytest.raises(SequenceError, match="method must be one of"):
        reconstruct(seq, device_set(), method="cubic")
    with pytest.raises(SequenceError, match="spacing must be a positive number of mm, got -1"):
        reconstruct(seq, device_set(), spacing_mm=-1.0)
    with pytest.raises(SequenceError, match=r"synthetic\.xml: no <VolumeReconstruction> element"):
        reconstruct(seq, DeviceSet("synthetic.xml", {"ImageToProbe": IMAGE_TO_PROBE}))
    for k in seq.transform_valid["ProbeToTracker"].nonzero()[0]:
        seq.transform_valid["ProbeToTracker"][k] = False
    with pytest.raises(SequenceError, match=r"synthetic: no frame has a valid ImageToReference chain"):
        reconstruct(seq, device_set())
    clipped = ReconstructionConfig((1.0,) * 3, clip_origin=(500, 0), clip_size=(10, 10))
    with pytest.raises(SequenceError, match=r"clip rectangle origin \(500, 0\)"):
        reconstruct(linear_sequence(), DeviceSet("c.xml", {"ImageToProbe": IMAGE_TO_PROBE}, clipped))


@pytest.mark.parametrize("method", ["plus", "sdw"])
def test_fan_clipping_keeps_only_the_pixels_inside_plus_fan(method):
    """Inside PLUS's fan (apex (20, -5) px, -30..+20 deg, radii 10..30 px) the frames hold 50, outside 250."""
    rows, cols, n = 31, 41, 6
    mats = sweep(n, 1.0, rows, cols)
    j, i = np.mgrid[0:rows, 0:cols].astype(float)
    x, y = i - 20.0, j + 5.0
    inside = (x >= np.tan(np.deg2rad(-30)) * y) & (x <= np.tan(np.deg2rad(20)) * y) & (np.hypot(x, y) >= 10) & (np.hypot(x, y) <= 30)
    assert 0.2 < inside.mean() < 0.8
    images = np.tile(np.where(inside, 50, 250).astype(np.uint8), (n, 1, 1))
    fan = ReconstructionConfig((1.0,) * 3, fan_angles_deg=(20.0, -30.0), fan_origin=(20.0, -5.0), fan_radii=(10.0, 30.0))
    np.testing.assert_array_equal(fan_mask(fan, (rows, cols)), inside)  # the angles in either order
    rec = reconstruct(make_sequence(images, mats), DeviceSet("fan.xml", {"ImageToProbe": IMAGE_TO_PROBE}, fan), method=method)
    assert set(np.unique(rec.data)) == {0, 50}
    unclipped = reconstruct(make_sequence(images, mats), device_set(), method=method)
    assert unclipped.data.max() == 250
