"""Tests of the synthetic lumbar cohort (coarse voxels: the whole file runs in well under a minute)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

import sono_mj
from sono_mj.cohort import cache, generator, render, splits
from sono_mj.cohort import build_cohort, cohort_dir, generate_volume, load_split, make_scan, split_ids
from sono_mj.exceptions import ConfigurationError
from sono_mj.pose import rotation_about

COARSE = 1.0  # mm: image-property tests
FAST = 2.0  # mm: geometry tests
CACHE_VOXEL = 4.0  # mm: cache tests (41 tiny volumes)


@pytest.fixture(scope="module")
def coarse_volumes() -> dict[int, sono_mj.Volume]:
    return {s: generate_volume(s, 0, voxel_mm=COARSE) for s in (0, 1, 2)}


def _structure_ncc(a: np.ndarray, b: np.ndarray) -> float:
    """NCC of blurred images with each row's mean removed (lateral structure, not layering)."""
    a = ndimage.gaussian_filter(a.astype(float), 2.0)
    b = ndimage.gaussian_filter(b.astype(float), 2.0)
    a -= a.mean(axis=1, keepdims=True)
    b -= b.mean(axis=1, keepdims=True)
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


# -- image formation ---------------------------------------------------------------------------
def test_goal_image_shows_bright_bone_with_shadows(coarse_volumes):
    for vol in coarse_volumes.values():
        img = sono_mj.sample_image(vol, vol.goal).astype(float)
        h, w = img.shape
        px = 80.0 / h  # mm per row
        start = int(25 / px)  # below skin, fat and fascia
        peak_rows = start + np.argmax(img[start:-10], axis=0)
        peaks = img[peak_rows, np.arange(w)]
        bright = peaks > 150
        assert bright.mean() > 0.35, "the laminae should give bright echoes across much of the image"
        band = int(round(8 / px))
        above = [img[max(0, r - 2 - band) : r - 2, c].mean() for r, c in zip(peak_rows, range(w)) if bright[c]]
        below = [img[r + 4 : r + 4 + band, c].mean() for r, c in zip(peak_rows, range(w)) if bright[c]]
        assert np.mean(below) < 0.4 * np.mean(above), (np.mean(above), np.mean(below))
        assert np.mean(img[-20:]) < np.mean(img[20:60]), "deep rows (shadows, attenuation) are darker"


def test_goal_image_differs_from_nearby_poses(coarse_volumes):
    for vol in coarse_volumes.values():
        goal = vol.goal
        surface = sono_mj.extract_surface(vol)
        ref = sono_mj.sample_image(vol, goal)
        moved = []
        for axis in (goal.x_axis, goal.y_axis):
            for sign in (1.0, -1.0):
                p = goal.position + sign * 0.010 * axis
                p[2] = surface.height(p[0], p[1])
                moved.append(goal.with_position(p))
        for name in "xyz":
            for sign in (1.0, -1.0):
                moved.append(goal.with_rotation(goal.rotation @ rotation_about(name, sign * np.deg2rad(10.0))))
        scores = [_structure_ncc(ref, sono_mj.sample_image(vol, pose)) for pose in moved]
        assert max(scores) < 0.8, scores
        assert np.mean(scores) < 0.5, scores


def test_subjects_differ(coarse_volumes):
    v0, v1, v2 = coarse_volumes[0], coarse_volumes[1], coarse_volumes[2]
    assert v0.metadata["subject_params"] != v1.metadata["subject_params"]
    depths = [v.goal.position[2] - v.metadata["goal_target_m"][2] for v in (v0, v1, v2)]
    assert np.ptp(depths) > 1e-3, depths
    imgs = [sono_mj.sample_image(v, v.goal).astype(float) for v in (v0, v1, v2)]
    assert np.mean(np.abs(imgs[0] - imgs[1])) > 10 and np.mean(np.abs(imgs[1] - imgs[2])) > 10


def test_same_seed_same_bytes_other_seed_other_volume():
    a = generate_volume(3, 1, seed=7, voxel_mm=FAST)
    b = generate_volume(3, 1, seed=7, voxel_mm=FAST)
    c = generate_volume(3, 1, seed=8, voxel_mm=FAST)
    assert a.data.dtype == np.uint8
    assert np.array_equal(a.data, b.data)
    assert np.array_equal(a.goal.matrix, b.goal.matrix)
    assert a.metadata == b.metadata
    assert a.data.shape != c.data.shape or not np.array_equal(a.data, c.data)


def test_speckle_is_correlated_and_rayleigh():
    sp = render.make_speckle((64, 64, 64), 0.5e-3, np.random.SeedSequence(1))
    re, im = render._speckle_slab(sp, 64, 0, 64)
    env = np.hypot(re, im)[4:-4, 4:-4, 4:-4]
    snr = env.mean() / env.std()
    assert abs(snr - 1.913) < 0.15, snr  # Rayleigh: mean/std = 1.913
    assert abs(np.mean(env**2) - 1.0) < 0.15  # unit mean power

    def lag1(axis: int) -> float:
        x = env - env.mean()
        a, b = np.take(x, range(0, 54), axis=axis), np.take(x, range(1, 55), axis=axis)
        return float((a * b).mean() / x.var())

    assert lag1(0) > 0.5 and lag1(1) > 0.6 and lag1(2) > 0.15  # grains span several voxels laterally


# -- geometry ------------------------------------------------------------------------------------
@pytest.mark.parametrize("subject,scan", [(0, 0), (4, 1), (9, 0), (16, 1)])
def test_goal_inside_on_surface_and_psl(subject, scan):
    vol = generate_volume(subject, scan, voxel_mm=FAST)
    goal = vol.goal
    p = goal.position
    assert np.all(p[:2] - vol.lower[:2] > 0.040) and np.all(vol.upper[:2] - p[:2] > 0.040)
    surface = sono_mj.extract_surface(vol)
    assert surface.inside(p[0], p[1])
    assert abs(surface.height(p[0], p[1]) - p[2]) <= vol.spacing[2]
    assert abs(goal.y_axis @ np.array([0.0, 1.0, 0.0])) > 0.97  # array along the spine
    tilt = np.rad2deg(goal.tilt)
    assert 3.0 < tilt < 12.0, tilt
    target = np.array(vol.metadata["goal_target_m"])
    assert target[0] > p[0], "the beam tilts medially (towards +x) from the patient's left"
    assert vol.metadata["level"] == "L3" and vol.metadata["side"] == "left"
    assert {"subject", "scan", "seed"} <= set(vol.metadata)


def test_surface_extraction_recovers_skin():
    for subject, scan in [(0, 0), (6, 1)]:
        sc = make_scan(subject, scan, voxel_mm=FAST)
        vol = generator.volume_from_scan(sc, seed=0)
        surface = sono_mj.extract_surface(vol)
        core = ndimage.binary_erosion(sc.footprint, iterations=3)
        err = np.abs(surface.heights - sc.skin_z)[core]
        assert err.max() <= vol.spacing[2], err.max()
        assert np.array_equal(surface.footprint[core], np.ones(core.sum(), dtype=bool))


def test_start_region_has_tissue():
    vol = generate_volume(2, 0, voxel_mm=FAST)
    surface = sono_mj.extract_surface(vol)
    lo, size = vol.lower, vol.size
    xs = lo[0] + size[0] * np.linspace(0.3, 0.7, 5)
    ys = lo[1] + size[1] * np.linspace(0.2, 0.8, 7)
    for x in xs:
        for y in ys:
            assert surface.inside(x, y)
            pose = sono_mj.ProbePose.upright(np.array([x, y, surface.height(x, y)]), yaw=0.7)
            assert (sono_mj.sample_image(vol, pose) > 0).mean() > 0.6


def test_invalid_arguments():
    with pytest.raises(ConfigurationError, match="subject"):
        generate_volume(-1, 0)
    with pytest.raises(ConfigurationError, match="voxel_mm"):
        generate_volume(0, 0, voxel_mm=0.05)
    with pytest.raises(ConfigurationError, match="side"):
        generate_volume(0, 0, voxel_mm=FAST, side="up")
    with pytest.raises(ConfigurationError, match="setting"):
        split_ids("extra", "train")
    with pytest.raises(ConfigurationError, match="part"):
        split_ids("intra", "validation")


# -- splits --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_splits_sizes_and_disjoint(seed):
    everything = splits.cohort_ids(seed)
    assert len(everything) == 41 and len({s for s, _ in everything}) == 17
    for setting in ("intra", "inter"):
        train, test = split_ids(setting, "train", seed), split_ids(setting, "test", seed)
        assert len(train) == 33 and len(test) == 8
        assert not set(train) & set(test)
        assert sorted(train + test) == sorted(everything)
        train_subjects, test_subjects = {s for s, _ in train}, {s for s, _ in test}
        if setting == "intra":
            assert len(train_subjects) == 17 and len(test_subjects) == 8
        else:
            assert len(train_subjects) == 14 and len(test_subjects) == 3
            assert not train_subjects & test_subjects
    assert split_ids("inter", "test", seed) == split_ids("inter", "test", seed)


# -- cache ---------------------------------------------------------------------------------------
def test_cache_reused_when_valid_rebuilt_when_key_changes(tmp_path, monkeypatch):
    folder = build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path, progress=False)
    assert folder == cohort_dir(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["complete"] and len(manifest["files"]) == 41
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.npz")}
    assert len(stamps) == 41

    calls = []
    real = generator.generate_volume

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(generator, "generate_volume", counting)
    assert build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path, progress=False) == folder
    assert calls == []
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("*.npz")} == stamps
    assert cache.is_valid(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path)

    # a damaged file is regenerated, the others reused
    victim = folder / "sub03_scan1.npz"
    victim.write_bytes(b"broken")
    assert not cache.is_valid(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path)
    build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path, progress=False)
    assert calls == [(3, 1)]
    assert sono_mj.load_volume(victim).goal is not None

    # a new key (generator version) is a new cohort
    monkeypatch.setattr(generator, "GENERATOR_VERSION", "test-bump")
    calls.clear()
    other = build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path, progress=False)
    assert other != folder and len(calls) == 41


def test_parallel_build_gives_the_same_volumes(tmp_path):
    serial = build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path / "a", progress=False)
    parallel = build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path / "b", progress=False, workers=2)
    for name in ("sub00_scan0.npz", "sub16_scan1.npz"):
        a, b = sono_mj.load_volume(serial / name), sono_mj.load_volume(parallel / name)
        assert np.array_equal(a.data, b.data) and np.allclose(a.goal.matrix, b.goal.matrix)
    assert cache.is_valid(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path / "b")
    with pytest.raises(ConfigurationError, match="workers"):
        build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path / "c", workers=-1)


def test_load_split_returns_volumes_with_goals(tmp_path):
    vols = load_split("inter", "test", voxel_mm=CACHE_VOXEL, cache_dir=tmp_path, progress=False)
    ids = split_ids("inter", "test")
    assert [(v.metadata["subject"], v.metadata["scan"]) for v in vols] == ids
    for v in vols:
        assert v.goal is not None and v.data.dtype == np.uint8
        assert v.metadata["level"] == "L3"
    again = generate_volume(*ids[0], voxel_mm=CACHE_VOXEL)
    assert np.array_equal(again.data, vols[0].data)
    assert np.allclose(again.goal.matrix, vols[0].goal.matrix)


def test_prune_removes_only_other_versions(tmp_path, monkeypatch):
    current = build_cohort(voxel_mm=CACHE_VOXEL, cache_dir=tmp_path, progress=False)
    stale = tmp_path / "cohort-v0-seed0-4mm-0123456789"
    stale.mkdir()
    (stale / "manifest.json").write_text(json.dumps({"key": {"generator_version": "0"}, "files": {}}))
    (tmp_path / "unrelated").mkdir()
    assert cache.prune(tmp_path, dry_run=True) == [stale] and stale.exists()
    assert cache.prune(tmp_path) == [stale]
    assert not stale.exists() and current.exists() and (tmp_path / "unrelated").exists()


def test_cache_root_resolution(tmp_path, monkeypatch):
    monkeypatch.setenv("SONO_MJ_CACHE", str(tmp_path / "env"))
    assert cache.cache_root() == tmp_path / "env"
    assert cache.cache_root(tmp_path / "arg") == tmp_path / "arg"
    monkeypatch.delenv("SONO_MJ_CACHE")
    assert "sono-mj" in str(cache.cache_root())
