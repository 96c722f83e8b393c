"""A small analytic spine-like phantom, built in a fraction of a second.

It stands in for the synthetic cohort in fast tests (and as the fallback default data):
a prone back whose skin is ``z = skin_height(x, y)``, smooth soft-tissue texture with
attenuation, and a paramedian row of sloping bright "laminae" at 35-45 mm depth with
dark (but non-zero) acoustic shadows beneath, so that images change with the pose and
the PSL-like goal image is unique. The goal is the upright pose over the lamina row,
long axis along the spine (y).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from sono_mj.pose import ProbePose
from sono_mj.volume import Volume

#: Phantom extent (m) along x, y, z and the skin's top height.
EXTENT = (0.120, 0.160, 0.090)
LAMINA_OFFSET_X = 0.012  # paramedian offset of the lamina row (m)
LAMINA_PITCH_Y = 0.034  # vertebral spacing (m)


def skin_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Analytic skin height (m): a transverse arch, paraspinal bulges, gentle lordosis."""
    xc, yc = EXTENT[0] / 2, EXTENT[1] / 2
    u = x - xc
    z = 0.080 - 1.5 * u**2 + 0.003 * np.exp(-(((np.abs(u) - 0.025) / 0.012) ** 2)) - 0.002 * np.exp(-((u / 0.006) ** 2))
    return z + 0.004 * np.cos(2 * np.pi * (y - yc) / 0.30)


def make_phantom(voxel_mm: float = 1.0, seed: int = 0) -> Volume:
    """The phantom as a uint8 :class:`Volume` with its goal pose."""
    h = voxel_mm * 1e-3
    n = [int(round(e / h)) + 1 for e in EXTENT]
    x = np.arange(n[0]) * h
    y = np.arange(n[1]) * h
    z = np.arange(n[2]) * h
    X, Y = np.meshgrid(x, y, indexing="ij")
    skin = skin_height(X, Y)
    depth = skin[:, :, None] - z[None, None, :]  # (nx, ny, nz) depth below skin, m

    rng = np.random.default_rng(seed)
    texture = ndimage.gaussian_filter(rng.standard_normal(n).astype(np.float32), sigma=1.2 / voxel_mm)
    texture /= texture.std() + 1e-9
    tissue = 90.0 + 25.0 * texture + 30.0 * ((depth > 0.012) & (depth < 0.014))  # fascia line
    tissue *= np.exp(-depth / 0.08)  # attenuation

    # Laminae: plates sloping ~25 deg along y, one per vertebra, on both sides.
    lamina_depth = 0.038 + 0.010 * (((Y - 0.02) % LAMINA_PITCH_Y) / LAMINA_PITCH_Y)
    lateral = np.minimum(np.abs(X - EXTENT[0] / 2 - LAMINA_OFFSET_X), np.abs(X - EXTENT[0] / 2 + LAMINA_OFFSET_X))
    in_lamina_xy = (lateral < 0.007) & (((Y - 0.02) % LAMINA_PITCH_Y) < 0.024)
    bone_depth = np.where(in_lamina_xy, skin - lamina_depth, -np.inf)[:, :, None]
    zz = z[None, None, :]
    bone = np.abs(zz - bone_depth) < 0.0015
    shadow = zz < bone_depth - 0.0015
    image = np.where(bone, 240.0, np.where(shadow, 4.0 + 2.0 * np.abs(texture), tissue))
    image = np.where(depth >= 0, np.clip(image, 1.0, 255.0), 0.0)
    data = image.astype(np.uint8)

    gx = EXTENT[0] / 2 + LAMINA_OFFSET_X
    gy = EXTENT[1] / 2
    goal = ProbePose.upright([gx, gy, float(skin_height(np.array(gx), np.array(gy)))], yaw=np.pi)
    return Volume(
        data=data,
        spacing=np.full(3, h),
        origin=np.zeros(3),
        goal=goal,
        name=f"phantom-{seed}",
        metadata={"source": "sono_mj.phantom", "seed": seed, "voxel_mm": voxel_mm},
    )


def curved_back(shape: tuple[int, int, int] = (110, 150, 70), spacing: float = 1e-3, origin=(-0.05, 0.10, 0.02)) -> Volume:
    """A featureless prone back for robot tests: uniform tissue (gray 120) under the skin
    ``z = 55 mm + 8 mm cos(x / 45 mm) - 4 mm (y / 75 mm)^2`` (x, y about the volume centre)."""
    origin = np.asarray(origin, dtype=float)
    x, y, z = (origin[a] + spacing * np.arange(shape[a]) for a in range(3))
    xc, yc = x - x.mean(), y - y.mean()
    skin = origin[2] + 0.055 + 0.008 * np.cos(xc / 0.045)[:, None] - 0.004 * (yc / 0.075)[None, :] ** 2
    data = np.where(z[None, None, :] <= skin[:, :, None], 120, 0).astype(np.uint8)
    return Volume(data, spacing=np.full(3, spacing), origin=origin, name="curved-back")


def phantom_volumes(count: int = 2, voxel_mm: float = 1.0) -> list[Volume]:
    """``count`` phantoms with different texture seeds."""
    return [make_phantom(voxel_mm=voxel_mm, seed=s) for s in range(count)]
