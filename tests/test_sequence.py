"""PLUS sequences and device sets: reading, the transform chain, and every bad-input error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from sono_mj import load_volume
from sono_mj.exceptions import SequenceError, VolumeError
from sono_mj.plus import DeviceSet, image_to_frame, read_device_set, read_sequence, write_sequence
from sono_mj.plus.transforms import split_transform_name

DATA = Path(__file__).resolve().parents[1] / "data" / "plus_spine_phantom"
RECORDING = DATA / "SpinePhantomFreehand.igs.mha"
DEVICE_SET = DATA / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"
PLUS_VOLUME = DATA / "SpinePhantomFreehandReconstructed.mha"

EYE = " ".join(str(v) for v in np.eye(4).reshape(-1))


def write_raw(path: Path, n_frames: int, fields: dict[str, str], rows: int = 4, cols: int = 5, extra: dict[str, str] | None = None) -> Path:
    """A sequence file with exactly ``fields`` in its header (written by SimpleITK, not by write_sequence)."""
    image = sitk.GetImageFromArray(np.full((n_frames, rows, cols), 7, dtype=np.uint8))
    for key, value in {**fields, **(extra or {})}.items():
        image.SetMetaData(key, value)
    sitk.WriteImage(image, str(path))
    return path


def frame_fields(n: int, names=("ProbeToTracker",), matrix: str = EYE) -> dict[str, str]:
    out = {}
    for i in range(n):
        for name in names:
            out[f"Seq_Frame{i:04d}_{name}Transform"] = matrix
            out[f"Seq_Frame{i:04d}_{name}TransformStatus"] = "OK"
        out[f"Seq_Frame{i:04d}_Timestamp"] = str(0.1 * i)
        out[f"Seq_Frame{i:04d}_ImageStatus"] = "OK"
    return out


def write_device_set(path: Path, matrix: str, recon: str = '<VolumeReconstruction OutputSpacing="1 1 1"/>') -> Path:
    path.write_text(
        f'<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Probe" Matrix="{matrix}"/>'
        f"</CoordinateDefinitions>{recon}</PlusConfiguration>"
    )
    return path


# -- the shipped recording ---------------------------------------------------------------------
def test_reads_the_shipped_recording():
    seq = read_sequence(RECORDING)
    assert seq.images.shape == (21, 616, 820) and seq.images.dtype == np.uint8
    assert sorted(seq.transforms) == ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"]
    assert all(v.all() for v in seq.transform_valid.values()) and seq.image_valid.all()
    # typed from the file's header: Seq_Frame0000_ProbeToTrackerTransform, Seq_Frame0000_Timestamp
    np.testing.assert_allclose(seq.transforms["ProbeToTracker"][0, 0], [0.231245, 0.951424, -0.203269, 172.641])
    np.testing.assert_allclose(seq.transforms["ReferenceToTracker"][1, 1, 3], 93.985)
    assert seq.timestamps[0] == pytest.approx(215.102186) and np.all(np.diff(seq.timestamps) > 0)
    assert seq.orientation == "MFA"


def test_shipped_calibration_with_unequal_scales_and_shear_is_accepted():
    ds = read_device_set(DEVICE_SET)
    m = ds.transforms["ImageToProbe"]
    scales = np.linalg.norm(m[:3, :3], axis=0)
    assert scales[0] != pytest.approx(scales[1], rel=1e-3)  # unequal pixel scales
    assert ds.transforms["ImageToProbe"][0, 3] == pytest.approx(15.3978)
    cfg = ds.reconstruction
    assert cfg.output_spacing == (0.5, 0.5, 0.5) and cfg.clip_size == (820, 616) and cfg.interpolation == "linear"
    assert cfg.hole_filling[0].length_limit == 9 and cfg.hole_filling[0].sticks_to_use == 1


def test_chain_lands_on_the_grid_plus_computed():
    """PLUS's volume starts at the lowest corner pixel in Reference: our chain must land there."""
    matrices, valid, path = image_to_frame(read_sequence(RECORDING), read_device_set(DEVICE_SET), "Reference")
    assert [(s.name, s.inverted) for s in path] == [("ImageToProbe", False), ("ProbeToTracker", False), ("ReferenceToTracker", True)]
    corners = np.array([[c, r, 0, 1] for c in (0, 819) for r in (0, 615)], dtype=float).T
    lowest = np.matmul(matrices[valid], corners)[:, :3].min(axis=(0, 2))
    np.testing.assert_allclose(lowest, sitk.ReadImage(str(PLUS_VOLUME)).GetOrigin(), atol=1e-3)


def test_load_volume_refuses_a_sequence_but_not_a_plus_volume():
    with pytest.raises(VolumeError, match=r"SpinePhantomFreehand.igs.mha.*Seq_Frame0000_ProbeToTrackerTransform.*python -m sono_mj.reconstruct"):
        load_volume(RECORDING)
    assert "Kinds = domain domain list" in PLUS_VOLUME.read_bytes()[:600].decode("latin1")
    assert load_volume(PLUS_VOLUME, up="-z").shape == (147, 106, 104)


# -- chain order -------------------------------------------------------------------------------
def test_chain_composes_in_order_hand_computed(tmp_path):
    """Pixel (100, 0): image (100, 0, 0) -> probe (20, 0, 0) -> tracker (0, 120, 0) -> reference (0, 120, -50)."""
    image_to_probe = "0.1 0 0 10  0 0.1 0 0  0 0 0.1 0  0 0 0 1"
    probe_to_tracker = "0 -1 0 0  1 0 0 100  0 0 1 0  0 0 0 1"  # 90 deg about z, then 100 mm along y
    reference_to_tracker = "1 0 0 0  0 1 0 0  0 0 1 50  0 0 0 1"
    fields = frame_fields(1, ("ProbeToTracker", "ReferenceToTracker"))
    fields["Seq_Frame0000_ProbeToTrackerTransform"] = probe_to_tracker
    fields["Seq_Frame0000_ReferenceToTrackerTransform"] = reference_to_tracker
    seq = read_sequence(write_raw(tmp_path / "s.igs.mha", 1, fields))
    ds = read_device_set(write_device_set(tmp_path / "d.xml", image_to_probe))
    m, valid, _ = image_to_frame(seq, ds, "Reference")
    np.testing.assert_allclose(m[0] @ [100, 0, 0, 1], [0, 120, -50, 1], atol=1e-9)
    back, _, _ = image_to_frame(seq, ds, target="Image", source="Reference")  # the inverse chain
    np.testing.assert_allclose(back[0] @ [0, 120, -50, 1], [100, 0, 0, 1], atol=1e-9)
    tracker, _, _ = image_to_frame(seq, ds, "Tracker")
    np.testing.assert_allclose(tracker[0] @ [100, 0, 0, 1], [0, 120, 0, 1], atol=1e-9)


def test_transform_names_split_on_the_capitalised_to():
    assert split_transform_name("ToolToTracker", "x") == ("Tool", "Tracker")
    assert split_transform_name("ImageToProbe", "x") == ("Image", "Probe")
    with pytest.raises(SequenceError, match="'ProbeTracker'"):
        split_transform_name("ProbeTracker", "x")
    with pytest.raises(SequenceError, match="ambiguous"):
        split_transform_name("AToBToC", "x")


# -- statuses, orientation, formats --------------------------------------------------------------
def test_statuses_and_invalid_frames_are_flagged(tmp_path):
    fields = frame_fields(4, ("ProbeToTracker", "ReferenceToTracker"))
    fields["Seq_Frame0001_ProbeToTrackerTransformStatus"] = "INVALID"
    fields["Seq_Frame0001_ProbeToTrackerTransform"] = "nan " * 16  # invalid frames may hold anything
    fields["Seq_Frame0002_ImageStatus"] = "INVALID"
    del fields["Seq_Frame0003_ReferenceToTrackerTransformStatus"]  # no status: OK
    seq = read_sequence(write_raw(tmp_path / "s.igs.mha", 4, fields))
    assert seq.transform_valid["ProbeToTracker"].tolist() == [True, False, True, True]
    ds = DeviceSet("mem", {"ImageToProbe": np.eye(4)})
    _, valid, _ = image_to_frame(seq, ds, "Reference")
    assert valid.tolist() == [True, False, False, True]


@pytest.mark.parametrize("orientation, flip", [("MF", (1, 1)), ("MFA", (1, 1)), ("UF", (1, -1)), ("MN", (-1, 1)), ("UN", (-1, -1))])
def test_orientation_is_brought_to_mf(tmp_path, orientation, flip):
    frames = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    image = sitk.GetImageFromArray(frames)
    for k, v in {**frame_fields(2), "UltrasoundImageOrientation": orientation}.items():
        image.SetMetaData(k, v)
    sitk.WriteImage(image, str(tmp_path / "o.igs.mha"))
    seq = read_sequence(tmp_path / "o.igs.mha")
    np.testing.assert_array_equal(seq.images, frames[:, :: flip[0], :: flip[1]])


@pytest.mark.parametrize("suffix", [".igs.mha", ".seq.mha", ".igs.nrrd"])
def test_write_read_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, size=(3, 6, 7), dtype=np.uint8)
    mats = np.tile(np.eye(4), (3, 1, 1))
    mats[:, :3, 3] = rng.normal(size=(3, 3)) * 10
    ok = np.array([True, False, True])
    path = write_sequence(tmp_path / f"r{suffix}", frames, {"ProbeToTracker": mats}, {"ProbeToTracker": ok}, timestamps=[1.0, 1.5, 2.0])
    seq = read_sequence(path)
    np.testing.assert_array_equal(seq.images, frames)
    np.testing.assert_allclose(seq.transforms["ProbeToTracker"][ok], mats[ok], atol=1e-6)
    assert seq.transform_valid["ProbeToTracker"].tolist() == ok.tolist()
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.5, 2.0])
    with pytest.raises(VolumeError, match="tracked frame sequence"):
        load_volume(path)


# -- bad input: each error names the file and the field -------------------------------------------
def test_missing_transform_for_a_frame(tmp_path):
    fields = frame_fields(4)
    del fields["Seq_Frame0002_ProbeToTrackerTransform"]
    with pytest.raises(SequenceError, match=r"s\.igs\.mha: frame 2 lacks field 'Seq_Frame0002_ProbeToTrackerTransform'"):
        read_sequence(write_raw(tmp_path / "s.igs.mha", 4, fields))


@pytest.mark.parametrize("fields_for, frames", [(5, 4), (3, 4)])
def test_frame_count_must_match_the_transforms(tmp_path, fields_for, frames):
    with pytest.raises(SequenceError, match=r"s\.igs\.mha: field 'DimSize' gives %d frames" % frames):
        read_sequence(write_raw(tmp_path / "s.igs.mha", frames, frame_fields(fields_for)))


@pytest.mark.parametrize(
    "value, message",
    [("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0", "expected 16 numbers"), ("nan " * 16, "not 4 x 4 and finite"),
     ("1 0 0 0 0 1 0 0 0 0 0 0 0 0 0 1", "not invertible"), ("a " * 16, "expected 16 numbers")],
)
def test_malformed_frame_transform(tmp_path, value, message):
    fields = frame_fields(2)
    fields["Seq_Frame0001_ProbeToTrackerTransform"] = value
    with pytest.raises(SequenceError, match=r"s\.igs\.mha: field 'Seq_Frame0001_ProbeToTrackerTransform'.*" + message):
        read_sequence(write_raw(tmp_path / "s.igs.mha", 2, fields))


@pytest.mark.parametrize("key, value, message", [
    ("Seq_Frame0001_ProbeToTrackerTransformStatus", "MAYBE", r"field 'Seq_Frame0001_ProbeToTrackerTransformStatus': status 'MAYBE'"),
    ("Seq_Frame0000_Timestamp", "noon", r"field 'Seq_Frame0000_Timestamp' is not a number"),
    ("Seq_Frame0000_ImageStatus", "BLURRY", r"field 'Seq_Frame0000_ImageStatus'"),
    ("UltrasoundImageOrientation", "XY", r"field 'UltrasoundImageOrientation' is 'XY'"),
])
def test_malformed_status_timestamp_orientation(tmp_path, key, value, message):
    fields = frame_fields(2)
    fields[key] = value
    with pytest.raises(SequenceError, match=r"s\.igs\.mha: " + message):
        read_sequence(write_raw(tmp_path / "s.igs.mha", 2, fields))


def test_not_a_sequence_and_unreadable_files(tmp_path):
    with pytest.raises(SequenceError, match="no per-frame transform field"):
        read_sequence(PLUS_VOLUME)
    with pytest.raises(SequenceError, match="no such sequence file"):
        read_sequence(tmp_path / "missing.igs.mha")
    (tmp_path / "junk.igs.mha").write_text("ObjectType = Image\nNDims = 3\nDimSize = 4 4\n")
    with pytest.raises(SequenceError, match=r"junk\.igs\.mha: cannot read sequence"):
        read_sequence(tmp_path / "junk.igs.mha")
    rgb = sitk.GetImageFromArray(np.zeros((2, 4, 5, 3), dtype=np.uint8), isVector=True)
    for k, v in frame_fields(2).items():
        rgb.SetMetaData(k, v)
    sitk.WriteImage(rgb, str(tmp_path / "rgb.igs.mha"))
    with pytest.raises(SequenceError, match=r"rgb\.igs\.mha: expected a stack of 2-D gray frames"):
        read_sequence(tmp_path / "rgb.igs.mha")


def test_unknown_frame_name_and_unconnected_frames(tmp_path):
    seq = read_sequence(write_raw(tmp_path / "s.igs.mha", 2, frame_fields(2, ("ProbeToTracker", "StylusToTracker"))))
    ds = read_device_set(write_device_set(tmp_path / "d.xml", EYE))
    with pytest.raises(SequenceError, match=r"s\.igs\.mha with .*d\.xml: unknown coordinate frame 'Nowhere'.*'Tracker'"):
        image_to_frame(seq, ds, "Nowhere")
    ds2 = DeviceSet("d2.xml", {"ImageToProbe": np.eye(4), "PhantomToReference": np.eye(4)})
    with pytest.raises(SequenceError, match="no chain of transforms leads from 'Image' to 'Reference'"):
        image_to_frame(seq, ds2, "Reference")
    ds3 = DeviceSet("d3.xml", {"ImageToProbe": np.eye(4), "ProbeToTracker": np.eye(4)})
    with pytest.raises(SequenceError, match=r"d3\.xml and .*s\.igs\.mha: transform ProbeToTracker is defined both"):
        image_to_frame(seq, ds3, "Tracker")


@pytest.mark.parametrize("matrix, message", [
    ("1 0 0 0 0 1 0 0 0 0 0 0 0 0 0 1", "not invertible"),
    ("1 0 0 0 0 1 0 0 0 0 1e-20 0 0 0 0 1", "not invertible"),
    ("1 0 0 inf 0 1 0 0 0 0 1 0 0 0 0 1", "not 4 x 4 and finite"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 1 0 1", "bottom row must be 0 0 0 1"),
    ("1 0 0 0 0 1 0 0 0 0 1 0", "expected 16 numbers"),
])
def test_calibration_must_be_a_finite_invertible_affine_map(tmp_path, matrix, message):
    path = write_device_set(tmp_path / "d.xml", matrix)
    with pytest.raises(SequenceError, match=r"d\.xml: CoordinateDefinitions/Transform ImageToProbe attribute 'Matrix'.*" + message):
        read_device_set(path)


@pytest.mark.parametrize("recon, message", [
    ("<VolumeReconstruction/>", "attribute 'OutputSpacing' is required"),
    ('<VolumeReconstruction OutputSpacing="0.5 0.5"/>', "attribute 'OutputSpacing' must be 3 finite numbers"),
    ('<VolumeReconstruction OutputSpacing="0.5 0 0.5"/>', "attribute 'OutputSpacing' must be positive"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" Interpolation="CUBIC"/>', "attribute 'Interpolation' is 'CUBIC'"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" CompoundingMode="MAXIMUM"/>', "attribute 'CompoundingMode' is 'MAXIMUM'"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" FanAnglesDeg="-30 95"/>', r"attribute 'FanAnglesDeg' must be two angles in \(-90, 90\)"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" FanAnglesDeg="-30 30" FanRadiusStartPixel="50" FanRadiusStopPixel="20"/>', "attributes 'FanRadiusStartPixel' / 'FanRadiusStopPixel' must satisfy 0 <= start <= stop"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" FillHoles="ON"/>', 'FillHoles="ON" needs a <HoleFilling> element'),
    ('<VolumeReconstruction OutputSpacing="1 1 1" FillHoles="ON"><HoleFilling><HoleFillingElement Type="GAUSSIAN"/></HoleFilling></VolumeReconstruction>', "HoleFillingElement Type 'GAUSSIAN' is not supported"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" OutputExtent="0 10 5 2 0 3"/>', "attribute 'OutputExtent' must list min <= max"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" SkipInterval="2"/>', "attribute 'SkipInterval' = 2 is not supported"),
    ('<VolumeReconstruction OutputSpacing="1 1 1" PixelRejectionThreshold="5"/>', "attribute 'PixelRejectionThreshold' is not supported"),
])
def test_bad_reconstruction_parameters(tmp_path, recon, message):
    with pytest.raises(SequenceError, match=r"d\.xml: VolumeReconstruction: " + message):
        read_device_set(write_device_set(tmp_path / "d.xml", EYE, recon))


def test_bad_device_set_files(tmp_path):
    with pytest.raises(SequenceError, match="no such device-set"):
        read_device_set(tmp_path / "none.xml")
    (tmp_path / "bad.xml").write_text("<PlusConfiguration><Coord")
    with pytest.raises(SequenceError, match=r"bad\.xml: not valid XML"):
        read_device_set(tmp_path / "bad.xml")
    (tmp_path / "half.xml").write_text('<PlusConfiguration><CoordinateDefinitions><Transform From="Image"/></CoordinateDefinitions></PlusConfiguration>')
    with pytest.raises(SequenceError, match=r"half\.xml: CoordinateDefinitions/Transform needs From, To and Matrix"):
        read_device_set(tmp_path / "half.xml")
    twice = f'<Transform From="Image" To="Probe" Matrix="{EYE}"/>'
    (tmp_path / "twice.xml").write_text(f"<PlusConfiguration><CoordinateDefinitions>{twice}{twice}</CoordinateDefinitions></PlusConfiguration>")
    with pytest.raises(SequenceError, match=r"twice\.xml: CoordinateDefinitions defines ImageToProbe twice"):
        read_device_set(tmp_path / "twice.xml")
