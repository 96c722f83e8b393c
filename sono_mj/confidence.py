"""Ultrasound confidence maps (Karamalis et al., random walks) and the ROI mean c_t.

The map follows the official MATLAB code of Karamalis et al. (Medical Image Analysis
16(6), 2012), which MONAI >= 1.4 (``monai.data.UltrasoundConfidenceMap``, mode "B",
sink mode "all") reproduces. For a B-mode image ``I`` of ``h`` rows (depth, row 0 at the
probe face) and ``w`` columns (scanlines):

1. min-max normalisation ``x = (I - min I) / (max I - min I + eps)``
   (``eps`` the float64 machine epsilon, so a constant image gives ``x = 0``);
2. attenuation weighting ``x(r, c) <- x(r, c) * (1 - exp(-alpha * d_r))`` with the
   depth ``d_r = r / (h - 1)`` in [0, 1];
3. an 8-connected graph on the pixels. For every edge ``e = (p, q)`` let
   ``s_e = |x_p - x_q|``; then ``s_e <- s_e / (max_e s_e + eps)``, ``s_e <- s_e + gamma``
   on horizontal and diagonal edges, ``s_e <- s_e / (max_e s_e + eps)`` again, and the
   edge weight is ``w_e = exp(-beta * s_e) + 1e-5``;
4. the graph Laplacian ``L = D - W`` (``D`` the weighted degrees). The top row is
   seeded with 1 (source, the transducer), the bottom row with 0 (sink); the map is the
   random-walk probability ``x_U`` of the unseeded pixels ``U`` (rows 1 .. h-2) solving
   the Dirichlet problem ``L_UU x_U = -L_UM x_M = W_U,top 1``; seeds keep their labels.

``L_UU`` is symmetric positive definite (every pixel reaches a seed through vertical
edges of weight >= 1e-5), has the same sparsity for every image of a given shape, and
only its values change from frame to frame. :class:`ConfidenceMapSolver` therefore
builds, once per image shape, a nested-dissection ordering of the pixel grid (a
geometric one: recursively cut the larger side of the rectangle with a one-pixel line,
which separates an 8-connected grid; the lines and the leaf boxes are the supernodes),
the lower-triangular pattern of the permuted matrix and the symbolic analysis of a
multifrontal Cholesky factorisation (:mod:`sono_mj.multifrontal`); each image then costs
one compiled pass that writes the weights into the fixed pattern, the numeric
factorisation ``P L_UU P^T = R R^T`` (compiled, the two halves below the top separator
on the two cores) and two triangular solves. ``backend="superlu"`` solves the same
system with SciPy's SuperLU (same ordering, diagonal pivoting): the same solution to
rounding, several times slower, kept as the reference (see ``docs/confidence.md``).

Degenerate inputs have a defined result: a constant or all-zero image (probe off the
patient) gives ``x = 0`` everywhere, so vertical edges weigh ``1 + 1e-5`` and
horizontal and diagonal ones ``exp(-beta) + 1e-5`` (for ``gamma > 0``): the map is
then close to the linear ramp ``1 - r / (h - 1)`` in every column; an image of 2 rows is all seeds
(row 0 is 1, row 1 is 0); an image of 1 row is all source (1, as in the reference,
whose source label is written last).
"""

from __future__ import annotations

import math
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sono_mj.exceptions import ConfidenceError, NotPositiveDefiniteError

if TYPE_CHECKING:  # numba is imported only for backend="multifrontal"
    from sono_mj.multifrontal import MultifrontalCholesky

__all__ = [
    "BACKENDS", "ConfidenceMapSolver", "compiled_kernels", "confidence_map", "nested_dissection", "roi_slices",
    "system_values_numpy", "ROI_SHAPE", "ROI_REFERENCE_IMAGE",
]

#: The paper's ROI (rows, columns) on its 150 x 150 image.
ROI_SHAPE = (110, 90)
#: The image size the ROI is defined on.
ROI_REFERENCE_IMAGE = (150, 150)

#: ``eps`` of the normalisations (the float64 machine epsilon).
EPS = float(np.finfo(np.float64).eps)
#: The constant added to every edge weight.
WEIGHT_FLOOR = 1e-5
#: The linear-solver backends: compiled multifrontal Cholesky (numba) or SciPy's SuperLU.
BACKENDS = ("multifrontal", "superlu")
_MODES = ("exact",)
# Shapes whose per-shape analysis confidence_map() keeps (least recently used dropped first).
_ONE_OFF_SHAPES = 4
_ND_LEAF = 4  # nested-dissection leaf side (px); measured fastest (docs/confidence.md)


def roi_slices(shape: tuple[int, int]) -> tuple[slice, slice]:
    """The ROI over which c_t is averaged, as ``(row slice, column slice)``.

    The paper uses 110 x 90 px of its 150 x 150 image. Placement (documented choice):
    centred in both directions, i.e. rows 20..129 (110 rows of depth starting below
    the 20-row near field, where the map is ~1 for every image, and ending 20 rows
    above the sink row, where it is ~0) and columns 30..119 (90 scanlines centred).
    For other image sizes the ROI scales proportionally:
    ``rows = max(1, round(h * 110 / 150))``, ``cols = max(1, round(w * 90 / 150))``,
    each centred (``start = (n - size) // 2``).

    Raises:
        ConfidenceError: ``shape`` is not two positive integers.
    """
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError) as exc:
        raise ConfidenceError(f"roi_slices: shape must be (rows, columns), got {shape!r}") from exc
    if h < 1 or w < 1:
        raise ConfidenceError(f"roi_slices: shape must be positive, got {shape!r}")
    rh = max(1, min(h, round(h * ROI_SHAPE[0] / ROI_REFERENCE_IMAGE[0])))
    rw = max(1, min(w, round(w * ROI_SHAPE[1] / ROI_REFERENCE_IMAGE[1])))
    r0 = (h - rh) // 2
    c0 = (w - rw) // 2
    return slice(r0, r0 + rh), slice(c0, c0 + rw)


def nested_dissection(rows: int, cols: int, leaf: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Geometric nested-dissection ordering of a ``rows x cols`` 8-connected grid.

    Node ``(i, j)`` has the row-major id ``i * cols + j``. A rectangle is cut across its
    longer side by a one-node line (which separates an 8-connected grid); the two
    halves are ordered first, recursively, and the separator last. Rectangles with
    at most ``leaf**2`` nodes are ordered row-major.

    Returns:
        ``(order, supernodes)``: ``order[k]`` is the id of the k-th node eliminated;
        ``supernodes`` the increasing boundaries (``0 .. rows*cols``) of the blocks of
        consecutive positions that form one separator line or one leaf box.
    """
    out: list[np.ndarray] = []
    stack: list[tuple[int, int, int, int, bool]] = [(0, rows, 0, cols, False)]
    # Iterative post-order: a popped "emit" entry writes its separator after its children.
    while stack:
        i0, i1, j0, j1, emit = stack.pop()
        hr, hc = i1 - i0, j1 - j0
        if hr <= 0 or hc <= 0:
            continue
        if emit:
            if hc >= hr:
                m = (j0 + j1) // 2
                out.append(np.arange(i0, i1) * cols + m)
            else:
                m = (i0 + i1) // 2
                out.append(m * cols + np.arange(j0, j1))
            continue
        if hr * hc <= leaf * leaf or (hr <= 2 and hc <= 2):
            ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
            out.append((ii * cols + jj).ravel())
            continue
        stack.append((i0, i1, j0, j1, True))
        if hc >= hr:
            m = (j0 + j1) // 2
            stack.append((i0, i1, m + 1, j1, False))
            stack.append((i0, i1, j0, m, False))
        else:
            m = (i0 + i1) // 2
            stack.append((m + 1, i1, j0, j1, False))
            stack.append((i0, m, j0, j1, False))
    order = np.concatenate(out).astype(np.int64) if out else np.zeros(0, dtype=np.int64)
    supernodes = np.concatenate([[0], np.cumsum([b.size for b in out])]).astype(np.int64)
    return order, supernodes


def _validate(image: np.ndarray) -> np.ndarray:
    """Return ``image`` as a finite float64 (h, w) array or raise :class:`ConfidenceError`."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ConfidenceError(f"confidence map needs a 2-D (rows, columns) image, got shape {arr.shape}")
    if arr.size == 0:
        raise ConfidenceError(f"confidence map needs a non-empty image, got shape {arr.shape}")
    if arr.dtype == object or np.iscomplexobj(arr) or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ConfidenceError(f"confidence map needs a real numeric image, got dtype {arr.dtype}")
    x = arr.astype(np.float64)
    if not np.isfinite(x).all():
        bad = np.argwhere(~np.isfinite(x))[0]
        raise ConfidenceError(
            f"confidence map needs finite pixels; pixel {tuple(int(v) for v in bad)} is {x[tuple(bad)]} "
            f"({int((~np.isfinite(x)).sum())} non-finite pixels)"
        )
    return x


def system_values_numpy(
    x: np.ndarray, alpha: float, beta: float, gamma: float, pos: np.ndarray, inv: np.ndarray, data: np.ndarray,
    b: np.ndarray,
) -> None:
    """The confidence system of the (raw, finite, ``h >= 3``) image ``x`` in NumPy.

    Writes ``data``, the lower-triangular CSC values of ``P L_UU P^T``, and ``b``, the
    right-hand side in elimination order (steps 1-4 of the module docstring). ``pos[v]``
    is the CSC position of value ``v`` of the layout ``[degrees of the n unknowns |
    vertical | horizontal | diagonal | anti-diagonal edges between unknowns]`` (row-major
    within each block); ``inv[u]`` is the elimination position of the row-major unknown
    ``u = (r - 1) w + c``. Edges: vertical ``(r, c)-(r+1, c)``, horizontal ``(r, c)-(r, c+1)``,
    diagonal ``(r, c)-(r+1, c+1)``, anti-diagonal ``(r, c+1)-(r+1, c)``. The backend
    ``"superlu"`` uses this; :func:`sono_mj.confidence_kernels.system_values` is the same
    in one compiled pass, checked against this on first use (:func:`compiled_kernels`).
    """
    h, w = x.shape
    nr = h - 2
    att = 1.0 - np.exp(-alpha * (np.arange(h) / (h - 1)))
    y = (x - x.min()) / ((x.max() - x.min()) + EPS) * att[:, None]
    dv = np.abs(y[1:, :] - y[:-1, :])
    dh = np.abs(y[:, 1:] - y[:, :-1])
    dd = np.abs(y[1:, 1:] - y[:-1, :-1])
    da = np.abs(y[1:, :-1] - y[:-1, 1:])
    mv = float(dv.max(initial=0.0))
    mo = max(float(dh.max(initial=0.0)), float(dd.max(initial=0.0)), float(da.max(initial=0.0)))
    den1 = max(mv, mo) + EPS
    m2 = mv / den1
    if w > 1:
        m2 = max(m2, mo / den1 + gamma)
    den2 = m2 + EPS
    wv = np.exp(-beta * (dv / den1) / den2) + WEIGHT_FLOOR
    wh = np.exp(-beta * (dh / den1 + gamma) / den2) + WEIGHT_FLOOR
    wd = np.exp(-beta * (dd / den1 + gamma) / den2) + WEIGHT_FLOOR
    wa = np.exp(-beta * (da / den1 + gamma) / den2) + WEIGHT_FLOOR
    deg = np.zeros((h, w))
    deg[:-1, :] += wv
    deg[1:, :] += wv
    deg[:, :-1] += wh
    deg[:, 1:] += wh
    deg[:-1, :-1] += wd
    deg[1:, 1:] += wd
    deg[:-1, 1:] += wa
    deg[1:, :-1] += wa
    data[pos] = np.concatenate([
        deg[1:-1, :].ravel(), -wv[1:nr, :].ravel(), -wh[1:nr + 1, :].ravel(), -wd[1:nr, :].ravel(),
        -wa[1:nr, :].ravel(),
    ])
    top = wv[0, :].copy()  # edges from the source row into row 1
    top[1:] += wd[0, :]
    top[:-1] += wa[0, :]
    b[:] = 0.0
    b[inv[:w]] = top


def _unknowns_into_map_numpy(y: np.ndarray, inv: np.ndarray, out: np.ndarray) -> None:
    """``out[1:-1]`` = the solution ``y`` (elimination order) in pixel order, clipped to [0, 1]."""
    h, w = out.shape
    out[1:-1, :] = np.clip(y[inv].reshape(h - 2, w), 0.0, 1.0)


_KERNELS_LOCK = threading.Lock()
_KERNELS: list[ModuleType | None] = []  # [] until first asked; then [module] or [None]


def compiled_kernels() -> ModuleType | None:
    """:mod:`sono_mj.confidence_kernels` if the compiled path works in this process, else None.

    The first call imports the kernels (numba, :mod:`sono_mj.multifrontal`) and runs
    :func:`_self_check`: maps of small images by the compiled path (values, the
    multifrontal factorisation with its loop and its BLAS kernels, the two-thread split)
    against the NumPy/SuperLU path. If the import, the compilation or the check fails, it
    warns once (``RuntimeWarning``, naming the cause) and every later call returns None:
    solvers asking for ``"multifrontal"`` then use ``"superlu"``.
    """
    with _KERNELS_LOCK:
        if not _KERNELS:
            try:
                from sono_mj import confidence_kernels

                _self_check(confidence_kernels)
                _KERNELS.append(confidence_kernels)
            except Exception as exc:  # noqa: BLE001 - any failure of the compiled path means: fall back
                _KERNELS.append(None)
                warnings.warn(
                    "sono_mj.confidence: the compiled multifrontal solver is not usable in this process "
                    f"({type(exc).__name__}: {exc}); confidence maps use backend='superlu' instead (the same maps "
                    "to ~1e-11, ~10x slower). The compiled path needs numba (pyproject.toml gives the tested range).",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return _KERNELS[0]


def _resolve_backend(backend: str) -> str:
    """The backend a solver asking for ``backend`` uses (``"multifrontal"`` falls back)."""
    if backend not in BACKENDS:
        raise ConfidenceError(f"confidence backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "multifrontal" and compiled_kernels() is None:
        return "superlu"
    return backend


def _kernels_for(backend: str) -> ModuleType | None:
    """The compiled kernels for a resolved ``backend`` (None for "superlu")."""
    return compiled_kernels() if backend == "multifrontal" else None


@dataclass
class _GridSystem:
    """Everything reusable for one image shape: pattern, ordering, factorisation."""

    shape: tuple[int, int]
    n: int  # unknowns, (h-2) * w
    inv: np.ndarray  # inv[u] = elimination position of row-major unknown u
    pos: np.ndarray  # CSC position of each value of the system_values layout
    indptr: np.ndarray  # lower triangle of P A P^T, CSC
    indices: np.ndarray
    backend: str
    _chol: "MultifrontalCholesky | None" = None
    _kernels: ModuleType | None = None  # sono_mj.confidence_kernels for "multifrontal"
    _csc_full: sp.csc_matrix | None = None
    _full_map: np.ndarray | None = None  # full symmetric CSC data = lower data[_full_map]

    @classmethod
    def build(
        cls, shape: tuple[int, int], backend: str, parallel: bool = True, blas_min_work: float | None = None,
        kernels: ModuleType | None = None,
    ) -> "_GridSystem":
        """The system of ``shape`` for ``backend``; ``"multifrontal"`` needs ``kernels``, the
        compiled module (:func:`compiled_kernels`)."""
        h, w = shape
        nr = h - 2
        n = nr * w
        ids = np.arange(n).reshape(nr, w)
        # Value layout of system_values: [diag (n) | vertical | horizontal | diag | anti].
        blocks_i = [ids.ravel()]
        blocks_j = [ids.ravel()]
        blocks_i += [ids[:-1, :].ravel(), ids[:, :-1].ravel(), ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()]
        blocks_j += [ids[1:, :].ravel(), ids[:, 1:].ravel(), ids[1:, 1:].ravel(), ids[1:, :-1].ravel()]
        gi = np.concatenate(blocks_i)
        gj = np.concatenate(blocks_j)
        order, supernodes = nested_dissection(nr, w, _ND_LEAF)
        inv = np.empty(n, dtype=np.int64)
        inv[order] = np.arange(n)
        pi, pj = inv[gi], inv[gj]
        row = np.maximum(pi, pj)  # lower triangle of P A P^T
        col = np.minimum(pi, pj)
        srt = np.argsort(col * n + row, kind="stable")
        pos = np.empty(gi.size, dtype=np.int64)
        pos[srt] = np.arange(gi.size)
        col_s, row_s = col[srt], row[srt]
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(indptr, col_s + 1, 1)
        indptr = np.cumsum(indptr)
        sysm = cls(shape=shape, n=n, inv=inv.astype(np.int32), pos=pos.astype(np.int32), indptr=indptr,
                   indices=row_s, backend=backend)
        if backend == "multifrontal":
            from sono_mj.multifrontal import MultifrontalCholesky

            if kernels is None:
                raise ConfidenceError("backend 'multifrontal' needs the compiled kernels (compiled_kernels())")
            sysm._kernels = kernels

            extra = {} if blas_min_work is None else {"blas_min_work": blas_min_work}
            sysm._chol = MultifrontalCholesky(indptr, row_s, supernodes, parallel=parallel, **extra)
        else:
            # Full symmetric CSC of P A P^T for SuperLU (natural column order).
            lower = np.arange(row_s.size)
            off = row_s != col_s
            fi = np.concatenate([row_s, col_s[off]])
            fj = np.concatenate([col_s, row_s[off]])
            fsrc = np.concatenate([lower, lower[off]])
            fs = np.argsort(fj * n + fi, kind="stable")
            fptr = np.zeros(n + 1, dtype=np.int64)
            np.add.at(fptr, fj[fs] + 1, 1)
            sysm._csc_full = sp.csc_matrix((np.ones(fs.size), fi[fs], np.cumsum(fptr)), shape=(n, n))
            sysm._full_map = fsrc[fs]
        return sysm

    def solve(self, data: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Solve ``P A P^T y = b`` for the lower CSC values ``data``; ``b`` and ``y`` in elimination order."""
        if self.backend == "multifrontal":
            try:
                return self._chol.factor_solve(data, b)
            except NotPositiveDefiniteError as exc:  # pragma: no cover - SPD by construction
                raise ConfidenceError(f"confidence system of shape {self.shape}: {exc}") from exc
        a = self._csc_full
        a.data = data[self._full_map]
        lu = spla.splu(a, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        return lu.solve(b)

    def confidence_map(self, x: np.ndarray, alpha: float, beta: float, gamma: float) -> np.ndarray:
        """The map of the validated float64 image ``x`` (of this system's shape, ``h >= 3``)."""
        h, w = x.shape
        out = np.zeros((h, w))
        out[0, :] = 1.0
        data = np.empty(self.indices.size)
        b = np.empty(self.n)
        if self._kernels is not None:
            self._kernels.system_values(x, alpha, beta, gamma, self.pos, self.inv, data, b)
            self._kernels.unknowns_into_map(self.solve(data, b), self.inv, out)
        else:
            system_values_numpy(x, alpha, beta, gamma, self.pos, self.inv, data, b)
            _unknowns_into_map_numpy(self.solve(data, b), self.inv, out)
        return out


def _self_check(kernels: ModuleType) -> None:
    """Compare the compiled path with the NumPy/SuperLU one on two small random images.

    A 52 x 45 image (2250 unknowns: the two-thread split where two cores are free) through
    the loop kernels and a 9 x 13 one with every front through BLAS; both must agree
    with SuperLU to 1e-9 (they agree to ~1e-13). Raises ConfidenceError otherwise.
    """
    rng = np.random.default_rng(20261217)
    for shape, blas_min_work in (((52, 45), None), ((9, 13), 0.0)):
        x = rng.integers(0, 256, size=shape).astype(np.float64)
        ref = _GridSystem.build(shape, "superlu").confidence_map(x, 2.0, 90.0, 0.05)
        fast = _GridSystem.build(shape, "multifrontal", blas_min_work=blas_min_work, kernels=kernels)
        err = float(np.abs(fast.confidence_map(x, 2.0, 90.0, 0.05) - ref).max())
        if not err <= 1e-9:
            raise ConfidenceError(f"self-check of the compiled solver: {shape} map differs from SuperLU's by {err:.3g}")


def _check_parameters(alpha: float, beta: float, gamma: float, mode: str) -> tuple[float, float, float]:
    """``(alpha, beta, gamma)`` as floats, or ConfidenceError naming the bad parameter."""
    for name, value in (("alpha", alpha), ("beta", beta), ("gamma", gamma)):
        if not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(float(value)):
            raise ConfidenceError(f"confidence parameter {name} must be a finite number, got {value!r}")
        if float(value) < 0:
            raise ConfidenceError(f"confidence parameter {name} must be >= 0, got {value!r}")
    if mode not in _MODES:
        raise ConfidenceError(f"confidence mode must be one of {_MODES}, got {mode!r}")
    return float(alpha), float(beta), float(gamma)


def _seeds_only(shape: tuple[int, int]) -> np.ndarray:
    """The map of an image of at most 2 rows: row 0 is 1, the others 0 (all seeds)."""
    out = np.zeros(shape)
    out[0, :] = 1.0
    return out


class ConfidenceMapSolver:
    """Confidence maps for a stream of images, reusing per-shape work.

    Args:
        alpha: attenuation coefficient of the depth weighting ``1 - exp(-alpha d)``.
        beta: sensitivity of the edge weights ``exp(-beta s) + 1e-5``.
        gamma: penalty added to horizontal and diagonal edge differences.
        mode: ``"exact"`` -- the Dirichlet problem solved by a direct sparse factorisation
            (agrees with MONAI to ~1e-11).
        parallel: factor the two halves of the grid on two threads (when the process
            may use two cores). Pass False where several processes already share the
            cores, e.g. one environment per worker process: the result is the same to
            rounding, one map takes ~2x as long, and the cores are not oversubscribed.
        backend: ``"multifrontal"`` (default): the compiled multifrontal Cholesky
            factorisation (:mod:`sono_mj.multifrontal`, numba); if it cannot be built in
            this process or fails its self-check (:func:`compiled_kernels`), one
            ``RuntimeWarning`` and ``"superlu"`` instead. ``"superlu"``: NumPy for the
            system and SciPy's SuperLU (same ordering) for the solve, no numba at all;
            the same maps to rounding, ~10x slower. :attr:`backend` is the one in use.

    ``solver(image)`` returns the (h, w) float64 map in [0, 1]; ``solver.roi_mean(image)``
    the mean over :func:`roi_slices` (the paper's c_t). For each new image shape the
    solver computes and caches the nested-dissection ordering, the sparsity pattern
    and the symbolic factorisation; later images of that shape only redo the weights,
    the numeric factorisation and the solves. An image equal to the previous one (a
    rejected move images the same pose again) returns the previous map without solving.
    Not thread-safe (one solver per env).

    Raises:
        ConfidenceError: bad parameters or backend, or (on call) a non-2-D, empty,
            non-numeric or non-finite image.
    """

    def __init__(
        self,
        alpha: float = 2.0,
        beta: float = 90.0,
        gamma: float = 0.05,
        mode: str = "exact",
        parallel: bool = True,
        backend: str = "multifrontal",
    ) -> None:
        self.alpha, self.beta, self.gamma = _check_parameters(alpha, beta, gamma, mode)
        self.mode = mode
        self.parallel = bool(parallel)
        self.requested_backend = backend
        #: The backend in use: ``backend``, or "superlu" where "multifrontal" is not usable.
        self.backend = _resolve_backend(backend)
        self._systems: dict[tuple[int, int], _GridSystem] = {}
        # The last image and its map: a step whose move was rejected (tilt limit) images
        # the same pose again, and an identical image has an identical map.
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_systems"] = {}  # factorisation objects are not picklable; rebuilt lazily
        state["_last"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.requested_backend = state.get("requested_backend", state.get("backend", "multifrontal"))
        self.backend = _resolve_backend(self.requested_backend)  # what works in this process

    def _system(self, shape: tuple[int, int]) -> _GridSystem:
        sysm = self._systems.get(shape)
        if sysm is None:
            sysm = _GridSystem.build(shape, self.backend, self.parallel, kernels=_kernels_for(self.backend))
            self._systems[shape] = sysm
        return sysm

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The confidence map of ``image`` (float64, shape of ``image``, values in [0, 1])."""
        x = _validate(image)
        last = self._last
        if last is not None and last[0].shape == x.shape and np.array_equal(last[0], x):
            return last[1].copy()
        if x.shape[0] <= 2:
            return _seeds_only(x.shape)
        out = self._system(x.shape).confidence_map(x, self.alpha, self.beta, self.gamma)
        self._last = (x, out.copy())
        return out

    def roi_mean(self, image: np.ndarray) -> float:
        """c_t: the mean confidence over :func:`roi_slices` of the image."""
        cmap = self(image)
        rs, cs = roi_slices(cmap.shape)
        return float(cmap[rs, cs].mean())


# confidence_map()'s per-shape analyses, shared by all its calls (any parameters: they do not
# change the pattern), at most _ONE_OFF_SHAPES of them; the lock serialises callers on threads.
_ONE_OFF_LOCK = threading.Lock()
_ONE_OFF_SYSTEMS: "OrderedDict[tuple[tuple[int, int], str, bool], _GridSystem]" = OrderedDict()


def confidence_map(
    image: np.ndarray,
    alpha: float = 2.0,
    beta: float = 90.0,
    gamma: float = 0.05,
    mode: str = "exact",
    backend: str = "multifrontal",
    parallel: bool = True,
) -> np.ndarray:
    """One-off confidence map of ``image``; see :class:`ConfidenceMapSolver` and the module docstring.

    The per-shape work (ordering, pattern, symbolic factorisation) is cached across
    calls, for the last four shapes seen, so that a loop of calls costs about what a
    :class:`ConfidenceMapSolver` stream does (``benchmarks/bench_confidence.py``:
    ``one_off_ratio_*``). Calls from several threads are serialised. A
    :class:`ConfidenceMapSolver` is still the tool for a stream: it also skips repeated
    images, and one per thread runs in parallel.
    """
    alpha, beta, gamma = _check_parameters(alpha, beta, gamma, mode)
    backend = _resolve_backend(backend)
    x = _validate(image)
    if x.shape[0] <= 2:
        return _seeds_only(x.shape)
    key = (x.shape, backend, bool(parallel))
    with _ONE_OFF_LOCK:
        sysm = _ONE_OFF_SYSTEMS.get(key)
        if sysm is None:
            sysm = _GridSystem.build(x.shape, backend, parallel, kernels=_kernels_for(backend))
            _ONE_OFF_SYSTEMS[key] = sysm
            while len(_ONE_OFF_SYSTEMS) > _ONE_OFF_SHAPES:
                _ONE_OFF_SYSTEMS.popitem(last=False)
        else:
            _ONE_OFF_SYSTEMS.move_to_end(key)
        return sysm.confidence_map(x, alpha, beta, gamma)
