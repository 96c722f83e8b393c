"""Probe imaging: sampling a 2-D ultrasound image from a volume at a probe pose.

The image plane is the probe's ``y_P z_P`` plane (the paper, Sec. III-A; :mod:`sono_mj.pose`). Image rows run along
depth (+z_P, row 0 at the probe face), columns along the array (+y_P).

Two geometries:

* :class:`LinearProbe` -- the paper's rectangular image: ``width`` along y_P by
  ``depth`` along z_P. Pixel (r, c) sits at
  ``y = ((c + 0.5) / w - 0.5) * width`` and ``z = (r + 0.5) / h * depth``.
* :class:`ConvexProbe` -- a curved array of radius ``radius`` whose centre of
  curvature (the apex) lies ``radius`` behind the face centre; beams fan out over
  ``angle``. The image is in *beam space* (before scan conversion), as a scanner forms
  it and as the confidence map expects (one column per scanline): column c is the beam
  at ``phi = ((c + 0.5) / w - 0.5) * angle`` and row r the sample at depth
  ``s = (r + 0.5) / h * depth`` along it, i.e. at
  ``apex + (radius + s) (sin(phi) y_P + cos(phi) z_P)`` with ``apex = p - radius z_P``.

Gray values are interpolated trilinearly; points outside the volume give 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np
from scipy import ndimage

from sono_mj.exceptions import ImagingError
from sono_mj.pose import ProbePose
from sono_mj.volume import Volume

#: The paper's image size (rows, columns).
IMAGE_SHAPE = (150, 150)


@dataclass(frozen=True)
class LinearProbe:
    """Rectangular image ``width`` x ``depth`` (m) on ``shape`` = (rows, columns) pixels.

    Default 80 mm x 80 mm on 150 x 150 pixels (0.53 mm pixels, about the 0.5 mm voxels
    of the paper's volumes; deep enough for the laminae at 40-60 mm).
    """

    width: float = 0.080
    depth: float = 0.080
    shape: tuple[int, int] = IMAGE_SHAPE

    def __post_init__(self) -> None:
        _check_shape(self.shape)
        if not (self.width > 0 and self.depth > 0):
            raise ImagingError(f"probe width and depth must be positive (m), got {self.width}, {self.depth}")

    @cached_property
    def plane_points(self) -> np.ndarray:
        """``(h, w, 2)`` in-plane coordinates (y_P, z_P) in metres of every pixel."""
        h, w = self.shape
        y = ((np.arange(w) + 0.5) / w - 0.5) * self.width
        z = (np.arange(h) + 0.5) / h * self.depth
        return np.stack(np.broadcast_arrays(y[None, :], z[:, None]), axis=-1)


@dataclass(frozen=True)
class ConvexProbe:
    """Convex (curved-array) probe, beam-space image. Defaults: a C5-1B-class probe.

    ``radius`` 50 mm (published convex abdominal probes: 40-61 mm), ``angle`` 70 deg
    field of view (56-75 deg), ``depth`` 90 mm (lumbar imaging depth 8-10 cm).
    """

    radius: float = 0.050
    angle: float = np.deg2rad(70.0)
    depth: float = 0.090
    shape: tuple[int, int] = IMAGE_SHAPE

    def __post_init__(self) -> None:
        _check_shape(self.shape)
        if not (self.radius > 0 and self.depth > 0 and 0 < self.angle < np.pi):
            raise ImagingError(
                f"convex probe needs radius > 0, depth > 0 and 0 < angle < 180 deg, got "
                f"{self.radius} m, {self.depth} m, {np.rad2deg(self.angle):.1f} deg"
            )

    @cached_property
    def plane_points(self) -> np.ndarray:
        h, w = self.shape
        phi = ((np.arange(w) + 0.5) / w - 0.5) * self.angle
        s = (np.arange(h) + 0.5) / h * self.depth
        r = self.radius + s[:, None]
        y = r * np.sin(phi)[None, :]
        z = r * np.cos(phi)[None, :] - self.radius
        return np.stack([y, z], axis=-1)


ProbeGeometry = LinearProbe | ConvexProbe


def _check_shape(shape: tuple[int, int]) -> None:
    if len(shape) != 2 or any(int(n) != n or n < 2 for n in shape):
        raise ImagingError(f"image shape must be two integers >= 2 (rows, columns), got {shape!r}")


def make_probe(kind: str = "linear", shape: tuple[int, int] = IMAGE_SHAPE, **params: float) -> ProbeGeometry:
    """Probe geometry by name, ``"linear"`` (the paper's) or ``"convex"`` (C5-1B class)."""
    if kind == "linear":
        return LinearProbe(shape=tuple(shape), **params)
    if kind == "convex":
        return ConvexProbe(shape=tuple(shape), **params)
    raise ImagingError(f"probe geometry must be 'linear' or 'convex', got {kind!r}")


def pixel_positions(pose: ProbePose, probe: ProbeGeometry) -> np.ndarray:
    """World positions ``(h, w, 3)`` of every pixel of the image at ``pose``."""
    yz = probe.plane_points
    return pose.position + yz[..., :1] * pose.y_axis + yz[..., 1:] * pose.z_axis


_FLAT_CACHE: dict[ProbeGeometry, np.ndarray] = {}


def _flat_plane_points(probe: ProbeGeometry) -> np.ndarray:
    """``(2, h*w)`` in-plane coordinates, cached per geometry (they never change)."""
    flat = _FLAT_CACHE.get(probe)
    if flat is None:
        flat = np.ascontiguousarray(probe.plane_points.reshape(-1, 2).T)
        _FLAT_CACHE[probe] = flat
    return flat


def sample_plane(
    volume: Volume, pose: ProbePose, probe: ProbeGeometry | None = None, depth_map: Callable[[np.ndarray], np.ndarray] | None = None
) -> np.ndarray:
    """The ultrasound image ``(h, w)`` float32 seen by ``probe`` at ``pose``.

    Trilinear interpolation of the voxel grid; 0 outside the volume. One vectorised
    call, no Python loop over pixels. ``depth_map`` (optional) remaps each pixel's depth
    ``z`` along ``z_P`` to the depth sampled in the volume (tissue compression,
    :mod:`sono_mj.compression`).
    """
    probe = probe or LinearProbe()
    points = _flat_plane_points(probe)
    if depth_map is not None:
        points = np.stack([points[0], depth_map(points[1])])
    # index = (p + y * y_P + z * z_P - origin) / spacing, as one (3, 2) @ (2, N) product.
    axes = np.stack([pose.y_axis, pose.z_axis], axis=1) / volume.spacing[:, None]
    coords = axes @ points + ((pose.position - volume.origin) / volume.spacing)[:, None]
    values = ndimage.map_coordinates(volume.data, coords, order=1, mode="constant", cval=0.0, output=np.float32, prefilter=False)
    return values.reshape(probe.shape)


def sample_image(
    volume: Volume, pose: ProbePose, probe: ProbeGeometry | None = None, depth_map: Callable[[np.ndarray], np.ndarray] | None = None
) -> np.ndarray:
    """:func:`sample_plane` rounded to uint8 gray values (the observation's type)."""
    return np.clip(np.rint(sample_plane(volume, pose, probe, depth_map)), 0, 255).astype(np.uint8)
