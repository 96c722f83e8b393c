"""Volumes from tracked frame sequences (PLUS-compatible and squared-distance weighted).

``python -m sono_mj.reconstruct SEQUENCE --config XML --out VOLUME [--method plus|sdw]
[--spacing MM] [--preview PNG]`` reads a PLUS sequence and device set
(:mod:`sono_mj.plus`), maps every pixel of every valid frame into the output frame
(``Reference`` unless the configuration or ``--frame`` names another) and writes the
volume, see ``docs/reconstruction.md``.

Grid (as PLUS): voxel (0, 0, 0) at the minimum corner, over all valid frames, of the
clip rectangle's corner pixels mapped to the output frame, ``n = floor(range / s) + 1``
voxels per axis (the PLUS release that wrote the shipped phantom), unless the
configuration gives ``OutputOrigin`` and ``OutputExtent``.

Methods, with ``p`` a pixel's continuous voxel index and ``v`` its gray value:

* ``plus``, ``Interpolation="NEAREST_NEIGHBOR"``: ``v`` goes to voxel ``round(p)``;
  ``Interpolation="LINEAR"``: to the 8 voxels around ``p`` with the trilinear weights
  ``w = prod_a (1 - |p_a - i_a|)`` (a pixel is dropped when any of them lies outside).
  Mean compounding: ``V = round(sum w v / sum w)``. With ``FillHoles="ON"``, voxels of
  total weight ``sum w < 1`` are holes and get PLUS's STICK value: along each of 13
  directions the nearest voxels with weight on both sides, ``fwd`` and ``rvs`` steps
  away (``fwd + rvs < StickLengthLimit``), give ``(1 - a) V_rvs + a V_fwd`` with PLUS's
  ``a = (rvs + 1) / (fwd + rvs + 1)``, and the stick of largest
  ``mean(endpoint weight) / ((fwd + rvs + 1) |direction|)`` wins (ties averaged); the
  value is truncated to the voxel type; a hole no stick spans becomes 0.
* ``sdw``, the paper's squared-distance weighting (Huang et al., Ultrasonics 2005): each
  voxel is the weighted mean of the pixels within ``radius`` (mm) of its centre,
  ``w = 1 / (d + alpha)^2`` (``alpha`` > 0 keeps a pixel on a voxel centre finite);
  voxels with no pixel within the radius stay 0 (the radius is the hole filling).

Files: the volume is written in the output frame's axes (identity direction, mm, as
PLUS writes it) with a goal sidecar whose ``up`` field tells :func:`sono_mj.load_volume`
which axis points out of the patient. By default ``up`` is the output axis most nearly
opposite the mean beam direction (the image's +row axis); ``--up`` overrides it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numba
import numpy as np
from scipy import ndimage

from sono_mj.exceptions import SequenceError
from sono_mj.plus import DeviceSet, ReconstructionConfig, TrackedSequence, image_to_frame, read_device_set, read_sequence
from sono_mj.pose import ProbePose
from sono_mj.volume import Volume, canonicalize, save_volume

METHODS = ("plus", "sdw")
#: The 13 line directions of PLUS's STICK hole filling (one of each +/- pair).
STICKS = np.array(
    [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, -1, 0], [1, 0, -1], [0, 1, -1],
     [1, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1]],
    dtype=np.int64,
)
#: Fixed-point scale of PLUS's accumulation buffer (weight 1 = 256, capped at 65535).
ACCUMULATION_UNIT = 256.0


# -- kernels (one frame at a time, voxel index = affine @ (col, row, 1)) --------------
# ``proj`` (2 x 4): a voxel index's (col, row) in the frame's image plane, the pseudo-inverse
# of the affine (:func:`image_projection`); ``clip`` False skips the imaged-region test.
@numba.njit(cache=True, nogil=True, inline="always")
def _imaged(proj, mask, rect, x, y, z):
    col = int(math.floor(proj[0, 0] * x + proj[0, 1] * y + proj[0, 2] * z + proj[0, 3] + 0.5))
    row = int(math.floor(proj[1, 0] * x + proj[1, 1] * y + proj[1, 2] * z + proj[1, 3] + 0.5))
    return rect[0] <= col <= rect[1] and rect[2] <= row <= rect[3] and mask[row, col]


_NO_PROJECTION = np.zeros((2, 4))  # the kernels' placeholder when clip_to_image is off


def image_projection(affine: np.ndarray) -> np.ndarray:
    """2 x 4 ``P`` with ``(col, row) = P @ (i, j, k, 1)``: a voxel index projected
    orthogonally (in voxel units) onto the frame's image plane, ``A = affine``:
    ``P = [pinv(A[:, :2]), -pinv(A[:, :2]) A[:, 2]]``."""
    inv = np.linalg.pinv(affine[:, :2])
    return np.ascontiguousarray(np.c_[inv, -inv @ affine[:, 2]])


@numba.njit(cache=True, nogil=True)
def _paste_nearest(image, mask, rect, affine, proj, clip, vsum, wsum):
    nx, ny, nz = wsum.shape
    for j in range(rect[2], rect[3] + 1):
        bx = affine[0, 1] * j + affine[0, 2]
        by = affine[1, 1] * j + affine[1, 2]
        bz = affine[2, 1] * j + affine[2, 2]
        for i in range(rect[0], rect[1] + 1):
            if not mask[j, i]:
                continue
            ix = int(math.floor(bx + affine[0, 0] * i + 0.5))
            iy = int(math.floor(by + affine[1, 0] * i + 0.5))
            iz = int(math.floor(bz + affine[2, 0] * i + 0.5))
            if 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz:
                if clip and not _imaged(proj, mask, rect, ix, iy, iz):
                    continue
                vsum[ix, iy, iz] += image[j, i]
                wsum[ix, iy, iz] += 1.0


@numba.njit(cache=True, nogil=True)
def _paste_linear(image, mask, rect, affine, proj, clip, vsum, wsum):
    nx, ny, nz = wsum.shape
    for j in range(rect[2], rect[3] + 1):
        bx = affine[0, 1] * j + affine[0, 2]
        by = affine[1, 1] * j + affine[1, 2]
        bz = affine[2, 1] * j + affine[2, 2]
        for i in range(rect[0], rect[1] + 1):
            if not mask[j, i]:
                continue
            px = bx + affine[0, 0] * i
            py = by + affine[1, 0] * i
            pz = bz + affine[2, 0] * i
            x0 = math.floor(px)
            y0 = math.floor(py)
            z0 = math.floor(pz)
            fx = px - x0
            fy = py - y0
            fz = pz - z0
            ix, iy, iz = int(x0), int(y0), int(z0)
            if ix < 0 or iy < 0 or iz < 0:
                continue
            if ix + (fx != 0) >= nx or iy + (fy != 0) >= ny or iz + (fz != 0) >= nz:
                continue
            v = image[j, i]
            for cx in range(2):
                wx = fx if cx else 1.0 - fx
                if wx == 0.0:
                    continue
                for cy in range(2):
                    wy = fy if cy else 1.0 - fy
                    if wy == 0.0:
                        continue
                    for cz in range(2):
                        wz = fz if cz else 1.0 - fz
                        if wz == 0.0:
                            continue
                        if clip and not _imaged(proj, mask, rect, ix + cx, iy + cy, iz + cz):
                            continue
                        w = wx * wy * wz
                        vsum[ix + cx, iy + cy, iz + cz] += w * v
                        wsum[ix + cx, iy + cy, iz + cz] += w


@numba.njit(cache=True, nogil=True)
def _paste_sdw(image, mask, rect, affine, proj, clip, spacing, radius, alpha, vsum, wsum):
    nx, ny, nz = wsum.shape
    hx, hy, hz = radius / spacing[0], radius / spacing[1], radius / spacing[2]
    r2 = radius * radius
    for j in range(rect[2], rect[3] + 1):
        bx = affine[0, 1] * j + affine[0, 2]
        by = affine[1, 1] * j + affine[1, 2]
        bz = affine[2, 1] * j + affine[2, 2]
        for i in range(rect[0], rect[1] + 1):
            if not mask[j, i]:
                continue
            px = bx + affine[0, 0] * i
            py = by + affine[1, 0] * i
            pz = bz + affine[2, 0] * i
            v = image[j, i]
            for ix in range(max(0, int(math.ceil(px - hx))), min(nx - 1, int(math.floor(px + hx))) + 1):
                dx2 = ((ix - px) * spacing[0]) ** 2
                for iy in range(max(0, int(math.ceil(py - hy))), min(ny - 1, int(math.floor(py + hy))) + 1):
                    dxy2 = dx2 + ((iy - py) * spacing[1]) ** 2
                    if dxy2 > r2:
                        continue
                    for iz in range(max(0, int(math.ceil(pz - hz))), min(nz - 1, int(math.floor(pz + hz))) + 1):
                        d2 = dxy2 + ((iz - pz) * spacing[2]) ** 2
                        if d2 <= r2:
                            if clip and not _imaged(proj, mask, rect, ix, iy, iz):
                                continue
                            w = 1.0 / (math.sqrt(d2) + alpha) ** 2
                            vsum[ix, iy, iz] += w * v
                            wsum[ix, iy, iz] += w


@numba.njit(cache=True, nogil=True)
def _fill_sticks(values, acc, near, sticks, limit, n_use, out):
    """PLUS's STICK filling of the voxels with ``acc`` < 256 (``acc``: fixed-point weights).

    ``near``: False where no stick can span the hole (see :func:`fill_sticks`): it stays 0
    without searching."""
    nx, ny, nz = values.shape
    n_sticks = sticks.shape[0]
    stick_values = np.zeros(n_sticks)
    stick_weights = np.zeros(n_sticks)
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                if acc[x, y, z] >= 256:
                    out[x, y, z] = values[x, y, z]
                    continue
                if not near[x, y, z]:
                    out[x, y, z] = 0.0
                    continue
                for s in range(n_sticks):
                    dx, dy, dz = sticks[s, 0], sticks[s, 1], sticks[s, 2]
                    stick_weights[s] = 0.0
                    fwd = 0
                    xt, yt, zt = x, y, z
                    for step in range(1, limit):
                        xt += dx
                        yt += dy
                        zt += dz
                        if xt < 0 or yt < 0 or zt < 0 or xt >= nx or yt >= ny or zt >= nz:
                            break
                        if acc[xt, yt, zt] != 0:
                            fwd = step
                            break
                    if fwd == 0:
                        continue
                    fwd_val, fwd_acc = values[xt, yt, zt], acc[xt, yt, zt]
                    rvs = 0
                    xt, yt, zt = x, y, z
                    for step in range(1, limit - fwd):
                        xt -= dx
                        yt -= dy
                        zt -= dz
                        if xt < 0 or yt < 0 or zt < 0 or xt >= nx or yt >= ny or zt >= nz:
                            break
                        if acc[xt, yt, zt] != 0:
                            rvs = step
                            break
                    if rvs == 0:
                        continue
                    total = fwd + rvs + 1.0
                    w_fwd = (rvs + 1.0) / total
                    length = total * math.sqrt(dx * dx + dy * dy + dz * dz)
                    stick_weights[s] = (fwd_acc + acc[xt, yt, zt]) / (2.0 * 256.0) / length
                    stick_values[s] = math.floor((1.0 - w_fwd) * values[xt, yt, zt] + w_fwd * fwd_val)
                used = 0
                num = 0.0
                den = 0.0
                while used < n_use:
                    best = 0.0
                    for s in range(n_sticks):
                        if stick_weights[s] > best:
                            best = stick_weights[s]
                    if best == 0.0:
                        break
                    for s in range(n_sticks):
                        if stick_weights[s] == best:
                            num += stick_values[s] * best
                            den += best
                            used += 1
                            stick_weights[s] = 0.0
                out[x, y, z] = math.floor(num / den) if den > 0 else 0.0


def fill_sticks(values: np.ndarray, acc: np.ndarray, length_limit: int, sticks_to_use: int) -> np.ndarray:
    """One STICK hole-filling pass (see the module docstring) over ``values`` with the
    fixed-point weights ``acc``. A stick spans the hole with ``fwd + rvs <= length_limit - 1``
    steps, and a hole ``d`` steps (Chebyshev) from the nearest voxel with weight has
    ``fwd, rvs >= d``: holes with ``d > (length_limit - 1) // 2`` are left 0 without a search."""
    reach = (int(length_limit) - 1) // 2
    near = ndimage.maximum_filter(acc > 0, size=2 * reach + 1, mode="constant")
    out = np.zeros_like(values, dtype=np.float64)
    _fill_sticks(values.astype(np.float64), acc.astype(np.float64), near, STICKS, int(length_limit), int(sticks_to_use), out)
    return out


# -- grid -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    """Output voxel grid in the output frame (mm): voxel (i, j, k) at ``origin + spacing * (i, j, k)``."""

    origin: np.ndarray
    spacing: np.ndarray
    shape: tuple[int, int, int]

    def index_from_frame(self, matrix: np.ndarray) -> np.ndarray:
        """3 x 3 ``A`` with continuous voxel index ``= A @ (col, row, 1)`` for an image-to-frame map."""
        to_index = (matrix[:3, [0, 1, 3]] - np.c_[np.zeros((3, 2)), self.origin]) / self.spacing[:, None]
        return np.ascontiguousarray(to_index)


def clip_rectangle(config: ReconstructionConfig, frame_shape: tuple[int, int]) -> np.ndarray:
    """``[col0, col1, row0, row1]`` (inclusive) of the pixels used, PLUS's rule."""
    rows, cols = frame_shape
    if config.clip_size is None:
        return np.array([0, cols - 1, 0, rows - 1], dtype=np.int64)
    (c0, r0), (w, h) = config.clip_origin, config.clip_size
    rect = np.array([max(0, c0), min(cols - 1, c0 + w), max(0, r0), min(rows - 1, r0 + h)], dtype=np.int64)
    if rect[0] > rect[1] or rect[2] > rect[3]:
        raise SequenceError(f"clip rectangle origin {config.clip_origin} size {config.clip_size} lies outside the {cols} x {rows} frames")
    return rect


def fan_mask(config: ReconstructionConfig, frame_shape: tuple[int, int]) -> np.ndarray:
    """``(rows, cols)`` uint8, 1 where a pixel lies inside the configuration's clipping fan
    (PLUS's rule, :mod:`sono_mj.plus.config`); all ones without a fan."""
    if config.fan_angles_deg is None:
        return np.ones(frame_shape, dtype=np.uint8)
    rows, cols = np.indices(frame_shape, dtype=float)
    x, y = cols - config.fan_origin[0], rows - config.fan_origin[1]
    left, right = sorted(np.tan(np.deg2rad(config.fan_angles_deg)))
    r2 = x * x + y * y
    inside = (y >= 0) & (x >= left * y) & (x <= right * y) & (r2 >= config.fan_radii[0] ** 2) & (r2 <= config.fan_radii[1] ** 2)
    return inside.astype(np.uint8)


def grid_from_frames(matrices: np.ndarray, rect: np.ndarray, spacing: np.ndarray) -> Grid:
    """The grid covering the clip rectangle's corners over all ``matrices`` (PLUS's rule)."""
    corners = np.array([[rect[a], rect[b], 0.0, 1.0] for a in (0, 1) for b in (2, 3)]).T
    points = np.matmul(matrices, corners)[:, :3]  # (n, 3, 4)
    lower, upper = points.min(axis=(0, 2)), points.max(axis=(0, 2))
    shape = tuple(int(n) + 1 for n in np.floor((upper - lower) / spacing + 1e-9))
    return Grid(lower, np.asarray(spacing, dtype=float), shape)  # type: ignore[arg-type]


# -- reconstruction -----------------------------------------------------------------------
@dataclass
class Reconstruction:
    """A reconstructed volume in the output frame's axes (mm), before any ``up``.

    Attributes:
        data: ``(nx, ny, nz)`` gray values along the output frame's x, y, z.
        weight: ``(nx, ny, nz)`` accumulated pixel weight before hole filling.
        grid: where the voxels are.
        frame: name of the output frame.
        beam: mean unit beam direction (image +row) in the output frame.
        stats: frame counts, filled fractions and timings.
    """

    data: np.ndarray
    weight: np.ndarray
    grid: Grid
    frame: str
    beam: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def default_up(self) -> str:
        """The output axis most nearly opposite the mean beam direction (``"+z"`` ...)."""
        axis = int(np.argmax(np.abs(self.beam)))
        return ("-" if self.beam[axis] > 0 else "+") + "xyz"[axis]

    def to_volume(self, up: str | None = None, name: str = "reconstruction") -> Volume:
        """The world-aligned :class:`Volume` (metres) that ``load_volume`` of the saved file gives."""
        up = up or self.default_up
        data, spacing, origin = canonicalize(self.data, self.grid.spacing * 1e-3, self.grid.origin * 1e-3, np.eye(3), up=up, where=name)
        return Volume(data=data, spacing=spacing, origin=origin, name=name, metadata={"up": up, "frame": self.frame})


def _frame_geometry(
    sequence: TrackedSequence, device_set: DeviceSet, config: ReconstructionConfig, frame: str | None, spacing_mm: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Grid, str]:
    frame = frame or config.reference_frame
    matrices, valid, _ = image_to_frame(sequence, device_set, target=frame, source=config.image_frame)
    if not valid.any():
        raise SequenceError(f"{sequence.path}: no frame has a valid {config.image_frame}To{frame} chain (all transforms or images invalid)")
    rect = clip_rectangle(config, sequence.frame_shape)
    if spacing_mm is not None and not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise SequenceError(f"spacing must be a positive number of mm, got {spacing_mm!r}")
    spacing = np.full(3, float(spacing_mm)) if spacing_mm is not None else np.asarray(config.output_spacing, dtype=float)
    if config.output_origin is not None and config.output_extent is not None and spacing_mm is None:
        e = config.output_extent
        start = np.array(e[0::2], dtype=float)
        grid = Grid(np.asarray(config.output_origin) + start * spacing, spacing, (e[1] - e[0] + 1, e[3] - e[2] + 1, e[5] - e[4] + 1))
    else:
        grid = grid_from_frames(matrices[valid], rect, spacing)
    return matrices, valid, rect, grid, frame


def reconstruct(
    sequence: TrackedSequence,
    device_set: DeviceSet,
    method: str = "plus",
    spacing_mm: float | None = None,
    frame: str | None = None,
    radius_mm: float | None = None,
    alpha_mm: float | None = None,
    progress: bool = False,
    clip_to_image: bool = False,
) -> Reconstruction:
    """Reconstruct ``sequence`` on the grid of ``device_set``'s ``<VolumeReconstruction>``.

    Args:
        method: ``"plus"`` (the configuration's interpolation, mean compounding, its hole
            filling) or ``"sdw"`` (squared-distance weighting within ``radius_mm``,
            default 2 voxels; ``alpha_mm`` default a tenth of a voxel).
        spacing_mm: isotropic voxel size overriding ``OutputSpacing`` (the extent is then
            recomputed from the frames).
        frame: output coordinate frame (default the configuration's, ``Reference``).
        progress: show a tqdm bar over the frames.
        clip_to_image: a voxel takes a share of a frame's pixel only where the voxel itself
            projects into that frame's imaged region (clip rectangle and fan): no share for
            voxels above the probe face (air) or beside the image's edges. PLUS splats and
            weights those too (off: its rule), which lifts the skin of a reconstruction by
            about a voxel (linear) or the radius (sdw), docs/reconstruction.md.

    Invalid frames (a transform on the chain or the image not OK) are skipped and
    counted in ``stats``.
    """
    if method not in METHODS:
        raise SequenceError(f"method must be one of {METHODS}, got {method!r}")
    config = device_set.reconstruction
    if config is None:
        raise SequenceError(f"{device_set.path}: no <VolumeReconstruction> element")
    matrices, valid, rect, grid, frame = _frame_geometry(sequence, device_set, config, frame, spacing_mm)
    n_voxels = int(np.prod(grid.shape))
    if n_voxels > 2_000_000_000 // 8:
        raise SequenceError(f"output grid {grid.shape} at {grid.spacing.tolist()} mm is too large ({n_voxels} voxels)")
    vsum = np.zeros(grid.shape, dtype=np.float32)
    wsum = np.zeros(grid.shape, dtype=np.float32)
    radius = float(radius_mm) if radius_mm is not None else 2.0 * float(grid.spacing.max())
    alpha = float(alpha_mm) if alpha_mm is not None else 0.1 * float(grid.spacing.min())
    if method == "sdw" and not (radius > 0 and alpha > 0):
        raise SequenceError(f"sdw needs radius > 0 and alpha > 0 (mm), got {radius}, {alpha}")
    mask = fan_mask(config, sequence.frame_shape)
    frames = np.flatnonzero(valid)
    iterator: Any = frames
    if progress:
        from tqdm import tqdm

        iterator = tqdm(frames, desc=f"reconstruct ({method})", unit="frame", file=sys.stderr)
    t0, c0 = time.perf_counter(), time.process_time()
    for n in iterator:
        affine = grid.index_from_frame(matrices[n])
        proj = image_projection(affine) if clip_to_image else _NO_PROJECTION
        image = sequence.images[n]
        if method == "sdw":
            _paste_sdw(image, mask, rect, affine, proj, clip_to_image, grid.spacing, radius, alpha, vsum, wsum)
        elif config.interpolation == "nearest":
            _paste_nearest(image, mask, rect, affine, proj, clip_to_image, vsum, wsum)
        else:
            _paste_linear(image, mask, rect, affine, proj, clip_to_image, vsum, wsum)
    paste_s, paste_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    mean = np.divide(vsum, wsum, out=np.zeros_like(vsum), where=wsum > 0)
    if np.issubdtype(sequence.images.dtype, np.integer):
        info = np.iinfo(sequence.images.dtype)
        mean = np.clip(np.rint(mean), info.min, info.max)
    t1 = time.perf_counter()
    if method == "plus" and config.hole_filling:
        acc = np.minimum(np.rint(wsum.astype(np.float64) * ACCUMULATION_UNIT), 65535.0)
        filled = mean.astype(np.float64)
        for element in config.hole_filling:
            filled = fill_sticks(filled, acc, element.length_limit, element.sticks_to_use)
        mean = filled
    fill_s = time.perf_counter() - t1
    data = mean.astype(sequence.images.dtype)
    beams = matrices[valid][:, :3, 1]
    beam = beams.mean(axis=0)
    beam = beam / np.linalg.norm(beam)
    stats = {
        "frames": sequence.n_frames,
        "frames_used": int(valid.sum()),
        "frames_skipped": int((~valid).sum()),
        "frames_skipped_image_status": int((~sequence.image_valid).sum()),
        "method": method if method == "sdw" else f"plus-{config.interpolation}",
        "hole_filling": bool(method == "plus" and config.hole_filling),
        "clip_to_image": bool(clip_to_image),
        "grid_shape": list(grid.shape),
        "spacing_mm": grid.spacing.tolist(),
        "origin_mm": grid.origin.tolist(),
        "weighted_fraction": float((wsum > 0).mean()),
        "nonzero_fraction": float((data > 0).mean()),
        "paste_s": paste_s,
        "paste_cpu_s": paste_cpu_s,
        "fill_s": fill_s,
    }
    if method == "sdw":
        stats.update(radius_mm=radius, alpha_mm=alpha)
    return Reconstruction(data=data, weight=wsum, grid=grid, frame=frame, beam=beam, stats=stats)


# -- files ----------------------------------------------------------------------------------
def save_reconstruction(
    rec: Reconstruction, path: str | Path, up: str | None = None, goal: ProbePose | None = None, source: dict[str, Any] | None = None
) -> Path:
    """Write ``rec`` in its output frame's axes (mm in the file) and its goal sidecar.

    The sidecar holds ``up`` (what ``load_volume`` applies), the reconstruction's
    provenance, and either ``goal`` (world frame of the *loaded* volume) or, when none
    is known, an empty ``goal_template`` to fill in and rename to ``goal``.
    """
    up = up or rec.default_up
    rec.to_volume(up)  # checks 'up' and that the volume is not empty, with the file named below
    volume = Volume(data=rec.data, spacing=rec.grid.spacing * 1e-3, origin=rec.grid.origin * 1e-3, name=Path(path).stem)
    extra: dict[str, Any] = {
        "up": up,
        "frame": f"file axes: the recording's '{rec.frame}' frame (mm in the file); load_volume maps them to the world with 'up'",
        "reconstruction": {**(source or {}), **rec.stats},
    }
    if goal is not None:
        extra["goal"] = goal.to_dict()
    else:
        extra["goal_template"] = {"position_m": None, "quaternion_wxyz": None}
        extra["goal_help"] = (
            "fill in the goal probe pose in the world frame of the loaded volume "
            "(x lateral, y along the spine, z out of the back; metres, quaternion w x y z) and rename 'goal_template' to 'goal'"
        )
    return save_volume(volume, path, extra=extra)


def save_preview(volume: Volume, path: str | Path) -> Path:
    """Three orthogonal slices through the centre of the data, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = volume.data
    nonzero = np.argwhere(data > 0)
    c = np.round(nonzero.mean(axis=0)).astype(int) if len(nonzero) else np.array(data.shape) // 2
    s = volume.spacing * 1e3
    lo, hi = volume.lower * 1e3, volume.upper * 1e3
    views = [
        (data[:, :, c[2]].T, (lo[0], hi[0], lo[1], hi[1]), f"z = {lo[2] + c[2] * s[2]:.1f} mm", "x (mm)", "y (mm)"),
        (data[c[0], :, :].T, (lo[1], hi[1], lo[2], hi[2]), f"x = {lo[0] + c[0] * s[0]:.1f} mm", "y (mm)", "z (mm)"),
        (data[:, c[1], :].T, (lo[0], hi[0], lo[2], hi[2]), f"y = {lo[1] + c[1] * s[1]:.1f} mm", "x (mm)", "z (mm)"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for ax, (img, extent, title, xl, yl) in zip(axes, views):
        ax.imshow(img, cmap="gray", origin="lower", extent=extent, vmin=0, vmax=max(1, float(data.max())))
        ax.set(title=title, xlabel=xl, ylabel=yl)
    fig.suptitle(f"{volume.name} (world frame: z out of the back)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# -- command line -----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sono_mj.reconstruct", description="Reconstruct a volume from a PLUS tracked sequence.")
    p.add_argument("sequence", help="PLUS sequence file (.igs.mha, .seq.mha, .igs.nrrd)")
    p.add_argument("--config", required=True, help="PLUS device-set XML (CoordinateDefinitions, VolumeReconstruction)")
    p.add_argument("--out", required=True, help="output volume (.mha, .mhd, .nrrd, .nii, .nii.gz, .npz)")
    p.add_argument("--method", choices=METHODS, default="plus", help="plus: PLUS-compatible (default); sdw: squared-distance weighting")
    p.add_argument("--spacing", type=float, default=None, metavar="MM", help="isotropic voxel size overriding OutputSpacing")
    p.add_argument("--frame", default=None, help="output coordinate frame (default: the configuration's, Reference)")
    p.add_argument("--up", default=None, help="output axis out of the patient, +x..-z (default: against the mean beam)")
    p.add_argument("--radius", type=float, default=None, metavar="MM", help="sdw: radius (default 2 voxels)")
    p.add_argument("--clip-to-image", action="store_true",
                   help="a voxel takes a pixel's share only where it projects into that frame's imaged region "
                   "(no share for the air above the probe face: the skin is not lifted; PLUS's rule is off)")
    p.add_argument("--preview", default=None, metavar="PNG", help="write three orthogonal slices to this PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sequence = read_sequence(args.sequence)
    device_set = read_device_set(args.config)
    rec = reconstruct(sequence, device_set, method=args.method, spacing_mm=args.spacing, frame=args.frame, radius_mm=args.radius,
                      progress=not args.quiet, clip_to_image=args.clip_to_image)
    source = {"sequence": str(args.sequence), "config": str(args.config)}
    out = save_reconstruction(rec, args.out, up=args.up, source=source)
    if args.preview:
        save_preview(rec.to_volume(args.up, name=out.name), args.preview)
    print(json.dumps({"out": str(out), "up": args.up or rec.default_up, **rec.stats}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
