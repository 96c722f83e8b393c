"""3-D ultrasound volumes in the world frame, and their file formats.

A :class:`Volume` holds a voxel array indexed ``data[i, j, k]`` along world x, y, z
(lateral, along the spine, out of the back), the voxel spacing and the world position
of voxel (0, 0, 0), all in metres, and optionally the goal probe pose. The world
position of voxel ``(i, j, k)`` is ``origin + spacing * (i, j, k)``.

Files come in any orientation. Loading maps them into that frame exactly (no
resampling): the file's direction matrix must be a signed permutation (axis aligned),
and ``up`` names the file's physical axis that points out of the patient (``"+z"``
when the probe looked along -z of the file, ``"-z"`` when it looked along +z, as in
the PLUS phantom). Array axes are then transposed and flipped so that the volume's
axes run along world +x, +y, +z. Gray value 0 means "no data".

Formats: ``.mha``/``.mhd``, ``.nrrd``, ``.nii``/``.nii.gz`` through SimpleITK, and
``.npz``. The goal pose lives in a sidecar JSON beside the volume file
(``case.mha`` -> ``case.goal.json``), see :func:`goal_path` and the README.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sono_mj.exceptions import GoalError, VolumeError
from sono_mj.pose import ProbePose

ITK_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nii", ".nii.gz")
SUFFIXES = ITK_SUFFIXES + (".npz",)
GOAL_SUFFIX = ".goal.json"

#: How far (m) a goal may sit above the highest voxel and still count as on the skin.
GOAL_SURFACE_TOLERANCE = 2e-3

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Volume:
    """A 3-D ultrasound volume aligned with the world axes.

    Attributes:
        data: voxel array ``(nx, ny, nz)``, gray values (0 = no data), usually uint8.
        spacing: voxel size along x, y, z in metres (all > 0).
        origin: world position (m) of the centre of voxel (0, 0, 0).
        goal: the goal (standard-plane) probe pose in the world frame, or None.
        name: a short label (file stem or cohort id).
        metadata: free-form provenance (source path, original direction, up axis ...).
    """

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    goal: ProbePose | None = None
    name: str = "volume"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = self.metadata.get("source", self.name)
        data = np.asarray(self.data)
        if data.ndim != 3:
            raise VolumeError(f"{where}: a volume must be 3-D, got an array of shape {data.shape}")
        if data.size == 0 or min(data.shape) < 2:
            raise VolumeError(f"{where}: volume is empty or degenerate, shape {data.shape}")
        if not (np.issubdtype(data.dtype, np.number) and not np.iscomplexobj(data)):
            raise VolumeError(f"{where}: voxel type {data.dtype} is not a real number type")
        if np.issubdtype(data.dtype, np.floating) and not np.all(np.isfinite(data)):
            raise VolumeError(f"{where}: volume contains NaN or infinite voxels")
        if not np.any(data):
            raise VolumeError(f"{where}: volume is empty (every voxel is zero)")
        spacing = np.asarray(self.spacing, dtype=float).reshape(-1)
        if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise VolumeError(f"{where}: spacing must be 3 positive numbers (m), got {self.spacing!r}")
        origin = np.asarray(self.origin, dtype=float).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise VolumeError(f"{where}: origin must be 3 finite numbers (m), got {self.origin!r}")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", origin)
        if self.goal is not None:
            self._check_goal(self.goal)

    # -- geometry -------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]

    @property
    def lower(self) -> np.ndarray:
        """World position of the first voxel centre (= origin)."""
        return self.origin

    @property
    def upper(self) -> np.ndarray:
        """World position of the last voxel centre."""
        return self.origin + self.spacing * (np.array(self.shape) - 1)

    @property
    def size(self) -> np.ndarray:
        """Extent (m) along x (the paper's W), y (L) and z."""
        return self.upper - self.lower

    def index_from_world(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel indices of world points ``(..., 3)``."""
        return (np.asarray(points, dtype=float) - self.origin) / self.spacing

    def world_from_index(self, index: np.ndarray) -> np.ndarray:
        return self.origin + np.asarray(index, dtype=float) * self.spacing

    def contains(self, point: np.ndarray, tolerance: float = 0.0) -> bool:
        p = np.asarray(point, dtype=float)
        return bool(np.all(p >= self.lower - tolerance) and np.all(p <= self.upper + tolerance))

    def with_goal(self, goal: ProbePose | None) -> "Volume":
        return replace(self, goal=goal)

    def _check_goal(self, goal: ProbePose) -> None:
        where = self.metadata.get("source", self.name)
        if not isinstance(goal, ProbePose):
            raise GoalError(f"{where}: goal must be a ProbePose, got {type(goal).__name__}")
        p = goal.position
        inside_xy = np.all(p[:2] >= self.lower[:2]) and np.all(p[:2] <= self.upper[:2])
        inside_z = self.lower[2] <= p[2] <= self.upper[2] + GOAL_SURFACE_TOLERANCE
        if not (inside_xy and inside_z):
            raise GoalError(
                f"{where}: goal position {np.round(p * 1e3, 2).tolist()} mm lies outside the volume "
                f"[{np.round(self.lower * 1e3, 2).tolist()}, {np.round(self.upper * 1e3, 2).tolist()}] mm"
            )


# -- orientation ----------------------------------------------------------------------
def _up_rotation(up: str) -> np.ndarray:
    """Rotation that maps the file's physical axis ``up`` onto world +z (x kept if possible)."""
    if not isinstance(up, str) or len(up) != 2 or up[0] not in "+-" or up[1] not in _AXES:
        raise VolumeError(f"'up' must be one of +x -x +y -y +z -z, got {up!r}")
    sign = 1.0 if up[0] == "+" else -1.0
    axis = _AXES[up[1]]
    table = {
        (2, 1.0): np.eye(3),
        (2, -1.0): np.diag([1.0, -1.0, -1.0]),
        (0, 1.0): np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
        (0, -1.0): np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
        (1, 1.0): np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
        (1, -1.0): np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    }
    return table[(axis, sign)]


def canonicalize(
    data: np.ndarray,
    spacing: np.ndarray,
    origin: np.ndarray,
    direction: np.ndarray,
    up: str = "+z",
    where: str = "volume",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Transpose and flip ``data`` so its axes run along world +x, +y, +z.

    The file maps index to physical space as ``phys = origin + D @ (spacing * idx)``;
    world is ``R_up @ phys``. ``R_up @ D`` must be a signed permutation.
    Returns ``(data, spacing, origin)`` of the aligned volume.
    """
    direction = np.asarray(direction, dtype=float).reshape(3, 3)
    m = _up_rotation(up) @ direction
    axes = np.argmax(np.abs(m), axis=0)  # world axis of each file axis
    signs = np.sign(m[axes, range(3)])
    if sorted(axes.tolist()) != [0, 1, 2] or not np.allclose(np.abs(m[axes, range(3)]), 1.0, atol=1e-4):
        raise VolumeError(
            f"{where}: direction matrix {direction.round(4).tolist()} is oblique; only axis-aligned "
            "volumes are supported (resample it onto an axis-aligned grid first)"
        )
    world_origin = _up_rotation(up) @ np.asarray(origin, dtype=float)
    order = np.argsort(axes)  # file axis for each world axis
    out = np.transpose(data, order)
    new_spacing = np.asarray(spacing, dtype=float)[order]
    new_origin = world_origin.copy()
    for world_axis, file_axis in enumerate(order):
        if signs[file_axis] < 0:
            out = np.flip(out, axis=world_axis)
            new_origin[world_axis] -= new_spacing[world_axis] * (out.shape[world_axis] - 1)
    return np.ascontiguousarray(out), new_spacing, new_origin


# -- files ----------------------------------------------------------------------------
def _suffix(path: Path) -> str:
    name = path.name.lower()
    for suffix in sorted(SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix):
            return suffix
    raise VolumeError(f"{path}: unknown volume format; expected one of {', '.join(SUFFIXES)}")


def goal_path(volume_path: str | Path) -> Path:
    """The sidecar JSON of a volume file: ``case.nii.gz`` -> ``case.goal.json``."""
    path = Path(volume_path)
    return path.with_name(path.name[: -len(_suffix(path))] + GOAL_SUFFIX)


def _read_sidecar(path: Path) -> dict[str, Any]:
    sidecar = goal_path(path)
    if not sidecar.exists():
        return {}
    try:
        content = json.loads(sidecar.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise GoalError(f"{sidecar}: not valid JSON ({err})") from None
    if not isinstance(content, dict):
        raise GoalError(f"{sidecar}: expected a JSON object")
    return content


def load_volume(path: str | Path, up: str | None = None, goal: ProbePose | None = None) -> Volume:
    """Load a volume file into the world frame.

    Args:
        path: ``.mha``, ``.mhd``, ``.nrrd``, ``.nii``, ``.nii.gz`` or ``.npz`` file.
        up: the file's physical axis pointing out of the patient. Defaults to the
            sidecar's ``"up"`` field, else ``"+z"``.
        goal: overrides the sidecar's goal pose (world frame of the loaded volume).

    Raises:
        VolumeError: missing, unreadable, truncated, non-3-D, empty or non-finite data,
            non-positive spacing, unsupported orientation.
        GoalError: malformed sidecar or a goal outside the volume.
    """
    path = Path(path)
    if not path.exists():
        raise VolumeError(f"{path}: no such volume file")
    suffix = _suffix(path)
    sidecar = _read_sidecar(path)
    up = up or sidecar.get("up", "+z")
    if suffix == ".npz":
        data, spacing, origin, direction = _read_npz(path)
    else:
        data, spacing, origin, direction = _read_itk(path)
    data, spacing, origin = canonicalize(data, spacing, origin, direction, up=up, where=str(path))
    if goal is None and "goal" in sidecar:
        try:
            goal = ProbePose.from_dict(sidecar["goal"])
        except Exception as err:  # noqa: BLE001 - re-raised with the file named
            raise GoalError(f"{goal_path(path)}: field 'goal' is not a valid pose ({err})") from None
    metadata = {"source": str(path), "up": up, "source_direction": np.asarray(direction).tolist()}
    metadata.update({k: v for k, v in sidecar.items() if k not in ("goal", "up")})
    name = path.name[: -len(suffix)]
    return Volume(data=data, spacing=spacing, origin=origin, goal=goal, name=name, metadata=metadata)


def _read_itk(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import SimpleITK as sitk

    try:
        image = sitk.ReadImage(str(path))
        array = sitk.GetArrayFromImage(image)  # (z, y, x) [+ components]
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        reason = next((line for line in first if "rror" in line or "annot" in line), first[-1] if first else "")
        raise VolumeError(f"{path}: cannot read volume ({reason.strip()})") from None
    from sono_mj.plus.sequence import frame_transform_field

    tracked = frame_transform_field(image.GetMetaDataKeys())
    if tracked is not None:
        raise VolumeError(
            f"{path}: a PLUS tracked frame sequence (per-frame field '{tracked}'), not a reconstructed volume; "
            f"reconstruct it first: python -m sono_mj.reconstruct {path} --config DEVICE_SET.xml --out VOLUME.mha"
        )
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise VolumeError(
            f"{path}: expected a 3-D scalar volume, got {image.GetDimension()}-D with "
            f"{image.GetNumberOfComponentsPerPixel()} component(s) per voxel"
        )
    data = np.transpose(array, (2, 1, 0))
    spacing = np.array(image.GetSpacing(), dtype=float) * 1e-3  # ITK works in mm
    origin = np.array(image.GetOrigin(), dtype=float) * 1e-3
    direction = np.array(image.GetDirection(), dtype=float).reshape(3, 3)
    if np.any(spacing <= 0):
        raise VolumeError(f"{path}: field 'spacing' must be positive, got {np.round(spacing * 1e3, 4).tolist()} mm")
    return data, spacing, origin, direction


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "data" not in archive:
                raise VolumeError(f"{path}: npz volume lacks the array 'data' (has {sorted(archive.files)})")
            data = archive["data"]
            spacing = archive["spacing"] if "spacing" in archive else None
            origin = archive["origin"] if "origin" in archive else np.zeros(3)
            direction = archive["direction"] if "direction" in archive else np.eye(3)
    except VolumeError:
        raise
    except Exception as err:  # zipfile/zlib/pickle errors of a truncated or foreign file
        raise VolumeError(f"{path}: cannot read npz volume ({type(err).__name__}: {err})") from None
    if spacing is None:
        raise VolumeError(f"{path}: npz volume lacks the array 'spacing' (metres)")
    spacing = np.asarray(spacing, dtype=float).reshape(-1)
    if spacing.shape != (3,) or np.any(spacing <= 0):
        raise VolumeError(f"{path}: field 'spacing' must be 3 positive numbers (m), got {spacing.tolist()}")
    return data, spacing, np.asarray(origin, dtype=float), np.asarray(direction, dtype=float)


def save_volume(volume: Volume, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``volume`` (world-aligned, direction identity) and its goal sidecar.

    ``extra`` adds fields to the sidecar JSON (e.g. the cohort's subject id).
    Returns the path written.
    """
    path = Path(path)
    suffix = _suffix(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".npz":
        np.savez_compressed(path, data=volume.data, spacing=volume.spacing, origin=volume.origin, direction=np.eye(3))
    else:
        import SimpleITK as sitk

        image = sitk.GetImageFromArray(np.transpose(volume.data, (2, 1, 0)))
        image.SetSpacing(tuple(float(s) * 1e3 for s in volume.spacing))
        image.SetOrigin(tuple(float(o) * 1e3 for o in volume.origin))
        sitk.WriteImage(image, str(path), useCompression=True)
    sidecar = goal_path(path)
    fields: dict[str, Any] = dict(extra or {})
    if volume.goal is not None:
        fields["goal"] = volume.goal.to_dict()
    if fields:
        fields.setdefault("frame", "world (x lateral, y along the spine, z out of the back), metres")
        sidecar.write_text(json.dumps(fields, indent=2))
    elif sidecar.exists():
        sidecar.unlink()
    return path
