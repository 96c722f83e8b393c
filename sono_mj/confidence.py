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
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit, types
from numba.extending import intrinsic

from sono_mj.exceptions import ConfidenceError, NotPositiveDefiniteError
from sono_mj.multifrontal import MultifrontalCholesky
from sono_mj.simd import LANES as _W
from sono_mj.simd import ld, st, vabs, vhmax, vhmin, vload, vmax, vmin, vsub, vzero

__all__ = ["ConfidenceMapSolver", "confidence_map", "nested_dissection", "roi_slices", "ROI_SHAPE", "ROI_REFERENCE_IMAGE"]

#: The paper's ROI (rows, columns) on its 150 x 150 image.
ROI_SHAPE = (110, 90)
#: The image size the ROI is defined on.
ROI_REFERENCE_IMAGE = (150, 150)

_EPS = float(np.finfo(np.float64).eps)
# Fused multiply-adds in the exponential's polynomial (half its instructions; also more accurate).
_FAST_EXP = {"contract"}
_WEIGHT_FLOOR = 1e-5
_MODES = ("exact",)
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


@intrinsic
def _float_from_bits(typingctx, bits):
    """Reinterpret an int64 as the float64 with those bits (LLVM bitcast, vectorisable)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float64))

    return sig, codegen


_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that n * _LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10


@njit(cache=True, inline="always")
def _exp_nonpositive(x):
    """``exp(x)`` for ``x <= 0`` within about 1 ulp, in code the compiler can vectorise.

    ``x = n ln2 + r`` with ``|r| <= ln2 / 2``; ``exp(r)`` by its Taylor series to ``r^13``
    (truncation < 1e-17 relative); ``2^n`` built from its exponent bits. ``x`` below
    -700 is taken as -700 (``exp(-700)`` ~ 1e-304): the weights add 1e-5 to it anyway.
    libm's scalar ``exp`` made up half of the time of :func:`_system_values`.
    """
    x = max(x, -700.0)
    n = np.floor(x * _LOG2E + 0.5)
    r = (x - n * _LN2_HI) - n * _LN2_LO
    p = 1.6059043836821613e-10  # 1/13!
    p = p * r + 2.08767569878681e-09
    p = p * r + 2.505210838544172e-08
    p = p * r + 2.755731922398589e-07
    p = p * r + 2.7557319223985893e-06
    p = p * r + 2.48015873015873e-05
    p = p * r + 0.0001984126984126984
    p = p * r + 0.001388888888888889
    p = p * r + 0.008333333333333333
    p = p * r + 0.041666666666666664
    p = p * r + 0.16666666666666666
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    return p * _float_from_bits((np.int64(n) + 1023) << 52)


@njit(cache=True, nogil=True)
def _normalised_image(x, alpha, y):
    """Steps 1-2 of the module docstring into ``y``; returns the largest absolute
    difference across vertical edges and across all the others.

    The reductions run on explicit vectors (:mod:`sono_mj.simd`): numba's own ``min``,
    ``max`` and ``abs`` keep NaN semantics that stop LLVM from vectorising them (``x``
    is finite, checked before). Minima and maxima are exact, so the result is the
    same as that of plain loops.
    """
    h, w = x.shape
    xf = x.ravel()
    yf = y.ravel()
    n = h * w
    lo = ld(xf, 0)
    hi = lo
    i = 0
    if n >= _W:
        vlo = vload(xf, 0)
        vhi = vlo
        i = _W
        while i + _W <= n:
            v = vload(xf, i)
            vlo = vmin(vlo, v)
            vhi = vmax(vhi, v)
            i += _W
        lo = vhmin(vlo)
        hi = vhmax(vhi)
    while i < n:
        lo = min(lo, ld(xf, i))
        hi = max(hi, ld(xf, i))
        i += 1
    den0 = (hi - lo) + _EPS
    for r in range(h):
        att = 1.0 - np.exp(-alpha * (r / (h - 1)))
        o = r * w
        for c in range(w):
            st(yf, o + c, (ld(xf, o + c) - lo) / den0 * att)
    vmv = vzero()
    vmo = vzero()  # horizontal, diagonal and anti-diagonal share the +gamma
    mv = 0.0
    mo = 0.0
    for r in range(h):
        o = r * w
        c = 0
        while c + _W <= w - 1:
            vmo = vmax(vmo, vabs(vsub(vload(yf, o + c + 1), vload(yf, o + c))))
            c += _W
        while c < w - 1:
            mo = max(mo, abs(ld(yf, o + c + 1) - ld(yf, o + c)))
            c += 1
        if r > 0:
            u = o - w
            c = 0
            while c + _W <= w:
                vmv = vmax(vmv, vabs(vsub(vload(yf, o + c), vload(yf, u + c))))
                c += _W
            while c < w:
                mv = max(mv, abs(ld(yf, o + c) - ld(yf, u + c)))
                c += 1
            c = 0
            while c + _W <= w - 1:
                vmo = vmax(vmo, vabs(vsub(vload(yf, o + c + 1), vload(yf, u + c))))
                vmo = vmax(vmo, vabs(vsub(vload(yf, o + c), vload(yf, u + c + 1))))
                c += _W
            while c < w - 1:
                mo = max(mo, abs(ld(yf, o + c + 1) - ld(yf, u + c)), abs(ld(yf, o + c) - ld(yf, u + c + 1)))
                c += 1
    return max(mv, vhmax(vmv)), max(mo, vhmax(vmo))


@njit(cache=True, nogil=True, fastmath=_FAST_EXP)
def _system_values(x, alpha, beta, gamma, pos, inv, data, b):
    """Fill the confidence system of the (raw, finite, h >= 3) image ``x``.

    Writes ``data``, the lower-triangular CSC values of ``P L_UU P^T`` (``pos[v]`` is the
    CSC position of value ``v`` of the layout ``[degrees (n) | vertical | horizontal |
    diagonal | anti-diagonal]`` between unknowns), and ``b``, the right-hand side in
    elimination order (``inv[u]`` is the position of unknown ``u``). Edge weights as in
    the module docstring: vertical ``(r, c)-(r+1, c)``, horizontal ``(r, c)-(r, c+1)``,
    diagonal ``(r, c)-(r+1, c+1)``, anti-diagonal ``(r, c+1)-(r+1, c)``.
    """
    h, w = x.shape
    nr = h - 2
    n = nr * w
    y = np.empty((h, w))
    mv, mo = _normalised_image(x, alpha, y)
    den1 = max(mv, mo) + _EPS
    m2 = mv / den1
    if w > 1:
        m2 = max(m2, mo / den1 + gamma)
    k = -beta / (m2 + _EPS)
    # Weights in contiguous arrays first, so that the exponentials vectorise.
    wv = np.empty((h - 1, w))
    wh = np.empty((h, w - 1))
    wd = np.empty((h - 1, w - 1))
    wa = np.empty((h - 1, w - 1))
    kd = k / den1
    kg = k * gamma
    for r in range(h - 1):
        for c in range(w):
            wv[r, c] = _exp_nonpositive(kd * abs(y[r + 1, c] - y[r, c])) + _WEIGHT_FLOOR
    for r in range(h):
        for c in range(w - 1):
            wh[r, c] = _exp_nonpositive(kd * abs(y[r, c + 1] - y[r, c]) + kg) + _WEIGHT_FLOOR
    for r in range(h - 1):
        for c in range(w - 1):
            wd[r, c] = _exp_nonpositive(kd * abs(y[r + 1, c + 1] - y[r, c]) + kg) + _WEIGHT_FLOOR
            wa[r, c] = _exp_nonpositive(kd * abs(y[r + 1, c] - y[r, c + 1]) + kg) + _WEIGHT_FLOOR
    deg = np.zeros((h, w))
    b[:] = 0.0
    base_h = n + (nr - 1) * w
    base_d = base_h + nr * (w - 1)
    base_a = base_d + (nr - 1) * (w - 1)
    for r in range(h - 1):
        for c in range(w):
            wt = wv[r, c]
            deg[r, c] += wt
            deg[r + 1, c] += wt
            if r == 0:
                b[inv[c]] += wt
            elif r + 1 <= nr:
                data[pos[n + (r - 1) * w + c]] = -wt
    for r in range(h):
        for c in range(w - 1):
            wt = wh[r, c]
            deg[r, c] += wt
            deg[r, c + 1] += wt
            if 1 <= r <= nr:
                data[pos[base_h + (r - 1) * (w - 1) + c]] = -wt
    for r in range(h - 1):
        for c in range(w - 1):
            wdi = wd[r, c]
            wai = wa[r, c]
            deg[r, c] += wdi
            deg[r + 1, c + 1] += wdi
            deg[r, c + 1] += wai
            deg[r + 1, c] += wai
            if r == 0:
                b[inv[c + 1]] += wdi
                b[inv[c]] += wai
            elif r + 1 <= nr:
                data[pos[base_d + (r - 1) * (w - 1) + c]] = -wdi
                data[pos[base_a + (r - 1) * (w - 1) + c]] = -wai
    for r in range(1, h - 1):
        for c in range(w):
            data[pos[(r - 1) * w + c]] = deg[r, c]


@njit(cache=True, nogil=True)
def _unknowns_into_map(y, inv, out):
    """``out[1:-1]`` = the solution ``y`` (elimination order) in pixel order, clipped to [0, 1]
    (the exact map lies in [0, 1]; rounding can step outside it by ~1e-16)."""
    h, w = out.shape
    for r in range(1, h - 1):
        for c in range(w):
            out[r, c] = min(max(y[inv[(r - 1) * w + c]], 0.0), 1.0)


@dataclass
class _GridSystem:
    """Everything reusable for one image shape: pattern, ordering, factorisation."""

    shape: tuple[int, int]
    n: int  # unknowns, (h-2) * w
    inv: np.ndarray  # inv[u] = elimination position of row-major unknown u
    pos: np.ndarray  # CSC position of each value of the _system_values layout
    indptr: np.ndarray  # lower triangle of P A P^T, CSC
    indices: np.ndarray
    backend: str
    _chol: "MultifrontalCholesky | None" = None
    _csc_full: sp.csc_matrix | None = None
    _full_map: np.ndarray | None = None  # full symmetric CSC data = lower data[_full_map]

    @classmethod
    def build(cls, shape: tuple[int, int], backend: str, parallel: bool = True) -> "_GridSystem":
        h, w = shape
        nr = h - 2
        n = nr * w
        ids = np.arange(n).reshape(nr, w)
        # Value layout of _system_values: [diag (n) | vertical | horizontal | diag | anti].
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
            sysm._chol = MultifrontalCholesky(indptr, row_s, supernodes, parallel=parallel)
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


class ConfidenceMapSolver:
    """Confidence maps for a stream of images, reusing per-shape work.

    Args:
        alpha: attenuation coefficient of the depth weighting ``1 - exp(-alpha d)``.
        beta: sensitivity of the edge weights ``exp(-beta s) + 1e-5``.
        gamma: penalty added to horizontal and diagonal edge differences.
        mode: ``"exact"`` -- the Dirichlet problem solved by a direct sparse Cholesky
            factorisation (agrees with MONAI to ~1e-11).
        parallel: factor the two halves of the grid on two threads (when the process
            may use two cores). Pass False where several processes already share the
            cores, e.g. one environment per worker process: the result is the same to
            rounding, one map takes ~2x as long, and the cores are not oversubscribed.

    ``solver(image)`` returns the (h, w) float64 map in [0, 1]; ``solver.roi_mean(image)``
    the mean over :func:`roi_slices` (the paper's c_t). For each new image shape the
    solver computes and caches the nested-dissection ordering, the sparsity pattern
    and the symbolic factorisation; later images of that shape only redo the weights,
    the numeric factorisation and the solves. An image equal to the previous one (a
    rejected move images the same pose again) returns the previous map without solving.
    Not thread-safe (one solver per env).

    Raises:
        ConfidenceError: bad parameters, or (on call) a non-2-D, empty, non-numeric or
            non-finite image.
    """

    def __init__(
        self, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05, mode: str = "exact", parallel: bool = True
    ) -> None:
        for name, value in (("alpha", alpha), ("beta", beta), ("gamma", gamma)):
            if not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(float(value)):
                raise ConfidenceError(f"confidence parameter {name} must be a finite number, got {value!r}")
            if float(value) < 0:
                raise ConfidenceError(f"confidence parameter {name} must be >= 0, got {value!r}")
        if mode not in _MODES:
            raise ConfidenceError(f"confidence mode must be one of {_MODES}, got {mode!r}")
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.gamma = float(gamma)
        self.mode = mode
        self.parallel = bool(parallel)
        #: "multifrontal" (sono_mj.multifrontal) or "superlu" (SciPy, same ordering; the slower
        #: reference the benchmark and the tests compare against).
        self.backend = "multifrontal"
        self._systems: dict[tuple[int, int], _GridSystem] = {}
        # The last image and its map: a step whose move was rejected (tilt limit) images
        # the same pose again, and an identical image has an identical map.
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_systems"] = {}  # factorisation objects are not picklable; rebuilt lazily
        state["_last"] = None
        return state

    def _system(self, shape: tuple[int, int]) -> _GridSystem:
        sysm = self._systems.get(shape)
        if sysm is None:
            sysm = _GridSystem.build(shape, self.backend, self.parallel)
            self._systems[shape] = sysm
        return sysm

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The confidence map of ``image`` (float64, shape of ``image``, values in [0, 1])."""
        x = _validate(image)
        last = self._last
        if last is not None and last[0].shape == x.shape and np.array_equal(last[0], x):
            return last[1].copy()
        h, w = x.shape
        out = np.zeros((h, w))
        out[0, :] = 1.0
        if h <= 2:
            return out
        sysm = self._system((h, w))
        data = np.empty(sysm.indices.size)
        b = np.empty(sysm.n)
        _system_values(x, self.alpha, self.beta, self.gamma, sysm.pos, sysm.inv, data, b)
        _unknowns_into_map(sysm.solve(data, b), sysm.inv, out)
        self._last = (x, out.copy())
        return out

    def roi_mean(self, image: np.ndarray) -> float:
        """c_t: the mean confidence over :func:`roi_slices` of the image."""
        cmap = self(image)
        rs, cs = roi_slices(cmap.shape)
        return float(cmap[rs, cs].mean())


def confidence_map(
    image: np.ndarray, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05, mode: str = "exact"
) -> np.ndarray:
    """One-off confidence map of ``image``; see :class:`ConfidenceMapSolver` and the module docstring.

    For a stream of images create one :class:`ConfidenceMapSolver` and call it, so the
    per-shape ordering and symbolic factorisation are reused.
    """
    return ConfidenceMapSolver(alpha, beta, gamma, mode)(image)
