"""The patient's skin surface ``z = surface(x, y)`` extracted from a volume.

The paper: "for each pair of (x, y) in the volume V, we approximate the surface point as
the point with the largest z-coordinate whose gray value is not zero".

Real freehand reconstructions have gaps (the PLUS phantom is 71 % zero voxels), so the
raw per-column maximum is made robust in four documented steps:

1. *Raw heights*: for each column (i, j) the largest k with a non-zero voxel; columns
   with no data are holes.
2. *Outlier rejection*: a raw height more than ``outlier_mm`` below the median of its
   ``median_mm``-wide neighbourhood is a gap in the topmost layer (the column's first
   echo came from a deeper structure) and becomes a hole too.
3. *Footprint*: the columns where the patient is, i.e. columns with data, closed
   morphologically over ``closing_mm`` and with enclosed holes filled. Outside it the
   surface is extrapolated from the nearest footprint column (so ``height`` is finite
   everywhere), but :meth:`SurfaceMap.inside` reports it as off the patient.
4. *Hole filling and smoothing*: holes take the value of normalised Gaussian
   convolution of the valid heights (sigma ``smoothing_mm``), i.e. a locally weighted
   mean; then the whole map is smoothed with the same Gaussian, which removes the
   voxel staircase so the normal is well defined.

Heights are then queried anywhere with bilinear interpolation.

Orientation check: ultrasound attenuates with depth, so the tissue just under the skin
is brighter than the far end of each beam. If the 10 mm of data under the surface found
are darker on average than the 10 mm at the other end of the columns, the volume is
probably upside down (the "surface" is the far field) and a
:class:`SurfaceOrientationWarning` names the file and suggests the ``up`` to use.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sono_mj.exceptions import VolumeError
from sono_mj.volume import Volume


class SurfaceOrientationWarning(UserWarning):
    """The extracted surface looks like the far end of the beams (wrong ``up`` axis?)."""


@dataclass(frozen=True)
class SurfaceMap:
    """Skin height on the volume's (x, y) voxel grid, in world metres.

    Attributes:
        x0, y0: world x, y (m) of grid node (0, 0).
        dx, dy: grid spacing (m).
        heights: ``(nx, ny)`` world z (m) of the skin, finite everywhere.
        footprint: ``(nx, ny)`` bool, True where the patient is.
    """

    x0: float
    y0: float
    dx: float
    dy: float
    heights: np.ndarray
    footprint: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape  # type: ignore[return-value]

    @property
    def xs(self) -> np.ndarray:
        return self.x0 + self.dx * np.arange(self.heights.shape[0])

    @property
    def ys(self) -> np.ndarray:
        return self.y0 + self.dy * np.arange(self.heights.shape[1])

    def _grid_coords(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = (np.asarray(x, dtype=float) - self.x0) / self.dx
        v = (np.asarray(y, dtype=float) - self.y0) / self.dy
        nx, ny = self.heights.shape
        return np.clip(u, 0, nx - 1), np.clip(v, 0, ny - 1)

    def height(self, x: float | np.ndarray, y: float | np.ndarray) -> float | np.ndarray:
        """Skin z (m) at world (x, y), bilinear; clamped to the grid's edge outside it."""
        u, v = self._grid_coords(x, y)
        z = ndimage.map_coordinates(self.heights, [np.atleast_1d(u), np.atleast_1d(v)], order=1, mode="nearest")
        return float(z[0]) if np.ndim(x) == 0 and np.ndim(y) == 0 else z.reshape(np.shape(u))

    __call__ = height

    def gradient(self, x: float, y: float, half_width: float | None = None) -> np.ndarray:
        """(dz/dx, dz/dy) at (x, y), central differences of the interpolated surface over
        ``+- half_width`` (m; default half the grid spacing: the local slope; wider: the mean
        slope over ``2 half_width``)."""
        hx, hy = (0.5 * self.dx, 0.5 * self.dy) if half_width is None else (half_width, half_width)
        gx = (self.height(x + hx, y) - self.height(x - hx, y)) / (2 * hx)
        gy = (self.height(x, y + hy) - self.height(x, y - hy)) / (2 * hy)
        return np.array([gx, gy])

    def normal(self, x: float, y: float, half_width: float | None = None) -> np.ndarray:
        """Unit outward (upward) skin normal at (x, y), from :meth:`gradient` over ``half_width``."""
        gx, gy = self.gradient(x, y, half_width)
        n = np.array([-gx, -gy, 1.0])
        return n / np.linalg.norm(n)

    def inside(self, x: float | np.ndarray, y: float | np.ndarray) -> bool | np.ndarray:
        """Whether (x, y) lies over the patient (nearest footprint cell)."""
        u, v = self._grid_coords(x, y)
        inside_grid = (np.asarray(x) >= self.x0) & (np.asarray(x) <= self.xs[-1])
        inside_grid &= (np.asarray(y) >= self.y0) & (np.asarray(y) <= self.ys[-1])
        cell = self.footprint[np.rint(u).astype(int), np.rint(v).astype(int)]
        result = cell & inside_grid
        return bool(result) if np.ndim(result) == 0 else result

    def heightmap(self, resolution: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Export ``(xs, ys, z)`` for a height field or mesh; ``z[i, j]`` at ``(xs[i], ys[j])``.

        ``resolution`` (m) resamples the map onto a coarser or finer regular grid
        covering the same extent.
        """
        if resolution is None:
            return self.xs, self.ys, self.heights.copy()
        if resolution <= 0:
            raise ValueError(f"heightmap resolution must be positive, got {resolution}")
        xs = np.linspace(self.xs[0], self.xs[-1], max(2, int(round((self.xs[-1] - self.xs[0]) / resolution)) + 1))
        ys = np.linspace(self.ys[0], self.ys[-1], max(2, int(round((self.ys[-1] - self.ys[0]) / resolution)) + 1))
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        return xs, ys, self.height(gx, gy)


def raw_surface(volume: Volume) -> np.ndarray:
    """The paper's definition: per column the largest k with non-zero gray (-1 if none)."""
    nonzero = volume.data != 0
    nz = nonzero.shape[2]
    top = nz - 1 - np.argmax(nonzero[:, :, ::-1], axis=2)
    return np.where(nonzero.any(axis=2), top, -1)


def near_far_brightness(volume: Volume, slab_mm: float = 10.0) -> tuple[float, float]:
    """Mean gray of the ``slab_mm`` of data under the surface and at the far end of the columns."""
    nonzero = volume.data != 0
    top = raw_surface(volume)
    bottom = np.argmax(nonzero, axis=2)
    n = max(1, int(round(slab_mm * 1e-3 / volume.spacing[2])))
    k = np.arange(volume.shape[2])[None, None, :]
    near = (k <= top[..., None]) & (k > (top - n)[..., None]) & nonzero
    far = (k >= bottom[..., None]) & (k < (bottom + n)[..., None]) & nonzero
    return float(volume.data[near].mean()), float(volume.data[far].mean())


def _normalized_convolution(values: np.ndarray, weights: np.ndarray, sigma: tuple[float, float]) -> np.ndarray:
    num = ndimage.gaussian_filter(values * weights, sigma, mode="nearest")
    den = ndimage.gaussian_filter(weights.astype(float), sigma, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def extract_surface(
    volume: Volume,
    smoothing_mm: float = 1.0,
    median_mm: float = 5.0,
    outlier_mm: float = 3.0,
    closing_mm: float = 4.0,
    check_orientation: bool = True,
) -> SurfaceMap:
    """Extract the skin surface of ``volume`` (see the module docstring for the steps).

    Args:
        smoothing_mm: Gaussian sigma of hole filling and final smoothing.
        median_mm: width of the median window of the outlier test.
        outlier_mm: a raw height this far below the local median is a hole.
        closing_mm: morphological closing radius of the footprint.
        check_orientation: warn if the volume looks upside down (module docstring).

    Raises:
        VolumeError: if no column has data or the surface is implausible (see below).
    """
    where = volume.metadata.get("source", volume.name)
    dx, dy, dz = volume.spacing
    top = raw_surface(volume)
    valid = top >= 0
    if not valid.any():
        raise VolumeError(f"{where}: no column has a non-zero voxel; cannot extract a surface")
    z = volume.origin[2] + dz * top.astype(float)
    if check_orientation:
        near, far = near_far_brightness(volume)
        if near < far:
            up = volume.metadata.get("up", "+z")
            flipped = ("-" if up[0] == "+" else "+") + up[1]
            warnings.warn(
                f"{where}: the data under the extracted surface (mean gray {near:.0f}) is darker than at the far "
                f"end of the beams ({far:.0f}); the volume looks upside down — load it with up={flipped!r}?",
                SurfaceOrientationWarning,
                stacklevel=2,
            )

    # 2. outliers: holes in the topmost layer show as pits below the local median.
    size = (max(3, int(round(median_mm * 1e-3 / dx)) | 1), max(3, int(round(median_mm * 1e-3 / dy)) | 1))
    nearest = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    local = ndimage.median_filter(z[tuple(nearest)], size=size, mode="nearest")
    valid &= z >= local - outlier_mm * 1e-3

    # 3. footprint of the patient.
    radius = (max(1, int(round(closing_mm * 1e-3 / dx))), max(1, int(round(closing_mm * 1e-3 / dy))))
    structure = np.ones((2 * radius[0] + 1, 2 * radius[1] + 1), dtype=bool)
    footprint = ndimage.binary_closing(np.pad(top >= 0, [(radius[0],) * 2, (radius[1],) * 2]), structure)
    footprint = ndimage.binary_fill_holes(footprint[radius[0] : -radius[0], radius[1] : -radius[1]])

    # 4. fill holes by normalised convolution, growing until everything is covered.
    sigma = (smoothing_mm * 1e-3 / dx, smoothing_mm * 1e-3 / dy)
    heights = np.where(valid, z, 0.0)
    grow = sigma
    fill = _normalized_convolution(heights, valid, grow)
    while not np.all(np.isfinite(fill)) or np.any(~valid & ~np.isfinite(fill)):
        grow = (grow[0] * 2, grow[1] * 2)
        fill = np.where(np.isfinite(fill), fill, _normalized_convolution(heights, valid, grow))
        if grow[0] > 4 * max(heights.shape):
            break
    # Far-away holes (normalised weights underflow) take the nearest valid height.
    if not np.all(np.isfinite(fill)):
        idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
        fill = np.where(np.isfinite(fill), fill, z[tuple(idx)])
    heights = np.where(valid, z, fill)
    heights = ndimage.gaussian_filter(heights, sigma, mode="nearest")

    if not np.all(np.isfinite(heights)):
        raise VolumeError(f"{where}: surface extraction produced non-finite heights")
    return SurfaceMap(
        x0=float(volume.origin[0]),
        y0=float(volume.origin[1]),
        dx=float(dx),
        dy=float(dy),
        heights=heights,
        footprint=footprint,
    )
