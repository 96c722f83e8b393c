"""The parts of a PLUS device-set configuration (XML) that volume reconstruction needs.

``<CoordinateDefinitions>`` holds fixed transforms (``<Transform From="Image"
To="Probe" Matrix="16 numbers"/>``: the image-to-probe calibration, in mm per pixel,
scale and shear allowed); ``<VolumeReconstruction>`` the parameters, read with PLUS's
names and defaults:

=======================  ==================================================  ==========
attribute                meaning                                             default
=======================  ==================================================  ==========
OutputSpacing            voxel size (mm), 3 numbers                          required
OutputOrigin             position of voxel (0, 0, 0) in the reference (mm)   from frames
OutputExtent             6 ints ``i0 i1 j0 j1 k0 k1`` (inclusive)            from frames
ClipRectangleOrigin/Size the pixels used, ``col row`` / ``cols rows``        whole frame
FanAnglesDeg             fan clipping: ``left right`` angles (deg) from +row  no fan
FanOriginPixel           the fan's apex, ``col row`` (pixels)                0 0
FanRadiusStart/StopPixel the fan's radii (pixels)                            0 / 500
Interpolation            ``LINEAR`` (trilinear splat) or ``NEAREST_NEIGHBOR`` LINEAR
CompoundingMode          ``MEAN`` (the only mode implemented here)           MEAN
FillHoles                ``ON``/``OFF``; ``<HoleFilling>`` holds the elements OFF
ImageCoordinateFrame     the frames' pixel frame                             Image
ReferenceCoordinateFrame the output frame                                    Reference
=======================  ==================================================  ==========

Fan clipping follows PLUS's paste rule: with ``x = col - col_o``, ``y = row - row_o``
a pixel is used when ``y >= 0``, ``tan(left) <= x / y <= tan(right)`` and
``start^2 <= x^2 + y^2 <= stop^2`` (square pixels; both angles 0 = no fan).
Only ``STICK`` hole-filling elements (``StickLengthLimit``, ``NumberOfSticksToUse``), no
``SkipInterval`` > 1 and no ``PixelRejectionThreshold`` are implemented; a configuration asking for anything else
is refused with the attribute named, rather than reconstructed differently.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sono_mj.exceptions import SequenceError
from sono_mj.plus.transforms import check_affine, parse_matrix


@dataclass(frozen=True)
class StickFilling:
    """PLUS's STICK hole filling: interpolate along the best of 13 line directions."""

    length_limit: int = 9
    sticks_to_use: int = 1


@dataclass(frozen=True)
class ReconstructionConfig:
    """``<VolumeReconstruction>``, lengths in mm."""

    output_spacing: tuple[float, float, float]
    output_origin: tuple[float, float, float] | None = None
    output_extent: tuple[int, int, int, int, int, int] | None = None
    clip_origin: tuple[int, int] = (0, 0)
    clip_size: tuple[int, int] | None = None
    fan_angles_deg: tuple[float, float] | None = None
    fan_origin: tuple[float, float] = (0.0, 0.0)
    fan_radii: tuple[float, float] = (0.0, 500.0)
    interpolation: str = "linear"
    compounding: str = "mean"
    hole_filling: tuple[StickFilling, ...] = ()
    image_frame: str = "Image"
    reference_frame: str = "Reference"


@dataclass(frozen=True)
class DeviceSet:
    """A device-set file: its fixed transforms (``"ImageToProbe"`` -> 4 x 4) and parameters."""

    path: str
    transforms: dict[str, np.ndarray] = field(default_factory=dict)
    reconstruction: ReconstructionConfig | None = None


def _numbers(element: ET.Element, name: str, count: int, kind: type, where: str):
    text = element.get(name)
    if text is None:
        return None
    try:
        values = tuple(kind(float(v)) if kind is int else kind(v) for v in text.split())
    except ValueError:
        raise SequenceError(f"{where}: attribute '{name}' is not {count} numbers: {text!r}") from None
    if len(values) != count or not all(np.isfinite(values)):
        raise SequenceError(f"{where}: attribute '{name}' must be {count} finite numbers, got {text!r}")
    return values


def _choice(element: ET.Element, name: str, options: dict[str, str], default: str, where: str) -> str:
    text = element.get(name)
    if text is None:
        return default
    if text.upper() not in options:
        raise SequenceError(f"{where}: attribute '{name}' is {text!r}; supported: {', '.join(options)}")
    return options[text.upper()]


def _reconstruction(element: ET.Element, where: str) -> ReconstructionConfig:
    spacing = _numbers(element, "OutputSpacing", 3, float, where)
    if spacing is None:
        raise SequenceError(f"{where}: attribute 'OutputSpacing' is required")
    if min(spacing) <= 0:
        raise SequenceError(f"{where}: attribute 'OutputSpacing' must be positive, got {spacing}")
    extent = _numbers(element, "OutputExtent", 6, int, where)
    if extent is not None and any(extent[2 * a + 1] < extent[2 * a] for a in range(3)):
        raise SequenceError(f"{where}: attribute 'OutputExtent' must list min <= max per axis, got {extent}")
    clip_size = _numbers(element, "ClipRectangleSize", 2, int, where)
    if clip_size is not None and min(clip_size) <= 0:
        clip_size = None  # PLUS: a zero clip size means no clipping
    fan = _numbers(element, "FanAnglesDeg", 2, float, where) or _numbers(element, "FanAngles", 2, float, where)
    if fan is not None and not (all(np.isfinite(fan)) and all(-90.0 < a < 90.0 for a in fan)):
        raise SequenceError(f"{where}: attribute 'FanAnglesDeg' must be two angles in (-90, 90) deg, got {fan}")
    fan_origin = _numbers(element, "FanOriginPixel", 2, float, where) or _numbers(element, "FanOrigin", 2, float, where) or (0.0, 0.0)
    start = _numbers(element, "FanRadiusStartPixel", 1, float, where)
    stop = _numbers(element, "FanRadiusStopPixel", 1, float, where) or _numbers(element, "FanDepth", 1, float, where)
    fan_radii = (start[0] if start else 0.0, stop[0] if stop else 500.0)
    if not (0.0 <= fan_radii[0] <= fan_radii[1]):
        raise SequenceError(f"{where}: attributes 'FanRadiusStartPixel' / 'FanRadiusStopPixel' must satisfy 0 <= start <= stop, got {fan_radii}")
    skip = _numbers(element, "SkipInterval", 1, int, where)
    if skip is not None and skip[0] > 1:
        raise SequenceError(f"{where}: attribute 'SkipInterval' = {skip[0]} is not supported (every valid frame is used)")
    if element.get("PixelRejectionThreshold") is not None:
        raise SequenceError(f"{where}: attribute 'PixelRejectionThreshold' is not supported")
    compounding = _choice(element, "CompoundingMode", {"MEAN": "mean"}, "mean", where)
    fill = _choice(element, "FillHoles", {"ON": "on", "OFF": "off"}, "off", where) == "on"
    elements: list[StickFilling] = []
    if fill:
        holes = element.find("HoleFilling")
        if holes is None:
            raise SequenceError(f"{where}: FillHoles=\"ON\" needs a <HoleFilling> element")
        for item in holes.findall("HoleFillingElement"):
            kind = (item.get("Type") or "").upper()
            if kind != "STICK":
                raise SequenceError(f"{where}: HoleFillingElement Type {item.get('Type')!r} is not supported (only STICK)")
            limit = _numbers(item, "StickLengthLimit", 1, int, where)
            count = _numbers(item, "NumberOfSticksToUse", 1, int, where)
            if limit is None or count is None or limit[0] < 2 or count[0] < 1:
                raise SequenceError(f"{where}: STICK needs StickLengthLimit >= 2 and NumberOfSticksToUse >= 1")
            elements.append(StickFilling(limit[0], count[0]))
    return ReconstructionConfig(
        output_spacing=spacing,
        output_origin=_numbers(element, "OutputOrigin", 3, float, where),
        output_extent=extent,
        clip_origin=_numbers(element, "ClipRectangleOrigin", 2, int, where) or (0, 0),
        clip_size=clip_size,
        fan_angles_deg=tuple(fan) if fan is not None and any(fan) else None,  # type: ignore[arg-type]
        fan_origin=tuple(fan_origin),  # type: ignore[arg-type]
        fan_radii=fan_radii,
        interpolation=_choice(element, "Interpolation", {"LINEAR": "linear", "NEAREST_NEIGHBOR": "nearest"}, "linear", where),
        compounding=compounding,
        hole_filling=tuple(elements),
        image_frame=element.get("ImageCoordinateFrame", "Image"),
        reference_frame=element.get("ReferenceCoordinateFrame", "Reference"),
    )


def read_device_set(path: str | Path) -> DeviceSet:
    """Read the fixed transforms and the reconstruction parameters of a device-set XML.

    Raises:
        SequenceError naming the file and element/attribute: missing or malformed file, a
        ``<Transform>`` without From/To/Matrix, a matrix that is not a finite invertible
        affine map, a transform defined twice, bad or unsupported reconstruction attributes.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: no such device-set configuration file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise SequenceError(f"{path}: not valid XML ({err})") from None
    transforms: dict[str, np.ndarray] = {}
    definitions = root.find("CoordinateDefinitions")
    for item in definitions.findall("Transform") if definitions is not None else []:
        a, b, text = item.get("From"), item.get("To"), item.get("Matrix")
        if not a or not b or text is None:
            raise SequenceError(f"{path}: CoordinateDefinitions/Transform needs From, To and Matrix, got {dict(item.attrib)}")
        name = f"{a}To{b}"
        where = f"{path}: CoordinateDefinitions/Transform {name} attribute 'Matrix'"
        if name in transforms:
            raise SequenceError(f"{path}: CoordinateDefinitions defines {name} twice")
        transforms[name] = check_affine(parse_matrix(text, where), where)
    recon = root.find("VolumeReconstruction")
    config = _reconstruction(recon, f"{path}: VolumeReconstruction") if recon is not None else None
    return DeviceSet(str(path), transforms, config)
