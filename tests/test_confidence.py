"""Confidence maps: agreement with MONAI's reference implementation, edge cases, ROI."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from sono_mj.confidence import ConfidenceMapSolver, confidence_map, nested_dissection, roi_slices
from sono_mj.exceptions import ConfidenceError

monai_ucm = pytest.importorskip("monai.data.ultrasound_confidence_map")

TOL = 1e-4
PLUS = (
    Path(__file__).resolve().parents[1]
    / "data"
    / "plus_spine_phantom"
    / "SpinePhantomFreehandReconstructed.mha"
)


def reference(image: np.ndarray, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05) -> np.ndarray:
    return monai_ucm.UltrasoundConfidenceMap(alpha=alpha, beta=beta, gamma=gamma, mode="B", sink_mode="all")(image)


def bone_like(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Speckle with bright sloping lines (laminae) and dark acoustic shadows beneath."""
    h, w = shape
    img = rng.gamma(2.0, 20.0, size=shape)
    rows = np.arange(h)[:, None]
    cols = np.arange(w)[None, :]
    for k, (r0, slope) in enumerate(((0.35, 0.15), (0.55, -0.1))):
        c0, c1 = int(w * (0.1 + 0.45 * k)), int(w * (0.45 + 0.45 * k))
        line = r0 * h + slope * (cols - c0)
        inside = (cols >= c0) & (cols < c1)
        img = np.where(inside & (np.abs(rows - line) < 1.5), 250.0, img)
        img = np.where(inside & (rows > line + 1.5), img * 0.08, img)
    img[int(0.2 * h), :] = 255.0  # a bright horizontal line across the image
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def solver() -> ConfidenceMapSolver:
    return ConfidenceMapSolver()


@pytest.mark.parametrize("shape", [(150, 150), (37, 53), (64, 20)])
def test_random_images_match_monai(solver, shape):
    rng = np.random.default_rng(sum(shape))
    img = rng.integers(0, 256, size=shape).astype(np.uint8)
    ours = solver(img)
    assert ours.dtype == np.float64 and ours.shape == shape
    assert np.abs(ours - reference(img)).max() <= TOL


@pytest.mark.parametrize("shape", [(150, 150), (90, 120)])
def test_bone_lines_and_shadows_match_monai(solver, shape):
    img = bone_like(shape, np.random.default_rng(7))
    ours = solver(img)
    assert np.abs(ours - reference(img)).max() <= TOL
    # Below a bright line the confidence collapses (the shadow).
    h, w = shape
    col = int(w * 0.3)
    assert ours[int(0.8 * h), col] < ours[int(0.25 * h), col]


def test_other_parameters_match_monai(solver):
    img = bone_like((60, 70), np.random.default_rng(3))
    ours = ConfidenceMapSolver(alpha=1.0, beta=40.0, gamma=0.1)(img)
    assert np.abs(ours - reference(img, alpha=1.0, beta=40.0, gamma=0.1)).max() <= TOL


def test_float_input_matches_monai(solver):
    img = np.random.default_rng(5).random((50, 40)) * 3.0 - 1.0
    assert np.abs(solver(img) - reference(img)).max() <= TOL


@pytest.fixture(scope="module")
def plus_images() -> list[np.ndarray]:
    if not PLUS.exists():
        pytest.skip(f"PLUS volume not found at {PLUS}")
    import sono_mj

    volume = sono_mj.load_volume(PLUS, up="-z")
    surface = sono_mj.extract_surface(volume)
    lo = volume.origin
    hi = volume.origin + (np.array(volume.data.shape) - 1) * volume.spacing
    images = []
    for fx, fy, yaw in ((0.5, 0.5, 0.0), (0.45, 0.35, np.pi / 2), (0.55, 0.65, np.pi / 2)):
        x = lo[0] + fx * (hi[0] - lo[0])
        y = lo[1] + fy * (hi[1] - lo[1])
        pose = sono_mj.ProbePose.upright(np.array([x, y, surface.height(x, y)]), yaw)
        images.append(sono_mj.sample_image(volume, pose))
    return images


def test_plus_volume_slices_match_monai(solver, plus_images):
    for img in plus_images:
        assert img.shape == (150, 150) and img.dtype == np.uint8 and img.any()
        assert np.abs(solver(img) - reference(img)).max() <= TOL


def test_synthetic_cohort_images_match_monai(solver):
    cohort = pytest.importorskip("sono_mj.cohort")
    import sono_mj

    volume = cohort.generate_volume(0, 0, voxel_mm=2.0)  # coarse voxels: fast to generate
    goal = volume.goal
    shifted = sono_mj.ProbePose(goal.position + np.array([0.01, 0.0, 0.0]), goal.rotation)
    for pose in (goal, shifted):
        img = sono_mj.sample_image(volume, pose)
        assert img.any()
        assert np.abs(solver(img) - reference(img)).max() <= TOL


@pytest.mark.parametrize("value", [0, 37, 255])
def test_constant_and_zero_images(solver, value):
    img = np.full((40, 30), value, dtype=np.uint8)
    cmap = solver(img)
    assert np.isfinite(cmap).all() and cmap.min() >= 0.0 and cmap.max() <= 1.0
    assert np.all(cmap[0] == 1.0) and np.all(cmap[-1] == 0.0)
    assert np.all(np.diff(cmap, axis=0) <= 1e-12)  # decreasing with depth
    assert np.abs(cmap - reference(img)).max() <= TOL


@pytest.mark.parametrize("shape", [(3, 5), (5, 1), (3, 1), (20, 2), (4, 4)])
def test_small_images_match_monai(solver, shape):
    img = np.random.default_rng(11).integers(0, 256, size=shape).astype(np.uint8)
    assert np.abs(solver(img) - reference(img)).max() <= TOL


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (2, 2), (2, 9)])
def test_degenerate_shapes_are_all_seeds(solver, shape):
    img = np.random.default_rng(1).integers(0, 256, size=shape).astype(np.uint8)
    cmap = solver(img)
    assert cmap.shape == shape
    assert np.all(cmap[0] == 1.0)
    if shape[0] == 2:
        assert np.all(cmap[1] == 0.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_pixels_raise(solver, bad):
    img = np.zeros((20, 20))
    img[3, 4] = bad
    with pytest.raises(ConfidenceError, match=r"\(3, 4\)"):
        solver(img)


@pytest.mark.parametrize(
    "img", [np.zeros((4, 4, 3)), np.zeros(10), np.float64(1.0), np.zeros((0, 5)), np.array([["a", "b"]])]
)
def test_bad_input_raises(solver, img):
    with pytest.raises(ConfidenceError):
        solver(img)
    with pytest.raises(ConfidenceError):
        confidence_map(img)


@pytest.mark.parametrize(
    "kwargs", [{"alpha": np.nan}, {"beta": -1.0}, {"gamma": "x"}, {"mode": "approx"}]
)
def test_bad_parameters_raise(kwargs):
    with pytest.raises(ConfidenceError):
        ConfidenceMapSolver(**kwargs)


def test_roi_shape_and_placement():
    rs, cs = roi_slices((150, 150))
    assert (rs.stop - rs.start, cs.stop - cs.start) == (110, 90)
    assert (rs.start, cs.start) == (20, 30)
    rs, cs = roi_slices((75, 60))
    assert (rs.stop - rs.start, cs.stop - cs.start) == (55, 36)
    assert roi_slices((1, 1)) == (slice(0, 1), slice(0, 1))
    with pytest.raises(ConfidenceError):
        roi_slices((0, 5))


def test_roi_mean(solver, plus_images):
    img = plus_images[0]
    rs, cs = roi_slices(img.shape)
    c = solver.roi_mean(img)
    assert isinstance(c, float) and 0.0 < c < 1.0
    assert c == pytest.approx(float(reference(img)[rs, cs].mean()), abs=TOL)


def test_solver_reuse_across_shapes():
    rng = np.random.default_rng(2)
    a = bone_like((48, 40), rng)
    b = rng.integers(0, 256, size=(31, 57)).astype(np.uint8)
    c = bone_like((48, 40), rng)
    s = ConfidenceMapSolver()
    ma, mb, mc = s(a), s(b), s(c)
    assert len(s._systems) == 2
    for img, m in ((a, ma), (b, mb), (c, mc)):
        np.testing.assert_allclose(m, ConfidenceMapSolver()(img), atol=1e-12)
    assert np.abs(mc - reference(c)).max() <= TOL
    s2 = pickle.loads(pickle.dumps(s))  # caches are dropped, rebuilt on demand
    np.testing.assert_allclose(s2(a), ma, atol=1e-12)


def test_fast_exponential_matches_numpy():
    """The vectorisable exp of the edge weights: within 2 ulp of NumPy's on [-700, 0]."""
    from numba import njit

    from sono_mj.confidence import _FAST_EXP, _exp_nonpositive

    @njit(fastmath=_FAST_EXP)  # as compiled into the weights kernel
    def apply(x):
        out = np.empty_like(x)
        for i in range(x.size):
            out[i] = _exp_nonpositive(x[i])
        return out

    rng = np.random.default_rng(12)
    x = np.concatenate([-rng.uniform(0, 1, 5000), -rng.uniform(0, 90, 5000), -rng.uniform(0, 700, 5000),
                        [0.0, -0.0, -1e-300, -np.log(2) / 2, -np.log(2), -89.999, -700.0]])
    ref = np.exp(x)
    np.testing.assert_array_less(np.abs(apply(x) - ref), 2.3 * np.finfo(float).eps * ref + 1e-320)
    assert apply(np.array([-1000.0]))[0] == pytest.approx(np.exp(-700.0))  # clamped; weights add 1e-5


def test_superlu_reference_matches_monai():
    img = bone_like((45, 38), np.random.default_rng(4))
    s = ConfidenceMapSolver()
    s.backend = "superlu"
    assert np.abs(s(img) - reference(img)).max() <= TOL


@pytest.mark.parametrize("shape", [(1, 1), (5, 3), (148, 150), (17, 2)])
def test_nested_dissection_is_a_permutation(shape):
    perm, supernodes = nested_dissection(*shape)
    assert np.array_equal(np.sort(perm), np.arange(shape[0] * shape[1]))
    assert supernodes[0] == 0 and supernodes[-1] == perm.size and np.all(np.diff(supernodes) >= 1)


def test_repeated_image_reuses_the_last_map():
    rng = np.random.default_rng(9)
    a = bone_like((40, 30), rng)
    b = bone_like((40, 30), rng)
    s = ConfidenceMapSolver()
    ma = s(a)
    ma_again = s(a.copy())
    np.testing.assert_array_equal(ma, ma_again)
    ma_again[:] = -1.0  # callers own what they get back
    np.testing.assert_array_equal(s(a), ma)
    assert np.abs(s(b) - reference(b)).max() <= TOL
    assert s.roi_mean(b) == pytest.approx(float(reference(b)[roi_slices(b.shape)].mean()), abs=TOL)


def test_single_threaded_solver_gives_the_same_map():
    img = bone_like((150, 150), np.random.default_rng(21))
    two = ConfidenceMapSolver()
    one = ConfidenceMapSolver(parallel=False)
    np.testing.assert_allclose(one(img), two(img), rtol=0, atol=1e-12)
    assert not one._system(img.shape)._chol.parallel


def test_non_contiguous_images_give_the_same_map():
    img = bone_like((60, 50), np.random.default_rng(5))
    ref = ConfidenceMapSolver()(img)
    for view in (np.asfortranarray(img), np.repeat(img, 2, axis=1)[:, ::2], np.asfortranarray(img.astype(np.float32))):
        np.testing.assert_array_equal(ConfidenceMapSolver()(view), ref)
