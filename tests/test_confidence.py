"""Confidence maps: agreement with MONAI's reference implementation and with a SciPy
solve written here from the paper's equations, both backends on the same images, edge
cases, ROI, the fallback to SuperLU.

Only the comparisons with MONAI need MONAI (they skip without it); the others compare
with :func:`laplacian_reference`. ``tests/test_confidence_no_numba.py`` runs this file with
numba hidden, and ``tests/test_simd.py`` with ``SONO_MJ_CHECKED=1``.
"""

from __future__ import annotations

import importlib.util
import pickle
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import sono_mj.confidence as confidence
from sono_mj.confidence import BACKENDS, ConfidenceMapSolver, confidence_map, nested_dissection, roi_slices
from sono_mj.exceptions import ConfidenceError

HAVE_MONAI = importlib.util.find_spec("monai") is not None
needs_monai = pytest.mark.skipif(not HAVE_MONAI, reason="MONAI (the test extra) is not installed")


def _numba_importable() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


HAVE_NUMBA = _numba_importable()
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not importable (the superlu path is tested)")

TOL = 1e-4


_MONAI_MAPS: dict = {}


def monai_map(image: np.ndarray, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05) -> np.ndarray:
    """MONAI's map (mode "B", sink mode "all"), memoised: both backends compare with one solve."""
    image = np.asarray(image)
    key = (image.tobytes(), image.shape, image.dtype.str, alpha, beta, gamma)
    if key not in _MONAI_MAPS:
        from monai.data.ultrasound_confidence_map import UltrasoundConfidenceMap

        _MONAI_MAPS[key] = UltrasoundConfidenceMap(alpha=alpha, beta=beta, gamma=gamma, mode="B", sink_mode="all")(image)
    return _MONAI_MAPS[key]


_EQUATION_MAPS: dict = {}


def equations_map(image: np.ndarray, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05) -> np.ndarray:
    """The random-walk map from Karamalis et al.'s equations, assembled edge by edge with
    SciPy and solved by ``spsolve`` (no code shared with ``sono_mj.confidence``), memoised."""
    image = np.asarray(image)
    key = (image.tobytes(), image.shape, image.dtype.str, alpha, beta, gamma)
    if key not in _EQUATION_MAPS:
        _EQUATION_MAPS[key] = _equations_map(image, alpha, beta, gamma)
    return _EQUATION_MAPS[key]


def _equations_map(image: np.ndarray, alpha: float, beta: float, gamma: float) -> np.ndarray:
    x = np.asarray(image, dtype=np.float64)
    h, w = x.shape
    eps = np.finfo(np.float64).eps
    x = (x - x.min()) / (np.ptp(x) + eps)
    x = x * (1.0 - np.exp(-alpha * np.linspace(0.0, 1.0, h)))[:, None]
    ids = np.arange(h * w).reshape(h, w)
    # (p, q, gets gamma): vertical, horizontal, diagonal, anti-diagonal neighbours
    pairs = [(ids[:-1, :], ids[1:, :], False), (ids[:, :-1], ids[:, 1:], True),
             (ids[:-1, :-1], ids[1:, 1:], True), (ids[:-1, 1:], ids[1:, :-1], True)]
    p = np.concatenate([a.ravel() for a, _, _ in pairs])
    q = np.concatenate([b.ravel() for _, b, _ in pairs])
    penalised = np.concatenate([np.full(a.size, g) for a, _, g in pairs])
    s = np.abs(x.ravel()[p] - x.ravel()[q])
    s = s / (s.max(initial=0.0) + eps)
    s = s + gamma * penalised
    s = s / (s.max(initial=0.0) + eps)
    wgt = np.exp(-beta * s) + 1e-5
    n = h * w
    lap = sp.coo_matrix((np.concatenate([-wgt, -wgt]), (np.concatenate([p, q]), np.concatenate([q, p]))), shape=(n, n))
    lap = (lap + sp.diags(-np.asarray(lap.sum(axis=1)).ravel())).tocsr()
    seeds = np.concatenate([ids[0], ids[-1]])
    labels = np.concatenate([np.ones(w), np.zeros(w)])
    free = ids[1:-1].ravel()
    out = np.zeros(n)
    out[seeds] = labels
    rhs = -lap[free][:, seeds] @ labels
    if free.size:
        out[free] = spla.spsolve(lap[free][:, free].tocsc(), rhs)
    if h == 1:
        out[:] = 1.0  # all source (the source label is written last, as in MONAI)
    return out.reshape(h, w)


@pytest.fixture(scope="module", params=["equations", pytest.param("monai", marks=needs_monai)])
def reference(request):
    """The map to compare with: the SciPy solve of the equations above, or MONAI's."""
    return equations_map if request.param == "equations" else monai_map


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


@pytest.fixture(scope="module", params=BACKENDS)
def solver(request) -> ConfidenceMapSolver:
    """One solver per backend: every comparison below runs on both, on the same images."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numba hidden: multifrontal falls back (tested below)
        return ConfidenceMapSolver(backend=request.param)


@pytest.mark.parametrize("shape", [(150, 150), (37, 53), (64, 20)])
def test_random_images_match_the_references(reference, solver, shape):
    rng = np.random.default_rng(sum(shape))
    img = rng.integers(0, 256, size=shape).astype(np.uint8)
    ours = solver(img)
    assert ours.dtype == np.float64 and ours.shape == shape
    assert np.abs(ours - reference(img)).max() <= TOL


@pytest.mark.parametrize("shape", [(150, 150), (90, 120)])
def test_bone_lines_and_shadows_match_the_references(reference, solver, shape):
    img = bone_like(shape, np.random.default_rng(7))
    ours = solver(img)
    assert np.abs(ours - reference(img)).max() <= TOL
    # Below a bright line the confidence collapses (the shadow).
    h, w = shape
    col = int(w * 0.3)
    assert ours[int(0.8 * h), col] < ours[int(0.25 * h), col]


def test_other_parameters_match_the_references(reference, solver):
    img = bone_like((60, 70), np.random.default_rng(3))
    ours = ConfidenceMapSolver(alpha=1.0, beta=40.0, gamma=0.1, backend=solver.backend)(img)
    assert np.abs(ours - reference(img, alpha=1.0, beta=40.0, gamma=0.1)).max() <= TOL


def test_float_input_matches_the_references(reference, solver):
    img = np.random.default_rng(5).random((50, 40)) * 3.0 - 1.0
    assert np.abs(solver(img) - reference(img)).max() <= TOL


@pytest.fixture(scope="module")
def plus_images(plus_path) -> list[np.ndarray]:
    import sono_mj

    volume = sono_mj.load_volume(plus_path, up="-z")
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


def test_plus_volume_slices_match_the_references(reference, solver, plus_images):
    for img in plus_images:
        assert img.shape == (150, 150) and img.dtype == np.uint8 and img.any()
        assert np.abs(solver(img) - reference(img)).max() <= TOL


def test_synthetic_cohort_images_match_the_references(reference, solver):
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
def test_constant_and_zero_images(reference, solver, value):
    img = np.full((40, 30), value, dtype=np.uint8)
    cmap = solver(img)
    assert np.isfinite(cmap).all() and cmap.min() >= 0.0 and cmap.max() <= 1.0
    assert np.all(cmap[0] == 1.0) and np.all(cmap[-1] == 0.0)
    assert np.all(np.diff(cmap, axis=0) <= 1e-12)  # decreasing with depth
    assert np.abs(cmap - reference(img)).max() <= TOL


@pytest.mark.parametrize("shape", [(3, 5), (5, 1), (3, 1), (20, 2), (4, 4)])
def test_small_images_match_the_references(reference, solver, shape):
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


def test_roi_mean(reference, solver, plus_images):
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
    assert np.abs(mc - equations_map(c)).max() <= TOL
    s2 = pickle.loads(pickle.dumps(s))  # caches are dropped, rebuilt on demand
    np.testing.assert_allclose(s2(a), ma, atol=1e-12)


@needs_numba
def test_fast_exponential_matches_numpy():
    """The vectorisable exp of the edge weights: within 2 ulp of NumPy's on [-700, 0]."""
    from numba import njit

    from sono_mj.confidence_kernels import FAST_EXP, exp_nonpositive

    @njit(fastmath=FAST_EXP)  # as compiled into the weights kernel
    def apply(x):
        out = np.empty_like(x)
        for i in range(x.size):
            out[i] = exp_nonpositive(x[i])
        return out

    rng = np.random.default_rng(12)
    x = np.concatenate([-rng.uniform(0, 1, 5000), -rng.uniform(0, 90, 5000), -rng.uniform(0, 700, 5000),
                        [0.0, -0.0, -1e-300, -np.log(2) / 2, -np.log(2), -89.999, -700.0]])
    ref = np.exp(x)
    np.testing.assert_array_less(np.abs(apply(x) - ref), 2.3 * np.finfo(float).eps * ref + 1e-320)
    assert apply(np.array([-1000.0]))[0] == pytest.approx(np.exp(-700.0))  # clamped; weights add 1e-5


@needs_numba
def test_the_two_backends_agree_on_the_same_images():
    """Compiled multifrontal (numba weights) and NumPy + SuperLU: the same maps to rounding."""
    fast = ConfidenceMapSolver(backend="multifrontal")
    slow = ConfidenceMapSolver(backend="superlu")
    assert (fast.backend, slow.backend) == ("multifrontal", "superlu")
    assert slow._system((40, 30))._chol is None and fast._system((40, 30))._chol is not None
    rng = np.random.default_rng(4)
    for img in (bone_like((150, 150), rng), bone_like((45, 38), rng), rng.random((23, 61)) * 9.0 - 4.0):
        np.testing.assert_allclose(fast(img), slow(img), rtol=0, atol=1e-10)


def test_numpy_system_matches_a_dense_assembly():
    """The superlu path's values: the permuted lower triangle equals the equations' Laplacian."""
    img = bone_like((9, 7), np.random.default_rng(8))
    sysm = confidence._GridSystem.build((9, 7), "superlu")
    data, b = np.empty(sysm.indices.size), np.empty(sysm.n)
    confidence.system_values_numpy(img.astype(float), 2.0, 90.0, 0.05, sysm.pos, sysm.inv, data, b)
    lower = sp.csc_matrix((data, sysm.indices, sysm.indptr), shape=(sysm.n, sysm.n)).toarray()
    full = lower + np.tril(lower, -1).T
    order = np.argsort(sysm.inv)  # order[k] = unknown eliminated k-th
    luu = full[np.ix_(sysm.inv, sysm.inv)]  # back to row-major unknowns
    # The equations' map solves L_UU x = b: check with the independent solve.
    x = equations_map(img)[1:-1].ravel()
    np.testing.assert_allclose(luu @ x, b[sysm.inv], rtol=1e-12, atol=1e-12)
    assert np.array_equal(np.sort(order), np.arange(sysm.n))
    assert np.all(np.diag(luu) > 0) and np.allclose(luu, luu.T)


def test_compiled_solver_falls_back_to_superlu_with_one_warning(monkeypatch):
    """A failing self-check: one RuntimeWarning naming the cause, then superlu everywhere."""
    monkeypatch.setattr(confidence, "_KERNELS", [])

    def broken(kernels):
        raise ConfidenceError("self-check of the compiled solver: (52, 45) map differs from SuperLU's by 0.5")

    monkeypatch.setattr(confidence, "_self_check", broken)
    img = bone_like((30, 20), np.random.default_rng(6))
    with pytest.warns(RuntimeWarning, match=r"superlu.*|differs") as record:
        a = ConfidenceMapSolver()
        b = ConfidenceMapSolver(backend="multifrontal")
        one_off = confidence_map(img)
    assert len([w for w in record if issubclass(w.category, RuntimeWarning)]) == 1
    # the cause: the failed self-check, or (numba hidden) the failed import before it
    assert ("differs from SuperLU's by 0.5" if HAVE_NUMBA else "ModuleNotFoundError") in str(record[0].message)
    assert a.backend == b.backend == "superlu" and a.requested_backend == "multifrontal"
    np.testing.assert_allclose(a(img), equations_map(img), atol=1e-10)
    np.testing.assert_allclose(one_off, equations_map(img), atol=1e-10)


@needs_numba
def test_self_check_catches_wrong_kernels():
    """The self-check compares the compiled maps with SuperLU's: a kernel off by 1e-6 in
    one weight is refused; the real kernels pass."""
    from sono_mj import confidence_kernels as real

    confidence._self_check(real)

    def off(x, alpha, beta, gamma, pos, inv, data, b):
        real.system_values(x, alpha, beta, gamma, pos, inv, data, b)
        data[pos[x.shape[1] + 3]] *= 1.0 + 1e-6  # one off-diagonal weight

    broken = SimpleNamespace(system_values=off, unknowns_into_map=real.unknowns_into_map)
    with pytest.raises(ConfidenceError, match="self-check"):
        confidence._self_check(broken)


def test_superlu_backend_does_not_import_numba_kernels():
    """backend="superlu" builds no multifrontal factorisation and needs no compiled code."""
    s = ConfidenceMapSolver(backend="superlu")
    img = bone_like((33, 27), np.random.default_rng(10))
    np.testing.assert_allclose(s(img), equations_map(img), atol=1e-10)
    sysm = s._system(img.shape)
    assert sysm._chol is None and sysm._kernels is None


def test_unknown_backend_raises():
    with pytest.raises(ConfidenceError, match="backend"):
        ConfidenceMapSolver(backend="cholmod")
    with pytest.raises(ConfidenceError, match="backend"):
        confidence_map(np.zeros((5, 5)), backend="")


def test_one_off_calls_reuse_the_per_shape_analysis(monkeypatch):
    """confidence_map() builds each shape's system once (at most four shapes kept) and
    gives what a fresh solver gives, for any parameters."""
    monkeypatch.setattr(confidence, "_ONE_OFF_SYSTEMS", confidence.OrderedDict())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        confidence.compiled_kernels()  # its self-check builds systems of its own: before counting
    builds = []
    real_build = confidence._GridSystem.build.__func__

    def counting_build(cls, shape, *args, **kwargs):
        builds.append(shape)
        return real_build(cls, shape, *args, **kwargs)

    monkeypatch.setattr(confidence._GridSystem, "build", classmethod(counting_build))
    rng = np.random.default_rng(13)
    images = [bone_like((40, 30), rng) for _ in range(3)]
    for img in images:
        np.testing.assert_allclose(confidence_map(img), equations_map(img), atol=1e-10)
    np.testing.assert_allclose(confidence_map(images[0], alpha=1.0, beta=40.0, gamma=0.1),
                               equations_map(images[0], alpha=1.0, beta=40.0, gamma=0.1), atol=1e-10)
    assert builds == [(40, 30)]
    for shape in ((10, 11), (12, 13), (14, 15), (16, 17)):
        confidence_map(rng.random(shape))
    assert len(confidence._ONE_OFF_SYSTEMS) == 4 and builds[-1] == (16, 17)
    confidence_map(images[1])  # (40, 30) was dropped (least recently used): built again
    assert builds.count((40, 30)) == 2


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
    assert np.abs(s(b) - equations_map(b)).max() <= TOL
    assert s.roi_mean(b) == pytest.approx(float(equations_map(b)[roi_slices(b.shape)].mean()), abs=TOL)


@needs_numba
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
