"""PLUS tracked frame sequences (``.igs.mha``, ``.seq.mha``, ``.igs.nrrd``).

A sequence file is a stack of 2-D frames (MetaImage ``DimSize = cols rows n``) whose
header carries, per frame ``NNNN``:

* ``Seq_FrameNNNN_<From>To<To>Transform``: 16 numbers, the 4 x 4 map from ``<From>`` to
  ``<To>`` (millimetres), e.g. ``ProbeToTracker``, ``ReferenceToTracker``;
* ``Seq_FrameNNNN_<From>To<To>TransformStatus``: ``OK`` or ``INVALID`` (a missing status
  counts as ``OK``);
* ``Seq_FrameNNNN_Timestamp`` (s) and ``Seq_FrameNNNN_ImageStatus`` (``OK``/``INVALID``).

The header is read through SimpleITK's metadata dictionary; no hand-written parser.
Frames are returned in the ``MF`` orientation PLUS reconstructs from (column index
towards the probe's marked side, row index away from the transducer, i.e. depth): a file
written ``UF``, ``MN`` or ``UN`` (``UltrasoundImageOrientation``) is flipped on reading.
The image frame is in pixels (``ElementSpacing`` of a sequence is not used, as in PLUS):
pixel ``(column i, row j)`` sits at ``(i, j, 0)`` of the ``Image`` coordinate frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from sono_mj.exceptions import SequenceError
from sono_mj.plus.transforms import check_affine, parse_matrix, split_transform_name

#: A per-frame transform field: what tells a frame sequence from a reconstructed volume.
FRAME_TRANSFORM_FIELD = re.compile(r"^Seq_Frame(\d+)_(\w+)Transform$")
_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(\w+)$")

VALID_STATUS = "OK"
INVALID_STATUSES = ("INVALID", "OUT_OF_VIEW", "OUT_OF_VOLUME", "REQ_TIMEOUT", "UNKNOWN", "MISSING", "DISABLED")
ORIENTATIONS = ("MF", "UF", "MN", "UN")


def frame_transform_field(keys: Iterable[str]) -> str | None:
    """The first ``Seq_FrameNNNN_...Transform`` field among header ``keys``, or None.

    ``Kinds = domain domain list`` alone does not mark a sequence: PLUS writes it on
    reconstructed volumes too.
    """
    return next((k for k in sorted(keys) if FRAME_TRANSFORM_FIELD.match(k)), None)


@dataclass
class TrackedSequence:
    """Frames and their tracking, as recorded.

    Attributes:
        path: the file read (for messages).
        images: ``(n, rows, cols)`` pixels in the MF orientation.
        transforms: per-frame ``(n, 4, 4)`` maps by name (``"ProbeToTracker"`` ...), mm.
        transform_valid: per-frame status (True = OK) by name.
        timestamps: ``(n,)`` seconds (NaN where the file has none).
        image_valid: ``(n,)`` the frames' ``ImageStatus`` (True = OK).
        orientation: the file's ``UltrasoundImageOrientation``.
        header: the remaining (non per-frame) header fields.
    """

    path: str
    images: np.ndarray
    transforms: dict[str, np.ndarray]
    transform_valid: dict[str, np.ndarray]
    timestamps: np.ndarray
    image_valid: np.ndarray
    orientation: str = "MF"
    header: dict[str, str] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def frame_shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of one frame."""
        return int(self.images.shape[1]), int(self.images.shape[2])


def _status(value: str, where: str) -> bool:
    text = value.strip().upper()
    if text == VALID_STATUS:
        return True
    if text in INVALID_STATUSES:
        return False
    raise SequenceError(f"{where}: status {value!r} is neither {VALID_STATUS} nor one of {', '.join(INVALID_STATUSES)}")


def _to_mf(images: np.ndarray, orientation: str, where: str) -> np.ndarray:
    """Flip ``(n, rows, cols)`` frames from the file's orientation to MF."""
    code = orientation.strip().upper()[:2]
    if code not in ORIENTATIONS:
        raise SequenceError(f"{where}: field 'UltrasoundImageOrientation' is {orientation!r}, expected one of {ORIENTATIONS} (+ A/D)")
    if code[0] == "U":
        images = images[:, :, ::-1]
    if code[1] == "N":
        images = images[:, ::-1, :]
    return np.ascontiguousarray(images)


def _read_pixels(path: Path) -> tuple[np.ndarray, dict[str, str]]:
    """``(n, rows, cols)`` frames and the header dictionary, through SimpleITK."""
    import SimpleITK as sitk

    try:
        reader = sitk.ImageFileReader()
        reader.SetFileName(str(path))
        image = reader.Execute()
    except RuntimeError as err:
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        reason = next((line for line in lines if "rror" in line or "annot" in line), lines[-1] if lines else "")
        raise SequenceError(f"{path}: cannot read sequence ({reason})") from None
    header = {k: image.GetMetaData(k) for k in image.GetMetaDataKeys()}
    array = sitk.GetArrayFromImage(image)
    components = image.GetNumberOfComponentsPerPixel()
    if image.GetDimension() == 2 and components == 1:
        array = array[None]
    elif image.GetDimension() == 2 and components > 1 and header.get("Kinds", "").split()[-1:] == ["list"]:
        array = np.moveaxis(array, -1, 0)  # a NRRD 'list' axis read as pixel components
    elif image.GetDimension() != 3 or components != 1:
        raise SequenceError(
            f"{path}: expected a stack of 2-D gray frames, got a {image.GetDimension()}-D image with "
            f"{components} component(s) per pixel (field 'UltrasoundImageType' {header.get('UltrasoundImageType', 'unset')!r})"
        )
    if not (np.issubdtype(array.dtype, np.number) and not np.iscomplexobj(array)):
        raise SequenceError(f"{path}: pixel type {array.dtype} is not a real number type")
    return array, header


def read_sequence(path: str | Path) -> TrackedSequence:
    """Read a PLUS sequence file.

    Raises:
        SequenceError naming the file and field: unreadable file, no per-frame transform,
        a frame lacking a transform another frame has, fields for frames beyond the
        file's frame count (or frames without any field), a malformed matrix, status or
        timestamp, a transform marked OK that is not a finite invertible affine map.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: no such sequence file")
    images, header = _read_pixels(path)
    n = images.shape[0]
    per_frame: dict[str, dict[int, str]] = {}
    rest: dict[str, str] = {}
    for key, value in header.items():
        m = _FRAME_FIELD.match(key)
        if m:
            per_frame.setdefault(m.group(2), {})[int(m.group(1))] = value
        else:
            rest[key] = value
    names = sorted(k[: -len("Transform")] for k in per_frame if k.endswith("Transform"))
    if not names:
        raise SequenceError(f"{path}: no per-frame transform field (Seq_FrameNNNN_<From>To<To>Transform); not a tracked sequence")
    indices = sorted({i for values in per_frame.values() for i in values})
    if indices[-1] >= n or len(indices) != n:
        raise SequenceError(
            f"{path}: field 'DimSize' gives {n} frames but the per-frame fields name {len(indices)} frames "
            f"(Seq_Frame{indices[0]:04d} .. Seq_Frame{indices[-1]:04d}): the frame count does not match the transforms"
        )
    transforms: dict[str, np.ndarray] = {}
    valid: dict[str, np.ndarray] = {}
    for name in names:
        split_transform_name(name, f"{path}: field 'Seq_Frame0000_{name}Transform'")
        values, statuses = per_frame[name + "Transform"], per_frame.get(name + "TransformStatus", {})
        mats = np.tile(np.eye(4), (n, 1, 1))
        ok = np.ones(n, dtype=bool)
        for i in range(n):
            field_name = f"Seq_Frame{i:04d}_{name}Transform"
            if i not in values:
                raise SequenceError(f"{path}: frame {i} lacks field '{field_name}' (other frames have it)")
            if i in statuses:
                ok[i] = _status(statuses[i], f"{path}: field '{field_name}Status'")
            if ok[i]:
                mats[i] = check_affine(parse_matrix(values[i], f"{path}: field '{field_name}'"), f"{path}: field '{field_name}'")
        transforms[name] = mats
        valid[name] = ok
    timestamps = np.full(n, np.nan)
    for i, text in per_frame.get("Timestamp", {}).items():
        try:
            timestamps[i] = float(text)
        except ValueError:
            raise SequenceError(f"{path}: field 'Seq_Frame{i:04d}_Timestamp' is not a number: {text!r}") from None
    image_valid = np.ones(n, dtype=bool)
    for i, text in per_frame.get("ImageStatus", {}).items():
        image_valid[i] = _status(text, f"{path}: field 'Seq_Frame{i:04d}_ImageStatus'")
    orientation = rest.get("UltrasoundImageOrientation", "MF")
    images = _to_mf(images, orientation, str(path))
    return TrackedSequence(str(path), images, transforms, valid, timestamps, image_valid, orientation, rest)


def write_sequence(
    path: str | Path,
    images: np.ndarray,
    transforms: dict[str, np.ndarray],
    transform_valid: dict[str, np.ndarray] | None = None,
    timestamps: np.ndarray | None = None,
    image_valid: np.ndarray | None = None,
    extra: dict[str, str] | None = None,
) -> Path:
    """Write ``(n, rows, cols)`` MF frames and per-frame transforms as a PLUS sequence.

    ``.igs.mha`` / ``.seq.mha`` (MetaImage) or ``.igs.nrrd``, through SimpleITK, with the
    fields :func:`read_sequence` reads (``UltrasoundImageOrientation = MFA``).
    """
    import SimpleITK as sitk

    path = Path(path)
    images = np.asarray(images)
    if images.ndim != 3:
        raise SequenceError(f"{path}: frames must be an (n, rows, cols) array, got shape {images.shape}")
    n = images.shape[0]
    image = sitk.GetImageFromArray(images)
    image.SetMetaData("Kinds", "domain domain list")
    image.SetMetaData("UltrasoundImageOrientation", "MFA")
    image.SetMetaData("UltrasoundImageType", "BRIGHTNESS")
    for key, value in (extra or {}).items():
        image.SetMetaData(key, str(value))
    stamps = np.arange(n, dtype=float) if timestamps is None else np.asarray(timestamps, dtype=float)
    ok_image = np.ones(n, dtype=bool) if image_valid is None else np.asarray(image_valid, dtype=bool)
    for i in range(n):
        prefix = f"Seq_Frame{i:04d}_"
        for name, mats in transforms.items():
            split_transform_name(name, f"{path}: transform {name!r}")
            image.SetMetaData(prefix + name + "Transform", " ".join(f"{v:.9g}" for v in np.asarray(mats[i]).reshape(-1)))
            ok = True if transform_valid is None or name not in transform_valid else bool(transform_valid[name][i])
            image.SetMetaData(prefix + name + "TransformStatus", "OK" if ok else "INVALID")
        image.SetMetaData(prefix + "Timestamp", f"{stamps[i]:.6f}")
        image.SetMetaData(prefix + "ImageStatus", "OK" if ok_image[i] else "INVALID")
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(image, str(path), useCompression=True)
    return path
