import json

import numpy as np
import pytest
import SimpleITK as sitk

from sono_mj.exceptions import GoalError, VolumeError
from sono_mj.pose import ProbePose
from sono_mj.volume import Volume, canonicalize, goal_path, load_volume, save_volume


def small_volume(goal=True) -> Volume:
    rng = np.random.default_rng(0)
    data = rng.integers(0, 255, size=(12, 9, 7), dtype=np.uint8)
    spacing = np.array([0.5e-3, 0.6e-3, 0.7e-3])
    origin = np.array([0.01, -0.02, 0.03])
    vol = Volume(data=data, spacing=spacing, origin=origin, name="small")
    if goal:
        centre = (vol.lower + vol.upper) / 2
        vol = vol.with_goal(ProbePose.upright(centre, yaw=0.4))
    return vol


@pytest.mark.parametrize("suffix", [".mha", ".mhd", ".nrrd", ".nii", ".nii.gz", ".npz"])
def test_round_trip(tmp_path, suffix):
    vol = small_volume()
    path = save_volume(vol, tmp_path / f"case{suffix}")
    assert goal_path(path) == tmp_path / "case.goal.json"
    back = load_volume(path)
    np.testing.assert_array_equal(back.data, vol.data)
    np.testing.assert_allclose(back.spacing, vol.spacing, rtol=1e-6)
    np.testing.assert_allclose(back.origin, vol.origin, atol=1e-9)
    np.testing.assert_allclose(back.goal.matrix, vol.goal.matrix, atol=1e-9)
    assert back.name == "case"


def test_nrrd_written_by_pynrrd_is_read_in_mm(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    data = np.arange(4 * 5 * 6, dtype=np.uint8).reshape(4, 5, 6) + 1
    header = {"space": "left-posterior-superior", "space directions": np.diag([0.5, 0.75, 2.0]), "space origin": np.array([1.0, 2.0, 3.0])}
    nrrd.write(str(tmp_path / "x.nrrd"), data, header, index_order="F")
    vol = load_volume(tmp_path / "x.nrrd")
    np.testing.assert_array_equal(vol.data, data)
    np.testing.assert_allclose(vol.spacing, [0.5e-3, 0.75e-3, 2e-3])
    np.testing.assert_allclose(vol.origin, [1e-3, 2e-3, 3e-3])


def test_up_axis_maps_physical_points_rigidly(tmp_path):
    """A voxel's physical position is moved by the rigid 'up' rotation, nothing else."""
    data = np.ones((6, 5, 4), dtype=np.uint8)
    data[1, 2, 3] = 200
    spacing, origin = np.array([1.0, 2.0, 3.0]) * 1e-3, np.array([0.1, 0.2, 0.3])
    direction = np.diag([1.0, -1.0, -1.0])  # a file whose y and z axes run backwards
    phys = origin + direction @ (spacing * np.array([1, 2, 3]))
    for up, rot in [("+z", np.eye(3)), ("-z", np.diag([1.0, -1.0, -1.0])), ("+x", np.array([[0, 0, -1.0], [0, 1, 0], [1, 0, 0]]))]:
        out, sp, org = canonicalize(data, spacing, origin, direction, up=up)
        k = np.argwhere(out == 200)[0]
        np.testing.assert_allclose(org + sp * k, rot @ phys, atol=1e-12)


def test_plus_volume_orientation(plus_path):
    vol = load_volume(plus_path, up="-z")
    assert vol.shape == (147, 106, 104)
    np.testing.assert_allclose(vol.spacing, 0.5e-3)
    assert 0.25 < np.count_nonzero(vol.data) / vol.data.size < 0.33
    # up = -z flips z: the file's first slice (skin side) becomes the top of the world volume.
    raw = sitk.GetArrayFromImage(sitk.ReadImage(str(plus_path)))  # (z, y, x)
    np.testing.assert_array_equal(vol.data[:, ::-1, ::-1], np.transpose(raw, (2, 1, 0)))


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(VolumeError, match="no such volume file"):
        load_volume(tmp_path / "absent.mha")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(VolumeError, match="unknown volume format"):
        load_volume(tmp_path / "x.txt")


def test_truncated_and_garbage_files(tmp_path):
    path = save_volume(small_volume(goal=False), tmp_path / "t.mha")
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 40])
    with pytest.raises(VolumeError, match="t.mha"):
        load_volume(path)
    npz = save_volume(small_volume(goal=False), tmp_path / "t.npz")
    npz.write_bytes(npz.read_bytes()[:100])
    with pytest.raises(VolumeError, match="cannot read npz"):
        load_volume(npz)
    (tmp_path / "g.nii").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(VolumeError, match="cannot read volume"):
        load_volume(tmp_path / "g.nii")


def test_not_3d(tmp_path):
    sitk.WriteImage(sitk.GetImageFromArray(np.ones((5, 6), dtype=np.uint8)), str(tmp_path / "flat.mha"))
    with pytest.raises(VolumeError, match="3-D"):
        load_volume(tmp_path / "flat.mha")
    with pytest.raises(VolumeError, match="3-D"):
        Volume(data=np.ones((3, 3)), spacing=[1e-3] * 3)


def test_empty_nan_and_spacing(tmp_path):
    with pytest.raises(VolumeError, match="every voxel is zero"):
        Volume(data=np.zeros((4, 4, 4), np.uint8), spacing=[1e-3] * 3)
    bad = np.ones((4, 4, 4), np.float32)
    bad[1, 1, 1] = np.nan
    with pytest.raises(VolumeError, match="NaN"):
        Volume(data=bad, spacing=[1e-3] * 3)
    bad[1, 1, 1] = np.inf
    with pytest.raises(VolumeError, match="NaN or infinite"):
        Volume(data=bad, spacing=[1e-3] * 3)
    with pytest.raises(VolumeError, match="spacing"):
        Volume(data=np.ones((4, 4, 4)), spacing=[1e-3, 0.0, 1e-3])
    np.savez(tmp_path / "s.npz", data=np.ones((4, 4, 4)), spacing=np.array([1e-3, -1e-3, 1e-3]))
    with pytest.raises(VolumeError, match="s.npz.*spacing"):
        load_volume(tmp_path / "s.npz")
    np.savez(tmp_path / "z.npz", data=np.zeros((4, 4, 4)), spacing=np.array([1e-3] * 3))
    with pytest.raises(VolumeError, match="z.npz.*every voxel is zero"):
        load_volume(tmp_path / "z.npz")


def test_goal_outside_volume(tmp_path):
    vol = small_volume(goal=False)
    with pytest.raises(GoalError, match="outside the volume"):
        vol.with_goal(ProbePose.upright(vol.upper + 0.01))
    path = save_volume(vol, tmp_path / "g.mha")
    goal_path(path).write_text(json.dumps({"goal": {"position_m": [5.0, 5.0, 5.0], "quaternion_wxyz": [1, 0, 0, 0]}}))
    with pytest.raises(GoalError, match="outside the volume"):
        load_volume(path)
    goal_path(path).write_text("{not json")
    with pytest.raises(GoalError, match="g.goal.json"):
        load_volume(path)
    goal_path(path).write_text(json.dumps({"goal": {"position_m": [0, 0, 0]}}))
    with pytest.raises(GoalError, match="quaternion_wxyz"):
        load_volume(path)


@pytest.mark.parametrize("angle_deg", [20.0, 1.0])
def test_oblique_direction_matrix_is_refused(tmp_path, angle_deg):
    """A file whose axes are rotated off the world axes (here about z) is refused with an
    error naming the file; a signed permutation of the axes (axis aligned) loads."""
    data = np.arange(1, 6 * 5 * 4 + 1, dtype=np.uint8).reshape(4, 5, 6)  # SimpleITK order (z, y, x)
    a = np.deg2rad(angle_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    image = sitk.GetImageFromArray(data)
    image.SetSpacing((1.0, 1.0, 1.0))
    image.SetDirection(tuple(rz.ravel()))
    sitk.WriteImage(image, str(tmp_path / "oblique.mha"))
    with pytest.raises(VolumeError, match=r"oblique\.mha.*oblique"):
        load_volume(tmp_path / "oblique.mha")
    with pytest.raises(VolumeError, match="oblique"):
        canonicalize(data, np.ones(3), np.zeros(3), rz)
    # the same file with its x and y axes swapped and y reversed: axis aligned, accepted
    swap = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    image.SetDirection(tuple(swap.ravel()))
    sitk.WriteImage(image, str(tmp_path / "aligned.mha"))
    vol = load_volume(tmp_path / "aligned.mha")
    # file axis x (6 voxels) runs along world y, file axis y (5 voxels) along world -x
    assert vol.data.shape == (5, 6, 4)
