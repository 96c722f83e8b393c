"""Multifrontal supernodal Cholesky factorisation for a fixed sparsity pattern.

For a symmetric positive definite ``A`` whose pattern is fixed and whose values change
(the confidence-map system of every image of one shape), :class:`MultifrontalCholesky`
does the symbolic work once and each numeric factorisation ``A = L L^T`` and solve in
compiled code (numba), with the dense kernels of large fronts in BLAS/LAPACK (SciPy's
``cython_blas``/``cython_lapack``, the OpenBLAS SciPy ships).

The method (Duff & Reid 1983; Liu, SIAM Review 34(1), 1992). The columns, already in
elimination order, are partitioned into *supernodes* ``S_t`` = ``[start_t, end_t)`` of
consecutive columns eliminated together (a nested-dissection separator, or a leaf box).
Let ``R_t`` be the rows ``>= end_t`` that column block ``S_t`` couples to after the
elimination of all earlier supernodes: ``R_t = (rows(A[:, S_t]) U  U_{c child of t} R_c)
\\ [0, end_t)``. The parent of ``t`` is the supernode owning ``min R_t``; supernodes in
elimination order are a post-order of this assembly tree. Supernode ``t`` owns the dense
*frontal matrix* ``F_t`` on the index list ``S_t ++ R_t``:

    F_t = A[S_t ++ R_t, S_t]  (+) sum over children c of  U_c  (extend-add),

and a partial factorisation

    F_t = [[F11, F21^T], [F21, F22]]:   L11 = chol(F11),   L21 = F21 L11^{-T},
    U_t = F22 - L21 L21^T,

gives the columns ``S_t`` of ``L`` (``[L11; L21]``) and the update matrix ``U_t`` that the
parent absorbs. Only lower triangles are ever formed.

Storage. Front ``t`` is split into its *panel*, the columns ``S_t`` (``F11`` and ``F21``),
kept where they stay as part of ``L``, and its *update block* ``F22`` (``|R_t|^2``), kept on
a stack. Both are allocated (zeroed, ``A``'s entries added) when the first supernode of
``t``'s subtree comes up, outermost ancestor first; the blocks of the fronts on the path
from the current supernode to the root are then the top of the stack, and a finished
front adds ``U_t`` straight into its parent's panel and block, which lie just below.
A panel of ``s`` columns is a row-major ``(s, m)`` buffer with ``P[j, i] = F[i, j]`` for
``i >= j`` (``F`` column-major, as BLAS wants it; column ``j`` is a contiguous row), a
block likewise ``(r, r)``.

Solves run the same tree: ``L y = b`` in elimination order (per supernode: a triangular
solve with ``L11``, then ``y[R_t] -= L21 y[S_t]``), ``L^T x = y`` in reverse.

Threads. Under a root with two children (nested dissection's top separator) the two
subtrees share nothing until the root: the first is factored (and swept) on a worker
thread while the caller does the second, each on its own stack; the root is assembled
from both. Each subtree's arithmetic is fixed, so results do not depend on the timing.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from llvmlite import binding as llvm_binding
from numba import njit, types
from numba.extending import get_cython_function_address
from threadpoolctl import ThreadpoolController

from sono_mj.exceptions import NotPositiveDefiniteError

__all__ = ["MultifrontalCholesky", "NotPositiveDefiniteError"]


def _blas_symbol(module: str, name: str, nargs: int) -> types.ExternalFunction:
    """SciPy's LAPACK/BLAS routine ``name`` as a function compiled code calls by symbol.

    The routine's address is registered with LLVM under ``sono_mj_<name>``; calling it
    by that name (rather than through a ctypes pointer baked into the code) lets numba
    cache the compiled functions on disk. Fortran convention: every argument a pointer,
    passed here as an address (``array.ctypes.data``).
    """
    symbol = f"sono_mj_{name}"
    llvm_binding.add_symbol(symbol, get_cython_function_address(module, name))
    return types.ExternalFunction(symbol, types.void(*([types.uintp] * nargs)))


_dpotrf = _blas_symbol("scipy.linalg.cython_lapack", "dpotrf", 5)
_dtrsm = _blas_symbol("scipy.linalg.cython_blas", "dtrsm", 11)
_dsyrk = _blas_symbol("scipy.linalg.cython_blas", "dsyrk", 10)

# Reassociation and contraction (FMA) let the compiler vectorise sums; no 'nnan'/'ninf',
# so a NaN pivot is still caught.
_FAST = {"reassoc", "contract", "arcp", "nsz"}

# One BLAS thread per calling thread while factoring: OpenBLAS serialises concurrent callers
# that use its own thread pool, and its idle threads spin on the cores the solves need.
_BLAS_THREADS = ThreadpoolController()

# Fronts whose partial factorisation costs fewer multiply-adds than this use the compiled
# loops, larger ones LAPACK/BLAS (measured crossover, docs/confidence.md).
_BLAS_MIN_WORK = 100_000.0
# Below this many unknowns the two-thread split costs more than it saves.
_PARALLEL_MIN_N = 2000


@njit(cache=True, nogil=True)
def _partial_factor_blas(panel, block, m, s, chars, ints, alpha):
    """``dpotrf`` on F11, ``dtrsm`` for L21 (both in the panel), ``dsyrk`` into the block.

    Returns 0, or the 1-based column of ``S`` whose pivot was not positive.
    """
    r = m - s
    ints[0] = s
    ints[1] = m
    ints[2] = max(r, 1)
    # chars: L, R, T, N
    ch = chars.ctypes.data
    it = ints.ctypes.data
    al = alpha.ctypes.data
    p0 = panel.ctypes.data
    _dpotrf(ch, it, p0, it + 4, it + 12)
    if ints[3] != 0:
        return ints[3]
    if r > 0:
        alpha[0] = 1.0
        alpha[1] = -1.0
        # L21 := F21 L11^{-T}: side R, uplo L, trans T, diag N; B is r x s at F[s, 0].
        _dtrsm(ch + 1, ch, ch + 2, ch + 3, it + 8, it, al, p0, it + 4, p0 + 8 * s, it + 4)
        # U := F22 - L21 L21^T (lower): uplo L, trans N, n = r, k = s; U is the block (ld r).
        _dsyrk(ch, ch + 3, it + 8, it, al + 8, p0 + 8 * s, it + 4, al, block.ctypes.data, it + 8)
    return 0


@njit(cache=True, nogil=True, fastmath=_FAST)
def _partial_factor_loops(panel, block, m, s):
    """The same as :func:`_partial_factor_blas` in compiled loops (small fronts).

    Right-looking, four columns at a time: the four are factored among themselves,
    then every later column ``j`` gets their rank-4 update in one pass over its
    contiguous storage (a quarter of the loop overhead of one column at a time).
    """
    r = m - s
    k0 = 0
    while k0 < s:
        kb = min(4, s - k0)
        for k in range(k0, k0 + kb):
            pk = panel[k * m: (k + 1) * m]
            d = pk[k]
            if not d > 0.0:
                return k + 1
            d = np.sqrt(d)
            pk[k] = d
            inv = 1.0 / d
            tail = pk[k + 1: m]
            for i in range(m - k - 1):
                tail[i] *= inv
            for j in range(k + 1, k0 + kb):
                lj = pk[j]
                dst = panel[j * m + j: (j + 1) * m]
                src = pk[j: m]
                for i in range(m - j):
                    dst[i] -= lj * src[i]
        j1 = k0 + kb
        if kb == 4:
            p0 = panel[k0 * m: (k0 + 1) * m]
            p1 = panel[(k0 + 1) * m: (k0 + 2) * m]
            p2 = panel[(k0 + 2) * m: (k0 + 3) * m]
            p3 = panel[(k0 + 3) * m: (k0 + 4) * m]
            for j in range(j1, m):
                a0 = p0[j]
                a1 = p1[j]
                a2 = p2[j]
                a3 = p3[j]
                if j < s:
                    dst = panel[j * m + j: (j + 1) * m]
                else:
                    dst = block[(j - s) * r + (j - s): (j - s + 1) * r]
                s0 = p0[j: m]
                s1 = p1[j: m]
                s2 = p2[j: m]
                s3 = p3[j: m]
                for i in range(m - j):
                    dst[i] -= a0 * s0[i] + a1 * s1[i] + a2 * s2[i] + a3 * s3[i]
        else:
            for k in range(k0, j1):
                pk = panel[k * m: (k + 1) * m]
                for j in range(j1, m):
                    lj = pk[j]
                    if j < s:
                        dst = panel[j * m + j: (j + 1) * m]
                    else:
                        dst = block[(j - s) * r + (j - s): (j - s + 1) * r]
                    src = pk[j: m]
                    for i in range(m - j):
                        dst[i] -= lj * src[i]
        k0 += kb
    return 0


@njit(cache=True, nogil=True, fastmath=_FAST)
def _assemble(data, indptr, orig_off, st, s, m, panel, block):
    """Zero the lower triangles of a front's panel and block, add A's columns ``st : st+s``."""
    r = m - s
    for j in range(s):
        panel[j * m + j: (j + 1) * m] = 0.0
    for a in range(r):
        block[a * r + a: (a + 1) * r] = 0.0
    for e in range(indptr[st], indptr[st + s]):
        panel[orig_off[e]] += data[e]


@njit(cache=True, nogil=True, fastmath=_FAST)
def _extend_add(t, child, rc, rel, run_ptr, run_b0, run_len, run_dst, panel, block, mp, sp_):
    """Add the update block ``child`` (rc x rc) of front ``t`` into its parent's front.

    ``rel[a]`` is the parent position of update index ``a``; update indices fall in runs
    (``run_b0``, ``run_len``) of consecutive parent positions starting at ``run_dst``, so
    each column is added as a few contiguous slices. Parent column ``j`` lives in the
    panel (``j < sp_``) or in the block (row ``j - sp_``).
    """
    rp = mp - sp_
    q0, q1 = run_ptr[t], run_ptr[t + 1]
    for a in range(rc):
        j = rel[a]
        if j < sp_:
            col = panel[j * mp: (j + 1) * mp]
            shift = 0
        else:
            col = block[(j - sp_) * rp: (j - sp_ + 1) * rp]
            shift = sp_
        urow = child[a * rc: (a + 1) * rc]
        for q in range(q0, q1):
            b0 = run_b0[q]
            b1 = b0 + run_len[q]
            if b1 <= a:
                continue
            d0 = run_dst[q] - shift
            if b0 < a:
                d0 += a - b0
                b0 = a
            n = b1 - b0
            dst = col[d0: d0 + n]
            src = urow[b0: b1]
            for i in range(n):
                dst[i] += src[i]


@njit(cache=True, nogil=True)
def _factor_range(lo, hi, data, indptr, orig_off, sn_start, fr_ptr, parent, alloc_ptr, alloc, rel_ptr, rel,
                  run_ptr, run_b0, run_len, run_dst, use_blas, l_ptr, lstore, arena, slot_off):
    """Factor supernodes ``lo .. hi-1`` (a union of whole subtrees).

    Front ``t`` is its panel (columns ``S_t`` of ``L``, in ``lstore``) and its update
    block (in ``arena``). Both are allocated and assembled when the first supernode of
    ``t``'s subtree comes up (outermost ancestor first), so the blocks of the current
    root path sit on a stack and a finished front adds its update straight into its
    parent, which is allocated already. A front whose parent is outside the range keeps
    its block on the stack. Returns 0 or the failing (1-based) column.
    """
    chars = np.array([ord("L"), ord("R"), ord("T"), ord("N")], dtype=np.uint8)
    ints = np.zeros(4, dtype=np.int32)
    alpha = np.zeros(2)
    sp = 0
    top = 0
    for k in range(lo, hi):
        for q in range(alloc_ptr[k], alloc_ptr[k + 1]):
            a = alloc[q]
            if a >= hi:
                continue
            sa = sn_start[a + 1] - sn_start[a]
            ma = fr_ptr[a + 1] - fr_ptr[a]
            ra = ma - sa
            slot_off[sp] = top
            sp += 1
            _assemble(data, indptr, orig_off, sn_start[a], sa, ma, lstore[l_ptr[a]: l_ptr[a + 1]],
                      arena[top: top + ra * ra])
            top += ra * ra
        st = sn_start[k]
        s = sn_start[k + 1] - st
        m = fr_ptr[k + 1] - fr_ptr[k]
        r = m - s
        off = slot_off[sp - 1]
        panel = lstore[l_ptr[k]: l_ptr[k + 1]]
        block = arena[off: off + r * r]
        if use_blas[k]:
            fail = _partial_factor_blas(panel, block, m, s, chars, ints, alpha)
        else:
            fail = _partial_factor_loops(panel, block, m, s)
        if fail != 0:
            return st + fail
        p = parent[k]
        if p >= lo and p < hi:
            sp_ = sn_start[p + 1] - sn_start[p]
            mp = fr_ptr[p + 1] - fr_ptr[p]
            rp = mp - sp_
            poff = slot_off[sp - 2]
            _extend_add(k, block, r, rel[rel_ptr[k]: rel_ptr[k + 1]], run_ptr, run_b0, run_len, run_dst,
                        lstore[l_ptr[p]: l_ptr[p + 1]], arena[poff: poff + rp * rp], mp, sp_)
            sp -= 1
            top = off
    return 0


@njit(cache=True, nogil=True)
def _factor_root(root, data, indptr, orig_off, sn_start, fr_ptr, rel_ptr, rel, run_ptr, run_b0, run_len, run_dst,
                 l_ptr, lstore, block_a, ca, block_b, cb):
    """Assemble the root (no update block) from A and the update blocks of its two
    subtrees' roots ``ca``/``cb`` (each at the start of its own arena), then factor it."""
    chars = np.array([ord("L"), ord("R"), ord("T"), ord("N")], dtype=np.uint8)
    ints = np.zeros(4, dtype=np.int32)
    alpha = np.zeros(2)
    st = sn_start[root]
    s = sn_start[root + 1] - st
    m = fr_ptr[root + 1] - fr_ptr[root]
    panel = lstore[l_ptr[root]: l_ptr[root + 1]]
    empty = np.zeros(0)
    _assemble(data, indptr, orig_off, st, s, m, panel, empty)
    for ch, buf in ((ca, block_a), (cb, block_b)):
        rc = fr_ptr[ch + 1] - fr_ptr[ch] - (sn_start[ch + 1] - sn_start[ch])
        _extend_add(ch, buf, rc, rel[rel_ptr[ch]: rel_ptr[ch + 1]], run_ptr, run_b0, run_len, run_dst,
                    panel, empty, m, s)
    fail = _partial_factor_blas(panel, empty, m, s, chars, ints, alpha)
    if fail != 0:
        return st + fail
    return 0


@njit(cache=True, inline="always")
def _front_rows(t, sn_start, fr_ptr, fronts):
    """Front ``t``'s first column, ``s``, ``m``, ``r`` and its rows ``R_t`` (global indices)."""
    st = sn_start[t]
    s = sn_start[t + 1] - st
    m = fr_ptr[t + 1] - fr_ptr[t]
    return st, s, m, m - s, fronts[fr_ptr[t] + s: fr_ptr[t + 1]]


@njit(cache=True, nogil=True, fastmath=_FAST)
def _forward(y, lo, hi, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp):
    """``y <- L^{-1} y`` restricted to the supernodes ``lo .. hi-1`` (elimination order)."""
    for t in range(lo, hi):
        st, s, m, r, rows = _front_rows(t, sn_start, fr_ptr, fronts)
        ys = y[st: st + s]
        acc = tmp[:r]
        acc[:] = 0.0
        for j in range(s):
            pj = lstore[l_ptr[t] + j * m: l_ptr[t] + (j + 1) * m]
            xj = ys[j] / pj[j]
            ys[j] = xj
            low = pj[j + 1: s]
            yl = ys[j + 1: s]
            for i in range(s - j - 1):
                yl[i] -= low[i] * xj
            off = pj[s: m]
            for i in range(r):
                acc[i] += off[i] * xj
        for i in range(r):
            y[rows[i]] -= acc[i]


@njit(cache=True, nogil=True, fastmath=_FAST)
def _backward(y, lo, hi, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp):
    """``y <- L^{-T} y`` restricted to the supernodes ``hi-1 .. lo`` (reverse order)."""
    for t in range(hi - 1, lo - 1, -1):
        st, s, m, r, rows = _front_rows(t, sn_start, fr_ptr, fronts)
        ys = y[st: st + s]
        yr = tmp[:r]
        for i in range(r):
            yr[i] = y[rows[i]]
        for j in range(s - 1, -1, -1):
            pj = lstore[l_ptr[t] + j * m: l_ptr[t] + (j + 1) * m]
            acc = ys[j]
            low = pj[j + 1: s]
            yl = ys[j + 1: s]
            for i in range(s - j - 1):
                acc -= low[i] * yl[i]
            off = pj[s: m]
            for i in range(r):
                acc -= off[i] * yr[i]
            ys[j] = acc / pj[j]


class MultifrontalCholesky:
    """``A = L L^T`` for SPD matrices of one fixed lower-triangular pattern.

    Args:
        indptr, indices: the lower triangle (diagonal included) of ``A`` in CSC form, rows
            sorted within each column, columns already in elimination order.
        supernodes: ``(k + 1,)`` increasing column boundaries, ``0 .. n``: supernode ``t``
            is the columns ``supernodes[t] : supernodes[t + 1]``. Any partition into
            consecutive columns whose assembly tree they visit in post-order is valid
            (nested dissection gives one); its separators and leaf boxes make the fronts
            dense and few.
        blas_min_work: fronts of fewer multiply-adds use compiled loops, the others BLAS.
        parallel: factor and solve the two subtrees under a two-child root in two
            threads (when there are at least ``_PARALLEL_MIN_N`` unknowns and the
            process may run on two cores or more).

    Construction does the symbolic analysis (fronts, assembly tree, extend-add maps,
    storage); :meth:`factor` takes the values in the CSC order of ``indices`` and
    :meth:`solve` solves with the last factorisation.

    Raises:
        ValueError: malformed pattern or supernode partition, or supernodes that are not
            in post-order.
    """

    def __init__(
        self,
        indptr: np.ndarray,
        indices: np.ndarray,
        supernodes: np.ndarray,
        blas_min_work: float = _BLAS_MIN_WORK,
        parallel: bool = True,
    ) -> None:
        indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        indices = np.ascontiguousarray(indices, dtype=np.int64)
        sn = np.ascontiguousarray(supernodes, dtype=np.int64)
        n = indptr.size - 1
        if n < 1 or indptr[0] != 0 or indptr[-1] != indices.size or np.any(np.diff(indptr) < 1):
            raise ValueError("MultifrontalCholesky: indptr must start at 0, end at nnz and give every column its diagonal")
        if sn.size < 2 or sn[0] != 0 or sn[-1] != n or np.any(np.diff(sn) < 1):
            raise ValueError(f"MultifrontalCholesky: supernodes must increase strictly from 0 to n={n}")
        cols = np.repeat(np.arange(n), np.diff(indptr))
        if np.any(indices[indptr[:-1]] != np.arange(n)) or np.any(indices < cols):
            raise ValueError("MultifrontalCholesky: each column must hold its diagonal first and only rows below it")
        nsn = sn.size - 1
        owner = np.repeat(np.arange(nsn), np.diff(sn))
        structs: list[np.ndarray] = [None] * nsn  # type: ignore[list-item]
        children: list[list[int]] = [[] for _ in range(nsn)]
        parent = np.full(nsn, -1, dtype=np.int64)
        for t in range(nsn):
            st, en = int(sn[t]), int(sn[t + 1])
            parts = [indices[indptr[st]: indptr[en]]] + [structs[ch] for ch in children[t]]
            rows = np.unique(np.concatenate(parts))
            rows = rows[rows >= en]
            structs[t] = rows
            if rows.size:
                p = int(owner[rows[0]])
                parent[t] = p
                children[p].append(t)
        fronts = [np.concatenate([np.arange(sn[t], sn[t + 1]), structs[t]]) for t in range(nsn)]
        fr_ptr = np.zeros(nsn + 1, dtype=np.int64)
        fr_ptr[1:] = np.cumsum([f.size for f in fronts])
        sizes = np.diff(sn)
        m_all = np.diff(fr_ptr)
        r_all = m_all - sizes
        # Extend-add maps: parent positions of each update index, and their runs.
        rel_ptr = np.zeros(nsn + 1, dtype=np.int64)
        rel_ptr[1:] = np.cumsum(r_all)
        rel = np.zeros(int(rel_ptr[-1]), dtype=np.int64)
        run_ptr = np.zeros(nsn + 1, dtype=np.int64)
        run_b0: list[np.ndarray] = []
        run_len: list[np.ndarray] = []
        run_dst: list[np.ndarray] = []
        for t in range(nsn):
            p = parent[t]
            if p >= 0:
                pos = np.searchsorted(fronts[p], structs[t])
                if not np.array_equal(fronts[p][pos], structs[t]):  # pragma: no cover - invariant
                    raise AssertionError("front of a child not contained in its parent's front")
                rel[rel_ptr[t]: rel_ptr[t + 1]] = pos
                starts = np.flatnonzero(np.diff(pos, prepend=-2) != 1)
                run_b0.append(starts)
                run_len.append(np.diff(np.append(starts, pos.size)))
                run_dst.append(pos[starts])
            run_ptr[t + 1] = run_ptr[t] + (len(run_b0[-1]) if p >= 0 else 0)
        # Offsets of the original entries inside their panels.
        orig_off = np.empty(indices.size, dtype=np.int64)
        for t in range(nsn):
            st, en = int(sn[t]), int(sn[t + 1])
            e0, e1 = indptr[st], indptr[en]
            pos = np.searchsorted(fronts[t], indices[e0:e1])
            orig_off[e0:e1] = (cols[e0:e1] - st) * m_all[t] + pos
        # A front is allocated when the first supernode of its subtree comes up, outermost first.
        first = np.arange(nsn)
        for t in range(nsn):
            if parent[t] >= 0:
                first[parent[t]] = min(first[parent[t]], first[t])
        subtree = np.ones(nsn, dtype=np.int64)
        for t in range(nsn):
            if parent[t] >= 0:
                subtree[parent[t]] += subtree[t]
        bad = np.flatnonzero(np.arange(nsn) - first + 1 != subtree)
        if bad.size:
            raise ValueError(
                "MultifrontalCholesky: the supernodes are not a post-order of their assembly tree (the subtree "
                f"of supernode {int(bad[0])} is not contiguous); order the columns by a post-order, as nested "
                "dissection does"
            )
        alloc_order = np.lexsort((-np.arange(nsn), first))
        alloc_ptr = np.zeros(nsn + 1, dtype=np.int64)
        alloc_ptr[1:] = np.cumsum(np.bincount(first, minlength=nsn))
        # Two-way parallelism: the root's two subtrees are independent.
        roots = np.flatnonzero(parent < 0)
        split = None
        two_cores = len(os.sched_getaffinity(0)) >= 2 if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1) >= 2
        if parallel and two_cores and roots.size == 1 and len(children[roots[0]]) == 2 and n >= _PARALLEL_MIN_N:
            ca, cb = sorted(children[roots[0]])
            if first[ca] == 0 and first[cb] == ca + 1 and cb + 1 == roots[0] == nsn - 1:
                split = (int(ca), int(cb), int(roots[0]))
        ranges = [(0, split[0] + 1), (split[0] + 1, split[1] + 1)] if split else [(0, nsn)]
        arena_sizes = []
        for lo, hi in ranges:
            stack, peak = [], 0
            for k in range(lo, hi):
                for a in alloc_order[alloc_ptr[k]: alloc_ptr[k + 1]]:
                    if a < hi:
                        stack.append(int(r_all[a]) ** 2)
                peak = max(peak, sum(stack))
                if lo <= parent[k] < hi:
                    stack.pop()
            arena_sizes.append(peak)
        work = sizes.astype(np.float64) ** 3 / 3 + sizes**2 * r_all + sizes * r_all**2 / 2
        self.n = n
        self.nnz = int(indices.size)
        self.num_supernodes = nsn
        self.flops = float(2 * work.sum())
        self.factor_nnz = int((sizes * (sizes + 1) // 2 + sizes * r_all).sum())
        self.parallel = split is not None
        self._split = split
        self._ranges = ranges
        self._indptr = indptr
        self._orig_off = orig_off.astype(np.int32)  # int32 indices: half the cache footprint
        self._sn = sn
        self._fr_ptr = fr_ptr
        self._fronts = np.concatenate(fronts).astype(np.int32)
        self._parent = parent
        self._alloc_ptr = alloc_ptr
        self._alloc = alloc_order.astype(np.int64)
        self._rel_ptr = rel_ptr
        self._rel = rel.astype(np.int32)
        self._run_ptr = run_ptr
        cat = lambda parts: np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)  # noqa: E731
        self._run_b0 = cat(run_b0)
        self._run_len = cat(run_len)
        self._run_dst = cat(run_dst)
        self._use_blas = work >= blas_min_work
        self._l_ptr = np.zeros(nsn + 1, dtype=np.int64)
        self._l_ptr[1:] = np.cumsum(sizes * m_all)
        self._lstore = np.zeros(int(self._l_ptr[-1]))
        self._arenas = [np.zeros(max(a, 1)) for a in arena_sizes]
        self._slots = [np.zeros(nsn + 1, dtype=np.int64) for _ in ranges]
        self._tmps = [np.zeros(max(int(r_all.max()), 1)) for _ in ranges]
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = 0
        self._factored = False

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_pool"] = None
        return state

    def _in_worker(self, fn, *args):
        # A forked child inherits the executor but not its thread: make a new one there.
        if self._pool is None or self._pool_pid != os.getpid():
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="multifrontal")
            self._pool_pid = os.getpid()
        return self._pool.submit(fn, *args)

    def _factor_range(self, data: np.ndarray, i: int) -> int:
        lo, hi = self._ranges[i]
        return _factor_range(lo, hi, data, self._indptr, self._orig_off, self._sn, self._fr_ptr, self._parent,
                             self._alloc_ptr, self._alloc, self._rel_ptr, self._rel, self._run_ptr, self._run_b0,
                             self._run_len, self._run_dst, self._use_blas, self._l_ptr, self._lstore,
                             self._arenas[i], self._slots[i])

    def factor(self, data: np.ndarray) -> None:
        """Numeric factorisation of the matrix with CSC values ``data`` (lower triangle).

        With two independent subtrees under the root (nested dissection), the first is
        factored in a worker thread while the calling thread factors the second; the
        result does not depend on the timing (each subtree is computed alike).

        Raises:
            NotPositiveDefiniteError: a non-positive pivot (names the column).
        """
        data = np.ascontiguousarray(data, dtype=np.float64)
        if data.shape != (self.nnz,):
            raise ValueError(f"MultifrontalCholesky.factor: expected {self.nnz} values, got shape {data.shape}")
        if not np.isfinite(data).all():
            bad = int(np.flatnonzero(~np.isfinite(data))[0])
            raise ValueError(f"MultifrontalCholesky.factor: value {bad} is {data[bad]} (values must be finite)")
        self._factored = False
        with _BLAS_THREADS.limit(limits=1, user_api="blas"):
            fail = self._factor_all(data)
        if fail:
            raise NotPositiveDefiniteError(f"matrix is not positive definite (pivot of column {fail - 1} <= 0)")
        self._factored = True

    def _factor_all(self, data: np.ndarray) -> int:
        if self._split is None:
            fail = self._factor_range(data, 0)
        else:
            job = self._in_worker(self._factor_range, data, 0)
            fail_b = self._factor_range(data, 1)
            fail = job.result() or fail_b
            if not fail:
                ca, cb, root = self._split
                fail = _factor_root(root, data, self._indptr, self._orig_off, self._sn, self._fr_ptr, self._rel_ptr,
                                    self._rel, self._run_ptr, self._run_b0, self._run_len, self._run_dst,
                                    self._l_ptr, self._lstore, self._arenas[0], ca, self._arenas[1], cb)
        return fail

    def _sweep(self, kernel, y: np.ndarray, i: int) -> None:
        lo, hi = self._ranges[i]
        kernel(y, lo, hi, self._sn, self._fr_ptr, self._fronts, self._l_ptr, self._lstore, self._tmps[i])

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^{-1} b`` with the last factorisation (``b`` in elimination order)."""
        if not self._factored:
            raise RuntimeError("MultifrontalCholesky.solve before a successful factor()")
        b = np.asarray(b, dtype=np.float64)
        if b.shape != (self.n,):
            raise ValueError(f"MultifrontalCholesky.solve: expected shape ({self.n},), got {b.shape}")
        if self._split is None:
            y = b.copy()
            self._sweep(_forward, y, 0)
            self._sweep(_backward, y, 0)
            return y
        _, cb, root = self._split
        e_a, e_b = int(self._sn[self._ranges[0][1]]), int(self._sn[root])
        y_a = b.copy()
        y = b.copy()
        job = self._in_worker(self._sweep, _forward, y_a, 0)
        self._sweep(_forward, y, 1)
        job.result()
        # Each subtree subtracted its contributions from its own copy of the root's rows.
        y[:e_a] = y_a[:e_a]
        y[e_b:] += y_a[e_b:] - b[e_b:]
        tmp = self._tmps[1]
        _forward(y, root, root + 1, self._sn, self._fr_ptr, self._fronts, self._l_ptr, self._lstore, tmp)
        _backward(y, root, root + 1, self._sn, self._fr_ptr, self._fronts, self._l_ptr, self._lstore, tmp)
        job = self._in_worker(self._sweep, _backward, y, 0)
        self._sweep(_backward, y, 1)
        job.result()
        return y
