import numpy as np
import pytest

from sono_mj.surface import extract_surface, raw_surface
from sono_mj.volume import Volume, load_volume


def analytic_surface(x, y):
    return 0.030 + 0.004 * np.sin(x / 0.015) + 0.003 * np.cos(y / 0.02) - 4.0 * (x - 0.03) ** 2


def surface_volume(holes: float = 0.0, seed: int = 0) -> Volume:
    h = 0.5e-3
    nx, ny, nz = 120, 140, 90
    x, y, z = (np.arange(n) * h for n in (nx, ny, nz))
    zs = analytic_surface(x[:, None], y[None, :])
    data = np.where(z[None, None, :] <= zs[:, :, None], 100, 0).astype(np.uint8)
    if holes:
        rng = np.random.default_rng(seed)
        # Freehand-like gaps: whole empty columns and missing top layers.
        empty = rng.random((nx, ny)) < holes
        data[empty] = 0
        pits = (rng.random((nx, ny)) < holes) & ~empty
        kk = np.arange(nz)[None, None, :]
        top = raw_surface(Volume(data=data, spacing=[h] * 3))
        data[pits[:, :, None] & (kk > (top - 12)[:, :, None])] = 0
    return Volume(data=data, spacing=[h] * 3, origin=np.zeros(3))


def test_surface_of_analytic_volume_within_a_voxel():
    vol = surface_volume()
    surf = extract_surface(vol)
    xs, ys, z = surf.heightmap()
    truth = analytic_surface(xs[:, None], ys[None, :])
    assert np.max(np.abs(z - truth)[3:-3, 3:-3]) <= vol.spacing[2]
    # interpolated queries between grid nodes
    rng = np.random.default_rng(1)
    qx, qy = rng.uniform(0.005, 0.055, 200), rng.uniform(0.005, 0.065, 200)
    assert np.max(np.abs(surf.height(qx, qy) - analytic_surface(qx, qy))) <= vol.spacing[2]
    assert surf.inside(0.03, 0.03) and not surf.inside(-0.01, 0.03)


def test_surface_normal_matches_analytic_gradient():
    surf = extract_surface(surface_volume())
    x, y, e = 0.03, 0.035, 1e-5
    gx = (analytic_surface(x + e, y) - analytic_surface(x - e, y)) / (2 * e)
    gy = (analytic_surface(x, y + e) - analytic_surface(x, y - e)) / (2 * e)
    n_true = np.array([-gx, -gy, 1.0]) / np.linalg.norm([-gx, -gy, 1.0])
    assert np.degrees(np.arccos(np.clip(surf.normal(x, y) @ n_true, -1, 1))) < 2.0


def test_surface_with_gaps_is_filled():
    vol = surface_volume(holes=0.3)
    surf = extract_surface(vol)
    xs, ys, z = surf.heightmap()
    truth = analytic_surface(xs[:, None], ys[None, :])
    assert np.all(np.isfinite(z))
    assert np.all(surf.footprint[2:-2, 2:-2])
    assert np.percentile(np.abs(z - truth)[3:-3, 3:-3], 99) <= 2 * vol.spacing[2]


def test_plus_volume_surface_has_no_holes(plus_path):
    vol = load_volume(plus_path, up="-z")
    surf = extract_surface(vol)
    assert np.all(np.isfinite(surf.heights))
    fp = surf.footprint
    assert fp.mean() > 0.3
    from scipy import ndimage

    assert np.array_equal(ndimage.binary_fill_holes(fp), fp)  # no holes inside the footprint
    raw = raw_surface(vol)
    has_data = raw >= 0
    # Where the top layer is intact, the filled surface stays within 2 mm of the data.
    z_raw = vol.origin[2] + vol.spacing[2] * raw
    assert np.median(np.abs(surf.heights - z_raw)[has_data]) < 2e-3
    xs, ys, z = surf.heightmap(resolution=2e-3)
    assert z.shape == (len(xs), len(ys)) and np.all(np.isfinite(z))


def test_heightmap_resolution_must_be_positive():
    with pytest.raises(ValueError, match="resolution"):
        extract_surface(surface_volume()).heightmap(resolution=0.0)


def test_upside_down_volume_warns(plus_path):
    import warnings

    from sono_mj.surface import SurfaceOrientationWarning

    with pytest.warns(SurfaceOrientationWarning, match="up='-z'"):
        extract_surface(load_volume(plus_path, up="+z"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SurfaceOrientationWarning)
        extract_surface(load_volume(plus_path, up="-z"))
