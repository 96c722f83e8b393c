"""Scan conversion of convex-probe images: beam space -> a Cartesian image of the plane.

A :class:`~sono_mj.imaging.ConvexProbe` image is in beam space (column = beam at angle
``phi``, row = sample at depth ``s`` along it; :mod:`sono_mj.imaging`). The point of the
probe plane ``(y_P, z_P)`` on beam ``phi`` at depth ``s`` is
``(r sin(phi), r cos(phi) - R)`` with ``r = R + s`` (``R`` the radius, the apex at
``z_P = -R``). The inverse, used here for every Cartesian pixel centre ``(y, z)``:

    r = hypot(y, z + R),   phi = atan2(y, z + R),   s = r - R,
    column = (phi / angle + 1/2) w - 1/2,   row = s / depth * h - 1/2

(continuous beam-space indices), and the value is the bilinear interpolation of the
beam-space image there (``scipy.ndimage.map_coordinates``, order 1). Pixels outside the
fan (``|phi| > angle / 2`` or ``s`` outside ``[0, depth]``) are 0 and flagged by
:attr:`ScanConversion.inside`.

The Cartesian image (:class:`ScanConversion`) has square pixels of side ``pixel`` (default
the beam-space depth step), columns along +y_P and rows along +z_P as the linear
probe's image, and covers the fan's bounding box: ``y`` in ``+-(R + depth) sin(angle/2)``,
``z`` from the face's edge ``R cos(angle/2) - R`` to ``depth``. It is itself a probe
geometry (``shape``, ``plane_points``), so :func:`sono_mj.imaging.sample_plane` can sample
it directly (the reference the conversion is tested against), and its pixel-to-probe map
is affine: PLUS's ``ImageToProbe`` (:func:`sono_mj.acquire.image_to_probe_mm`), with the
fan as PLUS's clipping fan (:meth:`ScanConversion.plus_fan`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

from sono_mj.exceptions import ImagingError
from sono_mj.imaging import ConvexProbe


@dataclass(frozen=True)
class ScanConversion:
    """The Cartesian image of ``probe``'s fan on square pixels of ``pixel`` metres.

    Attributes:
        probe: the convex probe whose beam-space images are converted.
        pixel: side of a Cartesian pixel (m); ``None``: the beam-space depth step.
    """

    probe: ConvexProbe
    pixel: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.probe, ConvexProbe):
            raise ImagingError(f"scan conversion needs a ConvexProbe, got {type(self.probe).__name__}")
        if self.pixel is None:
            object.__setattr__(self, "pixel", self.probe.depth / self.probe.shape[0])
        if not (np.isfinite(self.pixel) and self.pixel > 0):
            raise ImagingError(f"scan conversion pixel must be a positive size (m), got {self.pixel!r}")

    # -- geometry -----------------------------------------------------------------------
    @property
    def _half_width(self) -> float:
        p = self.probe
        return (p.radius + p.depth) * np.sin(p.angle / 2)

    @property
    def _top(self) -> float:
        p = self.probe
        return p.radius * np.cos(p.angle / 2) - p.radius

    @cached_property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the Cartesian image."""
        rows = int(np.ceil((self.probe.depth - self._top) / self.pixel - 1e-9))
        cols = int(np.ceil(2 * self._half_width / self.pixel - 1e-9))
        return rows, cols

    @property
    def corner(self) -> tuple[float, float]:
        """``(y, z)`` (m) of the outer corner of pixel (0, 0) (its centre is half a pixel further)."""
        return -0.5 * self.shape[1] * self.pixel, self._top

    @cached_property
    def plane_points(self) -> np.ndarray:
        """``(h, w, 2)`` in-plane coordinates (y_P, z_P) in metres of every Cartesian pixel centre."""
        h, w = self.shape
        y0, z0 = self.corner
        y = y0 + (np.arange(w) + 0.5) * self.pixel
        z = z0 + (np.arange(h) + 0.5) * self.pixel
        return np.stack(np.broadcast_arrays(y[None, :], z[:, None]), axis=-1)

    @cached_property
    def _beam_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous beam-space (row, column) of every Cartesian pixel, and the fan mask."""
        p = self.probe
        h, w = p.shape
        y, z = self.plane_points[..., 0], self.plane_points[..., 1] + p.radius
        phi = np.arctan2(y, z)
        s = np.hypot(y, z) - p.radius
        inside = (np.abs(phi) <= p.angle / 2) & (s >= 0) & (s <= p.depth)
        rows = s / p.depth * h - 0.5
        cols = (phi / p.angle + 0.5) * w - 0.5
        return np.stack([rows, cols]), inside

    @property
    def inside(self) -> np.ndarray:
        """``(h, w)`` bool: the Cartesian pixels inside the fan."""
        return self._beam_coordinates[1]

    # -- conversion ---------------------------------------------------------------------
    def convert(self, beam_image: np.ndarray) -> np.ndarray:
        """The Cartesian image of a beam-space image (``probe.shape``), same dtype; 0 outside the fan."""
        beam_image = np.asarray(beam_image)
        if beam_image.shape != tuple(self.probe.shape):
            raise ImagingError(f"beam-space image must have the probe's shape {tuple(self.probe.shape)}, got {beam_image.shape}")
        coords, inside = self._beam_coordinates
        values = ndimage.map_coordinates(beam_image.astype(np.float32), coords[:, inside], order=1, mode="nearest", prefilter=False)
        out = np.zeros(self.shape, dtype=np.float32)
        out[inside] = values
        if np.issubdtype(beam_image.dtype, np.integer):
            info = np.iinfo(beam_image.dtype)
            return np.clip(np.rint(out), info.min, info.max).astype(beam_image.dtype)
        return out.astype(beam_image.dtype)

    def plus_fan(self) -> dict[str, str]:
        """PLUS ``<VolumeReconstruction>`` fan-clipping attributes of the Cartesian image (pixels).

        Pixel (col i, row j) has its centre at ``corner + (i + 1/2, j + 1/2) pixel``, so the
        apex ``(0, -R)`` is at ``col = -y0 / pixel - 1/2``, ``row = (-R - z0) / pixel - 1/2``.
        """
        p, (y0, z0) = self.probe, self.corner
        origin = (-y0 / self.pixel - 0.5, (-p.radius - z0) / self.pixel - 0.5)
        half = np.rad2deg(p.angle / 2)
        return {
            "FanAnglesDeg": f"{-half:.9g} {half:.9g}",
            "FanOriginPixel": f"{origin[0]:.9g} {origin[1]:.9g}",
            "FanRadiusStartPixel": f"{p.radius / self.pixel:.9g}",
            "FanRadiusStopPixel": f"{(p.radius + p.depth) / self.pixel:.9g}",
        }
